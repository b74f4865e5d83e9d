"""The outcome log: one Parquet row per part attempt of a sort-and-pack run (docs/logs.md).

Layout under the log's root (``flows.outcomes_dir``), partitioned by the run's start date (UTC)
and the job, so that a day's or a job's rows are one folder glob away::

    date=2026-12-15/job=SAMPLE-0001/<run_id>-a00003.parquet   one attempt, written as it ends
    date=2026-12-15/job=SAMPLE-0001/<run_id>.parquet          the run's rows, after compaction

Durability: each attempt's row is its own small file, written to a temporary file, fsync'ed,
renamed into place and the folder fsync'ed (``write``), so a crash loses at most the part in
hand. At the end of a run ``compact`` merges the run's small files into one file (also atomic)
and only then removes them; a crash between the two leaves duplicates that every reader drops
(rows are keyed by ``run_id`` + ``attempt``, see ``read_outcomes`` and the QA views).

The schema is versioned (``SCHEMA_VERSION``, in every row and in the file metadata); a reader
refuses files of a newer version. Columns are listed in ``SCHEMA`` and documented in docs/logs.md.
"""

from __future__ import annotations

import json
import os
import re
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from tacpat.atomic import atomic_output, exclusive_lock
from tacpat.errors import TacpatError

SCHEMA_VERSION = 2   # 2: regrasps, regrasp_reason (version 1 files read with them null)
META_KEY = b"tacpat.outcomes"
# Stages of one attempt, as the cell reports them in PartResult.durations_ms.
STAGES = ("detect", "pick", "tactile", "identify", "move", "insert")
STATUSES = ("inserted", "rejected", "fault")

_f64, _str = pa.float64(), pa.string()
_TS = pa.timestamp("ms", tz="UTC")
SCHEMA = pa.schema(
    [("schema_version", pa.int32()), ("run_id", _str), ("attempt", pa.int32()), ("cell", _str),
     ("job", _str), ("part", _str), ("part_type", _str), ("detected_model", _str), ("box", _str),
     ("destination", _str), ("expected_pattern", pa.int64()), ("identified_pattern", pa.int64()),
     ("status", _str), ("reason", _str), ("iou_loss", _f64), ("margin", _f64),
     ("x_mm", _f64), ("y_mm", _f64), ("theta_deg", _f64), ("y_ref_mm", _f64), ("fitness", _f64),
     ("refine_x_mm", _f64), ("refine_y_mm", _f64), ("refine_theta_deg", _f64),
     ("inserted", pa.bool_()), ("insertion_reason", _str),
     ("regrasps", pa.int32()), ("regrasp_reason", _str)]
    + [(f"{s}_ms", _f64) for s in STAGES]
    + [("total_ms", _f64), ("library_version", _str), ("config_hash", _str),
       ("software_version", _str), ("started_at", _TS), ("finished_at", _TS)])

_RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")


def outcome_row(result, *, run_id: str, attempt: int, cell: str, job: str,
                destination: str | None, part_type: str | None, library_version: str, config_hash: str,
                software_version: str, started_at: datetime, finished_at: datetime) -> dict:
    """The log row of one attempt from a ``PartResult`` (tacpat.cell.pack; see CONTRACTS.md)."""
    durations = dict(getattr(result, "durations_ms", None) or {})
    refine = getattr(result, "refinement_mm_deg", None) or (None, None, None)
    row = {
        "schema_version": SCHEMA_VERSION, "run_id": run_id, "attempt": int(attempt), "cell": cell,
        "job": job, "part": result.part,
        "part_type": part_type or result.detected_model, "detected_model": result.detected_model,
        "box": result.box, "destination": destination,
        "expected_pattern": result.expected_pattern, "identified_pattern": result.identified_pattern,
        "status": result.status, "reason": result.reason, "iou_loss": result.iou_loss,
        "margin": result.margin, "x_mm": result.x_mm, "y_mm": result.y_mm,
        "theta_deg": result.theta_deg, "y_ref_mm": result.y_ref_mm, "fitness": result.fitness,
        "refine_x_mm": refine[0], "refine_y_mm": refine[1], "refine_theta_deg": refine[2],
        "inserted": bool(result.inserted), "insertion_reason": result.insertion_reason,
        "regrasps": int(getattr(result, "regrasps", 0) or 0),
        "regrasp_reason": getattr(result, "regrasp_reason", None),
        # The part's own stages; detect_ms is the camera pass of its round (shared by its parts).
        "total_ms": float(sum(v for k, v in durations.items() if k != "detect" and v is not None)),
        "library_version": library_version, "config_hash": config_hash,
        "software_version": software_version, "started_at": started_at, "finished_at": finished_at,
    }
    for s in STAGES:
        row[f"{s}_ms"] = durations.get(s)
    return row


def validate_row(row: dict) -> dict:
    """The row with exactly the schema's columns; TacpatError naming a bad or missing value."""
    missing = [n for n in ("run_id", "attempt", "job", "status", "started_at") if row.get(n) is None]
    if missing:
        raise TacpatError(f"outcome row: missing {missing}")
    if row["status"] not in STATUSES:
        raise TacpatError(f"outcome row: status {row['status']!r} is not one of {STATUSES}")
    if not _RUN_ID.match(str(row["run_id"])) or not _RUN_ID.match(str(row["job"])):
        raise TacpatError(f"outcome row: run id {row['run_id']!r} / job {row['job']!r} must be "
                          "letters, digits, . _ - (they name files)")
    unknown = set(row) - set(SCHEMA.names)
    if unknown:
        raise TacpatError(f"outcome row: unknown column(s) {sorted(unknown)}")
    return {n: row.get(n) for n in SCHEMA.names} | {"schema_version": SCHEMA_VERSION}


