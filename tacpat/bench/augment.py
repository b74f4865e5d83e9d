"""Augmentation figures: time per part (cube, ~100k-face vane), a 300-part job, parallel speed-up.

Baselines run in the same command: pymeshlab's boolean difference for the carve step (the
alternative the issue names), and the same 300-part job with one worker for the speed-up.
"""

from __future__ import annotations

import os
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from tacpat.augment import (
    CarveSettings,
    LeaseStore,
    augment_job,
    carve,
    find_placement,
    load_manifest,
)
from tacpat.augment.part import load_part_mesh, write_stl
from tacpat.geometry import pattern_solid
from tacpat.library import load_library
from tacpat.sample_parts import write_sample_parts

# 300 parts: the paper's three parts and a few freeform vanes (~100k faces each).
JOB_PARTS = {"cube": 96, "stairs": 96, "cylinder": 96, "vane": 12}


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the pool's workers)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _time_part(stl: Path, pattern, settings: CarveSettings, out: Path, repeats: int) -> dict:
    steps = {"load_check_s": [], "place_s": [], "carve_verify_s": [], "write_s": [], "total_s": []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        mesh = load_part_mesh(stl)
        t1 = time.perf_counter()
        placement = find_placement(mesh, pattern, settings)
        t2 = time.perf_counter()
        result = carve(mesh, pattern, placement, settings.overshoot_mm)
        t3 = time.perf_counter()
        write_stl(result.mesh, out)
        t4 = time.perf_counter()
        for key, dt in zip(steps, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
            steps[key].append(dt)
    return {k: statistics.median(v) for k, v in steps.items()} | {"faces": len(mesh.faces)}


def _pymeshlab_carve_s(mesh, pattern, placement, overshoot_mm: float, repeats: int) -> float:
    import pymeshlab

    cutter = pattern_solid(pattern, overshoot_mm).apply_transform(placement.T_part_pattern)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int32)))
        ms.add_mesh(pymeshlab.Mesh(np.asarray(cutter.vertices), np.asarray(cutter.faces, dtype=np.int32)))
        ms.generate_boolean_difference(first_mesh=0, second_mesh=1)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(out_dir: Path) -> dict:
    lib = load_library()
    settings = CarveSettings()
    figures: dict = {"library": lib.version, "cpu_count": os.cpu_count(),
                     "load_average_1min_at_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="bench-augment-") as tmp:
        tmp = Path(tmp)
        parts = write_sample_parts(tmp / "parts")
        pattern = lib.patterns[0]

        # 1. One part, step by step (median of repeats, one process).
        per_part = {}
        for name, repeats in (("cube", 20), ("vane", 3)):
            per_part[name] = _time_part(parts[name], pattern, settings, tmp / f"{name}_out.stl", repeats)
        cube_mesh = load_part_mesh(parts["cube"])
        placement = find_placement(cube_mesh, pattern, settings)
        t_pml = _pymeshlab_carve_s(cube_mesh, pattern, placement, settings.overshoot_mm, 5)
        figures["per_part"] = per_part
        figures["cube_carve_pymeshlab_s"] = t_pml
        figures["cube_carve_pymeshlab_over_manifold"] = t_pml / per_part["cube"]["carve_verify_s"]

        # 2. A 300-part job end to end (manifest -> STLs, catalog, 3MF, report), 1 vs 2 workers.
        lines = [f"  - {{id: {n}, stl: parts/{n}.stl, quantity: {q}, order: BENCH, destination: BOX-{n}}}"
                 for n, q in JOB_PARTS.items()]
        (tmp / "job.yaml").write_text("job: BENCH-300\nparts:\n" + "\n".join(lines) + "\n")
        # Interleaved 1, 2, 2, 1 and the best of each: other work on the shared machine comes
        # and goes, and this keeps a burst from landing on one setting only.
        runs: dict[int, list[dict]] = {1: [], 2: []}
        for k, workers in enumerate((1, 2, 2, 1)):
            manifest = load_manifest(tmp / "job.yaml")
            store = LeaseStore(tmp / f"leases-{k}.sqlite")
            cpu0 = _cpu_s()
            t0 = time.perf_counter()
            report = augment_job(manifest, tmp / f"out-{k}", lib.patterns, lib.version, store,
                                 settings, workers=workers, show_progress=False)
            wall = time.perf_counter() - t0
            cpu = _cpu_s() - cpu0
            runs[workers].append({"wall_s": wall, "cpu_s": cpu, "cores_used": cpu / wall,
                                  "augmented": len(report.done),
                                  "failed": len(report.failed), "parts": len(report.rows),
                                  **{f"{k}_s": v for k, v in report.phase_s.items()}})
        # 3. Carving alone: 200 cubes, no 3MF (the parallel part of a job), same interleaving.
        (tmp / "cubes.yaml").write_text("job: BENCH-CUBES\nparts:\n  - {id: cube, stl: parts/cube.stl, "
                                        "quantity: 200, order: BENCH, destination: BOX}\n")
        cubes: dict[int, list[float]] = {1: [], 2: []}
        for k, workers in enumerate((1, 2, 2, 1)):
            t0 = time.perf_counter()
            augment_job(load_manifest(tmp / "cubes.yaml"), tmp / f"cubes-{k}", lib.patterns,
                        lib.version, LeaseStore(tmp / f"cubes-{k}.sqlite"), settings,
                        workers=workers, show_progress=False, write_3mf=False)
            cubes[workers].append(time.perf_counter() - t0)
        figures["cubes_200_no3mf_wall_s"] = {w: min(v) for w, v in cubes.items()}
        figures["cubes_200_no3mf_speedup_2_workers"] = min(cubes[1]) / min(cubes[2])

        job = {w: min(r, key=lambda x: x["wall_s"]) for w, r in runs.items()}
        figures["job_300"] = job
        figures["job_300_all_runs"] = runs
        figures["job_300_speedup_2_workers"] = job[1]["wall_s"] / job[2]["wall_s"]
        figures["job_300_carve_phase_speedup_2_workers"] = (
            min(r["carve_s"] for r in runs[1]) / min(r["carve_s"] for r in runs[2]))

    print(f"library {lib.version}, {os.cpu_count()} cores, load average at start "
          f"{figures['load_average_1min_at_start']:.1f} (other work on the machine slows both runs)")
    print(f"{'part':<6} {'faces':>7} {'load+check':>11} {'place':>8} {'carve+verify':>13} "
          f"{'write':>8} {'total':>8}")
    for name, r in per_part.items():
        print(f"{name:<6} {r['faces']:>7} {r['load_check_s'] * 1e3:>9.1f}ms {r['place_s'] * 1e3:>6.1f}ms "
              f"{r['carve_verify_s'] * 1e3:>11.1f}ms {r['write_s'] * 1e3:>6.1f}ms {r['total_s'] * 1e3:>6.1f}ms")
    print(f"cube carve, pymeshlab boolean instead of manifold3d: {t_pml * 1e3:.1f} ms "
          f"({figures['cube_carve_pymeshlab_over_manifold']:.1f}x slower)")
    for w, r in job.items():
        print(f"300-part job, {w} worker(s), best of 2: {r['wall_s']:.1f} s end to end ({r['augmented']} augmented, "
              f"{r['failed']} failed), {r['wall_s'] / r['parts'] * 1e3:.1f} ms/part, CPU {r['cpu_s']:.1f} s = "
              f"{r['cores_used']:.2f} cores busy; phases: hash+lease "
              f"{r['prepare_s']:.2f} s, carve {r['carve_s']:.2f} s, catalog+3MF+report {r['outputs_s']:.2f} s")
    c = figures["cubes_200_no3mf_wall_s"]
    print(f"200 cubes, carving only (no 3MF), best of 2: 1 worker {c[1]:.2f} s, 2 workers {c[2]:.2f} s "
          f"-> {figures['cubes_200_no3mf_speedup_2_workers']:.2f}x")
    print(f"parallel speed-up, 2 workers vs 1: {figures['job_300_speedup_2_workers']:.2f}x end to end, "
          f"{figures['job_300_carve_phase_speedup_2_workers']:.2f}x in the carve phase")
    return figures
