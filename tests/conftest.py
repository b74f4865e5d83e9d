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
def perception_cache():
    """The project's own perception cache (line_config.yaml's ``perception.cache_dir``) for the flow tests.

    The tests on the default config use it too, so the default library's index (minutes to build)
    is built once per checkout, not once per test process: ``get_index`` holds a lock while it
    builds, and the other xdist worker waits for it and loads the file.
    """
    from tacpat.config import load_line_config

    cfg = load_line_config()
    return cfg.resolve(cfg.perception.cache_dir)
