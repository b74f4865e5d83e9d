"""`make demo`: the whole line on the simulated cell, through the flows (flows/line.py runs it).

1. ensure the pattern library (``library.catalog``; built if missing);
2. augment the sample build job (``catalogs/sample_job/job.yaml``: the paper's stairs, cylinder
   and two cubes, and a guide vane), every part carved with its own leased pattern;
3. sort and pack it in the simulated cell: the 3D camera finds each part on the table, the robot
   picks it, the simulated GelSight Mini reads the imprint, perception identifies the part and
   refines its pose, the robot inserts it into its shadow box (or drops it in the reject bin);
4. print a summary and where the outcome log, the recording and the artifacts are.

Everything the demo writes goes under its output folder (``out/demo`` by default): its own config
(``line_config.yaml``, the project's with every generated path moved into the folder), leases,
caches, the augmented job, the simulated world, outcome log, recording and reports. Nothing is
written into tracked folders. This module holds the plain parts (config, summary text); the
orchestration is in flows/line.py.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from tacpat.atomic import atomic_write_text
from tacpat.config import LineConfig, load_line_config

SAMPLE_JOB = Path(__file__).resolve().parent.parent / "catalogs" / "sample_job" / "job.yaml"


def demo_config(out_dir: str | Path, base: LineConfig | None = None) -> Path:
    """Write ``<out_dir>/line_config.yaml``: ``base`` with every generated path under ``out_dir``."""
    out_dir = Path(out_dir).resolve()
    base = base or load_line_config()
    raw = base.model_dump(mode="json", exclude={"source"})
    raw["library"]["catalog"] = str(base.resolve(base.library.catalog))
    raw["augment"]["lease_db"] = str(out_dir / "leases.sqlite")
    raw["augment"]["cache_dir"] = str(out_dir / "cache" / "geometry")
    raw["perception"]["cache_dir"] = str(out_dir / "cache")
    for key in ("jobs_dir", "outcomes_dir", "recordings_dir", "state_dir", "reports_dir"):
        raw["flows"][key] = str(out_dir / key.removesuffix("_dir"))
    # Job manifests written elsewhere may name the sample parts (limits.input_dirs).
    raw["limits"]["input_dirs"] = [*raw["limits"]["input_dirs"], str(SAMPLE_JOB.parent / "parts")]
    path = out_dir / "line_config.yaml"
    atomic_write_text(path, "# written by `tacpat demo`: the project's line_config.yaml with every "
                            "generated path in this folder\n" + yaml.safe_dump(raw, sort_keys=False))
    load_line_config(path)  # the file it wrote is a valid config
    return path


def format_summary(summary: dict) -> str:
    """What the demo prints at the end."""
    lib, aug, pack = summary["library"], summary["augment"], summary["pack"]
    lines = [f"library   {lib['catalog']}: {lib['size']} patterns (version {lib['version']})",
             (f"augment   job {aug['job']}: {aug['augmented']} of {aug['parts']} parts carved, "
             f"{aug['failed']} failed -> {aug['out_dir']}"),
             (f"pack      run {pack['run_id']} on {pack['cell']}: {pack['done']} handled, "
             f"{pack['inserted']} inserted, {pack['rejected']} rejected, {pack['faults']} faults, "
             f"{pack['left_on_table']} left on the table"), ""]
    lines.append(f"  {'part':<12}{'status':<10}{'box':<14}{'Y_ref mm':>9}  reason")
    for p in pack["parts"]:
        y = "" if p["y_ref_mm"] is None else f"{p['y_ref_mm']:.3f}"
        lines.append(f"  {p['part']!s:<12}{p['status']:<10}{p['box']:<14}{y:>9}  {p['reason'] or ''}")
    lines += ["",
              f"outcome log  {pack['outcome_log']}   (tacpat qa report --logs {pack['outcomes_dir']})",
              f"recording    {pack['recording']}   (open in Foxglove)",
              (f"artifacts    {aug['out_dir']} (STLs, job.3mf, job_catalog.parquet, report.md); "
              f"Prefect artifacts 'augmentation-*', 'sort-and-pack-*' on the Prefect server"),
              f"config       {summary['config']}"]
    return "\n".join(lines)
