"""Perception speed: identification + registration after the mask, against a plain baseline.

For candidate sets of 30, 1,095, 10,000 and 100,000 patterns (the default library and the bench's
expanded libraries, which share their first 1,095 patterns), on simulator frames of patterns from the
default library at 320 x 240:

* ours: :func:`tacpat.perception.pipeline.identify_segmented` (descriptor shortlist, aligned IoU,
  decision, contour registration), per frame, median and p95;
* baseline, in the same run: a plain loop over the candidates (the paper's procedure as written):
  each pattern's mask rasterised with OpenCV at the imprint's centroid, IoU with OpenCV, the best
  one registered with FilterReg (probreg) from the mask's bounding-box centre;
* segmentation separately (it does not depend on the candidate count);
* a whole frame at 320 x 240 as the line runs it: depth reconstructed from the colour image with the
  sensor's calibration (:meth:`ColourCalibration.depth_mm`, what a real sensor's driver does), then
  segmentation, identification among the 1,095 default patterns and registration.

The speed-up is baseline median / ours median. At 100,000 candidates the baseline runs on fewer
frames (it takes seconds per frame); the count is in the table.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from tacpat.config import load_line_config
from tacpat.coordinates import mm_from_px
from tacpat.pattern import rasterize_mask

SIZES = (30, 1095, 10_000, 100_000)
# TACPAT_BENCH_PERCEPTION_SIZES=30,1095 skips the expanded libraries (building and indexing 100,000
# patterns takes minutes on a fresh checkout).
SIZES_ENV = "TACPAT_BENCH_PERCEPTION_SIZES"
N_FRAMES = 30
N_BASELINE_FRAMES = {30: 30, 1095: 30, 10_000: 6, 100_000: 2}


def _frames(lib, n: int, seed: int = 7):
    from tacpat.sensor.sim import SimParams, render_pattern_press

    cfg = load_line_config()
    params = SimParams.from_config(cfg.sensor)
    rng = np.random.default_rng(seed)
    ids = rng.choice(np.asarray(lib.ids), size=n, replace=False)
    out = []
    for k, pid in enumerate(ids):
        x, y, th = rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0), rng.uniform(-3.0, 3.0)
        out.append(render_pattern_press(lib.by_id(int(pid)), x, y, th, params=params, seed=1000 + k))
    return out


def baseline_identify(frame, seg, patterns, point_cloud) -> tuple[int, float, tuple]:
    """The plain loop: per-pattern OpenCV IoU at the centroid, then FilterReg of the best."""
    from tacpat.perception.register import register

    mask = seg.mask.astype(np.uint8)
    m = cv2.moments(mask, binaryImage=True)
    c_mm = mm_from_px(np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]]), frame.shape_hw, frame.mm_per_px)
    best, best_loss = None, np.inf
    for p in patterns:
        pm = rasterize_mask(p.triangles_mm, frame.mm_per_px, frame.shape_hw, c_mm[0], c_mm[1], 0.0).view(np.uint8)
        inter = cv2.countNonZero(cv2.bitwise_and(pm, mask))
        union = cv2.countNonZero(cv2.bitwise_or(pm, mask))
        loss = 1.0 - inter / union
        if loss < best_loss:
            best, best_loss = p, loss
    v, u = np.nonzero(seg.mask)
    box_mm = mm_from_px(np.array([(u.min() + u.max()) / 2, (v.min() + v.max()) / 2]), frame.shape_hw, frame.mm_per_px)
    reg = register(point_cloud(best), frame.point_cloud_mm(seg.mask), (box_mm[0], box_mm[1], 0.0),
                   method="filterreg")
    return best.pattern_id, best_loss, (reg.x_mm, reg.y_mm, reg.theta_deg)


def _whole_frame(frames, lib, cfg) -> dict:
    """Reconstruction + segmentation + identification (1,095 candidates) + registration, per frame."""
    from tacpat.perception.pipeline import get_index, identify_frame
    from tacpat.sensor.sim import SimParams
    from tacpat.sensor.sim_calibration import sensor_calibration

    cal = sensor_calibration(SimParams.from_config(cfg.sensor))
    index = get_index(lib, frames[0].mm_per_px, cfg.perception, cfg.resolve(cfg.perception.cache_dir),
                      show_progress=False)
    rec_t, tot_t = [], []
    for f in frames:
        t0 = time.perf_counter()
        cal.depth_mm(f.rgb, f.background_rgb)
        t1 = time.perf_counter()
        identify_frame(f, lib, config=cfg, index=index)
        t2 = time.perf_counter()
        rec_t.append(t1 - t0)
        tot_t.append(t2 - t0)
    return {"reconstruction": _stat_ms(rec_t), "total": _stat_ms(tot_t)}


def _stat_ms(values) -> dict:
    v = np.asarray(values, float) * 1000
    return {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)), "n": int(v.size)}


def run(out_dir: Path) -> dict:
    from tacpat.bench.library import bench_library
    from tacpat.library import load_library
    from tacpat.perception.pipeline import (
        _OUTLINES,
        _PointClouds,
        _segmenter,
        get_index,
        identify_segmented,
    )

    cfg = load_line_config()
    pc = cfg.perception
    base = load_library(cfg.resolve(cfg.library.catalog))
    frames = _frames(base, N_FRAMES)
    seg_fn = _segmenter(pc)
    seg_t, segs = [], []
    for f in frames:
        t0 = time.perf_counter()
        segs.append(seg_fn.segment(f))
        seg_t.append(time.perf_counter() - t0)
    figures: dict = {"frames": N_FRAMES, "resolution": f"{frames[0].shape_hw[1]}x{frames[0].shape_hw[0]}",
                     "segmentation": _stat_ms(seg_t), "sizes": {}}
    figures["whole_frame"] = _whole_frame(frames, base, cfg)

    def clouds_of(lib):
        return lambda p: _PointClouds.get(p, str(lib.version), cfg.resolve(pc.cache_dir))

    for p in base.patterns:  # the point clouds exist before timing (cached on disk after one run)
        if any(p.pattern_id == f.truth.pattern_id for f in frames):
            clouds_of(base)(p)
    rows = []
    import os

    sizes = tuple(int(x) for x in os.environ.get(SIZES_ENV, "").split(",") if x) or SIZES
    for size in sizes:
        size_frames, size_segs = frames, segs
        if size < len(base):
            # A job's leased set: the true pattern and size - 1 others.
            lib = base
            rng = np.random.default_rng(size)
            others = rng.choice(np.setdiff1d(base.ids, [f.truth.pattern_id for f in frames]),
                                size=size - 1, replace=False)
            cand_sets = [np.concatenate([[f.truth.pattern_id], others]) for f in frames]
        elif size == len(base):
            lib, cand_sets = base, [None] * len(frames)
        else:
            # Frames of this library's own patterns (the expanded libraries grow v1, not the default).
            lib = bench_library(size, progress=False)
            cand_sets = [None] * len(frames)
            size_frames = _frames(lib, N_FRAMES, seed=size)
            size_segs = [seg_fn.segment(f) for f in size_frames]
        t0 = time.perf_counter()
        # Separability (the decision's thresholds) is precomputed for the default library; for the
        # bench's 10k / 100k libraries the index alone is built (the decision falls back to max_loss).
        if lib is not base:
            print(f"index of the {size:,}-pattern library: loaded if cached, else built (~15 ms a pattern)",
                  flush=True)
        index = get_index(lib, frames[0].mm_per_px, pc, cfg.resolve(pc.cache_dir),
                          separability=lib is base, show_progress=False)
        build_s = time.perf_counter() - t0
        # Each part's pattern is new to the line: nothing kept per pattern from earlier frames
        # (its registration outline, its unpacked table) helps the timed frames.
        _OUTLINES.clear()
        index._luts.clear()
        ours_t, ours_ok, ours_wrong = [], 0, 0
        for f, s, cands in zip(size_frames, size_segs, cand_sets):
            t0 = time.perf_counter()
            r = identify_segmented(f, s, lib, cands, cfg, index)
            ours_t.append(time.perf_counter() - t0)
            ours_ok += int(r.identified and r.pattern_id == f.truth.pattern_id)
            ours_wrong += int(r.identified and r.pattern_id != f.truth.pattern_id)  # the rest refused
        nb = min(N_BASELINE_FRAMES[size], len(frames))
        base_t, base_ok = [], 0
        pats_all = lib.patterns
        for f, s, cands in list(zip(size_frames, size_segs, cand_sets))[:nb]:
            pats = pats_all if cands is None else [lib.by_id(int(i)) for i in cands]
            t0 = time.perf_counter()
            pid, _, _ = baseline_identify(f, s, pats, clouds_of(lib))
            base_t.append(time.perf_counter() - t0)
            base_ok += int(pid == f.truth.pattern_id)
        o, b = _stat_ms(ours_t), _stat_ms(base_t)
        entry = {"ours": o, "ours_correct": ours_ok, "ours_wrong": ours_wrong, "baseline": b, "baseline_correct": base_ok,
                 "speedup_median": b["median_ms"] / o["median_ms"], "index_build_or_load_s": build_s,
                 "library_size": len(lib)}
        figures["sizes"][str(size)] = entry
        rows.append((size, o, b, entry["speedup_median"], ours_ok, ours_wrong, len(frames), base_ok, nb, build_s))
    print(f"segmentation: median {figures['segmentation']['median_ms']:.1f} ms, "
          f"p95 {figures['segmentation']['p95_ms']:.1f} ms ({N_FRAMES} frames)")
    wf = figures["whole_frame"]
    print(f"whole frame (reconstruction + segmentation + identification among {len(base)} + registration): "
          f"median {wf['total']['median_ms']:.1f} ms, p95 {wf['total']['p95_ms']:.1f} ms "
          f"(reconstruction alone median {wf['reconstruction']['median_ms']:.1f} ms)")
    print(f"{'candidates':>10} | {'ours med':>8} {'p95':>7} {'correct':>7} {'wrong':>5} | {'baseline med':>12} "
          f"{'p95':>8} {'correct':>7} | {'speed-up':>8} | index s   (ours: correct + wrong + refused = frames)")
    for size, o, b, sp, ok, bad, n, bok, nb, bs in rows:
        print(f"{size:>10} | {o['median_ms']:>8.1f} {o['p95_ms']:>7.1f} {ok:>3}/{n:<3} {bad:>5} | "
              f"{b['median_ms']:>12.1f} {b['p95_ms']:>8.1f} {bok:>3}/{nb:<3} | {sp:>7.1f}x | {bs:.1f}")
    return figures
