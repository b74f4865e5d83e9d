"""Library figures: build 1095, expand to 10k and 100k, cost of the incremental delta(S) check.

Run with ``.venv/bin/python -m tacpat.bench library`` (part of ``make bench``).

* Build time of the paper library v1 (``catalogs/patterns.parquet``) and of the readable
  library v2 (``catalogs/patterns_v2.parquet``: readability rule + IoU separation) from their
  recorded parameters, in the same run (v2 / v1 ratio), and that both reproduce the committed
  catalogs' versions.
* Expansion of v1 1095 -> 10,000 -> 100,000 (seed BENCH_SEED; v1's rules, which can grow that
  far: v2's IoU check is linear in the library size), with the acceptance rate along the way:
  where acceptance collapses, if it does. The libraries are cached as
  ``out/bench/library_10000.parquet`` and ``out/bench/library_100000.parquet`` for other
  benchmarks (``bench_library(size)``).
* Cost per candidate of the incremental check at 1k, 10k, 100k patterns, for the same fresh
  candidates, three ways: a plain per-pattern Python loop (baseline), a vectorised numpy scan
  over the whole library, and the k-d-tree-pruned exact check the build uses (per candidate, and
  batched as in the build). All three must agree on every decision.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from tacpat.library import (
    DispersionIndex,
    PatternLibrary,
    build_library,
    expand_library,
    load_library,
    save_library,
)
from tacpat.library.anneal import anneal_candidates
from tacpat.library.build import build_params, candidate_seeds
from tacpat.library.hu import hu_from_raw, log_hu, triangle_raw_moments

BENCH_SEED = 2026
CACHE_DIR = Path(__file__).resolve().parents[2] / "out" / "bench"
SIZES = (1_000, 10_000, 100_000)
CATALOGS = Path(__file__).resolve().parents[2] / "catalogs"
V1_CATALOG = CATALOGS / "patterns.parquet"        # the paper's rules; the scale benchmarks grow it
V2_CATALOG = CATALOGS / "patterns_v2.parquet"     # readability rule + IoU separation


def _cache_path(size: int, cache_dir: Path = CACHE_DIR) -> Path:
    return Path(cache_dir) / f"library_{size}.parquet"


def bench_library(size: int, cache_dir: Path = CACHE_DIR, progress: bool = True) -> PatternLibrary:
    """A library of ``size`` patterns: up to the default library's size, its first ``size``
    patterns; beyond, the committed paper library v1 expanded with BENCH_SEED (v2's IoU rule is
    linear in the library size and does not grow to 100k).

    Loaded from ``out/bench/library_<size>.parquet`` when cached there, else built (10k and 100k
    are built in steps 1095 -> 10,000 -> 100,000 so they share their first patterns) and cached.
    """
    default = load_library()
    if size <= len(default):
        return PatternLibrary(default.table.iloc[:size], default.spec)
    path = _cache_path(size, cache_dir)
    if path.is_file():
        lib = load_library(path)
        if len(lib) == size:
            return lib
    base = load_library(V1_CATALOG)
    start = bench_library(10_000, cache_dir, progress) if size > 10_000 else base
    lib = expand_library(start, size - len(start), seed=BENCH_SEED, progress=progress)
    save_library(lib, path)
    return lib


def _fresh_candidates(lib: PatternLibrary, count: int) -> np.ndarray:
    """Log-Hu moments of ``count`` annealed candidates not drawn by any build (own stream)."""
    grid = lib.grid
    seeds = candidate_seeds(BENCH_SEED, 10**9, 0, count)
    res = anneal_candidates(grid, seeds, lib.spec["n_triangles_min"], lib.spec["n_triangles_max"])
    raw = res.selected.astype(float) @ triangle_raw_moments(grid.triangles_mm)
    return log_hu(hu_from_raw(raw))


def _python_loop_accepts(H_list: list, h: np.ndarray, alpha: float) -> bool:
    """Baseline: one pattern at a time in plain Python, both directions of d."""
    h = [float(v) for v in h]
    inv_h = [1.0 / abs(v) for v in h]
    for Hj in H_list:
        d_new = 0.0
        d_old = 0.0
        for m in range(7):
            diff = abs(Hj[m] - h[m])
            d_new += diff * inv_h[m]
            d_old += diff / abs(Hj[m])
        if d_new <= alpha or d_old <= alpha:
            return False
    return True


def _per_candidate_ms(fn, items, repeats: int = 3) -> float:
    """Best of ``repeats`` timings (the machine is shared: the minimum is the least disturbed)."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for it in items:
            fn(it)
        best = min(best, time.perf_counter() - t0)
    return best / len(items) * 1e3


