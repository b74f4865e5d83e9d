"""`make bench`: figures measured on this machine, as ratios against baselines run in the same command.

Each area has a module here with ``run(out_dir: Path) -> dict`` that prints its table and returns
its figures; :mod:`tacpat.bench.__main__` runs them all and writes ``out/bench/<area>.json``.
"""

AREAS = ["library", "sensor_real", "augment", "part_time_limit", "sensor_sim", "perception", "flows"]  # module names under tacpat.bench, in run order, e.g. "library"
