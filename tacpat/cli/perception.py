"""`tacpat identify FRAME.npz` and `tacpat evaluate perception`: the perception commands."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from tacpat.errors import TacpatError

DEFAULT_CAMPAIGNS = ("paper30,default,outside10,outside20,outside30,tilt,noise2x,noise4x,blur000,blur003,"
                     "blur006,blur010,blur015,fill03,fill05,fill07,fill09,press02,press10,drift10,drift20,"
                     "edge,edge_stairs,edge_cylinder,edge_vane,gelsight,tilt_force")
evaluate_app = typer.Typer(help="Reproducible evaluations on simulated frames.", no_args_is_help=True)


def identify(
    frame: Annotated[Path, typer.Argument(help="frame file (.npz, see tacpat/frame.py)")],
    library: Annotated[Path | None, typer.Option("--library", help="pattern catalog (default: library.catalog)")] = None,
    candidates: Annotated[str | None, typer.Option("--candidates", help="comma-separated pattern ids leased to the "
                                                                         "job (default: the whole library)")] = None,
    registration: Annotated[str | None, typer.Option("--registration",
                                                     help="contour | filterreg | icp_point | icp_generalized")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object on stdout")] = False,
    config: Annotated[str | None, typer.Option("--config", help="path to line_config.yaml")] = None,
) -> None:
    """Identify the pattern in one tactile frame and register its pose (one JSON object with --json)."""
    from tacpat.config import load_line_config
    from tacpat.frame import load_frame
    from tacpat.perception.pipeline import identify_frame, require_library

    cfg = load_line_config(config)
    fr = load_frame(frame)
    lib = require_library(library, cfg)
    ids = None
    if candidates:
        try:
            ids = [int(t) for t in candidates.replace(" ", "").split(",") if t]
        except ValueError as exc:
            raise TacpatError(f"--candidates {candidates!r}: give pattern ids as integers, e.g. 12,57,301") from exc
        if not ids:
            raise TacpatError("--candidates is empty; leave it out to match against the whole library")
    result = identify_frame(fr, lib, candidates=ids, config=cfg, register_method=registration)
    out = result.to_json_dict()
    if as_json:
        typer.echo(json.dumps(out))
        return
    if result.identified:
        typer.echo(f"identified pattern {result.pattern_id}: x {result.x_mm:+.3f} mm, y {result.y_mm:+.3f} mm, "
                   f"theta {result.theta_deg:+.2f} deg (IoU loss {result.iou_loss:.3f}, margin {result.margin:.3f}, "
                   f"fitness {result.fitness:.2f})")
    else:
        typer.echo(f"rejected: {result.reason}")
    typer.echo("timings (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in result.timings_ms.items()))


@evaluate_app.command("perception")
def evaluate_perception(
    out: Annotated[Path, typer.Option("--out", help="folder for results and plots")] = Path("out/eval/perception"),
    grasps: Annotated[int, typer.Option("--grasps", help="grasps of the default campaign")] = 10000,
    hard_grasps: Annotated[int | None, typer.Option("--hard-grasps",
                                                    help="grasps per harder campaign (default: --grasps)")] = None,
    campaigns: Annotated[str, typer.Option("--campaigns", help="comma-separated campaigns")] = DEFAULT_CAMPAIGNS,
    seed: Annotated[int, typer.Option("--seed", help="seed of the grasps and the sensor noise")] = 0,
    workers: Annotated[int, typer.Option("--workers", help="processes (the machine's cores)")] = 2,
    resolution: Annotated[str, typer.Option("--resolution", help="320x240 or 640x480")] = "320x240",
    compare_registration: Annotated[int, typer.Option(
        "--compare-registration", help="run every registration method on the first N default grasps")] = 0,
    library: Annotated[Path | None, typer.Option("--library", help="pattern catalog (default: library.catalog)")] = None,
    exact: Annotated[bool, typer.Option("--exact/--no-exact",
                                        help="also identify each frame on the simulator's exact indentation "
                                             "(diagnosis: the old figures beside)")] = True,
    job_size: Annotated[int, typer.Option(
        "--job-size", help="identify each grasp among its pattern and N-1 others drawn at random (a build "
                           "job's candidates, as the pack flow passes them); 0: the whole library")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as JSON on stdout")] = False,
    config: Annotated[str | None, typer.Option("--config", help="path to line_config.yaml")] = None,
) -> None:
    """Identification and pose accuracy on simulator frames (fixed seeds), with plots and a confusion summary."""
    from tacpat.config import load_line_config
    from tacpat.perception.evaluate import CAMPAIGNS, run_campaigns
    from tacpat.perception.pipeline import library_path

    cfg = load_line_config(config)
    names = [c for c in campaigns.replace(" ", "").split(",") if c]
    unknown = [c for c in names if c not in CAMPAIGNS]
    if unknown or not names:
        raise TacpatError(f"--campaigns: unknown {unknown}; choose from {list(CAMPAIGNS)}")
    lib_path = library_path(library, cfg)
    summary = run_campaigns(lib_path, cfg, out, names, grasps=grasps, hard_grasps=hard_grasps, seed=seed,
                            workers=workers, resolution=resolution, compare_registration=compare_registration,
                            compare_exact=exact, job_size=job_size)
    if as_json:
        typer.echo(json.dumps(summary))
        return
    typer.echo(f"library {summary['library_version']}: {summary['job_size']} candidates per grasp"
               + (" (a job's, --job-size)" if job_size else " (the whole library)"))
    typer.echo(format_summary_table(summary))
    typer.echo(f"-> {out}/summary.json (per campaign: results.csv, summary.json, errors.png, worst.png)")


def format_summary_table(summary: dict) -> str:
    """The campaigns as a text table: reconstructed depth, with the exact-depth figures beside."""
    nan = float("nan")
    header = (f"{'campaign':<14}{'grasps':>7}{'ident':>8}{'wrong':>6}{'xy p95':>8}{'xy max':>8}{'th p95':>7}"
              f"{'th max':>7} | {'exact:ident':>11}{'wrong':>6}{'xy p95':>8}{'th p95':>7}  rejected (reconstructed)")
    lines = [header]
    for name, s in summary["campaigns"].items():
        pe = s.get("pose_error", {})
        xy, th = pe.get("xy_mm", {}), pe.get("theta_deg", {})
        ex = s.get("exact_depth", {})
        epe = ex.get("pose_error", {})
        rej = ", ".join(f"{k} {v}" for k, v in s["rejected_by_reason"].items()) or "-"
        exact = (f"{ex['share_correct']:>11.1%}{ex['identified_wrong']:>6}"
                 f"{epe.get('xy_mm', {}).get('p95', nan):>8.3f}{epe.get('theta_deg', {}).get('p95', nan):>7.2f}"
                 if ex else f"{'-':>11}{'-':>6}{'-':>8}{'-':>7}")   # --no-exact: not measured
        lines.append(
            f"{name:<14}{s['grasps']:>7}{s['share_correct']:>8.1%}{s['identified_wrong']:>6}"
            f"{xy.get('p95', nan):>8.3f}{xy.get('max', nan):>8.3f}{th.get('p95', nan):>7.2f}{th.get('max', nan):>7.2f} | "
            f"{exact}  {rej}")
        if s.get("by_outside_side"):
            lines.append(f"{'':<14}identified by the edge the pattern runs off: " + ", ".join(
                f"{side} {v['identified_correct']}/{v['grasps']}" for side, v in s["by_outside_side"].items()))
    return "\n".join(lines)


@evaluate_app.command("perception-segmentation")
def evaluate_segmentation(
    frames: Annotated[int, typer.Option("--frames", help="frames per blur")] = 10,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="print the table as JSON on stdout")] = False,
) -> None:
    """Mask vs true raster IoU loss by perception.boundary_fraction and measurement blur (simulator frames)."""
    from tacpat.perception.evaluate import segmentation_calibration

    table = segmentation_calibration(frames, seed)
    if as_json:
        typer.echo(json.dumps(table))
        return
    for frac, by_blur in table.items():
        typer.echo(f"boundary_fraction {frac}: IoU loss at blur " +
                   ", ".join(f"{b} mm {v:.3f}" for b, v in by_blur.items()))


def register(app: typer.Typer) -> None:
    """Add `identify` and `evaluate perception` to the root app (one line in tacpat/cli.py)."""
    app.command("identify")(identify)
    app.add_typer(evaluate_app, name="evaluate")
