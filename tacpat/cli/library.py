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


def _summary(lib, path: Path, op: dict) -> dict:
    return {"catalog": str(path), "version": lib.version, "size": len(lib),
            "id_range": [int(lib.ids.min()), int(lib.ids.max())] if len(lib) else None,
            "alpha": lib.spec["alpha"], "seed": op["seed"], "accepted": op["accepted"],
            "candidates": op["candidates"], "rejected_dispersion": op["rejected_dispersion"],
            "rejected_iou": op.get("rejected_iou", 0), "failed_anneal": op["failed_anneal"]}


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
    max_candidates: int = typer.Option(None, "--max-candidates",
                                       help="give up after this many candidates"),
    force: bool = typer.Option(False, "--force",
                               help="replace an existing catalog (printed parts may carry its "
                                    "patterns: prefer `expand`)"),
    config: str = _CONFIG,
    as_json: bool = _JSON,
) -> None:
    """Build a new library from its seed (the default reproduces catalogs/patterns.parquet)."""
    from tacpat.library import build_library, save_library
    cfg, lcfg = _library_config(config)
    path = Path(out) if out is not None else cfg.resolve(lcfg.catalog)
    if path.exists() and not force:
        raise TacpatError(f"{path} already exists; parts may already carry its patterns. Use "
                          "`tacpat library expand` to add patterns, --out NEW.parquet for a new "
                          "library, or --force to replace it")
    from tacpat.library.catalog import catalog_lock
    lib = build_library(size, seed, grid_rows=grid_rows, grid_cols=grid_cols,
                        pattern_size_mm=pattern_size_mm, n_triangles_min=n_min,
                        n_triangles_max=n_max, alpha=alpha, min_iou_loss=min_iou_loss,
                        max_candidates=max_candidates, config=lcfg)
    with catalog_lock(path):
        save_library(lib, path)
    op = lib.spec["history"][-1]
    _echo(_summary(lib, path, op), as_json,
          f"built {len(lib)} patterns ({op['candidates']} candidates, "
          f"{op['rejected_dispersion']} rejected by dispersion, {op['rejected_iou']} by IoU, "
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
    src = Path(catalog) if catalog is not None else cfg.resolve(lcfg.catalog)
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
    cfg, lcfg = _library_config(config)
    src = Path(catalog) if catalog is not None else cfg.resolve(lcfg.catalog)
    lib = load_library(src)
    rep = write_report(lib, out, mm_per_px=cfg.sensor.mm_per_px, sheet_max=sheet_max,
                       n_refine=n_refine)
    if as_json:
        typer.echo(json.dumps(rep, indent=2, default=str))
    else:
        typer.echo(format_report(rep))
        typer.echo("wrote " + ", ".join(rep["files"].values()))
