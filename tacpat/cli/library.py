"""`tacpat library build|expand|report`: create, grow and inspect the pattern catalog."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from tacpat.errors import TacpatError

app = typer.Typer(help="The pattern library (paper §III-B): build, expand, report.",
                  no_args_is_help=True)

# typer declares options as parameter defaults; ruff's B008 is disabled for that in this module.
# ruff: noqa: B008
_CONFIG = typer.Option(None, "--config", help="path to line_config.yaml (default: the project's)")
_JSON = typer.Option(False, "--json", help="print the result as JSON on stdout")


def _library_config(config: str | None):
    from tacpat.config import load_line_config
    cfg = load_line_config(config)
    return cfg, cfg.library


def _catalog_path(catalog: Path | None, cfg) -> Path:
    """The --catalog given, else the config's library.catalog (resolved against the config file)."""
    return Path(catalog) if catalog is not None else cfg.resolve(cfg.library.catalog)


def _summary(lib, path: Path, op: dict) -> dict:
    return {"catalog": str(path), "version": lib.version, "size": len(lib),
            "id_range": [int(lib.ids.min()), int(lib.ids.max())] if len(lib) else None,
            "alpha": lib.spec["alpha"], "seed": op["seed"], "accepted": op["accepted"],
            "candidates": op["candidates"], "rejected_dispersion": op["rejected_dispersion"],
            "rejected_iou": op.get("rejected_iou", 0),
            "rejected_readability": op.get("rejected_readability", 0),
            "failed_anneal": op["failed_anneal"]}


def _echo(summary: dict, as_json: bool, text: str) -> None:
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
    else:
        typer.echo(text)


@app.command("build")
def build(
    size: int = typer.Option(None, "--size", help="patterns to accept (default: library.size)"),
    seed: int = typer.Option(None, "--seed", help="build seed (default: library.seed)"),
    out: Path = typer.Option(None, "--out", help="catalog to write (default: library.catalog)"),
    grid_rows: int = typer.Option(None, "--grid-rows", help="grid cells vertically"),
    grid_cols: int = typer.Option(None, "--grid-cols", help="grid cells horizontally"),
    n_min: int = typer.Option(None, "--n-min", help="fewest triangles per pattern"),
    n_max: int = typer.Option(None, "--n-max", help="most triangles per pattern"),
    alpha: float = typer.Option(None, "--alpha", help="dispersion threshold, > 0"),
    pattern_size_mm: float = typer.Option(None, "--pattern-size-mm", help="grid square side, mm"),
    min_iou_loss: float = typer.Option(None, "--min-iou-loss",
                                       help="also refuse near-duplicate masks (0 = off)"),
    min_feature_mm: float = typer.Option(None, "--min-feature-mm",
                                         help="readability: every piece holds a disc of this "
                                              "radius, mm (0 = off)"),
    min_piece_triangles: int = typer.Option(None, "--min-piece-triangles",
                                            help="readability: triangles in the smallest "
                                                 "edge-connected piece (1 = off)"),
    first_id: int = typer.Option(None, "--first-id", help="id of the first pattern"),
    like: Path = typer.Option(None, "--like",
                              help="rebuild with the parameters recorded in this catalog (e.g. "
                                   "catalogs/patterns.parquet reproduces v1); other options "
                                   "override them"),
    max_candidates: int = typer.Option(None, "--max-candidates",
                                       help="give up after this many candidates"),
    force: bool = typer.Option(False, "--force",
                               help="replace an existing catalog (printed parts may carry its "
                                    "patterns: prefer `expand`)"),
    config: str = _CONFIG,
    as_json: bool = _JSON,
) -> None:
    """Build a new library from its seed (the default reproduces catalogs/patterns_v2.parquet)."""
    from tacpat.library import build_library, save_library
    cfg, lcfg = _library_config(config)
    path = Path(out) if out is not None else cfg.resolve(lcfg.catalog)
    if path.exists() and not force:
        raise TacpatError(f"{path} already exists; parts may already carry its patterns. Use "
                          "`tacpat library expand` to add patterns, --out NEW.parquet for a new "
                          "library, or --force to replace it")
    import time

    from tacpat.library.catalog import catalog_lock
    given = {"size": size, "seed": seed, "grid_rows": grid_rows, "grid_cols": grid_cols,
             "pattern_size_mm": pattern_size_mm, "n_triangles_min": n_min,
             "n_triangles_max": n_max, "alpha": alpha, "min_iou_loss": min_iou_loss,
             "min_feature_mm": min_feature_mm, "min_piece_triangles": min_piece_triangles,
             "first_id": first_id}
    params = {}
    if like is not None:
        from tacpat.library import load_library
        from tacpat.library.build import build_params
        params = build_params(load_library(like))
    params.update({k: v for k, v in given.items() if v is not None})
    t0 = time.perf_counter()
    lib = build_library(**params, max_candidates=max_candidates, config=lcfg)
    build_s = time.perf_counter() - t0
    with catalog_lock(path):
        save_library(lib, path)
    op = lib.spec["history"][-1]
    summary = {**_summary(lib, path, op), "build_s": round(build_s, 2),
               "acceptance": round(op["accepted"] / max(1, op["candidates"]), 4)}
    _echo(summary, as_json,
          f"built {len(lib)} patterns in {build_s:.1f} s ({op['candidates']} candidates, "
          f"acceptance {summary['acceptance']:.3f}; refused: "
          f"{op.get('rejected_readability', 0)} by readability, "
          f"{op['rejected_dispersion']} by dispersion, {op['rejected_iou']} by IoU, "
          f"{op['failed_anneal']} failed annealing) -> {path} [{lib.version}]")


