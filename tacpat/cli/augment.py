"""`tacpat augment`: carve every part of a build job with its own pattern (docs/augment.md)."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from typer.core import TyperGroup

from tacpat.errors import TacpatError

# typer declares options as parameter defaults.
# ruff: noqa: B008


class _DefaultRun(TyperGroup):
    """``tacpat augment JOB --out DIR`` means ``tacpat augment run JOB --out DIR``."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and not args[0].startswith("-"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


app = typer.Typer(cls=_DefaultRun, no_args_is_help=True, add_completion=False,
                  help="Augment build jobs: carve a unique pattern into every part; manage leases.")

_CONFIG = typer.Option(None, "--config", help="path to line_config.yaml")
_JSON = typer.Option(False, "--json", help="print the result as JSON on stdout")


def _load(config):
    from tacpat.config import load_line_config
    cfg = load_line_config(config)
    return cfg


@app.command("run")
def run(manifest: Path = typer.Argument(..., help="job manifest (.yaml or .csv)"),
        out: Path = typer.Option(..., "--out", help="output folder for this job"),
        workers: int = typer.Option(None, "--workers", min=1, help="parallel parts (default: augment.workers)"),
        no_3mf: bool = typer.Option(False, "--no-3mf", help="skip the whole-job 3MF"),
        config: str = _CONFIG, as_json: bool = _JSON) -> None:
    """Augment a build job: lease patterns, carve the parts, write STLs, catalog, 3MF, report.

    Exit status 0 when every part was augmented, 1 when some failed (see the report), 2 on a
    problem with the manifest, config or library as a whole.
    """
    from tacpat.augment import CarveSettings, augment_job, lease_store_from_config, load_manifest
    from tacpat.library import load_library
    from tacpat.limits import InputLimits

    cfg = _load(config)
    limits = InputLimits.from_config(cfg)
    job = load_manifest(manifest, limits, [cfg.resolve(d) for d in cfg.limits.input_dirs])
    lib = load_library(cfg.resolve(cfg.library.catalog))
    usable = [p for p in lib.patterns if p.meta.get("status") != "retired"]
    store = lease_store_from_config(cfg)
    report = augment_job(job, out, usable, lib.version, store,
                         CarveSettings.from_config(cfg.augment),
                         workers=workers or cfg.augment.workers, write_3mf=not no_3mf,
                         cache_dir=cfg.resolve(cfg.augment.cache_dir), limits=limits)
    summary = report.summary()
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
    else:
        typer.echo(f"job {report.job}: {summary['augmented']} of {summary['parts']} parts augmented "
                   f"({summary['reused']} already done), {summary['failed']} failed, "
                   f"{summary['wall_s']} s -> {out}")
        for f in report.failed:
            typer.echo(f"  FAILED {f['part']}: {f['reason']}")
        if report.layout_note:
            typer.echo(f"  note: {report.layout_note}")
    if report.failed:
        raise typer.Exit(1)


@app.command("release")
def release(job: str = typer.Option(None, "--job", help="job id"),
            part: list[str] = typer.Option(None, "--part", help="part id (repeatable)"),
            pattern: list[int] = typer.Option(None, "--pattern", help="pattern id (repeatable)"),
            reason: str = typer.Option("released by hand", "--reason"),
            config: str = _CONFIG, as_json: bool = _JSON) -> None:
    """Release pattern leases (e.g. parts packed, scrapped or never printed)."""
    from tacpat.augment import lease_store_from_config

    if part and job is None:
        raise TacpatError("--part needs --job (part ids are unique only within a job)")
    cfg = _load(config)
    store = lease_store_from_config(cfg)
    released = store.release(job, part or None, pattern or None, reason)
    if as_json:
        typer.echo(json.dumps([r.__dict__ for r in released], indent=2))
    else:
        typer.echo(f"released {len(released)} lease(s)")
        for r in released:
            typer.echo(f"  pattern {r.pattern_id}: {r.job}/{r.part}")


@app.command("leases")
def leases(job: str = typer.Option(None, "--job", help="only this job"),
           config: str = _CONFIG, as_json: bool = _JSON) -> None:
    """List the pattern leases currently held."""
    from tacpat.augment import lease_store_from_config

    cfg = _load(config)
    held = lease_store_from_config(cfg).active(job)
    if as_json:
        typer.echo(json.dumps([r.__dict__ for r in held], indent=2))
        return
    typer.echo(f"{len(held)} lease(s) held")
    for r in held:
        typer.echo(f"  pattern {r.pattern_id}: {r.job}/{r.part} since {r.leased_at}")


@app.command("sample-parts")
def sample_parts(folder: Path = typer.Argument(..., help="where to write the STLs"),
                 only: list[str] = typer.Option(None, "--only", help="stairs, cylinder, cube, vane")) -> None:
    """Write the sample parts (paper's stairs, cylinder, cube; freeform vane) as STLs."""
    from tacpat.sample_parts import SAMPLE_PARTS, write_sample_parts

    unknown = [n for n in only or [] if n not in SAMPLE_PARTS]
    if unknown:
        raise TacpatError(f"unknown sample part(s) {unknown}; choose from {list(SAMPLE_PARTS)}")
    for name, path in write_sample_parts(folder, only or None).items():
        typer.echo(f"{name}: {path}")


@app.command("pattern-stl")
def pattern_stl(pattern_id: int = typer.Argument(..., help="pattern id in the library"),
                out: Path = typer.Option(..., "--out", help="STL file to write"),
                overshoot_mm: float = typer.Option(None, "--overshoot-mm",
                                                   help="cutter height above the face (default: config)"),
                config: str = _CONFIG) -> None:
    """Write one library pattern's engraving solid as an STL (pattern frame, mm)."""
    from tacpat.geometry import write_pattern_stl
    from tacpat.library import load_library

    cfg = _load(config)
    lib = load_library(cfg.resolve(cfg.library.catalog))
    overshoot = cfg.augment.overshoot_mm if overshoot_mm is None else overshoot_mm
    typer.echo(str(write_pattern_stl(lib.by_id(pattern_id), out, overshoot)))
