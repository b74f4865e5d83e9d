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


def score(image_rgb: np.ndarray, real: BallPress, region: BallPress | None = None) -> PressScore:
    """Colour MAE and SSIM of an image against a real press (see the module docstring).

    The contact region is drawn around ``region``'s centre and radius (default: ``real``'s labels).
    """
    a = image_rgb.astype(np.float64)
    b = real.rgb.astype(np.float64)
    err = np.abs(a - b)
    h, w = real.rgb.shape[:2]
    v, u = np.mgrid[:h, :w]
    region = real if region is None else region
    cu, cv = region.centre_px
    disk = (u - cu) ** 2 + (v - cv) ** 2 <= (2.0 * region.radius_px) ** 2
    half = round(2.0 * region.radius_px)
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
             progress=None, downsample: int = 1, sensor_model: str = "mini",
             labels: str = "dataset") -> dict:
    """Score the simulator and the unshaded-background baseline on the real ball presses.

    ``downsample`` > 1 compares on a coarser grid (the real images area-averaged, the simulator
    rendering directly at ``downsample`` x 0.0295 mm/px): 2 gives 320 x 240 at 0.059 mm/px, the
    line's resolution over the calibration's field of view.

    ``labels``: "dataset" renders each press at the dataPack's hand-drawn contact circle;
    "remeasured" at the circle :func:`remeasure_labels` measures on the image (estimators
    calibrated on the simulator's own renders only, nothing fitted to the real presses). With
    "remeasured" the contact region follows the remeasured circle; ``sim_dataset_region`` gives the
    simulator's errors over the dataset labels' region as well.

    Returns a dict with per-press rows and the means (``sim`` and ``background`` entries).
    """
    if labels not in ("dataset", "remeasured"):
        raise ValueError(f"labels must be 'dataset' or 'remeasured', got {labels!r}")
    presses = load_ball_presses(sensor_model) if presses is None else presses
    params = SimParams.calibration_grid(lookup_reference=lookup_reference, sensor_model=sensor_model)
    if downsample > 1:
        presses = [downsample_press(p, downsample) for p in presses]
        params = SimParams(width_px=params.width_px // downsample, height_px=params.height_px // downsample,
                           mm_per_px=params.mm_per_px * downsample, lookup_reference=lookup_reference,
                           sensor_model=sensor_model)
    background = render_colour(np.full(render_grid(params).padded_hw, _FAR_Z_MM, np.float32),
                                params=params, noise_scale=0.0).background_rgb
    rendered_at = remeasure_labels(presses, params) if labels == "remeasured" else presses
    rows = []
    for i, (press, at) in enumerate(zip(presses, rendered_at)):
        image = render_ball_press(at, params)
        sim = score(image, press, region=at)
        base = score(background, press, region=at)
        rows.append({"press": i, "radius_px": at.radius_px, "centre_px": list(map(float, at.centre_px)),
                     "sim": sim, "background": base, "sim_dataset_region": score(image, press)})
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
            "labels": labels, "sim": mean("sim"), "background": mean("background"),
            "sim_dataset_region": mean("sim_dataset_region"),
            "per_press": [{"press": r["press"], "radius_px": r["radius_px"], "centre_px": r["centre_px"],
                           "sim_mae_contact_rgb": [round(v, 3) for v in r["sim"].mae_contact_rgb],
                           "background_mae_contact_rgb": [round(v, 3) for v in r["background"].mae_contact_rgb],
                           "sim_ssim_contact": round(r["sim"].ssim_contact, 4),
                           "background_ssim_contact": round(r["background"].ssim_contact, 4)}
                          for r in rows]}


def _colour_change_stats(image_rgb: np.ndarray, background_smooth: np.ndarray) -> tuple[np.ndarray, float]:
    """Model-free measures of a press on an image: (centroid u, v) px and an equivalent radius px.

    Colour change = |image - background| (Euclidean over R, G, B, after a 1 px Gaussian against
    the noise). Centroid: weighted by the change above 10 levels; radius: that of the disk whose
    area equals the pixels changed by more than 20 levels.
    """
    img = cv2.GaussianBlur(image_rgb.astype(np.float32), (0, 0), 1.0)
    change = np.linalg.norm(img - background_smooth, axis=2)
    weight = np.clip(change - 10.0, 0.0, None)
    if weight.sum() <= 0:
        raise ValueError("no colour change above 10 levels: no press to measure")
    v, u = np.mgrid[:change.shape[0], :change.shape[1]]
    centre = np.array([(weight * u).sum(), (weight * v).sum()]) / weight.sum()
    return centre, float(np.sqrt((change > 20.0).sum() / np.pi))


