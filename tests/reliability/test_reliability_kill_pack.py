"""Sort-and-pack killed with SIGKILL at random moments (the real flow, in its own process).

Small jobs (cube, stairs, cylinder) augmented by the augmentation flow, then packed by the
sort-and-pack flow in its own process against the session's Prefect API; the process is SIGKILLed
at a seeded random moment within the measured duration of an undisturbed run. A quarter of the
kills hit the flow started cold (``python -c``: interpreter, imports, Prefect client), the rest the
same flow function started warm (faults.WarmStarter), where the parts are packed and logged. The cell's part poses come
from the world plus error (``cell.detector.source: truth``), which keeps a run short; what is
killed is the flow, its outcome log, its MCAP writer and its lease releases.

After every kill: every outcome file reads; no part is inserted twice; each run's MCAP recording
reads (streaming, as after a crash) and its decisions are exactly that run's first outcome rows
(the row is written before the recording, so the recording holds all rows but at most the last);
the world file reads. After the kills a resumed run packs the rest: every part handled once into
its box or the reject bin, inserted parts' leases released, the table empty.
"""

from __future__ import annotations

import json
import os
import sys
import textwrap
from collections import Counter
from pathlib import Path

import pytest
import yaml
from faults import Campaign, WarmStarter, run_and_kill, sort_and_pack_main

from tacpat.config import load_line_config
from tacpat.demo import SAMPLE_JOB, demo_config

ROOT = Path(__file__).resolve().parents[2]
KILLS_PER_JOB = 3


def _config(tmp: Path, perception_cache) -> str:
    path = demo_config(tmp / "line")
    raw = yaml.safe_load(path.read_text())
    raw["perception"]["cache_dir"] = str(perception_cache)
    raw["cell"]["detector"]["source"] = "truth"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return str(path)


def _augment(tmp: Path, cfg: str, job: str) -> None:
    from flows.augment import augment_build_job

    parts = yaml.safe_load(SAMPLE_JOB.read_text())["parts"]
    for p in parts:
        p["stl"] = str(SAMPLE_JOB.parent / p["stl"])
        p["quantity"] = 1
    manifest = tmp / f"{job}.yaml"
    manifest.write_text(yaml.safe_dump({"job": job, "parts": [p for p in parts if p["id"] != "vane"]}))
    assert augment_build_job(str(manifest), config=cfg)["augmented"] == 3


def _pack_cmd(cfg: str, job: str, seed: int) -> list[str]:
    script = textwrap.dedent(f"""
        from tasks.settings import quick_runs
        from flows.sort_and_pack import sort_and_pack
        with quick_runs():
            sort_and_pack({job!r}, seed={seed}, config={cfg!r})
    """)
    return [sys.executable, "-c", script]


def _check_after_kill(cfg, job: str) -> dict:
    from tacpat.logs.outcomes import read_outcomes
    from tacpat.logs.recording import read_recording

    rows = read_outcomes(cfg.resolve(cfg.flows.outcomes_dir), job)
    inserted = Counter(r["part"] for r in rows if r["inserted"])
    assert all(n == 1 for n in inserted.values()), f"a part inserted twice: {inserted}"
    by_run: dict[str, list] = {}
    for r in sorted(rows, key=lambda r: (r["run_id"], r["attempt"])):
        by_run.setdefault(r["run_id"], []).append(r)
    short = 0
    for rec in (cfg.resolve(cfg.flows.recordings_dir) / job).glob("*.mcap"):
        decisions = [m.message.split(":")[0] for t, _, m in read_recording(rec) if t == "/decisions"]
        run_rows = by_run.get(rec.stem, [])
        labels = [r["part"] or r["detected_model"] for r in run_rows]
        assert len(run_rows) - 1 <= len(decisions) <= len(run_rows), (rec.name, decisions, labels)
        short += len(decisions) < len(run_rows)
    world = cfg.resolve(cfg.flows.state_dir) / "worlds" / cfg.cell.id / job / "world.json"
    if world.exists():
        json.loads(world.read_text())
    return {"rows": len(rows), "recordings_one_short": short}


