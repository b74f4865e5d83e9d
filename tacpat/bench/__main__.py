"""python -m tacpat.bench [AREA ...]: run the benchmarks and write out/bench/<area>.json."""

from __future__ import annotations

import argparse
import importlib
import json
import time
from pathlib import Path

from tacpat.bench import AREAS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("areas", nargs="*", help=f"areas to run (default: all of {AREAS})")
    parser.add_argument("--out", default="out/bench", help="folder for the JSON results")
    args = parser.parse_args()
    areas = args.areas or AREAS
    unknown = [a for a in areas if a not in AREAS]
    if unknown:
        parser.error(f"unknown area(s) {unknown}; choose from {AREAS}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for area in areas:
        print(f"\n=== bench: {area} ===", flush=True)
        t0 = time.perf_counter()
        figures = importlib.import_module(f"tacpat.bench.{area}").run(out)
        figures["bench_wall_s"] = round(time.perf_counter() - t0, 1)
        (out / f"{area}.json").write_text(json.dumps(figures, indent=2, default=str))
        print(f"-> {out / f'{area}.json'}", flush=True)


if __name__ == "__main__":
    main()