def remeasure_labels(presses: list[BallPress], params: SimParams) -> list[BallPress]:
    """Contact circles measured on the real images, by estimators calibrated on the simulator.

    The dataPack's circles were drawn by hand (Taxim's calibration procedure) and disagree with
    the images (docs/sensor_sim.md: the presses sit at two fixed spots while the labelled centres
    scatter by up to 22 px). Here each press's centroid and equivalent radius
    (:func:`_colour_change_stats`) are measured on the real image and converted to a contact
    circle with the relation the *simulator's own* renders give: the centroid's offset from the
    true centre (mean over simulated presses) is removed, and the radius is read off the
    simulated (equivalent radius -> contact radius) curve. Nothing is fitted to the real presses;
    the real images only supply the two statistics.
    """
    background = render_colour(np.full(render_grid(params).padded_hw, _FAR_Z_MM, np.float32),
                               params=params, noise_scale=0.0).background_rgb
    bg = cv2.GaussianBlur(background.astype(np.float32), (0, 0), 1.0)
    h, w = params.shape_hw
    scale = 640.0 / w   # the calibration grid's pixels per output pixel, for the sampled radii
    offsets, curve = [], []
    ball_r_cal_px = 0.5 * ball_surface_z_mm.__defaults__[0] / 0.0295
    # contact radii from below the dataPack's range to the ball's size, calibration px
    for a_cal in np.arange(27.0, min(90.0, 0.99 * ball_r_cal_px), 3.0):
        for frac in ((0.52, 0.45), (0.54, 0.5)):  # two spots near the view's centre
            c = np.array([frac[0] * (w - 1), frac[1] * (h - 1)])
            sim = BallPress(background, c, a_cal / scale)
            centroid, r_eq = _colour_change_stats(render_ball_press(sim, params), bg)
            offsets.append(centroid - c)
            curve.append((r_eq, a_cal / scale))
    offset = np.mean(offsets, axis=0)
    curve = np.array(sorted(curve))
    out = []
    for press in presses:
        centroid, r_eq = _colour_change_stats(press.rgb, bg)
        out.append(BallPress(press.rgb, centroid - offset, float(np.interp(r_eq, curve[:, 0], curve[:, 1]))))
    return out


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


#: Bands of a ball press's contact (fractions of its labelled radius) for :func:`slope_ratios`.
SLOPE_BANDS = ((0.2, 0.5), (0.5, 0.8), (0.8, 1.0))


def slope_ratios(cal, presses, ball_radius_mm: float) -> list[float]:
    """Slope read from colour over the ball's slope, per band of the contact (:data:`SLOPE_BANDS`).

    Per press and band: the median slope magnitude the calibration reads there over the median of
    the ball's slope the label implies; the medians over the presses are returned. 1 everywhere:
    the lookup reads a ball press as the ball. A ratio above 1 inside and below 1 at the edge is
    what labels steeper than the gel near the contact's edge teach the table (docs/sensor_sim.md).
    """
    from tacpat.sensor.calibration import ball_gradients

    h, w = presses.shape_hw
    v, u = np.mgrid[:h, :w]
    rows = []
    for i in range(len(presses)):
        gx, gy = cal.gradients(presses.rgb[i], presses.background_rgb)
        c, a_px = presses.centre_px[i], float(presses.radius_px[i])
        lx, ly, inside = ball_gradients((h, w), c, a_px, ball_radius_mm / cal.mm_per_px)
        read, ball = np.hypot(gx, gy), np.hypot(lx, ly)
        frac = np.hypot(u - c[0], v - c[1]) / a_px
        rows.append([float(np.median(read[band]) / np.median(ball[band]))
                     for band in (inside & (frac >= lo) & (frac < hi) for lo, hi in SLOPE_BANDS)])
    return [round(float(x), 3) for x in np.median(rows, axis=0)]


def held_out_slope_ratios(presses, ball_radius_mm: float, mm_per_px: float,
                          n_folds: int = 4) -> list[float]:
    """:func:`slope_ratios` of presses read by calibrations made from the others (held out).

    Press ``i`` is in fold ``i % n_folds`` and is read by the default
    :func:`~tacpat.sensor.calibration.calibrate` of the other folds. Run on the real presses with
    their own calibrations and on simulated presses with theirs, it compares how the same method
    reads each kind: an honest simulator makes the two agree.
    """
    from tacpat.sensor.calibration import calibrate

    rows = []
    for fold in range(n_folds):
        test = [i for i in range(len(presses)) if i % n_folds == fold]
        train = [i for i in range(len(presses)) if i % n_folds != fold]
        cal = calibrate(presses.subset(train), ball_radius_mm, mm_per_px).calibration
        rows += [slope_ratios(cal, presses.subset([i]), ball_radius_mm) for i in test]
    return [round(float(x), 3) for x in np.median(rows, axis=0)]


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


