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
         seed: int = typer.Option(0, "--seed", help="seed of the simulated grasps and sensor noise"),
         config: str = typer.Option(None, "--config", help="path to line_config.yaml")) -> None:
    """Run the line as far as it goes today on the simulated cell (library -> augment -> grasp -> identify)."""
    from tacpat.config import load_line_config
    from tacpat.demo import run_demo
    summary = run_demo(out, load_line_config(config), seed=seed)
    if summary["wrong"]:
        raise typer.Exit(1)


def _register_subcommands() -> None:
    """Each area of the line owns its sub-command module; they are attached here."""
    from tacpat.cli import augment, camera, library, perception, sensor, sim

    app.add_typer(library.app, name="library")
    app.add_typer(augment.app, name="augment")
    app.add_typer(sensor.app, name="sensor")
    app.add_typer(sim.app, name="sim")
    app.add_typer(camera.app, name="camera")
    perception.register(app)  # `tacpat identify` and `tacpat evaluate ...`


_register_subcommands()
