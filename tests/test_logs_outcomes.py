"""The outcome log: durable rows, partitions, compaction, schema version, resume queries."""

import os
import signal
import subprocess
import sys
import textwrap
from datetime import timedelta

import pyarrow.parquet as pq
import pytest
from logs_fixtures import T0, FakeResult, row

from tacpat.errors import TacpatError
from tacpat.logs.outcomes import (
    SCHEMA,
    SCHEMA_VERSION,
    OutcomeLog,
    compact_all,
    log_files,
    next_attempt,
    packed_parts,
    read_outcomes,
)

REQUIRED = ["run_id", "job", "part", "box", "expected_pattern", "identified_pattern", "status", "reason", "iou_loss", "margin", "x_mm", "y_mm", "theta_deg", "y_ref_mm", "fitness", "inserted", "insertion_reason", "library_version", "config_hash", "software_version", "started_at"]


def test_schema_has_the_required_columns_and_a_duration_per_stage():
    assert set(REQUIRED) <= set(SCHEMA.names)
    assert {"detect_ms", "pick_ms", "tactile_ms", "identify_ms", "move_ms", "insert_ms"} <= set(SCHEMA.names)


def test_each_row_is_its_own_file_in_its_date_and_job_partition_then_compacted(tmp_path):
    log = OutcomeLog(tmp_path, "run1", "JOB-1", T0)
    p1 = log.write(row(FakeResult("cube-1", "inserted"), attempt=1))
    p2 = log.write(row(FakeResult("cube-2", "rejected", box="REJECT", inserted=False,
                                  reason="no pattern"), attempt=2))
    assert p1.parent == tmp_path / "date=2026-12-15" / "job=JOB-1"
    assert p1 != p2 and pq.read_table(p1).num_rows == 1
    assert [r["part"] for r in read_outcomes(tmp_path)] == ["cube-1", "cube-2"]
    target = log.compact()
    assert target.name == "run1.parquet" and log_files(tmp_path) == [target]
    rows = read_outcomes(tmp_path)
    assert [(r["part"], r["status"], r["schema_version"]) for r in rows] == [
        ("cube-1", "inserted", SCHEMA_VERSION), ("cube-2", "rejected", SCHEMA_VERSION)]
    assert rows[0]["pick_ms"] == 100.0 and rows[0]["total_ms"] == 260.0  # detect is the round's
    assert packed_parts(tmp_path, "JOB-1").keys() == {"cube-1"}


def test_leftovers_of_a_crashed_compaction_are_not_counted_twice(tmp_path):
    log = OutcomeLog(tmp_path, "run1", "JOB-1", T0)
    small = log.write(row(FakeResult("cube-1", "inserted")))
    data = small.read_bytes()
    log.compact()
    small.write_bytes(data)  # as if the crash came between the compacted write and the unlink
    assert len(read_outcomes(tmp_path)) == 1
    compact_all(tmp_path)
    assert len(log_files(tmp_path)) == 1 and len(read_outcomes(tmp_path)) == 1


def test_a_later_row_after_compaction_is_merged_not_lost(tmp_path):
    log = OutcomeLog(tmp_path, "run1", "JOB-1", T0)
    log.write(row(FakeResult("cube-1", "inserted"), attempt=1))
    log.compact()
    log.write(row(FakeResult("cube-2", "inserted"), attempt=2))
    log.compact()
    assert [r["part"] for r in read_outcomes(tmp_path)] == ["cube-1", "cube-2"]
    assert next_attempt(tmp_path, "run1", "JOB-1", T0) == 1  # compacted: numbering is the caller's


def test_bad_rows_are_refused_with_the_reason(tmp_path):
    log = OutcomeLog(tmp_path, "run1", "JOB-1", T0)
    with pytest.raises(TacpatError, match="status"):
        log.write(row(FakeResult("cube-1", "lost")))
    with pytest.raises(TacpatError, match="given to the log"):
        log.write(row(FakeResult("cube-1", "inserted"), run_id="other"))
    assert log_files(tmp_path) == []


def test_a_newer_schema_version_is_refused(tmp_path):
    import json

    log = OutcomeLog(tmp_path, "run1", "JOB-1", T0)
    p = log.write(row(FakeResult("cube-1", "inserted")))
    t = pq.read_table(p)
    pq.write_table(t.replace_schema_metadata({b"tacpat.outcomes": json.dumps({"schema_version": 99})}), p)
    with pytest.raises(TacpatError, match="schema version 99"):
        read_outcomes(tmp_path)


def test_a_regrasp_is_logged_and_a_version_1_file_still_reads(tmp_path):
    """Version 2 added the re-grasp columns; a file written before them reads with them null."""
    import json

    log = OutcomeLog(tmp_path, "run1", "JOB-1", T0)
    log.write(row(FakeResult("cube-1", "inserted", regrasps=1,
                             regrasp_reason="not identified: pattern incomplete"), attempt=1))
    old = log.write(row(FakeResult("cube-2", "inserted"), attempt=2))
    t = pq.read_table(old).drop_columns(["regrasps", "regrasp_reason"])
    t = t.replace_schema_metadata({b"tacpat.outcomes": json.dumps({"schema_version": 1})})
    pq.write_table(t, old)
    rows = {r["part"]: r for r in read_outcomes(tmp_path)}
    assert rows["cube-1"]["regrasps"] == 1 and "incomplete" in rows["cube-1"]["regrasp_reason"]
    assert rows["cube-2"]["regrasps"] is None and rows["cube-2"]["regrasp_reason"] is None
    log.compact()   # the merged file has both, in the current schema
    assert [r["regrasps"] for r in read_outcomes(tmp_path)] == [1, None]


def test_a_killed_writer_loses_at_most_the_part_in_hand(tmp_path):
    """SIGKILL in the middle of the third row: the first two rows are on disk and readable."""
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(os.path.dirname(__file__))!r})
        from logs_fixtures import T0, FakeResult, row
        from tacpat.logs import outcomes
        log = outcomes.OutcomeLog({str(tmp_path)!r}, "run1", "JOB-1", T0)
        log.write(row(FakeResult("cube-1", "inserted"), attempt=1))
        log.write(row(FakeResult("cube-2", "inserted"), attempt=2))
        real = outcomes.pq.write_table
        def dying(table, where, **kw):  # the process dies while the third file is being written
            open(where, "wb").write(b"PAR1 half")
            os.kill(os.getpid(), signal.SIGKILL)
        outcomes.pq.write_table = dying
        log.write(row(FakeResult("cube-3", "inserted"), attempt=3))
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, check=False)
    assert proc.returncode == -signal.SIGKILL
    assert [r["part"] for r in read_outcomes(tmp_path)] == ["cube-1", "cube-2"]


def test_runs_of_two_days_and_jobs_land_in_their_partitions(tmp_path):
    OutcomeLog(tmp_path, "r1", "A", T0).write(row(FakeResult("a", "inserted"), run_id="r1", job="A"))
    later = T0 + timedelta(days=1)
    OutcomeLog(tmp_path, "r2", "B", later).write(
        row(FakeResult("b", "fault", inserted=False), run_id="r2", job="B", started=later))
    assert {p.parent.relative_to(tmp_path).as_posix() for p in log_files(tmp_path)} == {
        "date=2026-12-15/job=A", "date=2026-12-16/job=B"}
    assert [r["part"] for r in read_outcomes(tmp_path, job="B")] == ["b"]