def check_cost(lib: PatternLibrary, n: int, cand: np.ndarray, n_loop: int) -> dict:
    """ms per candidate of the three checks against the first ``n`` patterns of ``lib``."""
    alpha = lib.spec["alpha"]
    H = np.ascontiguousarray(lib.hu_log[:n])
    index = DispersionIndex(H, alpha, symmetric=True)
    H_list = H.tolist()
    decisions = {
        "tree": [index.accepts(h) for h in cand],
        "vectorised": [index.min_d_brute(h) > alpha for h in cand],
        "python_loop": [_python_loop_accepts(H_list, h, alpha) for h in cand[:n_loop]],
    }
    agree = (decisions["tree"] == decisions["vectorised"]
             and decisions["python_loop"] == decisions["tree"][:n_loop])
    ms_loop = _per_candidate_ms(lambda h: _python_loop_accepts(H_list, h, alpha), cand[:n_loop])
    ms_vec = _per_candidate_ms(index.min_d_brute, cand)
    ms_tree = _per_candidate_ms(index.accepts, cand)

    def batched(cands):
        hits, n_indexed = index.tree_hits(cands)
        for h, js in zip(cands, hits):
            index.accepts(h, js, n_indexed)

    ms_batched = _per_candidate_ms(batched, [cand]) / len(cand)
    return {"library_size": n, "candidates": len(cand), "python_loop_candidates": n_loop,
            "python_loop_ms": round(ms_loop, 4), "vectorised_scan_ms": round(ms_vec, 4),
            "kdtree_ms": round(ms_tree, 4), "kdtree_batched_ms": round(ms_batched, 4),
            "speedup_vectorised_vs_loop": round(ms_loop / ms_vec, 1),
            "speedup_kdtree_vs_loop": round(ms_loop / ms_tree, 1),
            "speedup_kdtree_vs_vectorised": round(ms_vec / ms_tree, 1),
            "accept_rate": round(float(np.mean(decisions["tree"])), 4),
            "all_methods_agree": bool(agree)}


