"""What every run records about itself, and the lock that gives one cell to one run.

``cell_lock`` is an exclusive ``flock`` on ``<state_dir>/locks/<cell id>.lock``: a second run on
the same cell is refused at once with a message naming the run that holds it; runs on two cells
proceed. The kernel drops the lock when its process dies (even by SIGKILL), so a crashed run never
leaves the cell locked. It guards the cells driven from one machine (the cell's controller PC);
for cells whose runs may start on several machines see docs/flows.md (a Prefect global
concurrency limit per cell does the same through the server).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import secrets
import socket
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from functools import cache
from pathlib import Path

from tacpat.errors import TacpatError

_SAFE = re.compile(r"[^A-Za-z0-9._-]")


class CellBusy(TacpatError):
    """Another run holds the cell."""


def new_run_id(now: datetime | None = None) -> str:
    """A sortable, unique run id: UTC start time and 6 random hex digits."""
    now = now or datetime.now(UTC)
    return f"{now.strftime('%Y%m%dT%H%M%S')}-{secrets.token_hex(3)}"


def config_hash(config) -> str:
    """12 hex digits identifying the effective configuration (a ``LineConfig``)."""
    text = config.model_dump_json(exclude={"source"})
    return hashlib.sha256(text.encode()).hexdigest()[:12]


@cache
def software_version() -> str:
    """tacpat's version, with the git commit (and ``.dirty``) when run from a checkout."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        version = dist_version("tacpat")
    except PackageNotFoundError:
        version = "0"
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return version
    return f"{version}+g{commit}{'.dirty' if dirty else ''}"


@contextmanager
def cell_lock(state_dir: str | Path, cell_id: str, holder: dict) -> Iterator[Path]:
    """Hold cell ``cell_id`` for this run; ``CellBusy`` at once if another run holds it.

    ``holder`` (run id, job, ...) is written into the lock file so the refusal can name it.
    """
    path = Path(state_dir) / "locks" / f"{_SAFE.sub('_', cell_id)}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    fh = open(path, "a+")  # noqa: SIM115 (closed in the finally below, after the unlock)
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            try:
                who = json.loads(fh.read() or "{}")
            except ValueError:
                who = {}
            desc = ", ".join(f"{k} {v}" for k, v in who.items()) or "another run"
            raise CellBusy(f"cell {cell_id} is busy: {desc} holds it; one sort-and-pack run per "
                           f"cell at a time: wait for that run to end (or stop it), then start "
                           f"this one again") from None
        fh.seek(0)
        fh.truncate()
        fh.write(json.dumps({**holder, "pid": os.getpid(), "host": socket.gethostname(),
                             "since": datetime.now(UTC).isoformat(timespec="seconds")}))
        fh.flush()
        try:
            yield path
        finally:
            fh.seek(0)
            fh.truncate()
            fcntl.flock(fh, fcntl.LOCK_UN)
    finally:
        fh.close()
