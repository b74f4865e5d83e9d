"""`tacpat sensor ...`: the real GelSight Mini (list, capture) and its colour calibration."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from tacpat.errors import TacpatError

app = typer.Typer(
    help="Tactile sensor: find, capture from and calibrate a real GelSight Mini.",
    no_args_is_help=True,
)


def _parse_select(select: str | None, n: int) -> list[int]:
    """'0:12' (a slice), '0,2,5' (indices) or None (all) -> indices into n presses."""
    if select is None:
        return list(range(n))
    try:
        if ":" in select:
            parts = [int(p) if p else None for p in select.split(":")]
            idx = list(range(n))[slice(*parts)]
        else:
            idx = [int(p) for p in select.split(",") if p.strip()]
    except ValueError:
        raise TacpatError(
            f"--select {select!r}: give a slice like 0:12 or indices like 0,3,7"
        ) from None
    bad = [i for i in idx if not 0 <= i < n]
    if bad or not idx:
        raise TacpatError(
            f"--select {select!r}: indices must be in 0..{n - 1}, got {bad or 'none'}"
        )
    return idx


def _load_presses(path: Path, background: Path | None, select: str | None):
    from tacpat.sensor.calibration import load_ball_presses

    presses = load_ball_presses(path, background)
    return presses.subset(_parse_select(select, len(presses)))


@app.command("calibrate")
def calibrate_cmd(
    path: Annotated[
        Path,
        typer.Argument(
            help="folder of ball-press images (with background.png) or "
            "an .npz of presses (tacpat layout or Taxim's dataPack.npz)"
        ),
    ],
    ball_radius_mm: Annotated[
        float, typer.Option("--ball-radius-mm", help="radius of the ball, mm")
    ],
    out: Annotated[Path, typer.Option("--out", help="calibration file to write (.npz)")],
    mm_per_px: Annotated[
        float | None,
        typer.Option(
            "--mm-per-px",
            help="pixel pitch of the images; default sensor.mm_per_px "
            "from the config (then the images must have its size)",
        ),
    ] = None,
    background: Annotated[
        Path | None, typer.Option("--background", help="no-contact image (folder input)")
    ] = None,
    select: Annotated[
        str | None, typer.Option("--select", help="use only these presses, e.g. 0:12 or 1,4")
    ] = None,
    bin_size: Annotated[
        float, typer.Option("--bin-size", help="lookup cell width, colour units")
    ] = 4.0,
    radius_reduction_mm: Annotated[
        float | None,
        typer.Option(
            "--radius-reduction-mm",
            help="trust the ball's slope only this far inside each labelled contact circle "
            "(default 0.25: GelSight's own 4 px at 0.0634 mm/px)",
        ),
    ] = None,
    config: Annotated[str | None, typer.Option("--config", help="path to line_config.yaml")] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="print the summary as JSON on stdout")
    ] = False,
) -> None:
    """Build the colour -> gradient calibration from ball presses of known radius."""
    from tacpat.sensor.calibration import RADIUS_REDUCTION_MM, calibrate, save_calibration

    presses = _load_presses(path, background, select)
    if mm_per_px is None:
        from tacpat.config import load_line_config

        sensor = load_line_config(config).sensor
        if presses.shape_hw != (sensor.height_px, sensor.width_px):
            raise TacpatError(
                f"{path}: images are {presses.shape_hw[1]}x{presses.shape_hw[0]} px, "
                f"not the configured {sensor.width_px}x{sensor.height_px}; pass "
                f"--mm-per-px for their pixel pitch"
            )
        mm_per_px = sensor.mm_per_px
    if radius_reduction_mm is None:
        radius_reduction_mm = RADIUS_REDUCTION_MM
    report = calibrate(presses, ball_radius_mm, mm_per_px, bin_size=bin_size,
                       radius_reduction_mm=radius_reduction_mm)
    save_calibration(report.calibration, out)
    summary = {
        "out": str(out),
        "presses_used": len(report.used),
        "presses_skipped": [{"press": n, "reason": r} for n, r in report.skipped],
        "labels": "given" if presses.centre_px is not None else "located from colour",
        "samples": report.n_samples,
        "table_cells_filled": report.n_cells_filled,
        "image_size_px": [presses.shape_hw[1], presses.shape_hw[0]],
        "mm_per_px": mm_per_px,
        "ball_radius_mm": ball_radius_mm,
        "radius_reduction_mm": radius_reduction_mm,
    }
    if as_json:
        typer.echo(json.dumps(summary))
        return
    for name, reason in report.skipped:
        typer.echo(f"skipped {name}: {reason}", err=True)
    typer.echo(
        f"calibrated from {len(report.used)} presses ({summary['labels']}), "
        f"{report.n_samples} pixels, {report.n_cells_filled} lookup cells -> {out}"
    )


@app.command("evaluate")
def evaluate_cmd(
    calibration: Annotated[
        Path, typer.Argument(help="calibration .npz from `tacpat sensor calibrate`")
    ],
    path: Annotated[
        Path, typer.Argument(help="labelled ball presses (.npz with centres and radii)")
    ],
    select: Annotated[
        str | None, typer.Option("--select", help="only these presses, e.g. 12:24")
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="print the results as JSON on stdout")
    ] = False,
) -> None:
    """Reconstruct labelled presses from colour and compare centre, radius and sphere to labels."""
    from tacpat.sensor.calibration import evaluate_on_presses, load_calibration, summarise

    cal = load_calibration(calibration)
    presses = _load_presses(path, None, select)
    results = evaluate_on_presses(cal, presses)
    summary = summarise(results, cal.ball_radius_mm)
    if as_json:
        summary["presses"] = [
            {
                "press": r.name,
                "centre_error_px": round(r.centre_error_px, 2),
                "radius_error_px": round(r.radius_error_px, 2),
                "sphere_radius_mm": round(r.sphere_radius_mm, 3),
            }
            for r in results
        ]
        typer.echo(json.dumps(summary))
        return
    typer.echo(f"{'press':>22} {'centre err px':>14} {'radius err px':>14} {'sphere R mm':>12}")
    for r in results:
        typer.echo(
            f"{r.name:>22} {r.centre_error_px:14.1f} {r.radius_error_px:14.1f} "
            f"{r.sphere_radius_mm:12.3f}"
        )
    typer.echo(json.dumps(summary, indent=1))


@app.command("list")
def list_cmd(as_json: bool = typer.Option(False, "--json", help="JSON on stdout")) -> None:
    """Video devices found (video4linux capture nodes), GelSights marked."""
    from tacpat.sensor.gelsight_mini import list_video_devices

    devices = list_video_devices()
    rows = [
        {
            "path": str(d.path),
            "name": d.name,
            "gelsight": d.is_gelsight,
            "by_id": [str(p) for p in d.by_id],
        }
        for d in devices
    ]
    if as_json:
        typer.echo(json.dumps(rows))
        return
    if not rows:
        typer.echo("no video devices found", err=True)
    for r in rows:
        mark = "GelSight" if r["gelsight"] else "        "
        typer.echo(f"{mark}  {r['path']}  {r['name']}  {' '.join(r['by_id'])}")


@app.command("capture")
def capture_cmd(
    out: Annotated[
        Path,
        typer.Option("--out", help="frame file to write (.npz); with --count N, F_000.npz ..."),
    ],
    count: Annotated[int, typer.Option("--count", min=1, help="frames to record")] = 1,
    config: Annotated[str | None, typer.Option("--config", help="path to line_config.yaml")] = None,
    no_depth: Annotated[
        bool,
        typer.Option(
            "--no-depth",
            help="record colour only, no calibration needed (frames are flagged: no depth); "
            "such frames of ball presses can be calibrated from",
        ),
    ] = False,
    as_json: Annotated[
        bool, typer.Option("--json", help="print a summary as JSON on stdout")
    ] = False,
) -> None:
    """Capture frames from the real GelSight Mini (background taken at start) to .npz files."""
    from tacpat.config import load_line_config
    from tacpat.frame import save_frame
    from tacpat.progress import track
    from tacpat.sensor.gelsight_mini import GelSightMini

    cfg = load_line_config(config)
    paths = (
        [out]
        if count == 1
        else [out.with_name(f"{out.stem}_{i:03d}{out.suffix or '.npz'}") for i in range(count)]
    )
    rows = []
    with GelSightMini.from_line_config(cfg, use_calibration=not no_depth) as sensor:
        for path in track(paths, "capturing"):
            frame = sensor.capture()
            save_frame(frame, path)
            rows.append(
                {
                    "out": str(path),
                    "sensor_id": frame.sensor_id,
                    "usable": frame.usable,
                    "unusable_reason": frame.unusable_reason,
                    "depth_kind": frame.depth_kind,
                    "min_depth_mm": round(float(frame.depth_mm.min()), 4),
                    "max_depth_mm": round(float(frame.depth_mm.max()), 4),
                }
            )
    if as_json:
        typer.echo(json.dumps(rows))
        return
    for r in rows:
        state = "usable" if r["usable"] else f"UNUSABLE: {r['unusable_reason']}"
        typer.echo(
            f"{r['out']}: {r['sensor_id']}, {r['depth_kind']} depth {r['min_depth_mm']} .. "
            f"{r['max_depth_mm']} mm, {state}"
        )
