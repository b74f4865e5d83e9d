"""Nightly library expansion: add K patterns (incremental delta(S) check), then report on the library."""

from __future__ import annotations

from prefect import flow, get_run_logger

import tasks.settings  # noqa: F401 - line defaults for Prefect
from tacpat.config import load_line_config
from tacpat.errors import TacpatError
from tasks import library as lib_tasks


@flow(name="expand-library", log_prints=False)
def expand_library(k: int = 1000, seed: int | None = None, catalog: str | None = None,
                   report: bool = True, max_candidates: int | None = None,
                   config: str | None = None) -> dict:
    """Add ``k`` patterns to the catalog (default: ``library.catalog``) and report on it.

    ``seed`` defaults to ``library.seed``: every expansion draws its own candidates anyway (the
    candidate stream starts at the first new id).
    """
    cfg = load_line_config(config)
    if not 1 <= k <= cfg.flows.expand_k_max:
        raise TacpatError(f"k = {k}: an expansion adds 1..{cfg.flows.expand_k_max} patterns "
                          "(flows.expand_k_max)")
    if max_candidates is not None and max_candidates < k:
        raise TacpatError(f"max_candidates = {max_candidates} < k = {k}: give at least k candidates")
    path = str(cfg.resolve(catalog or cfg.library.catalog))
    log = get_run_logger()
    result = lib_tasks.expand_catalog(path, k, cfg.library.seed if seed is None else seed,
                                      max_candidates)
    log.info("added %d of %d requested patterns (acceptance %.1f%%): %s has %d patterns",
             result["accepted"], k, 100 * result["acceptance"], path, result["size"])
    rep = None
    if report:
        out = lib_tasks.report_dir(cfg.resolve(cfg.flows.reports_dir), result["version"])
        rep = lib_tasks.library_report(path, str(out), cfg.sensor.mm_per_px)
        log.info("delta(S) = %.4f, closest pair IoU loss %s -> %s", rep["delta_S"],
                 rep["closest_iou_loss"], out)
    lib_tasks.expansion_artifact(result, rep)
    return {"expansion": result, "report": rep}


if __name__ == "__main__":
    expand_library()
