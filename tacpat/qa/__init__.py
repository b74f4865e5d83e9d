"""QA over the outcome logs with DuckDB (docs/qa.md).

``open_logs`` loads the outcome log's Parquet files into an in-memory DuckDB database as the table
``outcomes`` (deduplicated by run and attempt, see tacpat.logs.outcomes), then locks the
connection down before any user query runs:

- ``enable_external_access = false``: no query can read or write any file (the log files
  included: their rows are already in memory), attach a database or load an extension;
- ``lock_configuration = true``: no query can turn that back on;
- ``run_sql`` accepts only SELECT statements (``duckdb.extract_statements``), one at a time, so
  even the in-memory copy cannot be changed.

The log files themselves are only ever opened for reading, before the lock-down.
"""

from __future__ import annotations

from pathlib import Path

import duckdb

from tacpat.errors import TacpatError
from tacpat.logs.outcomes import SCHEMA, log_files

# Keys of one attempt: the compacted file and a crashed compaction's leftovers may both hold it.
_DEDUP = "QUALIFY row_number() OVER (PARTITION BY run_id, attempt ORDER BY finished_at) = 1"


def open_logs(root: str | Path) -> duckdb.DuckDBPyConnection:
    """An in-memory, locked-down DuckDB connection with the table ``outcomes``."""
    root = Path(root)
    files = log_files(root)
    con = duckdb.connect(":memory:")
    if files:
        listing = ", ".join("'" + str(p).replace("'", "''") + "'" for p in files)
        con.execute(f"CREATE TABLE outcomes AS SELECT * FROM read_parquet([{listing}], "
                    f"union_by_name = true) {_DEDUP}")
        have = {r[0] for r in con.execute("SELECT column_name FROM information_schema.columns "
                                          "WHERE table_name = 'outcomes'").fetchall()}
        for f in SCHEMA:   # columns newer than every file (only older schema versions): null
            if f.name not in have:
                con.execute(f'ALTER TABLE outcomes ADD COLUMN "{f.name}" {_duck_type(f.type)}')
    else:  # no runs yet: an empty table with the log's columns
        cols = ", ".join(f'"{f.name}" {_duck_type(f.type)}' for f in SCHEMA)
        con.execute(f"CREATE TABLE outcomes ({cols})")
    con.execute("SET autoinstall_known_extensions = false")
    con.execute("SET autoload_known_extensions = false")
    con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")
    return con


def run_sql(con: duckdb.DuckDBPyConnection, sql: str) -> tuple[list[str], list[tuple]]:
    """Column names and rows of one read-only SELECT; TacpatError for anything else."""
    try:
        statements = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise TacpatError(f"query: {exc}") from None
    if len(statements) != 1:
        raise TacpatError(f"query: one statement at a time, got {len(statements)}")
    if statements[0].type != duckdb.StatementType.SELECT:
        raise TacpatError(f"query: only SELECT queries are allowed (read-only logs), got "
                          f"{statements[0].type.name}")
    # DuckDB reports a data-modifying CTE (WITH x AS (DELETE ...) SELECT ...) as a SELECT: run
    # every query in a transaction that is rolled back, so not even the in-memory copy changes.
    con.execute("BEGIN TRANSACTION")
    try:
        cur = con.execute(sql)
        rows = cur.fetchall()
        columns = [d[0] for d in cur.description]
    except duckdb.Error as exc:
        raise TacpatError(f"query: {exc}") from None
    finally:
        con.execute("ROLLBACK")
    return columns, rows


def _duck_type(t) -> str:
    import pyarrow as pa

    if pa.types.is_timestamp(t):
        return "TIMESTAMPTZ"
    return {pa.int32(): "INTEGER", pa.int64(): "BIGINT", pa.float64(): "DOUBLE",
            pa.bool_(): "BOOLEAN"}.get(t, "VARCHAR")
