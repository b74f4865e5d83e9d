"""Prefect settings the line runs with (measured in ARCHITECTURE.md, Prefect 3 notes)."""

from __future__ import annotations

import os
from contextlib import contextmanager

# No internet on the line's machines: never phone home.
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
# The temporary server of a run without PREFECT_API_URL starts in 7-13 s on an idle machine and
# took > 20 s (Prefect's default limit) on a loaded 2-core one: give it time.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "300")


@contextmanager
def quick_runs():
    """No flow-run heartbeat thread (it costs ~1 s per flow run): for the demo, tests, benches."""
    from prefect.settings import PREFECT_FLOWS_HEARTBEAT_FREQUENCY, temporary_settings

    with temporary_settings(updates={PREFECT_FLOWS_HEARTBEAT_FREQUENCY: None}):
        yield


@contextmanager
def local_api(startup_timeout_s: int = 600):
    """A temporary Prefect API for this process (test harness: its own SQLite), heartbeats off.

    For tests and benchmarks: a loaded 2-core machine takes 30-60 s to start the server.
    """
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=startup_timeout_s), quick_runs():
        yield


def probe_flow(n: int = 30) -> dict:
    """Median cost of an empty task run and of a run-logger line inside a flow (ms), measured now."""
    import statistics
    import time

    from prefect import flow, get_run_logger, task
    from prefect.cache_policies import NONE

    @task(name="probe", cache_policy=NONE)
    def probe(i: int) -> int:
        return i

    @flow(name="probe-overhead")
    def measure() -> dict:
        log = get_run_logger()
        runs, logs = [], []
        for i in range(n):
            t0 = time.perf_counter()
            probe(i)
            t1 = time.perf_counter()
            log.info("probe %d", i)
            runs.append(t1 - t0)
            logs.append(time.perf_counter() - t1)
        return {"n": n, "task_run_ms": round(1000 * statistics.median(runs), 1),
                "log_ms": round(1000 * statistics.median(logs), 2)}

    return measure()