def run(out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    figures: dict = {}
    # 1. build the paper library v1 and the readable library v2 from their recorded parameters
    base = load_library(V1_CATALOG)
    # wall time, and this process's CPU time (the machine is shared: CPU time is steadier)
    t0, c0 = time.perf_counter(), time.process_time()
    built = build_library(**build_params(base), progress=False)
    figures["build_1095_s"] = round(time.perf_counter() - t0, 2)
    figures["build_1095_cpu_s"] = round(time.process_time() - c0, 2)
    figures["build_reproduces_committed_catalog"] = built.version == base.version
    figures["build_1095_candidates"] = built.spec["history"][0]["candidates"]
    v2 = load_library(V2_CATALOG)
    t0, c0 = time.perf_counter(), time.process_time()
    built_v2 = build_library(**build_params(v2), progress=False)
    op = built_v2.spec["history"][0]
    figures["build_v2"] = {
        "version": built_v2.version, "reproduces_committed_catalog": built_v2.version == v2.version,
        "wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(time.process_time() - c0, 2),
        "candidates": op["candidates"], "acceptance": round(op["accepted"] / op["candidates"], 4),
        "rejected_readability": op["rejected_readability"], "rejected_iou": op["rejected_iou"],
        "rejected_dispersion": op["rejected_dispersion"]}
    figures["build_v2"]["cpu_over_v1"] = round(figures["build_v2"]["cpu_s"]
                                               / max(figures["build_1095_cpu_s"], 1e-3), 1)
    # 2. expand to 10k and 100k (measured every run; the results refresh the cache)
    t0, c0 = time.perf_counter(), time.process_time()
    lib10k = expand_library(built, 10_000 - len(built), seed=BENCH_SEED, progress=False)
    figures["expand_to_10000_s"] = round(time.perf_counter() - t0, 1)
    figures["expand_to_10000_cpu_s"] = round(time.process_time() - c0, 1)
    save_library(lib10k, _cache_path(10_000, out_dir))
    t0, c0 = time.perf_counter(), time.process_time()
    lib100k = expand_library(lib10k, 90_000, seed=BENCH_SEED, progress=False)
    figures["expand_10000_to_100000_s"] = round(time.perf_counter() - t0, 1)
    figures["expand_10000_to_100000_cpu_s"] = round(time.process_time() - c0, 1)
    save_library(lib100k, _cache_path(100_000, out_dir))
    curve = [pt for h in lib100k.spec["history"] for pt in h["acceptance_curve"]]
    figures["acceptance_curve"] = curve
    figures["expansions"] = [{k: v for k, v in h.items() if k != "acceptance_curve"}
                             for h in lib100k.spec["history"]]
    # 3. cost per candidate of the incremental check
    cand = _fresh_candidates(lib100k, 400)
    figures["check_cost"] = [check_cost(lib100k, n, cand, n_loop=max(20, 40_000 // n))
                             for n in SIZES]
    c = {r["library_size"]: r for r in figures["check_cost"]}
    for key in ("python_loop_ms", "vectorised_scan_ms", "kdtree_ms"):
        figures[f"{key}_growth_100k_over_10k"] = round(c[100_000][key] / c[10_000][key], 2)

    print(f"build {len(base)} patterns: {figures['build_1095_s']} s "
          f"(CPU {figures['build_1095_cpu_s']} s) "
          f"({figures['build_1095_candidates']} candidates), reproduces committed catalog: "
          f"{figures['build_reproduces_committed_catalog']}")
    b2 = figures["build_v2"]
    print(f"build v2 {len(v2)} patterns: {b2['wall_s']} s (CPU {b2['cpu_s']} s, x{b2['cpu_over_v1']} "
          f"v1's) ({b2['candidates']} candidates, acceptance {b2['acceptance']}; refused "
          f"{b2['rejected_readability']} by readability, {b2['rejected_iou']} by IoU, "
          f"{b2['rejected_dispersion']} by dispersion), reproduces committed catalog: "
          f"{b2['reproduces_committed_catalog']}")
    print(f"expand 1095 -> 10,000: {figures['expand_to_10000_s']} s "
          f"(CPU {figures['expand_to_10000_cpu_s']} s);  10,000 -> 100,000: "
          f"{figures['expand_10000_to_100000_s']} s (CPU {figures['expand_10000_to_100000_cpu_s']} s)")
    print("acceptance rate vs library size:")
    shown = curve[::max(1, len(curve) // 12)]
    for size, rate in shown + ([curve[-1]] if curve and shown[-1] != curve[-1] else []):
        print(f"  {size:>7}  {rate:.3f}")
    print("incremental delta(S) check, ms per candidate (same candidates, both directions of d):")
    print(f"  {'library':>8} {'py loop':>10} {'numpy scan':>11} {'k-d tree':>9} {'batched':>8}"
          f" {'loop/numpy':>11} {'loop/tree':>10} {'agree':>6}")
    for r in figures["check_cost"]:
        print(f"  {r['library_size']:>8} {r['python_loop_ms']:>10.3f} {r['vectorised_scan_ms']:>11.3f}"
              f" {r['kdtree_ms']:>9.3f} {r['kdtree_batched_ms']:>8.3f}"
              f" {r['speedup_vectorised_vs_loop']:>11.1f} {r['speedup_kdtree_vs_loop']:>10.1f}"
              f" {r['all_methods_agree']!s:>6}")
    print("growth 10k -> 100k (10x patterns): " + ", ".join(
        f"{k.split('_ms')[0]} x{figures[f'{k}_growth_100k_over_10k']}"
        for k in ("python_loop_ms", "vectorised_scan_ms", "kdtree_ms")))
    return figures
