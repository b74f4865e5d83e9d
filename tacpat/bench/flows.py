"""Flow figures, each against a baseline run in the same command (docs/flows.md):

1. sort-and-pack orchestration overhead per part: the flow against the same calls (cell, pack_part,
   outcome log, MCAP, leases) in a plain loop, same job, same seed, so the same work;
2. a 300-part augmentation: the flow on threads against the flow on a Dask LocalCluster, and the
   plain ``augment_job`` on local processes;
3. expansion throughput: the flow against a plain ``expand_catalog`` call, same K.

The flows run against a temporary local Prefect API (tasks.settings.local_api); this module calls
them through flows/ and tasks/ and does not talk to Prefect itself.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import yaml

PACK_PARTS = 10          # cubes in the sort-and-pack job
AUG_PARTS = {"cube": 96, "stairs": 96, "cylinder": 96, "vane": 12}  # as tacpat.bench.augment
EXPAND_K = 2000


def _config(root: Path, **flows) -> str:
    from tacpat.demo import demo_config

    path = demo_config(root)
    raw = yaml.safe_load(path.read_text())
    raw["cell"]["detector"]["source"] = "truth"   # the camera is not what this measures
    raw["flows"].update(flows)
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return str(path)


def plain_sort_and_pack(cfg_path: str, job: str, seed: int) -> dict:
    """What the sort-and-pack flow does, as a plain loop without Prefect (the baseline)."""
    from tacpat.augment.leases import LeaseStore
    from tacpat.cell import JobContext, PerceptionContext, open_cell, pack_part
    from tacpat.config import load_line_config
    from tacpat.library import load_library
    from tacpat.logs.pack_run import PackRun
    from tacpat.logs.run import cell_lock, config_hash, new_run_id, software_version

    cfg = load_line_config(cfg_path)
    state = cfg.resolve(cfg.flows.state_dir)
    folder = cfg.resolve(cfg.flows.jobs_dir) / job
    run_id = new_run_id()
    with cell_lock(state, cfg.cell.id, {"run": run_id}):
        library = load_library(cfg.resolve(cfg.library.catalog))
        ctx = JobContext.from_job_dir(folder, library)
        run = PackRun(run_id=run_id, job=ctx, cell_id=cfg.cell.id,
                      outcomes_dir=cfg.resolve(cfg.flows.outcomes_dir),
                      recordings_dir=cfg.resolve(cfg.flows.recordings_dir),
                      leases=LeaseStore(cfg.resolve(cfg.augment.lease_db)),
                      config_hash=config_hash(cfg), software_version=software_version())
        try:
            with open_cell(cfg, seed=seed, world_dir=state / "worlds" / cfg.cell.id / job) as cell:
                cell.load_job(folder)
                perception = PerceptionContext.create(library, cfg)
                t_loop = time.perf_counter()
                for _ in range(cfg.flows.max_rounds):
                    dets = cell.detect()
                    if not dets:
                        break
                    for det in dets:
                        run.record(pack_part(cell, det, ctx, perception), label=det.truth_name)
                loop_s = time.perf_counter() - t_loop
        finally:
            summary = run.close()
    return {**summary, "pack_loop_s": loop_s}


def _pack(tmp: Path) -> dict:
    from flows.augment import augment_build_job
    from flows.sort_and_pack import sort_and_pack
    from tacpat.demo import SAMPLE_JOB

    manifest = tmp / "pack_job.yaml"
    manifest.write_text(yaml.safe_dump({"job": "BENCH-PACK", "parts": [
        {"id": "cube", "stl": str(SAMPLE_JOB.parent / "parts" / "cube.stl"), "quantity": PACK_PARTS,
         "order": "BENCH", "destination": "BOX-CUBE"}]}))
    out = {}
    for variant in ("plain", "flow", "plain2", "flow2"):  # interleaved: the machine's load drifts
        cfg = _config(tmp / f"pack-{variant}")
        augment_build_job(str(manifest), config=cfg)
        t0 = time.perf_counter()
        s = (plain_sort_and_pack(cfg, "BENCH-PACK", seed=1) if variant.startswith("plain")
             else sort_and_pack("BENCH-PACK", seed=1, config=cfg))
        out[variant] = {"wall_s": time.perf_counter() - t0, "loop_s": s["pack_loop_s"],
                        "done": s["done"], "inserted": s["inserted"]}
    best = {k: min(out[k], out[k + "2"], key=lambda v: v["loop_s"]) for k in ("plain", "flow")}
    n = best["flow"]["done"]
    per_part_ms = 1000 * (best["flow"]["loop_s"] - best["plain"]["loop_s"]) / max(n, 1)
    fixed_s = ((best["flow"]["wall_s"] - best["flow"]["loop_s"])
               - (best["plain"]["wall_s"] - best["plain"]["loop_s"]))
    return {"parts": n, "runs": out, "work_per_part_ms": round(1000 * best["plain"]["loop_s"] / n, 1),
            "overhead_per_part_ms": round(per_part_ms, 1), "overhead_fixed_per_run_s": round(fixed_s, 2),
            "goal_per_part_ms": 50}


def _prefect_floor(n: int = 30) -> dict:
    """What one empty task run and one log line cost here, now (the floor under the overhead)."""
    from tasks.settings import probe_flow

    return probe_flow(n)


def _augment(tmp: Path) -> dict:
    from flows.augment import augment_build_job
    from tacpat.augment import CarveSettings, LeaseStore, augment_job, load_manifest
    from tacpat.config import load_line_config
    from tacpat.library import load_library
    from tacpat.sample_parts import write_sample_parts

    parts = write_sample_parts(tmp / "parts")  # the 100k-face vane, as the augment bench
    manifest = tmp / "aug300.yaml"
    manifest.write_text(yaml.safe_dump({"job": "BENCH-300", "parts": [
        {"id": n, "stl": str(parts[n]), "quantity": q, "order": "BENCH", "destination": f"BOX-{n}"}
        for n, q in AUG_PARTS.items()]}))
    out = {}
    for variant in ("processes", "threads", "dask", "dask_running"):
        cfg = _config(tmp / f"aug-{variant}", threads=2)
        cluster = None
        if variant == "dask_running":  # a cluster already up, its workers warm (not timed)
            from distributed import Client, LocalCluster

            cluster = LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0")
            with Client(cluster) as client:
                client.run(lambda: __import__("tasks.augment") and None)
        t0 = time.perf_counter()
        if variant == "processes":  # tacpat's own pool, no flow
            c = load_line_config(cfg)
            lib = load_library(c.resolve(c.library.catalog))
            rep = augment_job(load_manifest(manifest), tmp / "aug-processes" / "job", lib.patterns,
                              lib.version, LeaseStore(c.resolve(c.augment.lease_db)),
                              CarveSettings.from_config(c.augment), workers=2, show_progress=False,
                              cache_dir=c.resolve(c.augment.cache_dir))
            s = rep.summary()
        else:
            s = augment_build_job(str(manifest), task_runner="dask" if cluster else variant,
                                  dask_address=cluster.scheduler_address if cluster else None,
                                  config=cfg)
        if cluster is not None:
            cluster.close()
        out[variant] = {"wall_s": round(time.perf_counter() - t0, 2), "augmented": s["augmented"],
                        "failed": s["failed"], "carve_s": s["phase_s"].get("carve")}
    base = out["threads"]["wall_s"]
    return {"parts": sum(AUG_PARTS.values()), "workers": 2, "runs": out,
            "dask_vs_threads": round(out["dask"]["wall_s"] / base, 2),
            "running_dask_vs_threads": round(out["dask_running"]["wall_s"] / base, 2),
            "processes_vs_threads": round(out["processes"]["wall_s"] / base, 2)}


def _expand(tmp: Path) -> dict:
    from flows.expand import expand_library
    from tacpat.config import load_line_config
    from tacpat.library import expand_catalog

    cfg = _config(tmp / "expand")
    src = load_line_config(cfg).library.catalog
    out = {}
    for variant in ("plain", "flow"):
        catalog = tmp / f"expand-{variant}.parquet"
        shutil.copy(src, catalog)
        t0 = time.perf_counter()
        if variant == "plain":
            expand_catalog(catalog, EXPAND_K, 77, progress=False)
        else:
            expand_library(k=EXPAND_K, seed=77, catalog=str(catalog), report=False, config=cfg)
        dt = time.perf_counter() - t0
        out[variant] = {"wall_s": round(dt, 2), "patterns_per_s": round(EXPAND_K / dt, 1)}
    return {"k": EXPAND_K, "runs": out,
            "flow_overhead_s": round(out["flow"]["wall_s"] - out["plain"]["wall_s"], 2)}


def run(out_dir: Path) -> dict:
    """All three; ``TACPAT_BENCH_FLOWS=pack,augment,expand`` picks some (they take minutes)."""
    import os

    from tasks.settings import local_api

    which = set(os.environ.get("TACPAT_BENCH_FLOWS", "pack,augment,expand").split(","))
    figures: dict = {"load_average_1min_at_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="bench-flows-") as tmp, local_api():
        tmp = Path(tmp)
        if "pack" in which:
            figures["prefect_floor_ms"] = f = _prefect_floor()
            print(f"Prefect on this machine now: an empty task run {f['task_run_ms']} ms, a log line "
                  f"{f['log_ms']} ms (median of {f['n']})", flush=True)
            figures["sort_and_pack"] = p = _pack(tmp)
            print(f"sort-and-pack, {p['parts']} parts: work {p['work_per_part_ms']} ms/part (plain loop); "
                  f"orchestration overhead {p['overhead_per_part_ms']} ms/part (goal <= 50) + "
                  f"{p['overhead_fixed_per_run_s']} s per run", flush=True)
        if "augment" in which:
            figures["augment_300"] = a = _augment(tmp)
            r = a["runs"]
            print(f"augmentation, {a['parts']} parts, 2 workers: threads {r['threads']['wall_s']} s, "
                  f"Dask LocalCluster started by the run {r['dask']['wall_s']} s ({a['dask_vs_threads']}x), "
                  f"already running {r['dask_running']['wall_s']} s ({a['running_dask_vs_threads']}x), plain "
                  f"processes {r['processes']['wall_s']} s ({a['processes_vs_threads']}x)", flush=True)
        if "expand" in which:
            figures["expand"] = e = _expand(tmp)
            print(f"expansion K={e['k']}: flow {e['runs']['flow']['patterns_per_s']} patterns/s, plain "
                  f"{e['runs']['plain']['patterns_per_s']} patterns/s (flow overhead "
                  f"{e['flow_overhead_s']} s)", flush=True)
    return figures