def slope_agreement(params: SimParams | None = None, n_sim_presses: int = 24) -> dict:
    """:func:`held_out_slope_ratios` on simulated presses of ``params``' sensor and on its real ones.

    Each kind is read by calibrations made from its own others (four folds).
    """
    from tacpat.sensor.sim_calibration import (
        SIM_BALL_DIAMETER_MM,
        ball_diameter_mm,
        real_ball_presses_on_grid,
        simulated_ball_presses,
    )

    params = params or SimParams()
    sim = held_out_slope_ratios(simulated_ball_presses(params, n_sim_presses, seed=7),
                                0.5 * SIM_BALL_DIAMETER_MM, params.mm_per_px)
    real = held_out_slope_ratios(real_ball_presses_on_grid(params),
                                 0.5 * ball_diameter_mm(params.sensor_model), params.mm_per_px)
    return {"bands": [list(b) for b in SLOPE_BANDS], "simulated_presses": sim, "real_presses": real}


# ---------------------------------------------------------------------------------------------
# Taxim's own renderer on the same presses (the reference for the method itself)


def validate_taxim_reference(presses: list[BallPress] | None = None, with_shadow: bool = True,
                             lookup_zero_bin: bool = True, labels: str = "dataset",
                             progress=None) -> dict:
    """The same scores for Taxim's own renderer (:mod:`tacpat.sensor.taxim_reference`).

    Mini only, on the calibration grid (640 x 480). ``with_shadow`` and ``lookup_zero_bin`` are
    Taxim's defaults; switching them off measures those two differences to our simulator inside
    Taxim's own pipeline. ``labels`` as in :func:`validate`.
    """
    from tacpat.sensor import taxim_reference

    presses = load_ball_presses("mini") if presses is None else presses
    params = SimParams.calibration_grid()
    rendered_at = remeasure_labels(presses, params) if labels == "remeasured" else presses
    scores = []
    for press, at in zip(presses, rendered_at):
        hm, press_mm = taxim_reference.ball_height_map_mm(at.centre_px, at.radius_px, BALL_DIAMETER_MM)
        image = taxim_reference.render(hm, press_mm, with_shadow=with_shadow, lookup_zero_bin=lookup_zero_bin)
        scores.append(score(image, press, region=at))
        if progress is not None:
            progress()
    return {"n_presses": len(scores), "renderer": "taxim (numpy transcription of taxim_torch.py)",
            "with_shadow": with_shadow, "lookup_zero_bin": lookup_zero_bin, "labels": labels,
            "mae_rgb": np.mean([s.mae_rgb for s in scores], axis=0).round(3).tolist(),
            "mae_contact_rgb": np.mean([s.mae_contact_rgb for s in scores], axis=0).round(3).tolist(),
            "ssim": round(float(np.mean([s.ssim for s in scores])), 4),
            "ssim_contact": round(float(np.mean([s.ssim_contact for s in scores])), 4)}


def noise_realism(sensor_model: str = "mini", mm_per_px: float = 0.0634, shape_hw=(240, 320)) -> dict:
    """The colour noise after blurs of ``FIT_BLURS_PX``: real frames, and the simulator's two models.

    Each figure is the frame-to-frame std per channel (R, G, B), 0..255: the difference of two
    frames after the blur, / sqrt 2 (real: pairs of taxim's ball presses far from both contacts,
    resampled to ``mm_per_px``; simulated: two noise draws on an untouched gel at that pitch).
    """
    from dataclasses import replace

    from tacpat.sensor.sim_noise import FIT_BLURS_PX, blur, measure_noise_model

    h, w = shape_hw
    base = SimParams(width_px=w, height_px=h, mm_per_px=mm_per_px, sensor_model=sensor_model)
    far_z = np.full(render_grid(base).padded_hw, _FAR_Z_MM, np.float32)
    out = {"sensor_model": sensor_model, "mm_per_px": mm_per_px, "blurs_px": list(FIT_BLURS_PX),
           "real": np.round(measure_noise_model(sensor_model, mm_per_px).measured_std_rgb, 3).tolist()}
    for model in ("white", "measured"):
        params = replace(base, noise_model=model)
        a, b = (render_colour(far_z, params=params, seed=s).rgb.astype(np.float32) for s in (11, 12))
        diff = a - b
        m = int(np.ceil(3 * max(FIT_BLURS_PX)))
        out[model] = [(blur(diff, blur_px)[m:-m, m:-m].reshape(-1, 3).std(axis=0) / np.sqrt(2.0)).round(3).tolist()
                      for blur_px in FIT_BLURS_PX]
    return out
