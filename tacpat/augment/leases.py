"""Pattern leases: each part in flight holds a pattern no other part in flight holds.

A lease is taken when a job is augmented and released when the part is packed (the sort-and-pack
run calls :meth:`LeaseStore.release`) or explicitly (``tacpat augment release``). Released
patterns go back to the pool, so the library is reused across jobs instead of growing.

Store (``augment.lease_db``): a SQLite file by default (one machine), or any SQLAlchemy URL, e.g.
``postgresql+psycopg://tacpat@db-host/tacpat``, so that several machines augment jobs against one
pool. The lease store is the only record of which pattern is leased: the pattern catalog's
``status`` column says only whether a pattern may be leased at all (``available``/``retired``).

Guarantees, on both back ends:

- **No pattern leased twice.** ``leases.pattern_id`` is the primary key, and allocation (read which
  patterns are free, insert the new leases) is serialised: SQLite takes its write lock with
  ``BEGIN IMMEDIATE`` before reading; PostgreSQL takes ``LOCK TABLE leases IN EXCLUSIVE MODE``
  (blocks every other writer, not readers) as the transaction's first statement, and under READ
  COMMITTED each later statement sees every lease committed before the lock was granted.
- **No lease lost.** A lease exists only once its transaction commits, and every lease and
  release is appended to ``lease_log`` in the same transaction. A transaction that fails on a
  transient conflict (SQLite busy beyond the timeout, PostgreSQL serialisation failure or
  deadlock, a dropped connection) is rolled back and retried from the start.

Tables (the same as the SQLite-only store before, so existing files keep working)::

    leases(pattern_id INTEGER PRIMARY KEY, job TEXT, part TEXT, library_version TEXT,
           leased_at TEXT (UTC ISO 8601), UNIQUE(job, part))
    lease_log(id INTEGER PRIMARY KEY AUTOINCREMENT, event TEXT ('lease' | 'release'),
              pattern_id INTEGER, job TEXT, part TEXT, at TEXT, reason TEXT)
"""

from __future__ import annotations

import random
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, DBAPIError, NoSuchModuleError, SQLAlchemyError
from sqlalchemy.pool import NullPool

from tacpat.errors import TacpatError

_BUSY_TIMEOUT_S = 60.0
_MAX_ATTEMPTS = 20
# PostgreSQL SQLSTATEs worth retrying the whole transaction for.
_RETRY_SQLSTATES = {"40001", "40P01", "55P03", "57P01", "08000", "08003", "08006"}
# Key of the advisory lock that serialises schema creation on PostgreSQL (any constant).
_PG_SCHEMA_LOCK = 0x7461_6370  # "tacp"

