"""What the per-part time limit costs on the flows' thread runner (``limits.part_timeout_s``).

The same job of cubes carved by two threads, as the flows' thread runner carves it (each thread
calls :func:`tacpat.augment.job.carve_part`): without a limit (in the thread, the path before
the limit held on this runner) and with one (each thread drives a carving worker process,
tacpat.augment.carve_worker). Interleaved none, limit, limit, none; best of each. The first run
with the limit starts the worker processes (their imports), reported apart. Prefect's own task
overhead is the same on both paths and not part of this: the threads here are plain ones.
"""

from __future__ import annotations

import os
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from tacpat.augment import CarveSettings, LeaseStore, augment_job, load_manifest
from tacpat.augment.carve_worker import close_workers
from tacpat.augment.job import carve_part
from tacpat.library import load_library
from tacpat.limits import InputLimits
from tacpat.sample_parts import write_sample_parts

N_PARTS = 60
THREADS = 2


def _on_threads(specs: list, advance):
    with ThreadPoolExecutor(THREADS) as pool:
        for part, result in pool.map(carve_part, specs):
            yield part, result
            advance()


def run(out_dir: Path) -> dict:
    lib = load_library()
    figures: dict = {"parts": N_PARTS, "threads": THREADS, "cpu_count": os.cpu_count(),
                     "load_average_1min_at_start": os.getloadavg()[0]}
    close_workers()
    with tempfile.TemporaryDirectory(prefix="bench-time-limit-") as tmp:
        tmp = Path(tmp)
        write_sample_parts(tmp / "parts", ["cube"])
        (tmp / "job.yaml").write_text(f"job: BENCH-LIMIT\nparts:\n  - {{id: cube, stl: parts/cube.stl, "
                                      f"quantity: {N_PARTS}, order: BENCH, destination: BOX}}\n")
        runs: dict[str, list[dict]] = {"none": [], "limit": []}
        first_with_limit = None
        for k, mode in enumerate(("none", "limit", "limit", "none", "none", "limit")):
            limits = InputLimits(part_timeout_s=None if mode == "none" else 600.0)
            t0 = time.perf_counter()
            report = augment_job(load_manifest(tmp / "job.yaml"), tmp / f"out-{k}", lib.patterns,
                                 lib.version, LeaseStore(tmp / f"leases-{k}.sqlite"), CarveSettings(),
                                 show_progress=False, write_3mf=False, cache_dir=tmp / "cache",
                                 run_parts=_on_threads, limits=limits)
            r = {"wall_s": time.perf_counter() - t0, "carve_s": report.phase_s["carve"],
                 "augmented": len(report.done), "failed": len(report.failed)}
            if mode == "limit" and first_with_limit is None:
                first_with_limit = r  # includes starting the worker processes
            else:
                runs[mode].append(r)
        close_workers()
    best = {m: min(v, key=lambda r: r["carve_s"]) for m, v in runs.items()}
    figures.update(
        runs=runs, first_with_limit=first_with_limit, best=best,
        carve_ms_per_part={m: 1e3 * r["carve_s"] / N_PARTS for m, r in best.items()},
        carve_ratio_limit_over_none=best["limit"]["carve_s"] / best["none"]["carve_s"],
        worker_start_s=first_with_limit["carve_s"] - best["limit"]["carve_s"])
    ms = figures["carve_ms_per_part"]
    print(f"{N_PARTS} cubes on {THREADS} threads, carve phase, best of 2 (load average at start "
          f"{figures['load_average_1min_at_start']:.1f}): no limit {ms['none']:.1f} ms/part, "
          f"with the limit (worker processes) {ms['limit']:.1f} ms/part -> "
          f"{figures['carve_ratio_limit_over_none']:.2f}x; starting the workers once: "
          f"{figures['worker_start_s']:.1f} s")
    for m, v in runs.items():
        print(f"  {m}: " + ", ".join(f"{r['carve_s']:.2f} s ({r['augmented']} ok, {r['failed']} failed)"
                                     for r in v))
    return figures


if __name__ == "__main__":
    run(Path("out/bench"))
