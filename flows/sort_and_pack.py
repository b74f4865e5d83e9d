"""Sort-and-pack a printed job: each part detected, picked, identified, refined, boxed or rejected."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger

import tasks.settings  # noqa: F401 - line defaults for Prefect
from tacpat.config import load_line_config
from tacpat.errors import TacpatError
from tasks import pack as pack_tasks


@flow(name="sort-and-pack")
def sort_and_pack(job: str, job_dir: str | None = None, seed: int = 0, fresh: bool = False,
                  config: str | None = None) -> dict:
    """Pack every part of printed job ``job`` in the cell of ``cell.id``; one run per cell at a time.

    ``job_dir`` defaults to ``<flows.jobs_dir>/<job>`` (where augment-build-job put it). A run
    stopped or crashed and started again carries on where it stopped (the simulated cell's world
    and the outcome log say which parts are packed); ``fresh`` starts the simulated table over.
    """
    import shutil
    import time

    from tacpat.augment.leases import lease_store_from_config
    from tacpat.cell import JobContext, PerceptionContext, open_cell
    from tacpat.library import load_library
    from tacpat.logs.pack_run import PackRun, tap_cell_camera
    from tacpat.logs.run import cell_lock, config_hash, new_run_id, software_version

    cfg = load_line_config(config)
    log = get_run_logger()
    folder = Path(job_dir) if job_dir else cfg.resolve(cfg.flows.jobs_dir) / job
    if not (folder / "job_catalog.parquet").is_file():
        raise TacpatError(f"job {job}: no job catalog in {folder}; augment the job first "
                          "(flow augment-build-job, or tacpat augment JOB.yaml --out DIR)")
    state = cfg.resolve(cfg.flows.state_dir)
    run_id = new_run_id()
    with cell_lock(state, cfg.cell.id, {"run": run_id, "job": job}):
        world_dir = state / "worlds" / cfg.cell.id / job
        if fresh and world_dir.exists():
            shutil.rmtree(world_dir)
        library = load_library(cfg.resolve(cfg.library.catalog))
        ctx = JobContext.from_job_dir(folder, library)
        if ctx.job_id != job:
            raise TacpatError(f"{folder} holds job {ctx.job_id}, not {job}")
        run = PackRun(run_id=run_id, job=ctx, cell_id=cfg.cell.id,
                      outcomes_dir=cfg.resolve(cfg.flows.outcomes_dir),
                      recordings_dir=cfg.resolve(cfg.flows.recordings_dir),
                      leases=lease_store_from_config(cfg),
                      config_hash=config_hash(cfg), software_version=software_version())
        try:
            run.release_packed()
            with open_cell(cfg, seed=seed, world_dir=world_dir) as cell:
                added = cell.load_job(folder)
                log.info("job %s on %s: %d parts, %d already packed by earlier runs, %d laid on the "
                         "table now", job, cfg.cell.id, len(ctx.rows), run.progress.already_packed, added)
                perception = PerceptionContext.create(library, cfg, echo=log.info)
                tap_cell_camera(cell, lambda image: run.recording.record_depth(
                    image, cfg.flows.record_point_clouds))
                progress = pack_tasks.LiveProgress(cfg.cell.id, job, run.progress.total)
                t_loop = time.perf_counter()
                try:
                    left = _pack_rounds(cell, ctx, perception, run, progress, cfg.flows.max_rounds)
                finally:
                    progress.close()
                loop_s = time.perf_counter() - t_loop
        finally:
            summary = run.close()
    summary["left_on_table"] = len(left)
    summary["pack_loop_s"] = round(loop_s, 4)  # detect + pack rounds (the bench compares it)
    pack_tasks.final_artifacts(summary)
    log.info("run %s: %s; outcome log %s, recording %s", run_id, run.progress.line(),
             summary["outcome_log"], summary["recording"])
    return summary


def _pack_rounds(cell, ctx, perception, run, progress, max_rounds: int) -> list:
    """Detect the table and pack what is on it, until it is empty or ``max_rounds`` are done.

    One camera pass serves a round: the simulated parts lie apart and stay put while a neighbour
    is picked. A part a fault left on the table is tried again in the next round. Returns the
    detections still on the table at the end.
    """
    log = get_run_logger()
    for round_no in range(1, max_rounds + 1):
        left = pack_tasks.detect_table(cell)
        if not left:
            return []
        log.info("round %d: %d parts on the table", round_no, len(left))
        for det in left:
            label = det.truth_name or f"{det.model}@{run.attempt + 1}"
            result, _ = pack_tasks.pack_one(cell, det, ctx, perception, run, label)
            log.info("%s -> %s %s%s | %s", result.part or det.model, result.box, result.status,
                     f" ({result.reason})" if result.reason else "", run.progress.line())
            progress.update(run.progress)
    return pack_tasks.detect_table(cell)


if __name__ == "__main__":
    import sys

    sort_and_pack(sys.argv[1])
