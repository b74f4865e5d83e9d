"""Perception timings of this checkout, for an interleaved before / after comparison of two checkouts.

Run it alternately in each checkout (same machine, one after the other, a few rounds), e.g. with a
git worktree of the older commit sharing this checkout's index cache (``ln -s`` its ``out/cache``):

    for r in 1 2 3 4; do
      (cd ../old && PYTHONPATH=. ../main/.venv/bin/python ../main/scripts/perception_rounds.py before$r)
      .venv/bin/python scripts/perception_rounds.py after$r
    done

Each run times the bench's 30 frames (:func:`tacpat.bench.perception._frames`) three times over:
identification + registration after the mask among the 1,095 default patterns, and the whole frame as
the line runs it (reconstruction from colour, segmentation, identification, registration). It prints
one JSON line: median and p95 in ms per stage. Ratios between the two checkouts' lines of the same
round are the figure; absolute times move with the machine's load.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace

import numpy as np

from tacpat.bench.perception import _frames
from tacpat.config import load_line_config
from tacpat.library import load_library
from tacpat.perception.pipeline import _segmenter, get_index, identify_segmented
from tacpat.sensor.sim import SimParams
from tacpat.sensor.sim_calibration import sensor_calibration


def main(label: str, rounds: int = 3) -> None:
    cfg = load_line_config()
    pc = cfg.perception
    lib = load_library(cfg.resolve(cfg.library.catalog))
    frames = _frames(lib, 30)
    cal = sensor_calibration(SimParams.from_config(cfg.sensor))
    index = get_index(lib, frames[0].mm_per_px, pc, cfg.resolve(pc.cache_dir), show_progress=False)
    seg = _segmenter(pc)
    segs = [seg.segment(f) for f in frames]
    for f, s in zip(frames[:3], segs[:3]):  # warm-up (and first-call compilation)
        identify_segmented(f, s, lib, None, cfg, index)
    times: dict[str, list[float]] = {"after_mask": [], "whole": [], "reconstruction": [], "segmentation": []}
    for _ in range(rounds):
        for f, s in zip(frames, segs):
            t0 = time.perf_counter()
            identify_segmented(f, s, lib, None, cfg, index)
            times["after_mask"].append(time.perf_counter() - t0)
        for f in frames:
            t0 = time.perf_counter()
            g = replace(f, depth_mm=cal.depth_mm(f.rgb, f.background_rgb))
            t1 = time.perf_counter()
            s = seg.segment(g)
            t2 = time.perf_counter()
            identify_segmented(g, s, lib, None, cfg, index)
            t3 = time.perf_counter()
            times["whole"].append(t3 - t0)
            times["reconstruction"].append(t1 - t0)
            times["segmentation"].append(t2 - t1)
    out = {k: {"median_ms": round(float(np.median(v)) * 1e3, 2), "p95_ms": round(float(np.percentile(v, 95)) * 1e3, 2)}
           for k, v in times.items()}
    print(label, json.dumps(out), flush=True)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "run")
