"""A throw-away PostgreSQL server for tests: ``initdb`` + ``pg_ctl`` on a temporary data directory.

``initdb`` refuses to run as root, so when the tests run as root (CI) the server runs as the
unprivileged user ``nobody`` (via ``runuser``) in a temporary folder that user owns. Trust
authentication on 127.0.0.1 only; ``fsync=off`` (the test is about concurrency, not power loss).
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from contextlib import contextmanager
from pathlib import Path


def find_pg_bin() -> Path | None:
    """The folder holding ``initdb`` and ``pg_ctl`` (PATH first, then Debian's layout)."""
    found = shutil.which("pg_ctl")
    if found and shutil.which("initdb"):
        return Path(found).parent
    for d in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        if os.access(os.path.join(d, "initdb"), os.X_OK) and os.access(os.path.join(d, "pg_ctl"), os.X_OK):
            return Path(d)
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PgUnavailable(RuntimeError):
    """No PostgreSQL server could be started here (the message says why)."""


@contextmanager
def postgres_server():
    """Start a server, yield its SQLAlchemy URL, stop it and delete its data on exit."""
    bin_dir = find_pg_bin()
    if bin_dir is None:
        raise PgUnavailable("no PostgreSQL server binaries (initdb, pg_ctl) on PATH or under "
                            "/usr/lib/postgresql/*/bin; install postgresql (apt-get install postgresql)")
    root = Path(tempfile.mkdtemp(prefix="tacpat-pg-"))
    prefix: list[str] = []
    if os.geteuid() == 0:
        try:
            nobody = pwd.getpwnam("nobody")
        except KeyError:
            shutil.rmtree(root, ignore_errors=True)
            raise PgUnavailable("running as root and there is no user 'nobody' to run initdb as") from None
        os.chown(root, nobody.pw_uid, nobody.pw_gid)
        runuser = shutil.which("runuser") or shutil.which("setpriv")
        if runuser is None:
            shutil.rmtree(root, ignore_errors=True)
            raise PgUnavailable("running as root and neither runuser nor setpriv is available")
        prefix = ([runuser, "-u", "nobody", "--"] if runuser.endswith("runuser") else
                  [runuser, f"--reuid={nobody.pw_uid}", f"--regid={nobody.pw_gid}", "--clear-groups"])
    data, log = root / "data", root / "server.log"
    port = _free_port()
    env = {**os.environ, "LC_ALL": "C", "HOME": str(root)}

    def run(*args: str, timeout: float = 120):
        return subprocess.run([*prefix, *args], cwd=root, env=env, check=False, capture_output=True,
                              text=True, timeout=timeout)

    started = False
    try:
        r = run(str(bin_dir / "initdb"), "-D", str(data), "-U", "tacpat", "--auth=trust",
                "--encoding=UTF8", "--no-sync")
        if r.returncode != 0:
            raise PgUnavailable(f"initdb failed: {(r.stderr or r.stdout).strip()[-500:]}")
        opts = (f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c fsync=off "
                f"-c max_connections=60 -c shared_buffers=16MB")
        r = run(str(bin_dir / "pg_ctl"), "-D", str(data), "-l", str(log), "-o", opts, "-w",
                "-t", "60", "start")
        if r.returncode != 0:
            tail = log.read_text()[-500:] if log.exists() else r.stderr
            raise PgUnavailable(f"pg_ctl start failed: {tail.strip()}")
        started = True
        yield f"postgresql+psycopg://tacpat@127.0.0.1:{port}/postgres"
    finally:
        if started:
            run(str(bin_dir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop", timeout=60)
        shutil.rmtree(root, ignore_errors=True)
