"""Concurrent leasing: 8 processes, 1,000+ leases, SQLite and a real PostgreSQL server.

Each worker process opens its own LeaseStore (as separate machines would) and leases jobs of a
few parts in a loop, releasing every third job right after (packed parts), so allocation and
release interleave across processes. Checked afterwards, from the database and the workers' own
records: no pattern is ever held by two parts at once, every lease a worker was granted is in the
lease log (none lost), and the leases held now are exactly those the log says are held.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections import defaultdict
from pathlib import Path

import pytest

from tacpat.augment.leases import LeaseStore

N_PROCESSES = 8
JOBS_PER_PROCESS = 32
PARTS_PER_JOB = 4           # 8 x 32 x 4 = 1,024 leases
POOL = range(1000, 1000 + 900)  # fewer patterns than leases: releases must be reused correctly


def _worker(where: str, worker: int, start, out) -> None:
    store = LeaseStore(where)
    start.wait()
    granted = []
    for j in range(JOBS_PER_PROCESS):
        job = f"W{worker}-J{j}"
        parts = [f"p{k}" for k in range(PARTS_PER_JOB)]
        got = store.lease(job, parts, POOL, "vtest")
        granted += [(job, part, pid) for part, pid in got.items()]
        if j % 3 == 2:
            store.release(job, reason="packed")
    store.close()
    out.put((worker, granted))


def _campaign(where: str) -> dict:
    ctx = mp.get_context("fork")  # no engine exists before the fork: each worker connects anew
    start, out = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(where, w, start, out)) for w in range(N_PROCESSES)]
    for p in procs:
        p.start()
    start.set()
    results = dict(out.get(timeout=600) for _ in procs)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    store = LeaseStore(where)
    log, active = store.log(), store.active()
    store.close()

    granted = [g for w in sorted(results) for g in results[w]]
    assert all(pid is not None for _, _, pid in granted), "pool large enough for every lease"
    assert len(granted) >= 1000
    # None lost: every lease a worker received is logged exactly once, nothing extra is logged.
    leased_events = [(e["job"], e["part"], e["pattern_id"]) for e in log if e["event"] == "lease"]
    assert sorted(leased_events) == sorted(granted)
    # Never two holders: per pattern the log alternates lease, release, lease, ... in commit order.
    holder: dict[int, tuple[str, str] | None] = defaultdict(lambda: None)
    for e in log:
        pid, who = e["pattern_id"], (e["job"], e["part"])
        if e["event"] == "lease":
            assert holder[pid] is None, f"pattern {pid} leased to {who} while {holder[pid]} held it"
            holder[pid] = who
        else:
            assert holder[pid] == who, f"pattern {pid} released by {who}, held by {holder[pid]}"
            holder[pid] = None
    # The table agrees with the log, and with the workers: unreleased jobs still hold theirs.
    held_by_log = {pid: who for pid, who in holder.items() if who is not None}
    assert {a.pattern_id: (a.job, a.part) for a in active} == held_by_log
    kept = {(job, part, pid) for job, part, pid in granted if int(job.split("J")[1]) % 3 != 2}
    assert {(a.job, a.part, a.pattern_id) for a in active} == kept
    assert len({a.pattern_id for a in active}) == len(active)
    return {"leases": len(granted), "releases": sum(e["event"] == "release" for e in log),
            "held": len(active)}


def _save(name: str, stats: dict) -> None:
    folder = os.environ.get("TACPAT_RELIABILITY_REPORT")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        (Path(folder) / f"{name}.json").write_text(json.dumps(
            {"name": name, "processes": N_PROCESSES, **stats, "double_leases": 0, "lost": 0}))


def test_concurrent_leases_sqlite(tmp_path):
    stats = _campaign(str(tmp_path / "leases.sqlite"))
    _save("leases_sqlite", stats)
    print(f"sqlite: {N_PROCESSES} processes, {stats}")


def test_concurrent_leases_postgresql(postgres_url):
    stats = _campaign(postgres_url)
    _save("leases_postgresql", stats)
    print(f"postgresql: {N_PROCESSES} processes, {stats}")


def test_lease_db_url_from_config(tmp_path, postgres_url):
    """`augment.lease_db` in line_config.yaml takes a path or a URL; the CLI uses either."""
    import subprocess
    import sys

    cfg = tmp_path / "line_config.yaml"
    cfg.write_text(f"augment:\n  lease_db: '{postgres_url}'\n")
    from tacpat.augment import lease_store_from_config
    from tacpat.config import load_line_config

    store = lease_store_from_config(load_line_config(cfg))
    assert store.backend == "postgresql"
    store.lease("CFG-JOB", ["a"], [7], "v")
    tacpat = str(Path(sys.executable).parent / "tacpat")
    r = subprocess.run([tacpat, "augment", "leases", "--job", "CFG-JOB", "--config", str(cfg)],
                       check=False, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "pattern 7: CFG-JOB/a" in r.stdout
    store.release("CFG-JOB")
    store.close()


def test_bad_lease_db_is_a_clear_error(tmp_path):
    from tacpat.errors import TacpatError

    bad = tmp_path / "notadb.sqlite"
    bad.write_bytes(b"this is not a database" * 100)
    with pytest.raises(TacpatError, match="not a usable lease database"):
        LeaseStore(bad)
    with pytest.raises(TacpatError, match="unsupported database|not a valid database URL"):
        LeaseStore("nosuchdialect://x/y")
