"""A real `prefect server`, the deployments served from prefect.yaml, one run triggered through the API.

The lightest real path: the nightly expansion deployment (schedule checked) run with K = 5 on a
small catalog. The server is PostgreSQL-backed, as in production, when the PostgreSQL binaries are
on the machine (a throw-away cluster in a temporary folder), SQLite otherwise. Generous timeouts:
a loaded 2-core machine takes a minute to start the server.
"""

import contextlib
import os
import pwd
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

from tacpat.library import build_library, load_library, save_library

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(what, check, timeout_s, proc=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the process exited ({proc.returncode})")
        with contextlib.suppress(Exception):  # not up yet
            if check():
                return
        time.sleep(1)
    raise AssertionError(f"{what}: not ready after {timeout_s} s")


def _start_postgres(port: int):
    """A throw-away PostgreSQL cluster (trust auth, 127.0.0.1:port); (process, folder) or None."""
    initdb, postgres = shutil.which("initdb"), shutil.which("postgres")
    if not (initdb and postgres):
        return None
    prefix, owner = [], None
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root
        try:
            owner = pwd.getpwnam("postgres")
        except KeyError:
            return None
        if not shutil.which("runuser"):
            return None
        prefix = ["runuser", "-u", "postgres", "--"]
    folder = Path(tempfile.mkdtemp(prefix="tacpat-pg-"))
    folder.chmod(0o755)
    data = folder / "data"
    data.mkdir()
    if owner is not None:
        os.chown(data, owner.pw_uid, owner.pw_gid)
    subprocess.run(prefix + [initdb, "-D", str(data), "--auth=trust", "-U", "postgres"], check=True,
                   capture_output=True, timeout=300)
    proc = subprocess.Popen(prefix + [postgres, "-D", str(data), "-p", str(port), "-h", "127.0.0.1",
                                      "-k", str(data)], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait("postgres", lambda: subprocess.run(
        ["psql", "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "-c", "CREATE DATABASE prefect"],
        capture_output=True, timeout=30, check=False).returncode == 0, 120, proc)
    return proc, folder


def _stop(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)


def test_served_deployment_runs_when_triggered_through_the_api(tmp_path):
    from prefect.client.orchestration import get_client
    from prefect.deployments import run_deployment
    from prefect.settings import PREFECT_API_URL, temporary_settings

    catalog = save_library(build_library(size=40, seed=5, progress=False), tmp_path / "patterns.parquet")
    from tacpat.demo import demo_config

    config = demo_config(tmp_path / "line")
    port = _free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect-home"), "PREFECT_API_URL": api,
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PREFECT_RUNNER_POLL_FREQUENCY": "2",
           "PYTHONPATH": str(ROOT)}
    logs = tmp_path / "server.log", tmp_path / "serve.log"
    files = contextlib.ExitStack()
    pg_port = _free_port()
    pg = _start_postgres(pg_port)
    if pg is not None:
        env["PREFECT_API_DATABASE_CONNECTION_URL"] = (
            f"postgresql+asyncpg://postgres@127.0.0.1:{pg_port}/prefect")
    server = subprocess.Popen([sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1",
                               "--port", str(port)], env=env, cwd=ROOT, start_new_session=True,
                              stdout=files.enter_context(open(logs[0], "w")),  # noqa: SIM115
                              stderr=subprocess.STDOUT)
    served = None
    try:
        _wait("prefect server", lambda: urllib.request.urlopen(f"{api}/health", timeout=5).status == 200,
              300, server)
        served = subprocess.Popen([sys.executable, "-m", "flows.serve", "--config", str(config)], env=env,
                                  cwd=ROOT, start_new_session=True, stdout=files.enter_context(open(logs[1], "w")),  # noqa: SIM115
                                  stderr=subprocess.STDOUT)
        with temporary_settings(updates={PREFECT_API_URL: api}):
            def deployed():
                with get_client(sync_client=True) as client:
                    return [client.read_deployment_by_name(n) for n in
                            ("expand-library/nightly", "augment-build-job/build-job", "sort-and-pack/operator")]
            _wait("served deployments", deployed, 300, served)
            nightly = deployed()[0]
            assert [s.schedule.cron for s in nightly.schedules] == ["0 2 * * *"]
            run = run_deployment("expand-library/nightly", timeout=600,
                                 parameters={"k": 5, "report": False, "catalog": str(catalog)})
        assert run.state.is_completed(), (run.state, logs[1].read_text()[-3000:])
        assert len(load_library(catalog)) == 45
        if pg is not None:  # the runs really are in PostgreSQL
            rows = subprocess.run(["psql", "-h", "127.0.0.1", "-p", str(pg_port), "-U", "postgres", "-d",
                                   "prefect", "-tAc", "SELECT count(*) FROM flow_run WHERE state_type = 'COMPLETED'"],
                                  capture_output=True, text=True, timeout=30, check=True).stdout
            assert int(rows.strip()) >= 1
    finally:
        if served is not None:
            _stop(served)
        _stop(server)
        if pg is not None:
            _stop(pg[0])
            shutil.rmtree(pg[1], ignore_errors=True)
        files.close()
