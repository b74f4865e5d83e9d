"""`tacpat sim ...`: the simulated GelSight Mini (render a frame, validate against real presses)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from tacpat.atomic import atomic_write_bytes
from tacpat.errors import TacpatError

# The GelSight Mini's two usual outputs: the official software's 320 x 240 and the calibration's grid.
RESOLUTIONS = {"320x240": (320, 240, 0.0634), "640x480": (640, 480, 0.0295)}

app = typer.Typer(help="Simulated GelSight Mini: render tactile frames, check realism.",
                  no_args_is_help=True)


@app.command("frame")
def frame_cmd(
    pattern_id: Annotated[int, typer.Option("--pattern-id", help="library pattern to press")],
    out: Annotated[Path, typer.Option("--out", help="frame file to write (.npz, docs/sensor_sim.md)")],
    x_mm: Annotated[float, typer.Option("--x-mm", help="pattern x in the sensor frame (image right)")] = 0.0,
    y_mm: Annotated[float, typer.Option("--y-mm", help="pattern y in the sensor frame (image down)")] = 0.0,
    theta_deg: Annotated[float, typer.Option("--theta-deg", help="in-plane rotation, x towards y")] = 0.0,
    tilt_x_deg: Annotated[float, typer.Option("--tilt-x-deg", help="face tilt about sensor x")] = 0.0,
    tilt_y_deg: Annotated[float, typer.Option("--tilt-y-deg", help="face tilt about sensor y")] = 0.0,
    press_depth_mm: Annotated[float | None, typer.Option(
        "--press-depth-mm", help="indentation of the deepest point (default: sensor.sim)")] = None,
    noise_scale: Annotated[float, typer.Option("--noise-scale", help="sensor noise multiplier")] = 1.0,
    lighting_drift: Annotated[float | None, typer.Option(
        "--lighting-drift", help="LED brightness change, 0.05 = +5 % (default: sensor.sim)")] = None,
    depth_mode: Annotated[str | None, typer.Option(
        "--depth-mode", help="reconstructed (depth from colour, as a real sensor; default) or "
                             "exact (the simulator's indentation, diagnosis only)")] = None,
    sensor_model: Annotated[str | None, typer.Option(
        "--sensor-model", help="mini (GelSight Mini) or gelsight (taxim's other GelSight)")] = None,
    blur_sigma_mm: Annotated[float | None, typer.Option(
        "--blur-sigma-mm", help="measurement blur of what the camera sees, mm")] = None,
    recess_fill: Annotated[float | None, typer.Option(
        "--recess-fill", help="how far the gel enters the recess, 0..1 of the press depth")] = None,
    seed: Annotated[int, typer.Option("--seed", help="noise seed")] = 0,
    catalog: Annotated[Path | None, typer.Option(
        "--catalog", help="pattern catalog (default: library.catalog in line_config.yaml)")] = None,
    resolution: Annotated[str | None, typer.Option(
        "--resolution", help="320x240 (0.0634 mm/px) or 640x480 (0.0295 mm/px); default: sensor in the config")] = None,
    png: Annotated[Path | None, typer.Option("--png", help="also write the RGB image as PNG")] = None,
    config: Annotated[Path | None, typer.Option("--config", help="path to line_config.yaml")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary on stdout")] = False,
) -> None:
    """Render one frame of a library pattern pressed at a pose and save it as .npz."""
    from tacpat.config import load_line_config
    from tacpat.frame import save_frame
    from tacpat.library.catalog import load_library
    from tacpat.sensor.sim import SimParams, render_pattern_press

    cfg = load_line_config(config)
    lib = load_library(catalog if catalog is not None else cfg.resolve(cfg.library.catalog))
    pattern = lib.by_id(pattern_id)
    if out.suffix != ".npz":
        raise TacpatError(f"--out {out}: a frame file must end in .npz")
    sensor_cfg = cfg.sensor
    if resolution is not None:
        if resolution not in RESOLUTIONS:
            raise TacpatError(f"--resolution {resolution!r}: choose one of {', '.join(RESOLUTIONS)}")
        w, h, pitch = RESOLUTIONS[resolution]
        sensor_cfg = sensor_cfg.model_copy(update={"width_px": w, "height_px": h, "mm_per_px": pitch})
    params = SimParams.from_config(sensor_cfg)
    overrides = {k: v for k, v in (("depth_mode", depth_mode), ("sensor_model", sensor_model),
                                   ("blur_sigma_mm", blur_sigma_mm), ("recess_fill", recess_fill))
                 if v is not None}
    if overrides:
        if sensor_model is not None and sensor_model != params.sensor_model:
            overrides.update(noise_std_rgb=None, sensor_id="")  # the other sensor's own noise, id
        params = replace(params, **overrides)
    frame = render_pattern_press(pattern, x_mm, y_mm, theta_deg, params=params, seed=seed,
                                 tilt_x_deg=tilt_x_deg, tilt_y_deg=tilt_y_deg,
                                 press_depth_mm=press_depth_mm, noise_scale=noise_scale,
                                 lighting_drift=lighting_drift)
    save_frame(frame, out)
    if png is not None:
        _write_png(png, frame.rgb)
    summary = {"out": str(out), "pattern_id": pattern_id, "x_mm": x_mm, "y_mm": y_mm,
               "theta_deg": theta_deg, "shape_hw": list(frame.shape_hw), "mm_per_px": frame.mm_per_px,
               "depth_kind": frame.depth_kind, "sensor_id": frame.sensor_id,
               "depth_min_mm": round(float(frame.depth_mm.min()), 4),
               "max_depth_mm": round(float(frame.depth_mm.max()), 4),
               "true_max_depth_mm": round(float(frame.true_depth_mm.max()), 4),
               "usable": frame.usable, "unusable_reason": frame.unusable_reason}
    if as_json:
        typer.echo(json.dumps(summary))
    else:
        typer.echo(f"wrote {out}: pattern {pattern_id} at ({x_mm}, {y_mm}) mm, {theta_deg} deg, "
                   f"{frame.shape_hw[1]}x{frame.shape_hw[0]} px, {frame.depth_kind} depth "
                   f"{summary['depth_min_mm']} .. {summary['max_depth_mm']} mm (true indentation "
                   f"up to {summary['true_max_depth_mm']} mm)"
                   + ("" if frame.usable else f", UNUSABLE: {frame.unusable_reason}"), err=True)


def _write_png(path: Path, rgb) -> None:
        
    import cv2

    if path.suffix.lower() != ".png":
        raise TacpatError(f"--png {path}: must end in .png")
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", rgb[..., ::-1])
    if not ok:
        raise TacpatError(f"--png {path}: could not encode the image")
    atomic_write_bytes(path, buf.tobytes())


@app.command("validate")
def validate_cmd(
    reference: Annotated[str, typer.Option(
        "--reference", help="lookup reference: flat (default) or taxim")] = "flat",
    downsample: Annotated[int, typer.Option(
        "--downsample", help="compare on a grid this many times coarser (2: 320x240 at 0.059 mm/px)")] = 1,
    sensor_model: Annotated[str, typer.Option(
        "--sensor-model", help="mini (24 real presses) or gelsight (48 real presses)")] = "mini",
    reconstruction: Annotated[bool, typer.Option(
        "--reconstruction/--no-reconstruction",
        help="also the depth errors of the reconstruction on simulated vs real presses")] = True,
    labels: Annotated[str, typer.Option(
        "--labels", help="dataset (the dataPack's hand-drawn circles) or remeasured (measured on the "
                         "images by estimators calibrated on the simulator)")] = "dataset",
    taxim_reference: Annotated[bool, typer.Option(
        "--taxim-reference/--no-taxim-reference",
        help="also render the presses with Taxim's own renderer (numpy transcription; mini, full "
             "resolution only)")] = False,
    noise: Annotated[bool, typer.Option(
        "--noise/--no-noise",
        help="also the colour noise after 0-4 px blurs at 320x240: real frames against the simulator's "
             "white and measured noise models")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="print the full result as JSON on stdout")] = False,
) -> None:
    """Render the real ball presses of a GelSight and compare with the real images.

    Then (default) reconstruct depth from colour with the simulated sensor's own calibration on
    new simulated presses and on the real presses, at 320x240, and compare both with the balls;
    and read each kind's slopes with a calibration made from the others of its kind.
    """
    from tacpat.progress import progress_bar
    from tacpat.sensor.sim import SimParams
    from tacpat.sensor.taxim_data import SENSOR_MODELS, load_ball_presses
    from tacpat.sensor.validate_sim import (
        reconstruction_agreement,
        slope_agreement,
        validate,
        validate_taxim_reference,
    )

    if reference not in ("flat", "taxim"):
        raise TacpatError(f"--reference {reference!r}: choose flat or taxim")
    if downsample not in (1, 2, 4, 8):
        raise TacpatError(f"--downsample {downsample}: choose 1, 2, 4 or 8")
    if sensor_model not in SENSOR_MODELS:
        raise TacpatError(f"--sensor-model {sensor_model!r}: choose one of {', '.join(SENSOR_MODELS)}")
    if labels not in ("dataset", "remeasured"):
        raise TacpatError(f"--labels {labels!r}: choose dataset or remeasured")
    if taxim_reference and (sensor_model != "mini" or downsample != 1):
        raise TacpatError("--taxim-reference: only for --sensor-model mini at --downsample 1")
    presses = load_ball_presses(sensor_model)
    with progress_bar("rendering ball presses", len(presses), enabled=not as_json) as advance:
        result = validate(reference, presses=presses, progress=advance, downsample=downsample,
                          sensor_model=sensor_model, labels=labels)
    if taxim_reference:
        with progress_bar("Taxim's own renderer", len(presses), enabled=not as_json) as advance:
            result["taxim_reference"] = validate_taxim_reference(presses, labels=labels, progress=advance)
    if reconstruction:
        with progress_bar("reconstructing presses", 2, enabled=not as_json) as advance:
            result["reconstruction"] = reconstruction_agreement(SimParams(sensor_model=sensor_model),
                                                                progress=advance)
        with progress_bar("slopes read, held out", 1, enabled=not as_json) as advance:
            result["slopes"] = slope_agreement(SimParams(sensor_model=sensor_model))
            advance()
    if noise:
        from tacpat.sensor.validate_sim import noise_realism

        result["noise"] = noise_realism(sensor_model)
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    typer.echo(format_validation(result))


def format_validation(result: dict) -> str:
    """The validation means as a small text table."""
    h, w = result["shape_hw"]
    lines = [(f"{result['n_presses']} real ball presses of sensor {result.get('sensor_model', 'mini')!r} "
              f"(ball {result['ball_diameter_mm']} mm, {w}x{h} at {result['mm_per_px']} mm/px), lookup "
              f"reference {result['lookup_reference']!r}, labels {result.get('labels', 'dataset')!r}"),
             (f"{'':12s} {'MAE R,G,B (frame)':>22s} {'MAE R,G,B (contact)':>24s} {'SSIM frame':>11s} "
             f"{'SSIM contact':>13s}")]
    for kind, name in (("sim", "simulator"), ("background", "background")):
        r = result[kind]
        lines.append(f"{name:12s} {_rgb(r['mae_rgb']):>22s} {_rgb(r['mae_contact_rgb']):>24s} "
                     f"{r['ssim']:11.4f} {r['ssim_contact']:13.4f}")
    tx = result.get("taxim_reference")
    if tx:
        lines.append(f"{'taxim (own)':12s} {_rgb(tx['mae_rgb']):>22s} {_rgb(tx['mae_contact_rgb']):>24s} "
                     f"{tx['ssim']:11.4f} {tx['ssim_contact']:13.4f}")
    target = 5.0
    worst = max(result["sim"]["mae_contact_rgb"])
    lines.append(f"target: contact MAE <= {target:g} on every channel: "
                 f"{'reached' if worst <= target else 'not reached'} (worst channel {worst:.2f})")
    rec = result.get("reconstruction")
    if rec:
        hh, ww = rec["shape_hw"]
        lines += ["", (f"depth from colour ({ww}x{hh}, calibration from {rec['calibration_source']} "
                       f"presses of the simulated sensor), against the balls the labels imply:"),
                  (f"{'':18s} {'n':>3s} {'press mm':>9s} {'peak err mm':>12s} {'cap MAE mm':>11s} "
                   f"{'sphere R mm':>12s}")]
        for key, name in (("simulated_presses", "simulated (new)"), ("real_presses", "real")):
            r = rec[key]
            lines.append(f"{name:18s} {r['n']:3d} {r['press_depth_mm_mean']:9.3f} "
                         f"{r['peak_depth_error_mm_mean']:+12.3f} {r['cap_depth_mae_mm']:11.3f} "
                         f"{r['sphere_radius_mm_mean']:8.3f}+-{r['sphere_radius_mm_std']:.2f}")
    sl = result.get("slopes")
    if sl:
        bands = "  ".join(f"{lo:g}-{hi:g}" for lo, hi in sl["bands"])
        lines += ["", ("slope read from colour / the ball's slope, by band of the contact radius "
                       "(each kind read by calibrations from its others, 4 folds; 1 = reads the ball):"),
                  f"{'':18s} {bands}"]
        for key, name in (("simulated_presses", "simulated (new)"), ("real_presses", "real")):
            lines.append(f"{name:18s} " + "  ".join(f"{x:7.2f}" for x in sl[key]))
    nz = result.get("noise")
    if nz:
        lines += ["", (f"colour noise, frame to frame, std R,G,B after a Gaussian blur ({nz['mm_per_px']} "
                       f"mm/px; sensor.sim.noise_model):"),
                  f"{'blur px':>8s} {'real':>20s} {'sim white':>20s} {'sim measured':>20s}"]
        for i, b in enumerate(nz["blurs_px"]):
            lines.append(f"{b:8.0f} {_rgb(nz['real'][i]):>20s} {_rgb(nz['white'][i]):>20s} "
                         f"{_rgb(nz['measured'][i]):>20s}")
    return "\n".join(lines)


def _rgb(v) -> str:
    return ", ".join(f"{x:.2f}" for x in v)
