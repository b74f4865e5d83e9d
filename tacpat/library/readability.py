"""Readability of a library, measured by simulation through the line's own sensor and perception path.

For every pattern, K grasps are simulated: the pattern's face pressed into the simulated sensor at
a random pose (offsets uniform in +-``max_offset_mm`` along both sensor axes, rotation uniform in
+-``max_theta_deg``: the paper's perturbations, +-2.5 mm along the finger and +-3 deg, widened to
the perception evaluation's +-3 mm), rendered by the simulator with the line's configured sensor
parameters (:func:`tacpat.sensor.sim.render_pattern_press`, ``SimParams.from_config``: the same
frames the line gets), and identified against the **whole** library by
:func:`tacpat.perception.pipeline.identify_frame`. A grasp is *identified* (correct), *wrong* (another
pattern) or *rejected*; a pattern's readability is its identified share.

The simulator's ground truth (pattern id, pose) is only used to score the answer. ``sim`` overrides
let the simulator's assumptions be varied (e.g. ``{"press_depth_mm": 0.3}``) to show a result does
not hang on one of them.

Outputs (:func:`write_readability`): ``grasps.parquet`` / ``.csv`` (one row per grasp),
``patterns.parquet`` / ``.csv`` (one row per pattern with its counts and geometric features,
:mod:`tacpat.library.features`) and ``summary.json``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, fields, replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pandas as pd

from tacpat.atomic import atomic_output, atomic_write_text
from tacpat.errors import TacpatError


@dataclass(frozen=True)
class ReadGrasp:
    """One simulated grasp of one pattern."""

    pattern_id: int
    k: int
    x_mm: float
    y_mm: float
    theta_deg: float
    seed: int


def readability_grasps(ids, grasps_per_pattern: int, seed: int, max_offset_mm: float = 3.0,
                       max_theta_deg: float = 3.0) -> list[ReadGrasp]:
    """K grasps per pattern; grasp k of pattern p depends only on (seed, p, k)."""
    out = []
    for pid in np.asarray(ids, dtype=np.int64):
        for k in range(grasps_per_pattern):
            rng = np.random.default_rng([int(seed), int(pid), k])
            x, y = rng.uniform(-max_offset_mm, max_offset_mm, 2)
            theta = rng.uniform(-max_theta_deg, max_theta_deg)
            out.append(ReadGrasp(int(pid), k, float(x), float(y), float(theta),
                                 int(rng.integers(2**31))))
    return out


def sim_params(config, sim: dict | None = None):
    """The simulator's parameters from the line config, with ``sim`` overrides (checked)."""
    from tacpat.sensor.sim import SimParams

    params = SimParams.from_config(config.sensor)
    if sim:
        known = {f.name for f in fields(SimParams)}
        bad = sorted(set(sim) - known)
        if bad:
            raise TacpatError(f"simulator parameters {bad} do not exist; known: {sorted(known)}")
        try:
            params = replace(params, **sim)
        except (TypeError, ValueError) as exc:
            raise TacpatError(f"simulator parameters {sim}: {exc}") from None
    return params


# ------------------------------------------------------------------------- worker processes
_W: dict = {}


def _init_worker(library, config, params) -> None:
    from tacpat.perception.pipeline import get_index

    _W.update(lib=library, config=config, params=params,
              index=get_index(library, params.mm_per_px, config.perception,
                              config.resolve(config.perception.cache_dir), show_progress=False))


def _run(g: ReadGrasp) -> dict:
    from tacpat.perception.pipeline import identify_frame
    from tacpat.sensor.sim import render_pattern_press

    lib = _W["lib"]
    t0 = time.perf_counter()
    frame = render_pattern_press(lib.by_id(g.pattern_id), g.x_mm, g.y_mm, g.theta_deg,
                                 params=_W["params"], seed=g.seed)
    t1 = time.perf_counter()
    r = identify_frame(frame, lib, config=_W["config"], index=_W["index"])
    t2 = time.perf_counter()
    if r.identified:
        outcome = "identified" if r.pattern_id == g.pattern_id else "wrong"
    else:
        outcome = "rejected"
    return {**asdict(g), "outcome": outcome, "reason": (r.reason or "").split(":")[0],
            "predicted_id": r.pattern_id, "best_id": r.best_id, "second_id": r.second_id,
            "iou_loss": r.iou_loss, "margin": r.margin, "render_ms": 1000 * (t1 - t0),
            "identify_ms": 1000 * (t2 - t1)}


