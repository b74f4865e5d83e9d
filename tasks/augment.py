"""Tasks of the build-job augmentation: one task per part, on the configured task runner."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.artifacts import create_table_artifact
from prefect.cache_policies import NONE
from prefect.futures import as_completed

from tacpat.augment.job import carve_part


@task(name="carve-parts", cache_policy=NONE, task_run_name="carve {label}")
def carve_parts_task(specs: list[tuple], label: str) -> list[tuple[str, dict]]:
    """Place and carve a batch of parts, write their STLs (tacpat.augment.job.carve_part; never raises)."""
    return [carve_part(spec) for spec in specs]


def parts_on(runner, tasks_per_worker: int = 4, workers: int = 2):
    """``run_parts`` for ``augment_job``: the parts as tasks on ``runner`` (an entered TaskRunner).

    Parts go in batches, ``tasks_per_worker`` x ``workers`` tasks in all (one part per task for
    small jobs): a task run costs ~5 ms on an idle machine and far more on a Dask worker, a small
    part ~10 ms of carving. Largest source files are dealt out first, round robin, so the big
    freeform parts spread over the batches.
    """
    def run_parts(specs: list, advance):
        order = sorted(specs, key=lambda s: -_size(s[1]))
        n_tasks = min(len(order), tasks_per_worker * workers)
        batches = [order[i::n_tasks] for i in range(n_tasks)] if n_tasks else []
        futures = [runner.submit(carve_parts_task, {"specs": b, "label": _label(b)}) for b in batches]
        for fut in as_completed(futures):
            results = fut.result()
            yield from results
            advance(len(results))
    return run_parts


def _label(batch: list[tuple]) -> str:
    return batch[0][0] if len(batch) == 1 else f"{len(batch)} parts ({batch[0][0]}, ...)"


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
