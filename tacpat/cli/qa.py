"""`tacpat qa`: QA's questions straight from the Parquet outcome logs (docs/qa.md)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

# typer declares options as parameter defaults.
# ruff: noqa: B008

app = typer.Typer(help="QA over the outcome logs (read-only, DuckDB): rates, failures, "
                       "distributions, plots, any SELECT.", no_args_is_help=True)

_LOGS = typer.Option(None, "--logs", help="outcome log folder (default: flows.outcomes_dir)")
_CONFIG = typer.Option(None, "--config", help="path to line_config.yaml")
_JSON = typer.Option(False, "--json", help="print the result as JSON on stdout")


def _open(logs: Path | None, config: str | None):
    from tacpat.config import load_line_config
    from tacpat.errors import TacpatError
    from tacpat.qa import open_logs

    root = logs
    if root is None:
        cfg = load_line_config(config)
        root = cfg.resolve(cfg.flows.outcomes_dir)
    if not Path(root).is_dir():
        raise TacpatError(f"{root}: no outcome log here; run a sort-and-pack first (make demo) "
                          "or pass --logs DIR")
    return open_logs(root)


@app.command("report")
def report(logs: Path = _LOGS, config: str = _CONFIG, as_json: bool = _JSON) -> None:
    """Success and reject rates by job, day and part type; failures; distributions."""
    from tacpat.qa.report import format_report, qa_report

    rep = qa_report(_open(logs, config))
    typer.echo(json.dumps(rep, indent=2, default=str) if as_json else format_report(rep))


@app.command("failures")
def failures(logs: Path = _LOGS, limit: int = typer.Option(50, "--limit", min=1),
             config: str = _CONFIG, as_json: bool = _JSON) -> None:
    """Failed attempts (rejected or fault) with their reasons."""
    from tacpat.qa.report import failures as fails

    rep = fails(_open(logs, config), limit)
    if as_json:
        typer.echo(json.dumps(rep, indent=2, default=str))
        return
    for r in rep["by_reason"]:
        typer.echo(f"{r['n']:>5}  {r['status']:<9} {r['reason']}")
    for r in rep["latest"]:
        typer.echo(f"  {r['started_at']}  {r['job']}/{r['part']}  {r['status']}: "
                   f"{r['reason'] or r['insertion_reason']}")


@app.command("plots")
def plots(out: Path = typer.Option(..., "--out", help="folder for the PNG files"),
          logs: Path = _LOGS, config: str = _CONFIG) -> None:
    """PNG plots: outcomes by job / day / part type, refinement and IoU margin histograms."""
    from tacpat.qa.report import write_plots

    for path in write_plots(_open(logs, config), out):
        typer.echo(str(path))


@app.command("sql")
def sql(query: str = typer.Argument(..., help="one SELECT over the table 'outcomes'"),
        logs: Path = _LOGS, config: str = _CONFIG, as_json: bool = _JSON) -> None:
    """Any read-only query (one SELECT) over the table ``outcomes``."""
    from tacpat.qa import run_sql

    cols, rows = run_sql(_open(logs, config), query)
    if as_json:
        typer.echo(json.dumps([dict(zip(cols, r)) for r in rows], indent=2, default=str))
        return
    typer.echo("\t".join(cols))
    for r in rows:
        typer.echo("\t".join("" if v is None else str(v) for v in r))


@app.command("compact")
def compact(logs: Path = _LOGS, config: str = _CONFIG) -> None:
    """Merge the row files a crashed run left into one file per run (the only writing command)."""
    from tacpat.config import load_line_config
    from tacpat.logs.outcomes import compact_all

    root = logs
    if root is None:
        cfg = load_line_config(config)
        root = cfg.resolve(cfg.flows.outcomes_dir)
    for path in compact_all(root):
        typer.echo(str(path))
