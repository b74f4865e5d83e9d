"""Realism of the simulator against the 24 real GelSight Mini ball presses of taxim's dataPack.

Each real press is labelled with its contact centre and radius (px, 640 x 480 at 0.0295 mm/px).
We render the same press (a ball of :data:`~tacpat.sensor.taxim_data.BALL_DIAMETER_MM`, pressed so
that its contact radius equals the label: press depth = R - sqrt(R^2 - a^2)) on the calibration grid
without sensor noise, and compare with the real image:

- per-pixel colour mean absolute error per channel (R, G, B; 0..255), over the whole frame and over
  the contact region (a disk of twice the labelled contact radius, where the press shows);
- SSIM (``skimage.metrics.structural_similarity``, RGB, data range 255) over the whole frame and
  over the square crop of side four contact radii around the contact.

The baseline is the unshaded background alone (the simulator's background frame, no contact): the
error a simulator that renders nothing would have. A simulator worth its name must beat it in the
contact region. The press images are real; the lookup table was fitted by Taxim's authors on presses
of this sensor (possibly these), so this is a check of our physics + optics pipeline against the
data, not an independent test of the calibration.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from skimage.metrics import structural_similarity

from tacpat.sensor.sim import SimParams, grid_xy_mm, render_colour, render_grid
from tacpat.sensor.taxim_data import BALL_DIAMETER_MM, BallPress, load_ball_presses

_FAR_Z_MM = 5.0


def ball_surface_z_mm(centre_px: np.ndarray, radius_px: float, params: SimParams,
                      ball_diameter_mm: float = BALL_DIAMETER_MM) -> tuple[np.ndarray, float]:
    """Surface map of a ball whose contact circle has the given centre and radius (px).

    Returns the z map (sensor frame, on :func:`render_grid`'s padded grid) and the press depth (mm).
    """
    grid = render_grid(params)
    r_mm = 0.5 * ball_diameter_mm
    a_mm = float(radius_px) * params.mm_per_px
    if a_mm >= r_mm:
        raise ValueError(f"contact radius {a_mm:.3f} mm is not smaller than the ball radius {r_mm} mm")
    press_mm = r_mm - np.sqrt(r_mm ** 2 - a_mm ** 2)
    h, w = params.shape_hw
    cx_mm = (float(centre_px[0]) - (w - 1) / 2.0) * params.mm_per_px
    cy_mm = (float(centre_px[1]) - (h - 1) / 2.0) * params.mm_per_px
    x, y = grid_xy_mm(grid.padded_hw, params.mm_per_px)
    rho2 = (x - cx_mm) ** 2 + (y - cy_mm) ** 2
    inside = rho2 < r_mm ** 2
    cap = r_mm - np.sqrt(np.where(inside, r_mm ** 2 - rho2, 0.0))
    z = np.where(inside, cap - press_mm, _FAR_Z_MM).astype(np.float32)
    return z, float(press_mm)


@dataclass(frozen=True)
class PressScore:
    """Errors of one image against one real press."""

    mae_rgb: tuple[float, float, float]           # whole frame
    mae_contact_rgb: tuple[float, float, float]   # disk of 2 x contact radius
    ssim: float                                   # whole frame
    ssim_contact: float                           # crop of 4 x contact radius


def score(image_rgb: np.ndarray, real: BallPress) -> PressScore:
    """Colour MAE and SSIM of an image against a real press (see the module docstring)."""
    a = image_rgb.astype(np.float64)
    b = real.rgb.astype(np.float64)
    err = np.abs(a - b)
    h, w = real.rgb.shape[:2]
    v, u = np.mgrid[:h, :w]
    cu, cv = real.centre_px
    disk = (u - cu) ** 2 + (v - cv) ** 2 <= (2.0 * real.radius_px) ** 2
    half = round(2.0 * real.radius_px)
    u0, u1 = max(0, int(cu) - half), min(w, int(cu) + half + 1)
    v0, v1 = max(0, int(cv) - half), min(h, int(cv) + half + 1)
    ssim_full = structural_similarity(image_rgb, real.rgb, channel_axis=2, data_range=255)
    ssim_crop = structural_similarity(image_rgb[v0:v1, u0:u1], real.rgb[v0:v1, u0:u1], channel_axis=2,
                                      data_range=255)
    return PressScore(tuple(err.mean(axis=(0, 1)).tolist()), tuple(err[disk].mean(axis=0).tolist()),
                      float(ssim_full), float(ssim_crop))


def render_ball_press(real: BallPress, params: SimParams) -> np.ndarray:
    """The simulator's noise-free image of one labelled ball press (calibration grid)."""
    z, press_mm = ball_surface_z_mm(real.centre_px, real.radius_px, params)
    # placed by its press depth: on a domed gel the ball then intrudes that far into the gel
    # where it touches (on the flat Mini gel this is the same surface)
    return render_colour(z, params=params, noise_scale=0.0, press_depth_mm=press_mm).rgb


def downsample_press(press: BallPress, factor: int) -> BallPress:
    """A real press area-averaged by an integer factor, its labels scaled to the coarser pixels."""
    h, w = press.rgb.shape[:2]
    rgb = cv2.resize(press.rgb, (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    centre = (np.asarray(press.centre_px, float) + 0.5) / factor - 0.5  # pixel centres, tacpat.coordinates
    return BallPress(rgb=rgb, centre_px=centre, radius_px=press.radius_px / factor)


def validate(lookup_reference: str = "flat", presses: list[BallPress] | None = None,
             progress=None, downsample: int = 1, sensor_model: str = "mini") -> dict:
    """Score the simulator and the unshaded-background baseline on the real ball presses.

    ``downsample`` > 1 compares on a coarser grid (the real images area-averaged, the simulator
    rendering directly at ``downsample`` x 0.0295 mm/px): 2 gives 320 x 240 at 0.059 mm/px, the
    line's resolution over the calibration's field of view.

    Returns a dict with per-press rows and the means (``sim`` and ``background`` entries).
    """
    presses = load_ball_presses(sensor_model) if presses is None else presses
    params = SimParams.calibration_grid(lookup_reference=lookup_reference, sensor_model=sensor_model)
    if downsample > 1:
        presses = [downsample_press(p, downsample) for p in presses]
        params = SimParams(width_px=params.width_px // downsample, height_px=params.height_px // downsample,
                           mm_per_px=params.mm_per_px * downsample, lookup_reference=lookup_reference,
                           sensor_model=sensor_model)
    background = render_colour(np.full(render_grid(params).padded_hw, _FAR_Z_MM, np.float32),
                                params=params, noise_scale=0.0).background_rgb
    rows = []
    for i, press in enumerate(presses):
        sim = score(render_ball_press(press, params), press)
        base = score(background, press)
        rows.append({"press": i, "radius_px": press.radius_px, "sim": sim, "background": base})
        if progress is not None:
            progress()

    def mean(kind: str) -> dict:
        s = [r[kind] for r in rows]
        return {"mae_rgb": np.mean([x.mae_rgb for x in s], axis=0).round(3).tolist(),
                "mae_contact_rgb": np.mean([x.mae_contact_rgb for x in s], axis=0).round(3).tolist(),
                "ssim": round(float(np.mean([x.ssim for x in s])), 4),
                "ssim_contact": round(float(np.mean([x.ssim_contact for x in s])), 4)}

    return {"n_presses": len(rows), "sensor_model": sensor_model, "ball_diameter_mm": BALL_DIAMETER_MM,
            "shape_hw": list(params.shape_hw),
            "mm_per_px": params.mm_per_px, "lookup_reference": lookup_reference,
            "sim": mean("sim"), "background": mean("background"),
            "per_press": [{"press": r["press"], "radius_px": r["radius_px"],
                           "sim_mae_contact_rgb": [round(v, 3) for v in r["sim"].mae_contact_rgb],
                           "background_mae_contact_rgb": [round(v, 3) for v in r["background"].mae_contact_rgb],
                           "sim_ssim_contact": round(r["sim"].ssim_contact, 4),
                           "background_ssim_contact": round(r["background"].ssim_contact, 4)}
                          for r in rows]}


def slope_scale_sensitivity(scales=(0.7, 1.0, 1.4, 2.0), presses: list[BallPress] | None = None) -> dict:
    """Contact-region errors when every slope is scaled by ``k`` (the ball's z map times k).

    A check of the slope convention between our gradients and the lookup table: if the table had
    been built with slopes in other units, a k other than 1 would fit the real presses better.
    """
    presses = load_ball_presses() if presses is None else presses
    params = SimParams.calibration_grid()
    out = {}
    for k in scales:
        scores = []
        for press in presses:
            z, _ = ball_surface_z_mm(press.centre_px, press.radius_px, params)
            z = np.where(z < _FAR_Z_MM, z * np.float32(k), z)
            scores.append(score(render_colour(z, params=params, noise_scale=0.0).rgb, press))
        out[float(k)] = {"mae_contact_rgb": np.mean([s.mae_contact_rgb for s in scores], axis=0).round(3).tolist(),
                         "ssim_contact": round(float(np.mean([s.ssim_contact for s in scores])), 4)}
    return out


# ---------------------------------------------------------------------------------------------
# Reconstruction: the same depth-from-colour on simulated and on real presses


def press_depth_errors(cal, presses, ball_radius_mm: float) -> dict:
    """Depth reconstructed from colour on labelled ball presses, against the ball the labels imply.

    For each press the label (centre, contact radius ``a``) implies the press depth
    ``d = R - sqrt(R^2 - a^2)`` and, inside the contact, the cap of the ball. Measured: the peak of
    the reconstructed depth relative to the image's level (:func:`measure_ball_press`) against
    ``d``, the mean absolute error of the depth inside the contact against the cap (both taken
    relative to their values at the contact edge, since the reconstruction is relative), and the
    radius of the sphere fitted to the reconstruction.
    """
    from tacpat.sensor.reconstruct import measure_ball_press

    mm = cal.mm_per_px
    h, w = presses.shape_hw
    v, u = np.mgrid[:h, :w]
    peak_err, cap_mae, spheres, depths = [], [], [], []
    for i in range(len(presses)):
        depth = cal.depth_mm(presses.rgb[i], presses.background_rgb)
        c, a_px = presses.centre_px[i], float(presses.radius_px[i])
        a_mm = a_px * mm
        d_mm = ball_radius_mm - np.sqrt(ball_radius_mm ** 2 - a_mm ** 2)
        rho2 = ((u - c[0]) ** 2 + (v - c[1]) ** 2) * mm * mm
        inside = rho2 < a_mm ** 2
        cap = np.sqrt(np.clip(ball_radius_mm ** 2 - rho2, 0, None)) - (ball_radius_mm - d_mm)
        ring = np.abs(np.sqrt(rho2) - a_mm) < 1.5 * mm
        rel = depth - float(np.median(depth[ring]))   # relative to the contact edge, as the cap
        cap_mae.append(float(np.abs(rel[inside] - cap[inside]).mean()))
        fit = measure_ball_press(depth, mm)
        peak_err.append(fit.max_depth_mm - d_mm)
        spheres.append(fit.sphere_radius_mm)
        depths.append(d_mm)
    return {"n": len(presses), "press_depth_mm_mean": round(float(np.mean(depths)), 3),
            "peak_depth_error_mm_mean": round(float(np.mean(peak_err)), 4),
            "peak_depth_error_mm_mean_abs": round(float(np.mean(np.abs(peak_err))), 4),
            "cap_depth_mae_mm": round(float(np.mean(cap_mae)), 4),
            "sphere_radius_mm_mean": round(float(np.mean(spheres)), 3),
            "sphere_radius_mm_std": round(float(np.std(spheres)), 3)}


def reconstruction_agreement(params: SimParams | None = None, n_sim_presses: int = 24,
                             progress=None) -> dict:
    """Depth errors of the simulated sensor's reconstruction on simulated vs real ball presses.

    The calibration is the simulated sensor's own (``params.calibration_source``). The simulated
    presses are new ones (another seed than the calibration's, so held out); the real presses are
    taxim's dataPack of ``params.sensor_model`` resampled onto the same grid. An honest simulator
    makes the two rows agree.
    """
    from tacpat.sensor.sim_calibration import (
        SIM_BALL_DIAMETER_MM,
        ball_diameter_mm,
        real_ball_presses_on_grid,
        sensor_calibration,
        simulated_ball_presses,
    )

    params = params or SimParams()
    cal = sensor_calibration(params)
    sim = press_depth_errors(cal, simulated_ball_presses(params, n_sim_presses, seed=7),
                             0.5 * SIM_BALL_DIAMETER_MM)
    if progress is not None:
        progress()
    real = press_depth_errors(cal, real_ball_presses_on_grid(params),
                              0.5 * ball_diameter_mm(params.sensor_model))
    if progress is not None:
        progress()
    return {"sensor_model": params.sensor_model, "calibration_source": params.calibration_source,
            "shape_hw": list(params.shape_hw), "mm_per_px": params.mm_per_px,
            "simulated_presses": sim, "real_presses": real}