def measure_readability(library, config, grasps_per_pattern: int = 3, seed: int = 0,
                        workers: int = 1, sim: dict | None = None, pattern_ids=None,
                        max_offset_mm: float = 3.0, max_theta_deg: float = 3.0,
                        progress: bool = True) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """Simulate K grasps of every pattern and identify each against the whole library.

    Parameters
    ----------
    library : PatternLibrary
    config : LineConfig (its sensor and perception sections are used)
    grasps_per_pattern : K >= 1
    seed : grasp poses and sensor noise
    workers : processes (1..2 on the shared machine)
    sim : overrides of the simulator's parameters (``SimParams`` field names)
    pattern_ids : measure only these patterns (still identified against the whole library)

    Returns
    -------
    (grasps, patterns, summary) : per-grasp rows, per-pattern rows (counts + features), summary
    """
    from tacpat.library.features import library_features
    from tacpat.perception.pipeline import get_index
    from tacpat.progress import progress_bar

    if int(grasps_per_pattern) != grasps_per_pattern or grasps_per_pattern < 1:
        raise TacpatError(f"--grasps-per-pattern {grasps_per_pattern}: need a whole number >= 1")
    if int(workers) != workers or workers < 1:
        raise TacpatError(f"--workers {workers}: need a whole number >= 1")
    ids = library.ids if pattern_ids is None else np.asarray(sorted(set(pattern_ids)), np.int64)
    for pid in ids:
        library.by_id(int(pid))                                  # unknown ids fail here, clearly
    params = sim_params(config, sim)
    t_start = time.perf_counter()
    # Build (or load) the perception index once, before any worker forks.
    get_index(library, params.mm_per_px, config.perception,
              config.resolve(config.perception.cache_dir), show_progress=progress)
    todo = readability_grasps(ids, int(grasps_per_pattern), seed, max_offset_mm, max_theta_deg)
    rows = []
    with progress_bar(f"readability of {len(ids)} patterns", len(todo), progress) as advance:
        if workers == 1:
            _init_worker(library, config, params)
            for g in todo:
                rows.append(_run(g))
                advance()
        else:
            ctx = get_context("fork" if os.name == "posix" else "spawn")
            with ctx.Pool(int(workers), _init_worker, (library, config, params)) as pool:
                for row in pool.imap(_run, todo, chunksize=8):
                    rows.append(row)
                    advance()
    grasps = pd.DataFrame(rows)
    per = (grasps.assign(identified=grasps.outcome == "identified",
                         rejected=grasps.outcome == "rejected", wrong=grasps.outcome == "wrong")
           .groupby("pattern_id")
           .agg(grasps=("k", "size"), identified=("identified", "sum"),
                rejected=("rejected", "sum"), wrong=("wrong", "sum"),
                median_iou_loss=("iou_loss", "median"), max_iou_loss=("iou_loss", "max"))
           .reset_index())
    per["readability"] = per["identified"] / per["grasps"]
    feats = library_features(library)
    per = per.merge(feats, on="pattern_id", how="left")
    wall_s = time.perf_counter() - t_start
    summary = summarize(grasps, per)
    summary.update(library_version=library.version, library_size=len(library),
                   catalog=str(library.source) if library.source else None,
                   grasps_per_pattern=int(grasps_per_pattern), seed=int(seed),
                   max_offset_mm=max_offset_mm, max_theta_deg=max_theta_deg,
                   sim_overrides=dict(sim or {}), workers=int(workers), wall_s=round(wall_s, 1),
                   sim_params={k: _plain(v) for k, v in asdict(params).items()})
    return grasps, per, summary


