"""Shared fixtures. ``prefect`` runs the flow tests under one Prefect test harness per test process
(one per xdist worker with ``-n 2``): its temporary server starts once, not per test."""

import pytest


@pytest.fixture(scope="session")
def prefect():
    """A Prefect API for the whole session (flows run for real against it); heartbeats off."""
    from tasks.settings import local_api

    with local_api():
        yield


@pytest.fixture(scope="session")
def perception_cache(tmp_path_factory):
    """One perception index cache for the flow tests (it takes a while to build)."""
    return tmp_path_factory.mktemp("perception-cache")