@app.command("expand")
def expand(
    k: int = typer.Option(..., "--k", "-k", help="patterns to add"),
    seed: int = typer.Option(None, "--seed",
                             help="expansion seed (default: library.seed; each expansion uses a "
                                  "distinct stream, the first new id)"),
    catalog: Path = typer.Option(None, "--catalog", help="catalog to expand (default: library.catalog)"),
    out: Path = typer.Option(None, "--out", help="where to write (default: replace --catalog atomically)"),
    max_candidates: int = typer.Option(None, "--max-candidates",
                                       help="give up after this many candidates"),
    config: str = _CONFIG,
    as_json: bool = _JSON,
) -> None:
    """Add K patterns, each checked against the whole library; existing ids never change."""
    from tacpat.library import expand_catalog
    cfg, lcfg = _library_config(config)
    src = _catalog_path(catalog, cfg)
    path = Path(out) if out is not None else src
    new = expand_catalog(src, k, lcfg.seed if seed is None else seed, path,
                         max_candidates=max_candidates)
    op = new.spec["history"][-1]
    n_before = len(new) - op["accepted"]
    _echo(_summary(new, path, op), as_json,
          f"added {op['accepted']} of {k} patterns ({op['candidates']} candidates, "
          f"{op['rejected_dispersion']} rejected by dispersion): {n_before} -> {len(new)} "
          f"-> {path} [{new.version}]")


@app.command("report")
def report(
    catalog: Path = typer.Option(None, "--catalog", help="catalog to report on (default: library.catalog)"),
    out: Path = typer.Option(Path("out/library_report"), "--out",
                             help="folder for report.json, contact_sheet.png, closest_pairs.png"),
    sheet_max: int = typer.Option(1200, "--sheet-max", help="patterns on the contact sheet"),
    n_refine: int = typer.Option(100, "--n-refine",
                                 help="closest centroid-aligned pairs refined by best alignment"),
    config: str = _CONFIG,
    as_json: bool = _JSON,
) -> None:
    """Size, delta(S), nearest-neighbour d, IoU separability; JSON + contact sheet + closest pairs."""
    from tacpat.library import load_library
    from tacpat.library.report import format_report, write_report
    cfg, _ = _library_config(config)
    src = _catalog_path(catalog, cfg)
    lib = load_library(src)
    rep = write_report(lib, out, mm_per_px=cfg.sensor.mm_per_px, sheet_max=sheet_max,
                       n_refine=n_refine)
    if as_json:
        typer.echo(json.dumps(rep, indent=2, default=str))
    else:
        typer.echo(format_report(rep))
        typer.echo("wrote " + ", ".join(rep["files"].values()))


def _sim_overrides(items: list[str] | None) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise TacpatError(f"--sim {item!r}: write KEY=VALUE, e.g. --sim press_depth_mm=0.3")
        try:
            out[key.strip()] = json.loads(value)
        except ValueError:
            out[key.strip()] = value
    return out