def _plain(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v


def summarize(grasps: pd.DataFrame, per: pd.DataFrame) -> dict:
    """Shares and the patterns that were not read every time."""
    n = len(grasps)
    counts = grasps["outcome"].value_counts()
    rej = grasps[grasps.outcome == "rejected"]
    unread = per[per.identified < per.grasps].sort_values(["readability", "pattern_id"])
    return {
        "grasps": n, "patterns": len(per),
        "identified": int(counts.get("identified", 0)), "rejected": int(counts.get("rejected", 0)),
        "wrong": int(counts.get("wrong", 0)),
        "identified_share": round(float(counts.get("identified", 0)) / n, 6) if n else None,
        "rejection_reasons": {str(k): int(v) for k, v in rej["reason"].value_counts().items()},
        "patterns_not_always_read": len(unread),
        "patterns_never_read": int((per.identified == 0).sum()),
        "unread_pattern_ids": [int(i) for i in unread.pattern_id],
        "rejections_from_not_always_read": int(unread.rejected.sum()),
        "ms_per_grasp_median": {"render": round(float(grasps.render_ms.median()), 1),
                                "identify": round(float(grasps.identify_ms.median()), 1)},
    }


def write_readability(out_dir: str | Path, grasps: pd.DataFrame, per: pd.DataFrame,
                      summary: dict) -> dict[str, str]:
    """Write grasps/patterns as Parquet and CSV and summary.json (each atomically)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    for name, df in (("grasps", grasps), ("patterns", per)):
        with atomic_output(out / f"{name}.parquet", suffix=".tmp.parquet") as tmp:
            df.to_parquet(tmp, index=False)
        atomic_write_text(out / f"{name}.csv", df.to_csv(index=False))
        files[name] = str(out / f"{name}.parquet")
    files["summary"] = str(out / "summary.json")
    summary = {**summary, "files": files}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=str))
    return files


def _exact_indentation_mm(frame) -> np.ndarray:
    """The simulator's exact gel indentation of a frame (ground truth, evaluation only)."""
    exact = getattr(frame, "true_depth_mm", None)         # simulated frames with reconstructed depth
    if exact is not None:
        return np.asarray(exact, dtype=float)
    if getattr(frame, "depth_kind", "exact") != "exact":
        raise TacpatError("the frame carries reconstructed depth and no true_depth_mm: the gel's "
                          "exact indentation is only known to the simulator")
    return np.asarray(frame.depth_mm, dtype=float)      # frames whose depth is the exact one


def piece_imprint_depths(library, config, pattern_ids=None, sim: dict | None = None) -> pd.DataFrame:
    """How far the simulated gel enters each piece of each pattern (the physics behind readability).

    Each pattern is rendered noise-free, centred, by the simulator with the line's parameters;
    for every edge-connected piece (:func:`tacpat.library.features.piece_labels`) the row gives
    its triangles, its inradius (largest inscribed disc, mm) and ``dip`` = the largest rise of the
    gel above the face level over the piece, as a share of the face's indentation (0: the gel
    stays pressed as if the piece were not engraved; 1: the gel leaves the recess floor free).
    Read from the simulator's exact indentation (ground truth), not from what perception sees.
    """
    from tacpat.library.features import _piece_inradius_mm, piece_labels
    from tacpat.pattern import rasterize_mask
    from tacpat.sensor.sim import render_pattern_press

    params = sim_params(config, sim)
    ids = library.ids if pattern_ids is None else np.asarray(pattern_ids, dtype=np.int64)
    rows = []
    for pid in ids:
        p = library.by_id(int(pid))
        frame = render_pattern_press(p, 0.0, 0.0, 0.0, params=params, seed=0, noise_scale=0.0)
        depth = _exact_indentation_mm(frame)
        whole = rasterize_mask(p.triangles_mm, frame.mm_per_px, frame.shape_hw)
        face = float(np.median(depth[~whole & (depth > 0.2 * depth.max())]))
        idx = np.asarray(p.meta["triangle_index"], dtype=np.int64)
        labels = piece_labels(library.grid, idx)
        for k in range(labels.max() + 1):
            m = rasterize_mask(p.triangles_mm[labels == k], frame.mm_per_px, frame.shape_hw)
            if not m.any():
                continue
            rows.append({"pattern_id": int(pid), "piece": k, "triangles": int((labels == k).sum()),
                         "inradius_mm": _piece_inradius_mm(library.grid, tuple(idx[labels == k])),
                         "dip": float((face - depth[m]).max() / face),
                         "dip_mean": float((face - depth[m]).mean() / face)})
    return pd.DataFrame(rows)
