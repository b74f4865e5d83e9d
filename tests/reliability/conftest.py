"""Fixtures of the reliability tests (faults, concurrency, bad input, security).

Fault-injection counts: ``make test`` runs a few kills per flow so that the mechanism is proven on
every run; ``make reliability`` sets ``TACPAT_RELIABILITY_KILLS`` (default there: 50) for the
full campaign. The seed of every campaign is printed and can be set with ``TACPAT_RELIABILITY_SEED``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from pg_server import PgUnavailable, postgres_server

# The shared test helpers in tests/ (e.g. logs_fixtures) for the tests in this folder.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


@pytest.fixture(scope="session")
def postgres_url():
    """SQLAlchemy URL of a PostgreSQL server started for this test session (skipped if none can)."""
    try:
        with postgres_server() as url:
            yield url
    except PgUnavailable as exc:
        pytest.skip(f"PostgreSQL lease test skipped: {exc}")


@pytest.fixture
def kills() -> int:
    """SIGKILLs per fault campaign: few in `make test`, 50+ in `make reliability`."""
    return int(os.environ.get("TACPAT_RELIABILITY_KILLS", "3"))


@pytest.fixture
def campaign_seed() -> int:
    return int(os.environ.get("TACPAT_RELIABILITY_SEED", "20261215"))
