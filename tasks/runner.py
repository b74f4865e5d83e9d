"""Where a flow's parallel tasks run, chosen in configuration (``flows.task_runner``)."""

from __future__ import annotations

from prefect.task_runners import ThreadPoolTaskRunner

from tacpat.config import FlowsConfig
from tacpat.errors import TacpatError


def task_runner_for(cfg: FlowsConfig, task_runner: str | None = None, dask_address: str | None = None):
    """A fresh task runner: threads (``flows.threads``) or Dask (``flows.dask_address``).

    ``task_runner`` / ``dask_address`` override the configuration for one run. With Dask and no
    address, a LocalCluster of ``flows.threads`` single-threaded worker processes is started for
    the run (and closed after it).
    """
    kind = task_runner or cfg.task_runner
    if kind == "threads":
        return ThreadPoolTaskRunner(max_workers=cfg.threads)
    if kind == "dask":
        from prefect_dask import DaskTaskRunner

        address = dask_address or cfg.dask_address
        if address:
            return DaskTaskRunner(address=address)
        return DaskTaskRunner(cluster_kwargs={"n_workers": cfg.threads, "threads_per_worker": 1,
                                              "processes": True, "dashboard_address": ":0"})
    raise TacpatError(f"task runner {kind!r}: use 'threads' or 'dask' (flows.task_runner)")
