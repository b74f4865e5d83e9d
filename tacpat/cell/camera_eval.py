"""How well the 3D camera finds parts: the sample parts at random poses, detected, compared to truth.

The error reported here is what the tactile refinement has to correct (paper §IV: the L515
gives the initial pose for the grasp). Each trial puts every sample part on the table at a random
upright pose (x, y within ``region_mm`` of the point below the camera, parts at least
``min_gap_mm`` apart, yaw uniform), captures one simulated frame and runs ``detect_parts``.
Each trial is a new camera (its own depth scale error and calibration error, drawn from the
configured bounds), so the figures spread over camera units, not over one unit's frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tacpat.cell.camera_detect import detect_parts, model_info
from tacpat.cell.camera_sim import SimulatedDepthCamera
from tacpat.cell.camera_types import T_from_xyz_rpy, yaw_deg_of
from tacpat.errors import TacpatError

SAMPLE_PARTS = ("cube", "cylinder", "stairs")


@dataclass
class PartErrors:
    """Errors of one part type over the trials (mm, deg)."""

    placed: int = 0
    detected: int = 0          # detected as the right model
    wrong_model: int = 0
    xy_mm: list[float] = field(default_factory=list)       # |(dx, dy)| of the part origin
    dx_mm: list[float] = field(default_factory=list)
    dy_mm: list[float] = field(default_factory=list)
    z_mm: list[float] = field(default_factory=list)
    yaw_deg: list[float] = field(default_factory=list)     # |yaw error| modulo the part's symmetry


def yaw_error_deg(yaw_est_deg: float, yaw_true_deg: float, symmetry_deg: float) -> float:
    """Signed yaw error modulo the part's turn symmetry (nan for a round part: yaw undefined)."""
    if symmetry_deg <= 0:
        return float("nan")
    d = (yaw_est_deg - yaw_true_deg) % symmetry_deg
    return float(d - symmetry_deg if d > symmetry_deg / 2 else d)


def random_layout(rng: np.random.Generator, names: list[str], centre_xy_mm, region_mm=(200.0, 150.0),
                  min_gap_mm: float = 80.0) -> dict[str, np.ndarray]:
    """Upright poses T_base_part on the table (z = 0): random x, y, yaw, parts apart."""
    for _ in range(1000):
        xy = rng.uniform(-1, 1, (len(names), 2)) * np.asarray(region_mm) + np.asarray(centre_xy_mm)
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(names)) * 1e9
        if d.min() >= min_gap_mm:
            yaws = rng.uniform(0.0, 360.0, len(names))
            return {n: T_from_xyz_rpy((x, y, 0.0), (0.0, 0.0, a)) for n, (x, y), a in zip(names, xy, yaws)}
    raise TacpatError(f"cannot place {len(names)} parts {min_gap_mm} mm apart in ±{region_mm} mm")