_META = sa.MetaData()
LEASES = sa.Table(
    "leases", _META,
    sa.Column("pattern_id", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("job", sa.Text, nullable=False),
    sa.Column("part", sa.Text, nullable=False),
    sa.Column("library_version", sa.Text),
    sa.Column("leased_at", sa.Text, nullable=False),
    sa.UniqueConstraint("job", "part"),
)
LEASE_LOG = sa.Table(
    "lease_log", _META,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("event", sa.Text, nullable=False),
    sa.Column("pattern_id", sa.Integer, nullable=False),
    sa.Column("job", sa.Text, nullable=False),
    sa.Column("part", sa.Text, nullable=False),
    sa.Column("at", sa.Text, nullable=False),
    sa.Column("reason", sa.Text),
    sqlite_autoincrement=True,
)


@dataclass(frozen=True)
class Lease:
    pattern_id: int
    job: str
    part: str
    library_version: str | None
    leased_at: str


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def is_url(where: str | Path) -> bool:
    """A ``lease_db`` value is a SQLAlchemy URL (``dialect[+driver]://...``), not a file path."""
    return isinstance(where, str) and "://" in where


def lease_store_from_config(cfg) -> LeaseStore:
    """The lease store named by ``augment.lease_db`` of a :class:`tacpat.config.LineConfig`.

    A URL is used as it is; a path is resolved against the config file's folder.
    """
    where = cfg.augment.lease_db
    return LeaseStore(where if is_url(where) else cfg.resolve(Path(where)))


class LeaseStore:
    """Leases in a SQLite file (a path) or a database server (a SQLAlchemy URL).

    Tables are created on first use. ``where`` may be a ``Path``, a path string or a URL string.
    """

    def __init__(self, where: str | Path):
        if is_url(where):
            try:
                url = make_url(str(where))
            except ArgumentError as exc:
                raise TacpatError(f"augment.lease_db {where!r}: not a valid database URL ({exc})") from None
            self.path = Path(url.database) if url.get_backend_name() == "sqlite" and url.database else None
        else:
            self.path = Path(where)
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise TacpatError(f"{self.path}: cannot create the lease database ({exc})") from None
            url = sa.URL.create("sqlite", database=str(self.path))
        self.url = url
        self._label = str(self.path) if self.path is not None else url.render_as_string(hide_password=True)
        self.backend = url.get_backend_name()
        try:
            self.engine = self._make_engine(url)
        except (NoSuchModuleError, ImportError, ArgumentError) as exc:
            raise TacpatError(f"augment.lease_db {self._label}: unsupported database "
                              f"({exc}); use a SQLite path or a postgresql+psycopg:// URL") from None
        try:
            self._create_schema()
        except DBAPIError as exc:
            raise TacpatError(f"{self._label}: not a usable lease database "
                              f"({type(exc.orig).__name__}: {str(exc.orig).strip()}); point "
                              f"augment.lease_db at a new file or database, or restore it") from None
        except OSError as exc:
            raise TacpatError(f"{self._label}: cannot create the lease database ({exc})") from None

    def __repr__(self) -> str:
        return f"LeaseStore({self._label})"

    def close(self) -> None:
        self.engine.dispose()

    # --- engine and transactions ------------------------------------------------------------

    def _make_engine(self, url) -> sa.Engine:
        if self.backend == "sqlite":
            # One connection per transaction (NullPool): nothing is shared across forked processes.
            engine = sa.create_engine(url, poolclass=NullPool,
                                      connect_args={"timeout": _BUSY_TIMEOUT_S})

            @event.listens_for(engine, "connect")
            def _autocommit_driver(dbapi_con, _record):
                dbapi_con.isolation_level = None  # SQLAlchemy, not pysqlite, issues BEGIN

            @event.listens_for(engine, "begin")
            def _begin_immediate(con):
                con.exec_driver_sql("BEGIN IMMEDIATE")  # the write lock before the first read

            return engine
        return sa.create_engine(url, pool_pre_ping=True, pool_size=1, max_overflow=2)

    def _create_schema(self) -> None:
        def create(con):
            if self.backend == "postgresql":
                # Two processes creating the tables at once would collide in the catalog.
                con.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_SCHEMA_LOCK})
            _META.create_all(con, checkfirst=True)
        self._transaction(create, lock=False)

    def _transaction(self, work, lock: bool = True):
        """Run ``work(connection)`` in one serialised write transaction, retrying transient failures."""
        for attempt in range(1, _MAX_ATTEMPTS + 1):
            try:
                with self.engine.begin() as con:
                    if lock and self.backend == "postgresql":
                        con.execute(sa.text("LOCK TABLE leases IN EXCLUSIVE MODE"))
                    return work(con)
            except DBAPIError as exc:
                if attempt == _MAX_ATTEMPTS or not self._transient(exc):
                    raise
            time.sleep(min(2.0, 0.01 * 2 ** attempt) * random.random())
        raise AssertionError("unreachable")

    def _transient(self, exc: DBAPIError) -> bool:
        if exc.connection_invalidated:
            return True
        if self.backend == "sqlite":
            return "locked" in str(exc.orig) or "busy" in str(exc.orig)
        return getattr(exc.orig, "sqlstate", None) in _RETRY_SQLSTATES

    # --- the API ---------------------------------------------------------------------------

    def lease(self, job: str, parts: Sequence[str], pattern_ids: Iterable[int],
              library_version: str | None = None) -> dict[str, int | None]:
        """Give each part of ``job`` a pattern from ``pattern_ids`` that no other lease holds.

        A part that already holds a lease keeps it (re-runs are idempotent). Free patterns are
        handed out lowest id first. Returns part -> pattern id, or None when the library is
        exhausted for that part.
        """
        candidates = sorted({int(i) for i in pattern_ids})
        parts = list(parts)

        def work(con) -> dict[str, int | None]:
            held = dict(con.execute(sa.select(LEASES.c.part, LEASES.c.pattern_id)
                                    .where(LEASES.c.job == job)).all())
            taken = set(con.execute(sa.select(LEASES.c.pattern_id)).scalars())
            free = iter(i for i in candidates if i not in taken)
            out: dict[str, int | None] = {}
            now = _now()
            new = []
            for part in parts:
                if part in held:
                    out[part] = int(held[part])
                    continue
                pid = next(free, None)
                out[part] = pid
                if pid is not None:
                    new.append({"pattern_id": pid, "job": job, "part": part,
                                "library_version": library_version, "leased_at": now})
            if new:
                con.execute(LEASES.insert(), new)
                con.execute(LEASE_LOG.insert(), [
                    {"event": "lease", "pattern_id": n["pattern_id"], "job": job,
                     "part": n["part"], "at": now, "reason": None} for n in new])
            return out

        return self._call(work)

    def release(self, job: str | None = None, parts: Sequence[str] | None = None,
                pattern_ids: Sequence[int] | None = None, reason: str = "released") -> list[Lease]:
        """Release leases matching all given filters (at least ``job`` or ``pattern_ids``).

        Returns the leases released (an unknown job/part/pattern releases nothing).
        """
        if job is None and not pattern_ids:
            raise TacpatError("release needs a job id or pattern ids (refusing to release everything)")
        cond = []
        if job is not None:
            cond.append(LEASES.c.job == job)
        if parts:
            cond.append(LEASES.c.part.in_(list(parts)))
        if pattern_ids:
            cond.append(LEASES.c.pattern_id.in_([int(p) for p in pattern_ids]))

        def work(con) -> list[Lease]:
            rows = [Lease(*r) for r in con.execute(sa.select(*_LEASE_COLS).where(*cond)).all()]
            if not rows:
                return rows
            con.execute(LEASES.delete().where(*cond))
            now = _now()
            con.execute(LEASE_LOG.insert(), [
                {"event": "release", "pattern_id": r.pattern_id, "job": r.job, "part": r.part,
                 "at": now, "reason": reason} for r in rows])
            return rows

        return self._call(work)

    def active(self, job: str | None = None) -> list[Lease]:
        """Leases currently held (of one job, or all), by pattern id."""
        q = sa.select(*_LEASE_COLS).order_by(LEASES.c.pattern_id)
        if job:
            q = q.where(LEASES.c.job == job)
        try:
            with self.engine.connect() as con:
                return [Lease(*r) for r in con.execute(q).all()]
        except SQLAlchemyError as exc:
            raise TacpatError(f"{self._label}: cannot read the leases ({exc})") from None

    def log(self, job: str | None = None) -> list[dict]:
        """The lease log (every lease and release, in order), of one job or all."""
        q = sa.select(LEASE_LOG).order_by(LEASE_LOG.c.id)
        if job:
            q = q.where(LEASE_LOG.c.job == job)
        with self.engine.connect() as con:
            return [dict(r._mapping) for r in con.execute(q).all()]

    def _call(self, work):
        try:
            return self._transaction(work)
        except DBAPIError as exc:
            raise TacpatError(f"{self._label}: lease database error ({type(exc.orig).__name__}: "
                              f"{str(exc.orig).strip()}); nothing was changed, retry") from None


_LEASE_COLS = (LEASES.c.pattern_id, LEASES.c.job, LEASES.c.part, LEASES.c.library_version,
               LEASES.c.leased_at)
