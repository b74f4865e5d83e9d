"""QA over the outcome logs: the figures, the plots, and a read-only SQL that cannot be broken."""

import json
from datetime import timedelta

import pytest
from logs_fixtures import T0, FakeResult, row
from typer.testing import CliRunner

from tacpat.cli import app
from tacpat.errors import TacpatError
from tacpat.logs.outcomes import OutcomeLog, log_files
from tacpat.qa import open_logs, run_sql
from tacpat.qa.report import qa_report, write_plots


@pytest.fixture
def logs(tmp_path):
    root = tmp_path / "outcomes"
    a = OutcomeLog(root, "r1", "JOB-A", T0)
    a.write(row(FakeResult("cube-1", "inserted"), run_id="r1", job="JOB-A", attempt=1))
    a.write(row(FakeResult("cube-2", "rejected", box="REJECT", inserted=False, reason="margin 0.01 < 0.05",
                           identified_pattern=None), run_id="r1", job="JOB-A", attempt=2))
    a.write(row(FakeResult("stairs", "fault", box="REJECT", inserted=False, reason="gripper: no part",
                           detected_model="stairs"), run_id="r1", job="JOB-A", attempt=3, part_type="stairs"))
    a.compact()
    day2 = T0 + timedelta(days=1)
    b = OutcomeLog(root, "r2", "JOB-B", day2)
    b.write(row(FakeResult("stairs", "inserted", detected_model="stairs", refinement_mm_deg=(0.0, 2.0, -1.0)),
                run_id="r2", job="JOB-B", started=day2, part_type="stairs"))
    return root


def test_rates_by_job_day_and_part_type(logs):
    rep = qa_report(open_logs(logs))
    assert rep["attempts"] == 4 and rep["runs"] == 2
    by_job = {r["job"]: r for r in rep["by_job"]}
    assert (by_job["JOB-A"]["inserted"], by_job["JOB-A"]["rejected"], by_job["JOB-A"]["faults"]) == (1, 1, 1)
    assert by_job["JOB-A"]["success_rate"] == pytest.approx(1 / 3, abs=1e-4)
    assert [r["day"] for r in rep["by_day"]] == ["2026-12-15", "2026-12-16"]
    assert {r["part_type"]: r["inserted"] for r in rep["by_part_type"]} == {"cube": 1, "stairs": 1}
    reasons = {r["reason"]: r["n"] for r in rep["failures"]["by_reason"]}
    assert reasons == {"margin 0.01 < 0.05": 1, "gripper: no part": 1}
    assert rep["distributions"]["refine_y_mm"]["max_abs"] == 2.0


def test_regrasps_are_counted_and_logs_from_before_them_still_read(tmp_path):
    import pyarrow.parquet as pq

    root = tmp_path / "outcomes"
    old = OutcomeLog(root, "r1", "JOB-A", T0)
    p = old.write(row(FakeResult("cube-1", "inserted"), run_id="r1", job="JOB-A"))
    t = pq.read_table(p).drop_columns(["regrasps", "regrasp_reason"])   # a schema version 1 file
    pq.write_table(t.replace_schema_metadata({b"tacpat.outcomes": json.dumps({"schema_version": 1})}), p)
    assert qa_report(open_logs(root))["by_job"][0]["regrasped"] == 0      # only old files: the column null
    new = OutcomeLog(root, "r2", "JOB-A", T0)
    new.write(row(FakeResult("cube-2", "inserted", regrasps=1, regrasp_reason="not identified: pattern "
                             "incomplete"), run_id="r2", job="JOB-A"))
    rep = qa_report(open_logs(root))
    assert rep["by_job"][0]["attempts"] == 2 and rep["by_job"][0]["regrasped"] == 1
    _cols, rows = run_sql(open_logs(root), "SELECT part, regrasps FROM outcomes ORDER BY part")
    assert rows == [("cube-1", None), ("cube-2", 1)]


def test_plots_are_pngs(logs, tmp_path):
    paths = write_plots(open_logs(logs), tmp_path / "plots")
    assert {p.name for p in paths} == {"rates_by_job.png", "rates_by_day.png", "rates_by_part_type.png",
                                       "distributions.png"}
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)


def test_sql_answers_a_select(logs):
    cols, rows = run_sql(open_logs(logs), "SELECT job, count(*) n FROM outcomes GROUP BY job ORDER BY job")
    assert cols == ["job", "n"] and rows == [("JOB-A", 3), ("JOB-B", 1)]


@pytest.mark.parametrize("attack", [
    "DELETE FROM outcomes",
    "DROP TABLE outcomes",
    "UPDATE outcomes SET inserted = true",
    "INSERT INTO outcomes (run_id) VALUES ('x')",
    "SELECT 1; DELETE FROM outcomes",
    "COPY outcomes TO '{logs}/date=2026-12-15/job=JOB-A/r1.parquet' (FORMAT parquet)",
    "ATTACH '{logs}/evil.db' AS evil",
    "SET enable_external_access = true",
    "PRAGMA enable_external_access",
    "CREATE TABLE x AS SELECT 1",
])
def test_sql_refuses_anything_but_a_select(logs, attack):
    before = {p: p.read_bytes() for p in log_files(logs)}
    con = open_logs(logs)
    with pytest.raises(TacpatError, match="only SELECT|one statement"):
        run_sql(con, attack.format(logs=logs))
    assert {p: p.read_bytes() for p in log_files(logs)} == before
    assert con.execute("SELECT count(*) FROM outcomes").fetchone() == (4,)


@pytest.mark.parametrize("attack", [
    "SELECT * FROM read_csv('/etc/passwd')",
    "SELECT * FROM '/etc/hostname'",
    "SELECT * FROM read_parquet('{logs}/**/*.parquet')",   # even the log files: only the loaded table
    "SELECT * FROM glob('/etc/*')",
    "SELECT * FROM read_text('/etc/passwd')",
])
def test_a_select_cannot_read_files(logs, attack):
    con = open_logs(logs)
    with pytest.raises(TacpatError, match="(?i)permission|disabled|does not exist"):
        run_sql(con, attack.format(logs=logs))
    assert run_sql(con, "SELECT current_setting('enable_external_access')")[1] == [(False,)]


def test_cli_sql_and_report(logs):
    r = CliRunner().invoke(app, ["qa", "sql", "SELECT part FROM outcomes WHERE inserted ORDER BY part",
                                 "--logs", str(logs), "--json"])
    assert r.exit_code == 0, r.output
    assert [x["part"] for x in json.loads(r.output)] == ["cube-1", "stairs"]
    r = CliRunner().invoke(app, ["qa", "report", "--logs", str(logs)])
    assert r.exit_code == 0 and "JOB-A" in r.output and "margin 0.01 < 0.05" in r.output
    r = CliRunner().invoke(app, ["qa", "sql", "DELETE FROM outcomes", "--logs", str(logs)])
    assert r.exit_code != 0


def test_no_logs_yet_is_an_empty_table_not_an_error(tmp_path):
    (tmp_path / "empty").mkdir()
    assert qa_report(open_logs(tmp_path / "empty"))["attempts"] == 0