def partition_dir(root: str | Path, started_at: datetime, job: str) -> Path:
    """The folder holding a run's rows: ``date=<UTC start date>/job=<job>``."""
    day = started_at.astimezone(UTC).date().isoformat()
    return Path(root) / f"date={day}" / f"job={job}"


class OutcomeLog:
    """The outcome log of one run: ``write`` a row per attempt, ``compact`` at the end."""

    def __init__(self, root: str | Path, run_id: str, job: str, started_at: datetime):
        self.root = Path(root)
        self.run_id = run_id
        self.job = job
        self.folder = partition_dir(root, started_at, job)

    def write(self, row: dict) -> Path:
        """Write one attempt's row durably (its own file: atomic rename, file and folder fsync)."""
        row = validate_row(row)
        if row["run_id"] != self.run_id or row["job"] != self.job:
            raise TacpatError(f"outcome row of run {row['run_id']} / job {row['job']} given to the "
                              f"log of run {self.run_id} / job {self.job}")
        path = self.folder / f"{self.run_id}-a{int(row['attempt']):05d}.parquet"
        _write_table(path, pa.Table.from_pylist([row], schema=SCHEMA))
        return path

    def compact(self) -> Path | None:
        """Merge this run's row files into ``<run_id>.parquet``; returns it (None: no rows)."""
        return compact_run(self.folder, self.run_id)


def compact_run(folder: str | Path, run_id: str) -> Path | None:
    """Merge a run's small files (and an earlier compacted file) into one, then remove them.

    Safe to call again after a crash and while the run still writes (the partition's compaction
    lock serialises compactors; rows are deduplicated by attempt).
    """
    folder = Path(folder)
    target = folder / f"{run_id}.parquet"
    with exclusive_lock(folder / ".compact.lock"):
        smalls = sorted(folder.glob(f"{run_id}-a*.parquet"))
        if not smalls:
            return target if target.is_file() else None
        tables = [_read_file(p) for p in ([target] if target.is_file() else []) + smalls]
        rows = _dedup(pa.concat_tables(tables).to_pylist())
        _write_table(target, pa.Table.from_pylist(rows, schema=SCHEMA))
        for p in smalls:
            p.unlink(missing_ok=True)
        _fsync_dir(folder)
    return target


def compact_all(root: str | Path, job: str | None = None) -> list[Path]:
    """Compact every run that left small files (a crashed run's rows), of one job or all."""
    root = Path(root)
    out = []
    for folder in sorted(root.glob(f"date=*/job={job or '*'}")):
        runs = {p.name.rsplit("-a", 1)[0] for p in folder.glob("*-a[0-9]*.parquet")}
        out += [p for r in sorted(runs) if (p := compact_run(folder, r)) is not None]
    return out


def log_files(root: str | Path, job: str | None = None) -> list[Path]:
    """The outcome log's Parquet files (not temporaries), of one job or all."""
    return sorted(p for p in Path(root).glob(f"date=*/job={job or '*'}/*.parquet")
                  if not p.name.startswith("."))


def read_outcomes(root: str | Path, job: str | None = None) -> list[dict]:
    """All rows (deduplicated by run and attempt), oldest first."""
    files = log_files(root, job)
    if not files:
        return []
    rows = _dedup(pa.concat_tables([_read_file(p) for p in files]).to_pylist())
    return sorted(rows, key=lambda r: (r["started_at"], r["run_id"], r["attempt"]))


def packed_parts(root: str | Path, job: str) -> dict[str, dict]:
    """Part -> its row, for every part of ``job`` the log says is in its box (inserted)."""
    return {r["part"]: r for r in read_outcomes(root, job) if r["inserted"] and r["part"]}


def next_attempt(root: str | Path, run_id: str, job: str, started_at: datetime) -> int:
    """The attempt number after the last one written by this run (1 for a new run)."""
    folder = partition_dir(root, started_at, job)
    done = [int(p.stem.rsplit("-a", 1)[1]) for p in folder.glob(f"{run_id}-a*.parquet")]
    return max(done, default=0) + 1


# --- internals ---------------------------------------------------------------------------------


def _write_table(path: Path, table: pa.Table) -> None:
    meta = {META_KEY: json.dumps({"schema_version": SCHEMA_VERSION}).encode()}
    table = table.replace_schema_metadata(meta)
    with atomic_output(path, suffix=".tmp.parquet") as tmp:  # fsyncs the file before the rename
        pq.write_table(table, tmp, compression="zstd")
    _fsync_dir(path.parent)  # ... and the folder after it: the rename itself is durable


def _read_file(path: Path) -> pa.Table:
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise TacpatError(f"{path}: unreadable outcome log file ({exc})") from None
    meta = json.loads((table.schema.metadata or {}).get(META_KEY, b"{}"))
    version = int(meta.get("schema_version", 0))
    if not 1 <= version <= SCHEMA_VERSION:
        raise TacpatError(f"{path}: outcome log schema version {version} is not supported by this "
                          f"tacpat (reads 1..{SCHEMA_VERSION}); upgrade tacpat")
    if table.schema.remove_metadata() == SCHEMA:
        return table
    for name in SCHEMA.names:   # columns added since the file's version: unknown, null
        if name not in table.column_names:
            table = table.append_column(name, pa.nulls(len(table), SCHEMA.field(name).type))
    return table.select(SCHEMA.names).cast(SCHEMA)


def _dedup(rows: list[dict]) -> list[dict]:
    seen: dict[tuple, dict] = {}
    for r in rows:
        seen.setdefault((r["run_id"], r["attempt"]), r)
    return list(seen.values())


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
