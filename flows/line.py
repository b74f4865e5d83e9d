"""The whole line on the simulated cell, through the three flows: what `make demo` runs."""

from __future__ import annotations

import argparse
from pathlib import Path

from prefect import flow

import tasks.settings  # noqa: F401 - line defaults for Prefect
from flows.augment import augment_build_job
from flows.sort_and_pack import sort_and_pack


@flow(name="line-demo")
def line_demo(out: str = "out/demo", seed: int = 0, config: str | None = None) -> dict:
    """Ensure the library, augment the sample job, sort and pack it; returns the three summaries."""
    from tacpat.config import load_line_config
    from tacpat.demo import SAMPLE_JOB, demo_config
    from tacpat.library import build_library, load_library, save_library

    base = load_line_config(config)
    catalog = base.resolve(base.library.catalog)
    if not catalog.is_file():  # a fresh clone has the committed catalog; build it if it is gone
        save_library(build_library(), catalog)
    lib = load_library(catalog)
    cfg_path = str(demo_config(out, base))
    aug = augment_build_job(str(SAMPLE_JOB), config=cfg_path)
    pack = sort_and_pack(aug["job"], seed=seed, config=cfg_path)
    return {"config": cfg_path, "augment": aug, "pack": pack,
            "library": {"catalog": str(catalog), "size": len(lib), "version": lib.version}}


def main(argv=None) -> int:
    from tacpat.demo import format_summary
    from tasks.settings import quick_runs

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="out/demo")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", default=None)
    args = parser.parse_args(argv)
    with quick_runs():
        summary = line_demo(str(Path(args.out).resolve()), args.seed, args.config)
    print("\n" + format_summary(summary))
    return 0 if summary["pack"]["faults"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
