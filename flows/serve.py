"""Serve the deployments of prefect.yaml from this process (schedules included): `make serve`.

Needs a Prefect server (``PREFECT_API_URL``); ``make serve`` starts one. Usage::

    python -m flows.serve [--config line_config.yaml] [--prefect-yaml prefect.yaml]

``--config`` becomes the ``config`` parameter of every deployment (default: the project's).
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

import yaml

import tasks.settings  # noqa: F401 - line defaults for Prefect

ROOT = Path(__file__).resolve().parent.parent


def load_deployments(prefect_yaml: Path = ROOT / "prefect.yaml", config: str | None = None) -> list:
    """RunnerDeployments for every entry of ``prefect_yaml`` (name, entrypoint, schedules, ...)."""
    from prefect.client.schemas.schedules import CronSchedule

    spec = yaml.safe_load(Path(prefect_yaml).read_text())
    out = []
    for d in spec["deployments"]:
        path, func = d["entrypoint"].split(":")
        flow = getattr(importlib.import_module(path.removesuffix(".py").replace("/", ".")), func)
        params = dict(d.get("parameters") or {})
        if config:
            params["config"] = str(Path(config).resolve())
        schedules = [CronSchedule(cron=s["cron"], timezone=s.get("timezone", "UTC"))
                     for s in d.get("schedules") or [] if s.get("active", True)]
        out.append(flow.to_deployment(name=d["name"], description=d.get("description"),
                                      tags=d.get("tags"), parameters=params, schedules=schedules))
    return out


def main(argv=None) -> None:
    from prefect import serve

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--config", default=None, help="line_config.yaml for every deployment")
    parser.add_argument("--prefect-yaml", default=str(ROOT / "prefect.yaml"))
    args = parser.parse_args(argv)
    serve(*load_deployments(Path(args.prefect_yaml), args.config))


if __name__ == "__main__":
    main()
