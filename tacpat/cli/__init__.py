"""`tacpat` command line. Each area of the line has its own sub-command module."""

from __future__ import annotations

import sys

import typer

from tacpat.errors import TacpatError

app = typer.Typer(help="tacpat: tactile pattern identification for sorting and packing 3D-printed parts",
                  no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)


@app.callback()
def _root() -> None:
    """tacpat: tactile pattern identification for sorting and packing 3D-printed parts."""


def main() -> None:
    """Entry point: user errors print one clear message and exit 2, no traceback."""
    try:
        app()
    except TacpatError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)


@app.command("config")
def show_config(config: str = typer.Option(None, "--config", help="path to line_config.yaml")) -> None:
    """Validate line_config.yaml and print the effective configuration."""
    from tacpat.config import load_line_config
    cfg = load_line_config(config)
    typer.echo(cfg.model_dump_json(indent=2))


@app.command("demo")
def demo(out: str = typer.Option("out/demo", "--out", help="folder for everything the demo writes"),
         seed: int = typer.Option(0, "--seed", help="seed of the simulated cell (table layout, grasps, noise)"),
         config: str = typer.Option(None, "--config", help="path to line_config.yaml")) -> None:
    """Run the whole line on the simulated cell through the flows (library -> augment -> sort and pack)."""
    import importlib

    # The orchestration lives in flows/ (tacpat itself never imports Prefect); tasks.settings sets
    # the line's Prefect defaults before Prefect is imported.
    importlib.import_module("tasks.settings")
    line = importlib.import_module("flows.line")
    args = ["--out", out, "--seed", str(seed)] + (["--config", config] if config else [])
    raise typer.Exit(line.main(args))


def _register_subcommands() -> None:
    """Each area of the line owns its sub-command module; they are attached here."""
    from tacpat.cli import augment, camera, cell, experiment, library, perception, qa, sensor, sim

    app.add_typer(library.app, name="library")
    app.add_typer(augment.app, name="augment")
    app.add_typer(sensor.app, name="sensor")
    app.add_typer(sim.app, name="sim")
    app.add_typer(cell.app, name="cell")
    app.add_typer(experiment.app, name="experiment")
    app.add_typer(qa.app, name="qa")
    app.add_typer(camera.app, name="camera")
    perception.register(app)  # `tacpat identify` and `tacpat evaluate ...`


_register_subcommands()
