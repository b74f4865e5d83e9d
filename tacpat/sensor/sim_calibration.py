"""The simulated sensor's colour calibration, made the way a user calibrates a real GelSight.

The simulated sensor reconstructs depth from its colour exactly as the real driver does
(:meth:`tacpat.sensor.calibration.ColourCalibration.depth_mm`), so it needs a calibration made by
the same :func:`tacpat.sensor.calibration.calibrate` code. Two sources (``SimParams.calibration_source``):

- ``"simulated"`` (default): ball presses *of the simulated sensor itself* (what a user does with a
  real sensor: press a ball of known radius where the sensor sees, then calibrate the sensor they
  have). :data:`N_PRESSES` presses of a :data:`BALL_DIAMETER_MM` ball, contact centres on a jittered
  grid over the view (:data:`CENTRE_SPAN`: all of a flat gel, the cap of a domed one), press depths 0.3 to 1.0 mm (the range of taxim's real
  Mini presses: contact radii 1.0 to 1.7 mm), rendered with the sensor's own noise, measurement
  blur and markers, on the output grid. The labels (centre, contact radius) are the geometry the
  simulator pressed, as a careful user's hand labels would be.
- ``"real"``: the real ball presses of taxim's dataPack for the sensor model, resampled onto the
  output grid by millimetre position (low-pass, then bilinear), their labels moved with them.

Why "simulated" is the default is measured in ``docs/sensor_sim.md`` (section "Reconstruction").

The calibration is cached in memory and on disk, keyed by its content: every parameter that
changes what the presses look like, the bytes of the sensor's calibration files, and the bytes of
the code that renders and calibrates. The disk cache lives in ``$TACPAT_CACHE_DIR`` (default
``~/.cache/tacpat``) under ``sensor_calibrations/``; deleting it only costs the rebuild (about
1.5 s at 320 x 240, 6 s at 640 x 480, with the 48 presses and the anchor tables).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import replace
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from tacpat.errors import TacpatError
from tacpat.sensor.calibration import (
    BallPresses,
    ColourCalibration,
    calibrate,
    load_calibration,
    save_calibration,
)
from tacpat.sensor.taxim_data import (
    BALL_DIAMETER_MM,
    calibration_dir,
    load_ball_presses,
    load_taxim_calibration,
)

if TYPE_CHECKING:
    from tacpat.sensor.sim import SimParams

#: Simulated calibration presses (taxim's real sets: 24 for the Mini, 48 for "gelsight"). Enough
#: to spread over the view, as the calibration's position-dependent tables need.
N_PRESSES = 48
#: Ball of the simulated calibration (the same 4 mm ball as the real Mini presses).
SIM_BALL_DIAMETER_MM = BALL_DIAMETER_MM
#: Press depths of the simulated calibration, mm (contact radius 1.05 to 1.73 mm with a 4 mm ball).
PRESS_DEPTH_RANGE_MM = (0.3, 1.0)
#: Contact centres stay within this share of the half-width / half-height from the view's centre,
#: per sensor model. A flat gel (the Mini) is pressed all over, contacts reaching the view's edges:
#: a slope's colour depends on where it is, and the calibration learns that only where it was
#: pressed. A domed gel ("gelsight") is pressed on its cap only: the ball model of ``calibrate``
#: takes the gel at rest as flat, which the dome's flanks (0.5 to 1.4 mm lower) are not.
CENTRE_SPAN = {"mini": 0.9, "gelsight": 0.6}
_FAR_Z_MM = 5.0
_SEED = 20260101  # fixed: the calibration is part of the sensor, not of any one experiment
_CODE_FILES = ("sim.py", "sim_calibration.py", "sim_noise.py", "calibration.py", "reconstruct.py", "taxim_data.py")

_memory: dict[str, ColourCalibration] = {}


def ball_diameter_mm(model: str) -> float:
    """Diameter of the ball of taxim's real presses of a sensor model (not recorded in the data).

    Both are taken as Taxim's calibration ball, 4.00 mm (an assumption; for "gelsight" it is
    checked in ``docs/sensor_sim.md`` by the sphere the reconstruction fits to its presses).
    """
    return BALL_DIAMETER_MM


def simulated_ball_presses(params: SimParams, n_presses: int = N_PRESSES,
                           seed: int = _SEED) -> BallPresses:
    """Labelled ball presses rendered by the simulated sensor itself, on its output grid."""
    from tacpat.sensor.sim import grid_xy_mm, render_colour, render_grid

    p = _press_params(params)
    grid = render_grid(p)
    h, w = p.shape_hw
    rng = np.random.default_rng(seed)
    r_mm = 0.5 * SIM_BALL_DIAMETER_MM
    cols = int(np.ceil(np.sqrt(n_presses * w / h)))
    rows = int(np.ceil(n_presses / cols))
    x, y = grid_xy_mm(grid.padded_hw, p.mm_per_px)
    span = CENTRE_SPAN[p.sensor_model]
    imgs, centres, radii = [], [], []
    background = None
    for k in range(n_presses):
        i, j = divmod(k, cols)
        # jittered grid of contact centres over the span of the view (px, output grid)
        fu = ((j + rng.uniform(0.2, 0.8)) / cols - 0.5) * 2 * span
        fv = ((i + rng.uniform(0.2, 0.8)) / rows - 0.5) * 2 * span
        cu, cv = (w - 1) / 2.0 * (1 + fu), (h - 1) / 2.0 * (1 + fv)
        depth = float(rng.uniform(*PRESS_DEPTH_RANGE_MM))
        cx, cy = (cu - (w - 1) / 2.0) * p.mm_per_px, (cv - (h - 1) / 2.0) * p.mm_per_px
        rho2 = (x - cx) ** 2 + (y - cy) ** 2
        inside = rho2 < r_mm ** 2
        z = np.where(inside, r_mm - np.sqrt(np.where(inside, r_mm ** 2 - rho2, 0.0)), _FAR_Z_MM)
        z = z.astype(np.float32)
        colour = render_colour(z, params=p, seed=rng, press_depth_mm=depth)
        # the label: the circle where the ball is in the gel (what the simulator pressed)
        contact = grid.crop(_intrusion_mm(z, depth, grid, p)) > 0
        imgs.append(colour.rgb)
        centres.append((cu, cv))
        radii.append(float(np.sqrt(contact.sum() / np.pi)))
        background = colour.background_rgb
    return BallPresses(np.stack(imgs), np.ascontiguousarray(background), np.array(centres, float),
                       np.array(radii, float), names=tuple(f"sim press {k}" for k in range(n_presses)))


def _intrusion_mm(z: np.ndarray, press_depth_mm: float, grid, params: SimParams) -> np.ndarray:
    """How far the part is in the (possibly domed) gel, as render_colour places it."""
    from tacpat.sensor.sim import _gel_rest_z_mm

    gel_z = _gel_rest_z_mm(grid.padded_hw, params.mm_per_px, params.sensor_model)
    if gel_z is not None:
        z = z - gel_z
    z = z - (grid.crop(z).min() + np.float32(press_depth_mm))
    return -z


def real_ball_presses_on_grid(params: SimParams) -> BallPresses:
    """Taxim's real ball presses of ``params.sensor_model`` resampled onto the output grid."""
    from tacpat.sensor.sim import grid_xy_mm

    cal = load_taxim_calibration(params.sensor_model)
    h, w = params.shape_hw
    x_mm, y_mm = grid_xy_mm((h, w), params.mm_per_px)
    u = np.broadcast_to(x_mm / cal.mm_per_px + (cal.width_px - 1) / 2.0, (h, w)).astype(np.float32)
    v = np.broadcast_to(y_mm / cal.mm_per_px + (cal.height_px - 1) / 2.0, (h, w)).astype(np.float32)
    scale = params.mm_per_px / cal.mm_per_px

    def resample(img: np.ndarray) -> np.ndarray:
        f = img.astype(np.float32)
        if scale > 1:  # low-pass before sampling more coarsely
            f = cv2.GaussianBlur(f, (0, 0), sigmaX=0.5 * scale, borderType=cv2.BORDER_REFLECT)
        f = cv2.remap(f, u, v, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.clip(np.rint(f), 0, 255).astype(np.uint8)

    presses = load_ball_presses(params.sensor_model)
    centres = np.array([((c[0] - (cal.width_px - 1) / 2.0) / scale + (w - 1) / 2.0,
                         (c[1] - (cal.height_px - 1) / 2.0) / scale + (h - 1) / 2.0)
                        for c in (pr.centre_px for pr in presses)])
    return BallPresses(np.stack([resample(pr.rgb) for pr in presses]), resample(cal.background_rgb),
                       centres, np.array([pr.radius_px / scale for pr in presses]),
                       names=tuple(f"real press {k}" for k in range(len(presses))))


def _press_params(params: SimParams) -> SimParams:
    """The sensor as it is when calibrated: same optics, noise, blur and markers; no drift."""
    return replace(params, lighting_drift=0.0, depth_mode="exact", recess_fill=None)


def calibration_key(params: SimParams) -> dict:
    """Everything the calibration depends on (what the presses look like, and how it is built)."""
    key = {"source": params.calibration_source, "sensor_model": params.sensor_model,
           "shape_hw": list(params.shape_hw), "mm_per_px": params.mm_per_px,
           "data": _data_digest(params.sensor_model), "code": _code_digest()}
    if params.calibration_source == "simulated":
        from tacpat.sensor.sim import noise_model

        noise = ({"noise_std_rgb": [round(s * params.noise_scale, 6) for s in params.noise_std_rgb]}
                 if params.noise_model == "white" else
                 {"noise_model": noise_model(params).scaled(params.noise_scale).key()})
        key.update(lookup_reference=params.lookup_reference, lookup_position=params.lookup_position, **noise,
                   blur_sigma_mm=params.blur_sigma_mm, marker_pitch_mm=params.marker_pitch_mm,
                   marker_radius_mm=params.marker_radius_mm, n_presses=N_PRESSES, seed=_SEED,
                   centre_span=CENTRE_SPAN[params.sensor_model],
                   ball_diameter_mm=SIM_BALL_DIAMETER_MM, press_depth_range_mm=PRESS_DEPTH_RANGE_MM)
    return key


def build_calibration(params: SimParams) -> ColourCalibration:
    """Make the calibration (no cache): presses from the configured source, then ``calibrate``."""
    if params.calibration_source == "simulated":
        presses, ball_mm = simulated_ball_presses(params), SIM_BALL_DIAMETER_MM
    else:
        presses, ball_mm = real_ball_presses_on_grid(params), ball_diameter_mm(params.sensor_model)
    report = calibrate(presses, 0.5 * ball_mm, params.mm_per_px)
    if report.skipped:
        raise TacpatError(f"simulated sensor calibration skipped presses: {report.skipped}")
    return report.calibration


def sensor_calibration(params: SimParams) -> ColourCalibration:
    """The simulated sensor's colour calibration (cached in memory and on disk, by content)."""
    key = calibration_key(params)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    cal = _memory.get(digest)
    if cal is not None:
        return cal
    h, w = params.shape_hw
    path = (cache_root() / "sensor_calibrations"
            / f"{params.sensor_model}_{params.calibration_source}_{w}x{h}_{digest}.npz")
    if path.is_file():
        try:
            cal = load_calibration(path)
        except TacpatError:
            cal = None  # a damaged cache file is rebuilt
    if cal is None:
        cal = build_calibration(params)
        try:
            save_calibration(cal, path)
        except OSError:
            pass  # a read-only cache only costs the rebuild next time
    _memory[digest] = cal
    return cal


def cache_root() -> Path:
    return Path(os.environ.get("TACPAT_CACHE_DIR") or Path.home() / ".cache" / "tacpat")


@lru_cache(maxsize=2)
def _data_digest(model: str) -> str:
    folder = calibration_dir(model)
    h = hashlib.sha256()
    for name in ("polycalib.npz", "dataPack.npz", "params.json", "gelmap.npy"):
        f = folder / name
        if f.is_file():
            h.update(name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:20]


@lru_cache(maxsize=1)
def _code_digest() -> str:
    here = Path(__file__).parent
    h = hashlib.sha256()
    for name in _CODE_FILES:
        h.update((here / name).read_bytes())
    return h.hexdigest()[:20]
