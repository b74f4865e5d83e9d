"""`tacpat experiment table1 / table2 / pack`: the paper's experiments in the simulated cell."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from tacpat.errors import TacpatError

app = typer.Typer(help="The paper's experiments (Tables I, II, §IV-C) in the simulated cell; docs/experiments.md.",
                  no_args_is_help=True)

OutOpt = Annotated[Path, typer.Option("--out", help="results folder (markdown, CSV, JSON)")]
SeedOpt = Annotated[int, typer.Option("--seed", help="seed of perturbations, grasp physics and sensor noise")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON object on stdout")]
ConfigOpt = Annotated[str | None, typer.Option("--config", help="path to line_config.yaml")]
DepthOpt = Annotated[str | None, typer.Option("--depth-mode", help="simulated tactile depth: reconstructed "
                                                                   "(default, as a real sensor) | exact (diagnosis)")]
GraspOpt = Annotated[list[str] | None, typer.Option("--grasp", help="override a cell.grasp_sim key, KEY=VALUE "
                                                                    "(repeatable), to vary the simulator's assumptions")]
DetectorOpt = Annotated[list[str] | None, typer.Option("--detector", help="override a cell.detector key, KEY=VALUE "
                                                                          "(repeatable), e.g. source=truth "
                                                                          "xy_sigma_mm=4.0")]
RegraspOpt = Annotated[list[str] | None, typer.Option("--regrasp", help="override a cell.regrasp key, KEY=VALUE "
                                                                        "(repeatable), e.g. max_regrasps=0")]


def _config(path: str | None, grasp: list[str] | None, depth_mode: str | None = None,
            detector: list[str] | None = None, regrasp: list[str] | None = None):
    from tacpat.config import load_line_config

    cfg = load_line_config(path)
    if depth_mode is not None:
        if depth_mode not in ("reconstructed", "exact"):
            raise TacpatError(f"--depth-mode {depth_mode!r}: use reconstructed or exact")
        sim = cfg.sensor.sim.model_copy(update={"depth_mode": depth_mode})
        cfg = cfg.model_copy(update={"sensor": cfg.sensor.model_copy(update={"sim": sim})})
    cell = cfg.cell
    for option, section, items in (("--grasp", "grasp_sim", grasp), ("--detector", "detector", detector),
                                   ("--regrasp", "regrasp", regrasp)):
        if items:
            cell = cell.model_copy(update={section: _overridden(getattr(cell, section), items, option,
                                                                f"cell.{section}")})
    return cfg.model_copy(update={"cell": cell})


def _overridden(section, items: list[str], option: str, name: str):
    """``section`` (a config model) with KEY=VALUE items applied, validated as the file would be."""
    from pydantic import ValidationError

    values = section.model_dump()
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in values:
            raise TacpatError(f"{option} {item!r}: give KEY=VALUE with KEY one of {sorted(values)}")
        values[key] = value
    try:
        return type(section).model_validate(values)
    except ValidationError as exc:
        bad = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise TacpatError(f"{option}: invalid {name} value ({bad})") from None


def _say(as_json: bool):
    return None if as_json else typer.echo


@app.command("table1")
def table1(trials: Annotated[int, typer.Option("--trials", min=1, help="grasps (each tried in both holes)")] = 1000,
           seed: SeedOpt = 0, cubes: Annotated[int, typer.Option("--cubes", min=1, help="cubes, each with its own "
                                                                                   "pattern, cycled over")] = 10,
           as_json: JsonOpt = False, out: OutOpt = Path("out/experiments"),
           grasp: GraspOpt = None, depth_mode: DepthOpt = None,
           config: ConfigOpt = None) -> None:
    """Table I: insertion of the 30.2 mm cube into the 31.6 / 30.7 mm holes, with and without refinement."""
    from tacpat.cell.experiments import run_table1

    res = run_table1(_config(config, grasp, depth_mode), trials, seed, out, cubes=cubes, echo=_say(as_json))
    if as_json:
        typer.echo(json.dumps(res, default=float))
        return
    typer.echo((out / "table1.md").read_text())


@app.command("table2")
def table2(seed: SeedOpt = 0, repeats: Annotated[int, typer.Option("--repeats", min=1, help="grasps per offset")] = 5,
           cubes: Annotated[int, typer.Option("--cubes", min=1, help="cubes, each with its own pattern")] = 10,
           as_json: JsonOpt = False, out: OutOpt = Path("out/experiments"), grasp: GraspOpt = None,
           depth_mode: DepthOpt = None, config: ConfigOpt = None) -> None:
    """Table II: Y offsets of +-1, +-2, +-3 mm alone; the estimated Y_ref and its error."""
    from tacpat.cell.experiments import run_table2

    res = run_table2(_config(config, grasp, depth_mode), seed, out, repeats=repeats, cubes=cubes, echo=_say(as_json))
    if as_json:
        typer.echo(json.dumps(res, default=float))
        return
    typer.echo((out / "table2.md").read_text())


@app.command("pack")
def pack(seed: SeedOpt = 0, runs: Annotated[int, typer.Option("--runs", min=1, help="independent packs "
                                                                                     "(seeds seed, seed+1, ...)")] = 1,
         as_json: JsonOpt = False, out: OutOpt = Path("out/experiments"),
         grasp: GraspOpt = None, depth_mode: DepthOpt = None, detector: DetectorOpt = None,
         regrasp: RegraspOpt = None, config: ConfigOpt = None) -> None:
    """§IV-C: stairs, cylinder and cube at random positions, identified against the whole library, packed."""
    from tacpat.cell.experiments import run_pack

    res = run_pack(_config(config, grasp, depth_mode, detector, regrasp), seed, out, runs=runs,
                   echo=_say(as_json))
    if as_json:
        typer.echo(json.dumps(res, default=float))
    else:
        typer.echo((out / "pack.md").read_text())
    if res["wrong_box"]:
        raise typer.Exit(1)
