"""Build-job augmentation: one manifest in; job catalog, STLs, 3MF and a per-part table out."""

from __future__ import annotations

from prefect import flow, get_run_logger

import tasks.settings  # noqa: F401 - line defaults for Prefect
from tacpat.config import load_line_config
from tasks.augment import augmentation_artifact, parts_on
from tasks.runner import task_runner_for


@flow(name="augment-build-job")
def augment_build_job(manifest: str, out: str | None = None, task_runner: str | None = None,
                      dask_address: str | None = None, write_3mf: bool = True,
                      config: str | None = None) -> dict:
    """Carve every part of the job in ``manifest`` with its own leased pattern, parts in parallel.

    ``out`` defaults to ``<flows.jobs_dir>/<job id>`` (where sort-and-pack finds the job).
    ``task_runner`` (threads | dask) and ``dask_address`` override ``flows.*`` for this run.
    """
    from tacpat.augment import CarveSettings, augment_job, lease_store_from_config, load_manifest
    from tacpat.library import load_library
    from tacpat.limits import InputLimits

    cfg = load_line_config(config)
    limits = InputLimits.from_config(cfg)
    job = load_manifest(manifest, limits, [cfg.resolve(d) for d in cfg.limits.input_dirs])
    out_dir = out or str(cfg.resolve(cfg.flows.jobs_dir) / job.job)
    lib = load_library(cfg.resolve(cfg.library.catalog))
    usable = [p for p in lib.patterns if p.meta.get("status") != "retired"]
    with task_runner_for(cfg.flows, task_runner, dask_address) as runner:
        report = augment_job(job, out_dir, usable, lib.version,
                             lease_store_from_config(cfg),
                             CarveSettings.from_config(cfg.augment), workers=cfg.flows.threads,
                             show_progress=False, write_3mf=write_3mf,
                             cache_dir=cfg.resolve(cfg.augment.cache_dir),
                             run_parts=parts_on(runner, workers=cfg.flows.threads), limits=limits)
    summary = report.summary()
    get_run_logger().info("job %s: %d of %d parts augmented (%d reused), %d failed, %.1f s -> %s",
                          job.job, summary["augmented"], summary["parts"], summary["reused"],
                          summary["failed"], summary["wall_s"], out_dir)
    for f in summary["failures"]:
        get_run_logger().warning("failed %s: %s", f["part"], f["reason"])
    augmentation_artifact(summary, report.rows)
    return summary


if __name__ == "__main__":
    import sys

    augment_build_job(sys.argv[1])