def evaluate_camera(cfg, models: dict[str, object], *, trials: int, seed: int) -> dict:
    """Detect the ``models`` (name -> mesh) at random poses ``trials`` times; errors per model.

    Model origin z: each mesh's lowest point rests on the table (z = 0 in the base frame).
    """
    if trials < 1:
        raise TacpatError(f"--trials must be >= 1, got {trials}")
    rng = np.random.default_rng(seed)
    names = list(models)
    sym = {n: model_info(m, cfg.detect.model_points).symmetry_deg for n, m in models.items()}
    z_min = {n: float(np.asarray(m.vertices)[:, 2].min()) for n, m in models.items()}
    errors = {n: PartErrors() for n in names}
    capture_s, detect_s, false_detections = [], [], 0
    centre = np.asarray(cfg.position_mm[:2])
    scale_errors = []
    for _ in range(trials):
        cam = SimulatedDepthCamera(cfg, rng)
        scale_errors.append(cam.depth_scale_error)
        layout = random_layout(rng, names, centre)
        for n in names:
            layout[n][2, 3] = -z_min[n]
        cam.set_scene([(n, models[n], layout[n]) for n in names])
        t0 = time.perf_counter()
        image = cam.capture()
        t1 = time.perf_counter()
        dets = detect_parts(image, models, cfg)
        t2 = time.perf_counter()
        capture_s.append(t1 - t0)
        detect_s.append(t2 - t1)
        seen = set()
        for det in dets:
            if det.truth_name is None or det.truth_name in seen:
                false_detections += 1
                continue
            seen.add(det.truth_name)
            e = errors[det.truth_name]
            if det.model != det.truth_name:
                e.wrong_model += 1
                continue
            e.detected += 1
            T_true = layout[det.truth_name]
            d = det.T_base_part[:3, 3] - T_true[:3, 3]
            e.dx_mm.append(float(d[0]))
            e.dy_mm.append(float(d[1]))
            e.xy_mm.append(float(np.hypot(d[0], d[1])))
            e.z_mm.append(float(d[2]))
            e.yaw_deg.append(abs(yaw_error_deg(yaw_deg_of(det.T_base_part), yaw_deg_of(T_true),
                                               sym[det.truth_name])))
        for n in names:
            errors[n].placed += 1
    rows = []
    for n in names:
        e = errors[n]
        rows.append({"part": n, "placed": e.placed, "detected": e.detected, "wrong_model": e.wrong_model,
                     "detection_rate": e.detected / e.placed, "yaw_symmetry_deg": sym[n],
                     **_stats("xy_mm", e.xy_mm), **_stats("z_mm", np.abs(e.z_mm)),
                     **_stats("yaw_deg", e.yaw_deg),
                     "mean_dx_mm": _mean(e.dx_mm), "mean_dy_mm": _mean(e.dy_mm)})
    return {"trials": trials, "seed": seed, "rows": rows, "false_detections": false_detections,
            "capture_s_median": float(np.median(capture_s)), "detect_s_median": float(np.median(detect_s)),
            "depth_scale_error_max": float(np.max(np.abs(scale_errors)))}


def _scaled(cfg, **noise):
    return cfg.model_copy(update={"noise": cfg.noise.model_copy(update=noise)})


def _noise_x(factor: float):
    return lambda c: _scaled(c, depth_std_at_1m_mm=c.noise.depth_std_at_1m_mm * factor)


# name -> (what changes, cfg -> cfg): the simulator's assumptions varied one at a time.
VARIANTS = {
    "default": ("line_config.yaml as it is", lambda c: c),
    "noise0.5x": ("depth noise std x 0.5", _noise_x(0.5)),
    "noise2x": ("depth noise std x 2", _noise_x(2.0)),
    "dropout": ("5 % random dropout, 80 % of edge pixels missing",
                lambda c: _scaled(c, dropout_fraction=0.05, edge_dropout_fraction=0.8,
                                  flying_pixel_fraction=0.2)),
    "no_bias": ("no depth scale error", lambda c: _scaled(c, depth_bias_at_1m_mm=0.0)),
    "calib1mm": ("hand-eye calibration error 1 mm, 0.2 deg (std per axis)",
                 lambda c: _scaled(c, extrinsic_error_mm=1.0, extrinsic_error_deg=0.2)),
    "vga": ("640 x 480 depth instead of 1024 x 768",
            lambda c: c.model_copy(update={"width_px": 640, "height_px": 480})),
}


def variant_config(cfg, name: str):
    """``cfg`` with one of :data:`VARIANTS` applied."""
    if name not in VARIANTS:
        raise TacpatError(f"unknown camera variant {name!r}; choose from {', '.join(VARIANTS)}")
    return VARIANTS[name][1](cfg)


def _mean(v) -> float | None:
    return float(np.mean(v)) if len(v) else None


def _stats(key: str, values) -> dict:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {f"{key}_p50": None, f"{key}_p95": None, f"{key}_max": None}
    return {f"{key}_p50": float(np.percentile(v, 50)), f"{key}_p95": float(np.percentile(v, 95)),
            f"{key}_max": float(v.max())}


def load_sample_models(folder: str | Path) -> dict[str, object]:
    """The sample parts (written if missing) as meshes: name -> trimesh.Trimesh."""
    import trimesh

    from tacpat.sample_parts import ensure_sample_parts

    paths = ensure_sample_parts(folder, list(SAMPLE_PARTS))
    return {n: trimesh.load(p, force="mesh") for n, p in paths.items()}
