"""Prefect settings the line runs with (measured in ARCHITECTURE.md, Prefect 3 notes)."""

from __future__ import annotations

import os
from contextlib import contextmanager

# No internet on the line's machines: never phone home.
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")


@contextmanager
def quick_runs():
    """No flow-run heartbeat thread (it costs ~1 s per flow run): for the demo, tests, benches."""
    from prefect.settings import PREFECT_FLOWS_HEARTBEAT_FREQUENCY, temporary_settings

    with temporary_settings(updates={PREFECT_FLOWS_HEARTBEAT_FREQUENCY: None}):
        yield
