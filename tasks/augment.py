"""Tasks of the build-job augmentation: one task per part, on the configured task runner."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.artifacts import create_table_artifact
from prefect.cache_policies import NONE
from prefect.futures import as_completed

from tacpat.augment.job import carve_part


@task(name="carve-part", cache_policy=NONE, task_run_name="carve {spec[0]}")
def carve_part_task(spec: tuple) -> tuple[str, dict]:
    """Place and carve one part and write its STL (tacpat.augment.job.carve_part; never raises)."""
    return carve_part(spec)


def parts_on(runner):
    """``run_parts`` for ``augment_job``: every part a task on ``runner`` (an entered TaskRunner)."""
    def run_parts(specs: list, advance):
        # Largest source files first: a big freeform part must not start last.
        order = sorted(specs, key=lambda s: -_size(s[1]))
        futures = [runner.submit(carve_part_task, {"spec": s}) for s in order]
        for fut in as_completed(futures):
            yield fut.result()
            advance()
    return run_parts


def _size(path: str) -> int:
    try:
        return Path(path).stat().st_size
    except OSError:
        return 0


@task(name="augmentation-artifact", cache_policy=NONE)
def augmentation_artifact(summary: dict, rows: list[dict]) -> None:
    """The per-part results as a table artifact (key ``augmentation-<job>``)."""
    table = [{"part": r["part"], "pattern": r["pattern_id"], "face": r["face"],
              "destination": r["destination"], "status": r["status"],
              "removed_mm3": None if r["removed_volume_mm3"] is None else round(r["removed_volume_mm3"], 3),
              "stl": r["output_stl"], "reason": r["reason"]} for r in rows]
    key = "augmentation-" + "".join(c if c.isalnum() else "-" for c in summary["job"].lower())
    create_table_artifact(table, key=key, description=(
        f"job {summary['job']}: {summary['augmented']} of {summary['parts']} parts augmented, "
        f"{summary['failed']} failed -> {summary['out_dir']}"))
