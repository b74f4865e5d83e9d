"""Pattern leases: each part in flight holds a pattern no other part in flight holds.

A lease is taken when a job is augmented and released when the part is packed (the sort-and-pack
run calls :meth:`LeaseStore.release`) or explicitly (``tacpat augment release``). Released
patterns go back to the pool, so the library is reused across jobs instead of growing.

Store: one SQLite file (``augment.lease_db``). Leasing runs in one ``BEGIN IMMEDIATE``
transaction, which takes SQLite's write lock before reading which patterns are free, so two jobs
leasing at the same time are serialised and can never receive the same pattern (the primary key
on ``pattern_id`` enforces it as well). Every lease and release is also appended to ``lease_log``.

Tables::

    leases(pattern_id INTEGER PRIMARY KEY, job TEXT, part TEXT, library_version TEXT,
           leased_at TEXT (UTC ISO 8601), UNIQUE(job, part))
    lease_log(id INTEGER PRIMARY KEY, event TEXT ('lease' | 'release'), pattern_id INTEGER,
              job TEXT, part TEXT, at TEXT, reason TEXT)
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from tacpat.errors import TacpatError

_SCHEMA = """
CREATE TABLE IF NOT EXISTS leases (
    pattern_id INTEGER PRIMARY KEY,
    job TEXT NOT NULL,
    part TEXT NOT NULL,
    library_version TEXT,
    leased_at TEXT NOT NULL,
    UNIQUE (job, part)
);
CREATE TABLE IF NOT EXISTS lease_log (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    event TEXT NOT NULL,
    pattern_id INTEGER NOT NULL,
    job TEXT NOT NULL,
    part TEXT NOT NULL,
    at TEXT NOT NULL,
    reason TEXT
);
"""
_BUSY_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class Lease:
    pattern_id: int
    job: str
    part: str
    library_version: str | None
    leased_at: str


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


class LeaseStore:
    """Leases in a SQLite file (created on first use)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self._connect() as con:
                con.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise TacpatError(f"{self.path}: not a usable lease database ({exc}); point "
                              f"augment.lease_db at a new file or restore it") from None
        except OSError as exc:
            raise TacpatError(f"{self.path}: cannot create the lease database ({exc})") from None

    @contextmanager
    def _connect(self):
        con = sqlite3.connect(self.path, timeout=_BUSY_TIMEOUT_S, isolation_level=None)
        try:
            yield con
        finally:
            con.close()

    @contextmanager
    def _write(self):
        """A write transaction holding SQLite's write lock from its first statement."""
        with self._connect() as con:
            con.execute("BEGIN IMMEDIATE")
            try:
                yield con
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise

    def lease(self, job: str, parts: Sequence[str], pattern_ids: Iterable[int],
              library_version: str | None = None) -> dict[str, int | None]:
        """Give each part of ``job`` a pattern from ``pattern_ids`` that no other lease holds.

        A part that already holds a lease keeps it (re-runs are idempotent). Free patterns are
        handed out lowest id first. Returns part -> pattern id, or None when the library is
        exhausted for that part.
        """
        candidates = sorted({int(i) for i in pattern_ids})
        with self._write() as con:
            held = dict(con.execute("SELECT part, pattern_id FROM leases WHERE job = ?", (job,)))
            taken = {row[0] for row in con.execute("SELECT pattern_id FROM leases")}
            free = iter(i for i in candidates if i not in taken)
            out: dict[str, int | None] = {}
            now = _now()
            for part in parts:
                if part in held:
                    out[part] = int(held[part])
                    continue
                pid = next(free, None)
                out[part] = pid
                if pid is None:
                    continue
                con.execute("INSERT INTO leases VALUES (?, ?, ?, ?, ?)",
                            (pid, job, part, library_version, now))
                con.execute("INSERT INTO lease_log (event, pattern_id, job, part, at) "
                            "VALUES ('lease', ?, ?, ?, ?)", (pid, job, part, now))
        return out

    def release(self, job: str | None = None, parts: Sequence[str] | None = None,
                pattern_ids: Sequence[int] | None = None, reason: str = "released") -> list[Lease]:
        """Release leases matching all given filters (at least ``job`` or ``pattern_ids``).

        Returns the leases released (an unknown job/part/pattern releases nothing).
        """
        if job is None and not pattern_ids:
            raise TacpatError("release needs a job id or pattern ids (refusing to release everything)")
        where, args = [], []
        if job is not None:
            where.append("job = ?")
            args.append(job)
        if parts:
            where.append(f"part IN ({','.join('?' * len(parts))})")
            args += list(parts)
        if pattern_ids:
            where.append(f"pattern_id IN ({','.join('?' * len(pattern_ids))})")
            args += [int(p) for p in pattern_ids]
        cond = " AND ".join(where)
        with self._write() as con:
            rows = [Lease(*r) for r in con.execute(
                f"SELECT pattern_id, job, part, library_version, leased_at FROM leases WHERE {cond}",
                args)]
            con.execute(f"DELETE FROM leases WHERE {cond}", args)
            now = _now()
            con.executemany("INSERT INTO lease_log (event, pattern_id, job, part, at, reason) "
                            "VALUES ('release', ?, ?, ?, ?, ?)",
                            [(r.pattern_id, r.job, r.part, now, reason) for r in rows])
        return rows

    def active(self, job: str | None = None) -> list[Lease]:
        """Leases currently held (of one job, or all), by pattern id."""
        with self._connect() as con:
            q = "SELECT pattern_id, job, part, library_version, leased_at FROM leases"
            rows = con.execute(q + (" WHERE job = ?" if job else "") + " ORDER BY pattern_id",
                               (job,) if job else ())
            return [Lease(*r) for r in rows]