@app.command("readability")
def readability(
    catalog: Path = typer.Option(None, "--catalog", help="catalog to measure (default: library.catalog)"),
    grasps_per_pattern: int = typer.Option(3, "--grasps-per-pattern", "-k",
                                           help="simulated grasps of every pattern"),
    seed: int = typer.Option(0, "--seed", help="grasp poses and sensor noise"),
    workers: int = typer.Option(1, "--workers", help="processes (at most 2 on a shared machine)"),
    sim: list[str] = typer.Option(None, "--sim",
                                  help="simulator parameter override KEY=VALUE (repeatable), e.g. "
                                       "press_depth_mm=0.3"),
    ids: str = typer.Option(None, "--ids", help="measure only these comma-separated pattern ids "
                                                "(identified against the whole library)"),
    out: Path = typer.Option(Path("out/library_readability"), "--out",
                             help="folder for grasps/patterns .parquet/.csv and summary.json"),
    config: str = _CONFIG,
    as_json: bool = _JSON,
) -> None:
    """Simulate K grasps of every pattern through the line's sensor and perception path."""
    from tacpat.library import load_library
    from tacpat.library.readability import measure_readability, write_readability
    cfg, _ = _library_config(config)
    src = _catalog_path(catalog, cfg)
    lib = load_library(src)
    pattern_ids = None
    if ids:
        try:
            pattern_ids = [int(t) for t in ids.replace(" ", "").split(",") if t]
        except ValueError:
            raise TacpatError(f"--ids {ids!r}: give pattern ids as integers, e.g. 12,57") from None
    grasps, per, summary = measure_readability(lib, cfg, grasps_per_pattern, seed, workers,
                                               _sim_overrides(sim), pattern_ids)
    files = write_readability(out, grasps, per, summary)
    if as_json:
        typer.echo(json.dumps({**summary, "files": files}, indent=2, default=str))
        return
    typer.echo(f"{lib.version}: {summary['grasps']} grasps of {summary['patterns']} patterns: "
               f"{summary['identified']} identified ({100 * summary['identified_share']:.2f} %), "
               f"{summary['rejected']} rejected {summary['rejection_reasons']}, "
               f"{summary['wrong']} wrong; {summary['patterns_not_always_read']} patterns not read "
               f"every time ({summary['patterns_never_read']} never) [{summary['wall_s']} s]")
    typer.echo("wrote " + ", ".join(files.values()))


@app.command("imprint-depth")
def imprint_depth(
    catalog: Path = typer.Option(None, "--catalog", help="catalog (default: library.catalog)"),
    every: int = typer.Option(5, "--every", help="measure every n-th pattern"),
    sim: list[str] = typer.Option(None, "--sim", help="simulator parameter override KEY=VALUE"),
    out: Path = typer.Option(Path("out/library_readability/pieces.csv"), "--out",
                             help="CSV, one row per piece"),
    config: str = _CONFIG,
) -> None:
    """How far the simulated gel enters each piece, by the piece's inradius (largest inner disc)."""
    import numpy as np

    from tacpat.atomic import atomic_write_text
    from tacpat.library import load_library
    from tacpat.library.readability import piece_imprint_depths
    if every < 1:
        raise TacpatError(f"--every {every}: need a whole number >= 1")
    cfg, _ = _library_config(config)
    lib = load_library(_catalog_path(catalog, cfg))
    df = piece_imprint_depths(lib, cfg, lib.ids[::every], _sim_overrides(sim))
    atomic_write_text(out, df.to_csv(index=False))
    # bins 0.05 mm wide, labelled by their lower edge (a lone triangle 0.39 mm, a pair ~0.56 mm)
    df["inradius_mm"] = (np.floor(df["inradius_mm"] / 0.05 + 1e-6) * 0.05).round(2)
    table = df.groupby("inradius_mm").agg(pieces=("dip", "size"), dip_min=("dip", "min"),
                                          dip_median=("dip", "median"), dip_max=("dip", "max"))
    typer.echo(f"{lib.version}: gel rise over each piece, share of the face's indentation "
               f"({len(df)} pieces of {df.pattern_id.nunique()} patterns)")
    typer.echo(table.round(3).to_string())
    typer.echo(f"wrote {out}")
