"""Secrets: a shared Prefect server refuses unauthenticated clients; no secret reaches logs,
artifacts or the line's outputs.

- The lease database password (in the ``augment.lease_db`` URL, the line's one secret) is used for
  a real PostgreSQL lease store while the augmentation flow and the CLI run; afterwards it is in no
  flow-run log, no artifact, no file the line wrote, nor the CLI's output.
- A real ``prefect server`` started with ``PREFECT_SERVER_API_AUTH_STRING`` answers 401 to a
  client without the auth string or with a wrong one, and serves a client that has it
  (``PREFECT_API_AUTH_STRING``); the server's own log does not contain it. That test starts a
  server (1-2 min here): `make reliability` only.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import yaml

from tacpat.demo import SAMPLE_JOB, demo_config

ROOT = Path(__file__).resolve().parents[2]
SECRET = "s3cr3t-Lease-Pw-4711"


def _all_text_under(folder: Path) -> list[Path]:
    hits = []
    for p in folder.rglob("*"):
        if p.is_file() and SECRET.encode() in p.read_bytes():
            hits.append(p)
    return hits


def test_lease_db_password_never_reaches_logs_artifacts_or_outputs(prefect, tmp_path, postgres_url,
                                                                   perception_cache):
    from prefect.client.orchestration import get_client

    from flows.augment import augment_build_job

    url = postgres_url.replace("tacpat@", f"tacpat:{SECRET}@")   # trust auth: any password works
    cfg_path = demo_config(tmp_path / "line")
    raw = yaml.safe_load(cfg_path.read_text())
    raw["augment"]["lease_db"] = url
    raw["perception"]["cache_dir"] = str(perception_cache)
    cfg_path.write_text(yaml.safe_dump(raw, sort_keys=False))
    parts = yaml.safe_load(SAMPLE_JOB.read_text())["parts"]
    for p in parts:
        p["stl"] = str(SAMPLE_JOB.parent / p["stl"])
        p["quantity"] = 1
    manifest = tmp_path / "SECRET-1.yaml"
    manifest.write_text(yaml.safe_dump({"job": "SECRET-1", "parts": [p for p in parts if p["id"] == "cube"]}))
    summary = augment_build_job(str(manifest), config=str(cfg_path))
    assert summary["augmented"] == 1
    assert SECRET not in json.dumps(summary)
    tacpat = str(Path(sys.executable).parent / "tacpat")
    r = subprocess.run([tacpat, "augment", "leases", "--config", str(cfg_path)], check=False,
                       capture_output=True, text=True)
    assert r.returncode == 0 and "SECRET-1/cube" in r.stdout, r.stderr
    assert SECRET not in r.stdout + r.stderr
    bad = yaml.safe_load(cfg_path.read_text())
    bad["augment"]["lease_db"] = url.replace("127.0.0.1:", "127.0.0.1:1")   # unreachable port
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(bad, sort_keys=False))
    r = subprocess.run([tacpat, "augment", "leases", "--config", str(tmp_path / "bad.yaml")],
                       check=False, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and SECRET not in r.stderr, r.stderr
    with get_client(sync_client=True) as client:
        logs = client.read_logs()
        artifacts = client.read_artifacts()
    assert logs, "the flow run logged to the API"
    assert not [log.message for log in logs if SECRET in log.message]
    assert not [a.key for a in artifacts if SECRET in json.dumps(a.data, default=str)]
    assert _all_text_under(tmp_path / "line") == [p for p in _all_text_under(tmp_path / "line")
                                                  if p.name in ("line_config.yaml",)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, auth: str | None) -> int:
    req = urllib.request.Request(url, method="POST", data=b"{}",
                                 headers={"Content-Type": "application/json"})
    if auth is not None:
        req.add_header("Authorization", "Basic " + base64.b64encode(auth.encode()).decode())
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status
    except urllib.error.HTTPError as exc:
        return exc.code


@pytest.mark.skipif("TACPAT_RELIABILITY_PACK_KILLS" not in os.environ,
                    reason="starts a real prefect server (1-2 min here): make reliability only")
def test_prefect_server_with_an_auth_string_refuses_other_clients(tmp_path):
    auth = f"tacpat-line:{SECRET}"
    port = _free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "home"), "PREFECT_API_URL": api,
           "PREFECT_SERVER_API_AUTH_STRING": auth, "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    log = tmp_path / "server.log"
    server = subprocess.Popen([sys.executable, "-m", "prefect", "server", "start", "--host",
                               "127.0.0.1", "--port", str(port)], env=env, cwd=ROOT,
                              start_new_session=True, stdout=open(log, "w"),  # noqa: SIM115
                              stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 300
        while True:
            assert server.poll() is None, log.read_text()[-2000:]
            try:
                if urllib.request.urlopen(f"{api}/health", timeout=5).status == 200:
                    break
            except OSError:
                pass
            assert time.monotonic() < deadline, "prefect server not up after 300 s"
            time.sleep(1)
        assert _get(f"{api}/flows/filter", None) == 401
        assert _get(f"{api}/flows/filter", "tacpat-line:wrong") == 401
        assert _get(f"{api}/flows/filter", auth) == 200
        script = ("from prefect import flow\n@flow\ndef hello():\n    return 42\n"
                  "assert hello() == 42\n")
        ok = subprocess.run([sys.executable, "-c", script], check=False, capture_output=True,
                            text=True, env={**env, "PREFECT_API_AUTH_STRING": auth}, timeout=300)
        assert ok.returncode == 0, ok.stderr[-2000:]
        refused = subprocess.run([sys.executable, "-c", script], check=False, capture_output=True,
                                 text=True, env={**env, "PREFECT_API_AUTH_STRING": "x:y"}, timeout=300)
        assert refused.returncode != 0
        assert SECRET not in ok.stdout + ok.stderr + refused.stdout + refused.stderr
    finally:
        os.killpg(server.pid, 15)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, 9)
            server.wait(timeout=30)
    assert SECRET not in log.read_text()
