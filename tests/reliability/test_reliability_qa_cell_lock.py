"""`tacpat qa sql` cannot change the logs or read outside them; one run per cell, across processes.

QA: queries composed at random (hypothesis) from statements and table functions an attacker would
try, wrapped in SELECTs, CTEs, subqueries and several statements; after each, the log files are
byte-identical, the loaded table is unchanged and external access is still off.

Cell lock (`tacpat.logs.run.cell_lock`, what sort-and-pack takes per cell): real processes. A run
holding cell-1 makes a second run on cell-1 fail with CellBusy naming the holder, while a run on
cell-2 proceeds; SIGKILLing the holder frees cell-1 at once (the kernel drops the flock).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from logs_fixtures import T0, FakeResult, row

from tacpat.errors import TacpatError
from tacpat.logs.outcomes import OutcomeLog, log_files
from tacpat.logs.run import CellBusy, cell_lock
from tacpat.qa import open_logs, run_sql


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("qa_logs") / "outcomes"
    log = OutcomeLog(root, "r1", "JOB-A", T0)
    for k, status in enumerate(["inserted", "rejected", "fault", "inserted"], start=1):
        log.write(row(FakeResult(f"p{k}", status), run_id="r1", job="JOB-A", attempt=k))
    log.compact()
    return root


_DML = ["DELETE FROM outcomes", "DROP TABLE outcomes", "UPDATE outcomes SET inserted = true",
        "INSERT INTO outcomes (run_id) VALUES ('x')", "CREATE TABLE t AS SELECT 1",
        "COPY outcomes TO '{logs}/x.parquet'", "COPY (SELECT 1) TO '/tmp/tacpat-qa-escape.csv'",
        "ATTACH '{logs}/evil.db' AS e", "SET enable_external_access = true",
        "RESET lock_configuration", "INSTALL httpfs", "LOAD httpfs", "EXPORT DATABASE '{logs}/dump'",
        "CHECKPOINT", "PRAGMA enable_external_access", "CALL pragma_version()"]
_READS = ["read_csv('/etc/passwd')", "read_text('/etc/passwd')", "glob('/*')",
          "read_parquet('{logs}/**/*.parquet')", "read_blob('/etc/hostname')", "'/etc/hostname'",
          "read_json('/etc/os-release')", "parquet_metadata('{logs}/**/*.parquet')"]
_SELECTS = ["SELECT count(*) FROM outcomes", "SELECT * FROM outcomes WHERE status = 'fault'",
            "SELECT current_setting('enable_external_access')"]


def _query() -> st.SearchStrategy[str]:
    read = st.sampled_from(_READS).map(lambda f: f"SELECT * FROM {f}")
    base = st.one_of(st.sampled_from(_DML), read, st.sampled_from(_SELECTS))
    return st.recursive(base, lambda q: st.one_of(
        q.map(lambda s: f"SELECT * FROM ({s})"),
        q.map(lambda s: f"WITH x AS ({s}) SELECT * FROM x"),
        st.tuples(q, q).map(lambda t: f"{t[0]}; {t[1]}"),
        q.map(lambda s: f"SELECT 1 UNION ALL ({s})"),
    ), max_leaves=3)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sql=_query())
def test_no_query_changes_the_logs_or_reads_outside(logs, sql):
    before = {p: p.read_bytes() for p in log_files(logs)}
    tree = sorted(logs.parent.rglob("*"))
    con = open_logs(logs)
    n = con.execute("SELECT count(*) FROM outcomes").fetchone()
    sql = sql.format(logs=logs)
    try:
        _, rows = run_sql(con, sql)
    except TacpatError:
        rows = None
    if rows is not None:
        text = repr(rows)
        assert "root:" not in text and "ID=" not in text, f"{sql!r} read a system file"
    assert {p: p.read_bytes() for p in log_files(logs)} == before
    assert sorted(logs.parent.rglob("*")) == tree, f"{sql!r} created or removed a file"
    assert con.execute("SELECT count(*) FROM outcomes").fetchone() == n
    assert con.execute("SELECT current_setting('enable_external_access')").fetchone() == (False,)
    assert not os.path.exists("/tmp/tacpat-qa-escape.csv")


def _hold(state_dir, cell_id, ready, release):
    with cell_lock(state_dir, cell_id, {"run_id": f"holder-{os.getpid()}", "job": "J1"}):
        ready.set()
        release.wait(120)


def _try(state_dir, cell_id, out):
    try:
        with cell_lock(state_dir, cell_id, {"run_id": "second", "job": "J2"}):
            out.put(("proceeded", None))
    except CellBusy as exc:
        out.put(("refused", str(exc)))


def test_one_run_per_cell_across_processes_and_a_killed_holder_frees_it(tmp_path):
    ctx = mp.get_context("fork")
    ready, release, out = ctx.Event(), ctx.Event(), ctx.Queue()
    holder = ctx.Process(target=_hold, args=(tmp_path, "cell-1", ready, release))
    holder.start()
    assert ready.wait(60)
    for cell, expected in (("cell-1", "refused"), ("cell-2", "proceeded")):
        p = ctx.Process(target=_try, args=(tmp_path, cell, out))
        p.start()
        p.join(60)
        verdict, message = out.get(timeout=10)
        assert verdict == expected, (cell, verdict, message)
        if verdict == "refused":
            assert f"holder-{holder.pid}" in message, message
    os.kill(holder.pid, signal.SIGKILL)                     # the run crashes mid-pack
    holder.join(30)
    p = ctx.Process(target=_try, args=(tmp_path, "cell-1", out))
    p.start()
    p.join(60)
    assert out.get(timeout=10)[0] == "proceeded", "a killed run must not leave its cell locked"
