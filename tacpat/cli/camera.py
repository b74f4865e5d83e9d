"""`tacpat camera ...`: the 3D camera above the table (detect parts, evaluate its error)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from tacpat.errors import TacpatError

DEFAULT_PARTS = Path("catalogs/sample_job/parts")
app = typer.Typer(help="3D camera (Intel RealSense L515 or its simulation): detect parts, measure the error.",
                  no_args_is_help=True)


def _fmt(v, nd=2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


@app.command("evaluate")
def evaluate_cmd(
    trials: Annotated[int, typer.Option("--trials", help="random layouts per variant (each: all sample parts)")] = 20,
    seed: Annotated[int, typer.Option("--seed", help="seed of the layouts and the camera noise")] = 0,
    variants: Annotated[str, typer.Option("--variants", help="comma-separated: default, noise0.5x, noise2x, "
                                                              "dropout, no_bias, calib1mm, vga, or all")] = "default",
    parts: Annotated[Path, typer.Option("--parts", help="folder of the sample part STLs (written if missing)")]
    = DEFAULT_PARTS,
    out: Annotated[Path | None, typer.Option("--out", help="also write the results as JSON here")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object on stdout")] = False,
    config: Annotated[str | None, typer.Option("--config", help="path to line_config.yaml")] = None,
) -> None:
    """The camera's pose error on the sample parts at random poses (simulated camera)."""
    from tacpat.atomic import atomic_write_text
    from tacpat.cell.camera_eval import (
        VARIANTS,
        evaluate_camera,
        load_sample_models,
        variant_config,
    )
    from tacpat.config import load_line_config

    cfg = load_line_config(config).cell.camera
    names = list(VARIANTS) if variants == "all" else [v.strip() for v in variants.split(",") if v.strip()]
    if not names:
        raise TacpatError("--variants: give at least one variant")
    for n in names:
        variant_config(cfg, n)  # unknown names fail before any work
    models = load_sample_models(parts)
    results = {}
    for n in names:
        r = evaluate_camera(variant_config(cfg, n), models, trials=trials, seed=seed)
        r["variant"], r["description"] = n, VARIANTS[n][0]
        results[n] = r
        if not as_json:
            _print_variant(r)
    summary = {"trials": trials, "seed": seed, "variants": results}
    if out is not None:
        atomic_write_text(out, json.dumps(summary, indent=2))
    if as_json:
        typer.echo(json.dumps(summary))


def _print_variant(r: dict) -> None:
    typer.echo(f"\n== {r['variant']}: {r['description']} ({r['trials']} trials, seed {r['seed']}) ==")
    typer.echo(f"{'part':<9} {'detected':>9}  {'xy mm p50/p95/max':>20}  {'|z| mm p95':>10}  "
               f"{'yaw deg p50/p95/max':>21}  yaw mod")
    for row in r["rows"]:
        sym = row["yaw_symmetry_deg"]
        typer.echo(f"{row['part']:<9} {row['detected']:>4}/{row['placed']:<4}  "
                   f"{_fmt(row['xy_mm_p50']):>6}/{_fmt(row['xy_mm_p95'])}/{_fmt(row['xy_mm_max'])}  "
                   f"{_fmt(row['z_mm_p95']):>10}  "
                   f"{_fmt(row['yaw_deg_p50'], 1):>7}/{_fmt(row['yaw_deg_p95'], 1)}/{_fmt(row['yaw_deg_max'], 1)}  "
                   f"{'round' if sym == 0 else f'{sym:g}'}")
    typer.echo(f"wrong model: {sum(row['wrong_model'] for row in r['rows'])}, false detections: "
               f"{r['false_detections']}, per frame: capture {r['capture_s_median']:.2f} s, "
               f"detect {r['detect_s_median']:.2f} s (median)")


@app.command("detect")
def detect_cmd(
    parts: Annotated[Path, typer.Option("--parts", help="folder of part STLs: the models to look for "
                                                         "(and, simulated, the parts put on the table)")]
    = DEFAULT_PARTS,
    seed: Annotated[int, typer.Option("--seed", help="simulated camera: layout and noise seed")] = 0,
    save: Annotated[Path | None, typer.Option("--save", help="also write the depth image (.npz: depth_mm, K, "
                                                              "T_base_camera)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object on stdout")] = False,
    config: Annotated[str | None, typer.Option("--config", help="path to line_config.yaml")] = None,
) -> None:
    """Capture one depth frame from the configured camera and print the parts found on the table."""
    import numpy as np
    import trimesh

    from tacpat.atomic import atomic_output
    from tacpat.cell.camera import detect_parts, open_camera, yaw_deg_of
    from tacpat.cell.camera_eval import SAMPLE_PARTS, load_sample_models, random_layout
    from tacpat.config import load_line_config

    cfg = load_line_config(config).cell.camera
    if Path(parts) == DEFAULT_PARTS:
        models = load_sample_models(parts)
    else:
        stls = sorted(Path(parts).glob("*.stl"))
        if not stls:
            raise TacpatError(f"--parts {parts}: no .stl files there")
        models = {p.stem: trimesh.load(p, force="mesh") for p in stls}
    rng = np.random.default_rng(seed)
    cam = open_camera(cfg, rng)
    try:
        layout = {}
        if cfg.backend == "sim":
            names = [n for n in models if n in SAMPLE_PARTS] or list(models)
            layout = random_layout(rng, names, cfg.position_mm[:2])
            for n in names:
                layout[n][2, 3] = -float(np.asarray(models[n].vertices)[:, 2].min())
            cam.set_scene([(n, models[n], layout[n]) for n in names])
        image = cam.capture()
    finally:
        cam.close()
    if save is not None:
        with atomic_output(save, suffix=".npz") as tmp:
            np.savez_compressed(tmp, depth_mm=image.depth_mm, K=image.K, T_base_camera=image.T_base_camera)
    dets = detect_parts(image, models, cfg)
    rows = []
    for d in dets:
        row = {"model": d.model, "x_mm": float(d.T_base_part[0, 3]), "y_mm": float(d.T_base_part[1, 3]),
               "z_mm": float(d.T_base_part[2, 3]), "yaw_deg": yaw_deg_of(d.T_base_part),
               "fitness": d.fitness, "rmse_mm": d.rmse_mm, "n_points": d.n_points,
               "yaw_symmetry_deg": d.yaw_symmetry_deg}
        if d.truth_name in layout:
            T = layout[d.truth_name]
            row.update(truth=d.truth_name, true_x_mm=float(T[0, 3]), true_y_mm=float(T[1, 3]),
                       true_yaw_deg=yaw_deg_of(T))
        rows.append(row)
    if as_json:
        typer.echo(json.dumps({"backend": cfg.backend, "detections": rows}))
        return
    typer.echo(f"{len(rows)} part(s) found ({cfg.backend} camera {cfg.camera_id})")
    for r in rows:
        line = (f"{r['model']:<9} x {r['x_mm']:8.2f}  y {r['y_mm']:8.2f}  yaw {r['yaw_deg']:7.1f} deg  "
                f"fitness {r['fitness']:.2f}  rmse {r['rmse_mm']:.2f} mm  {r['n_points']} points")
        if "truth" in r:
            line += (f"   (true: {r['truth']} x {r['true_x_mm']:.2f} y {r['true_y_mm']:.2f} "
                     f"yaw {r['true_yaw_deg']:.1f})")
        typer.echo(line)