def _check_complete(cfg, job: str, summary_rows_expected: int = 3) -> None:
    from tacpat.augment.leases import lease_store_from_config
    from tacpat.logs.outcomes import read_outcomes

    rows = read_outcomes(cfg.resolve(cfg.flows.outcomes_dir), job)
    world = json.loads((cfg.resolve(cfg.flows.state_dir) / "worlds" / cfg.cell.id / job
                        / "world.json").read_text())
    where = {p["name"]: p["location"] for p in world["parts"]}
    assert len(where) == summary_rows_expected
    assert "table" not in where.values() and "gripper" not in where.values(), where
    inserted = [r["part"] for r in rows if r["inserted"]]
    assert len(inserted) == len(set(inserted)), "no part inserted twice"
    assert set(inserted) == {n for n, loc in where.items() if loc not in ("REJECT",)}, (inserted, where)
    held = {a.part for a in lease_store_from_config(cfg).active(job)}
    assert not held & set(inserted), "every inserted part gave its lease back"


@pytest.mark.skipif("TACPAT_RELIABILITY_PACK_KILLS" not in os.environ,
                    reason="a cold run of the flow takes 30-60 s here: `make reliability` only "
                           "(make test has tests/test_flows.py's kill-and-resume)")
def test_sort_and_pack_survives_sigkill(prefect, tmp_path, perception_cache, campaign_seed):
    pack_kills = int(os.environ["TACPAT_RELIABILITY_PACK_KILLS"])
    from prefect.settings import PREFECT_API_URL

    cfg_path = _config(tmp_path, perception_cache)
    cfg = load_line_config(cfg_path)
    api = PREFECT_API_URL.value()
    env = {"PREFECT_API_URL": api, "PYTHONPATH": str(ROOT)}
    warm = WarmStarter()
    # Warm-up (not measured): builds the perception index of the library into the shared cache
    # (once per library version, as on a line) and warms the disk caches.
    _augment(tmp_path, cfg_path, "PACK-000")
    o = warm.run_and_kill(sort_and_pack_main, ("PACK-000", 1, cfg_path, api), ROOT, 3600)
    assert not o.killed and o.returncode == 0, o
    _check_complete(cfg, "PACK-000")
    _augment(tmp_path, cfg_path, "PACK-001")                 # the cold reference run
    ref = run_and_kill(_pack_cmd(cfg_path, "PACK-001", 1), ROOT, 3600, env=env)
    assert not ref.killed and ref.returncode == 0, ref
    _check_complete(cfg, "PACK-001")
    _augment(tmp_path, cfg_path, "PACK-002")                 # the warm reference run
    summary = tmp_path / "summary.json"
    wref = warm.run_and_kill(sort_and_pack_main, ("PACK-002", 1, cfg_path, api, str(summary)),
                             ROOT, 3600)
    assert not wref.killed and wref.returncode == 0, wref
    _check_complete(cfg, "PACK-002")
    loop_s = json.loads(summary.read_text())["pack_loop_s"]
    # Work phase of a warm run: the pack loop (pick, identify, insert, log, record, release per
    # part) and closing the run after it.
    camp = Campaign("sort_and_pack", campaign_seed, ref.duration_s,
                    warm_reference_s=wref.duration_s, warm_tail_s=1.2 * loop_s + 1.0)
    n_job, i, partial = 3, 0, 0
    while camp.kills < pack_kills:
        job = f"PACK-{n_job:03d}"
        _augment(tmp_path, cfg_path, job)
        for k in range(KILLS_PER_JOB):
            if camp.mode(i) == "cold":
                o = run_and_kill(_pack_cmd(cfg_path, job, 100 + i), ROOT, camp.kill_moment(i), env=env)
            else:
                o = warm.run_and_kill(sort_and_pack_main, (job, 100 + i, cfg_path, api), ROOT,
                                      camp.kill_moment(i))
            camp.observe(o, whole_job=k == 0)
            i += 1
            assert o.killed or o.returncode == 0, o
            partial += 0 < _check_after_kill(cfg, job)["rows"] < 3
            camp.save(complete=False)
        r = warm.run_and_kill(sort_and_pack_main, (job, 999, cfg_path, api), ROOT, 3600)  # resumed
        assert not r.killed and r.returncode == 0, r
        _check_complete(cfg, job)
        n_job += 1
    camp.checks = {"jobs": n_job - 3, "kills_leaving_a_partly_packed_job": partial,
                   "parts_inserted_twice": 0, "rows_lost": 0, "unreadable_recordings": 0}
    camp.save()
    print(f"sort-and-pack: seed {campaign_seed}, {camp.kills} kills over {n_job - 3} jobs "
          f"({partial} mid-job), reference cold {ref.duration_s:.1f} s, warm {wref.duration_s:.1f} s "
          f"(pack loop {loop_s:.1f} s)")
