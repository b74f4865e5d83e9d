"""The real GelSight Mini calibration data shipped in the MIT-licensed PyPI package ``taxim``.

``taxim/calib/gelsight_mini/`` holds, at 640 x 480 px and 0.0295 mm/px:

- ``polycalib.npz``: the colour lookup table of Taxim (Si & Yuan 2022). For each of 125 x 125 bins
  of the gel surface normal (tilt angle in [0, pi/2], direction in [-pi, pi]) six coefficients of a
  quadratic in the pixel position (x = column, y = row, calibration pixels) give the colour change
  against the background, 0..255 units.
- ``dataPack.npz``: the real no-contact background frame ``f0`` and 24 real ball presses ``imgs``,
  each labelled with its contact centre ``touch_center`` (x = column, y = row, px) and contact radius
  ``touch_radius`` (px). Images are stored in BGR channel order (OpenCV's).
- ``params.json``: the simulator parameters (blur sigmas relative to the image width/height).
- ``gelmap.npy`` (the undeformed gel surface; flat for the Mini) and ``shadowTable.npz`` (not used).

Only numpy reads these files; taxim's torch/jax code is never imported. Everything here is returned
in RGB order and the sensor-frame pixel convention of :mod:`tacpat.coordinates` (u = column, v = row).
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from tacpat.errors import TacpatError

#: Diameter of the indenter ball used for Taxim's GelSight Mini ball presses. The dataPack does not
#: record it; 4.00 mm is the value of Taxim's calibration procedure (an assumption we state).
BALL_DIAMETER_MM = 4.00


def calibration_dir() -> Path:
    """Folder of the GelSight Mini calibration inside the installed ``taxim`` package."""
    spec = importlib.util.find_spec("taxim")  # locate without importing taxim's modules
    if spec is None or not spec.submodule_search_locations:
        raise TacpatError("the 'taxim' package is not installed; it ships the GelSight Mini "
                          "calibration: install it from requirements.lock")
    folder = Path(next(iter(spec.submodule_search_locations))) / "calib" / "gelsight_mini"
    missing = [f for f in ("polycalib.npz", "dataPack.npz", "params.json") if not (folder / f).is_file()]
    if missing:
        raise TacpatError(f"{folder}: missing calibration file(s) {missing}; reinstall 'taxim'")
    return folder


@dataclass(frozen=True)
class GelSightMiniCalibration:
    """The real GelSight Mini calibration (RGB order, calibration pixel grid).

    Attributes
    ----------
    poly_rgb : (3, n_bins, n_bins, 6) float64
        Lookup-table coefficients per channel (R, G, B), per normal-tilt bin and normal-direction bin,
        of the quadratic ``[x^2, y^2, x*y, x, y, 1]`` in calibration pixels; colour change in 0..255.
    n_bins : int
        Bins per angle (125).
    background_rgb : (H, W, 3) uint8
        The real no-contact frame.
    width_px, height_px : int
        Calibration image size (640 x 480).
    mm_per_px : float
        Calibration pixel pitch (0.0295 mm/px).
    sim_params : dict
        ``params.json['simulator']`` (sigmas relative to the image width, height).
    """

    poly_rgb: np.ndarray
    n_bins: int
    background_rgb: np.ndarray
    width_px: int
    height_px: int
    mm_per_px: float
    sim_params: dict

    @property
    def elastic_sigmas_mm(self) -> tuple[float, ...]:
        """Taxim's pyramid of Gaussian sigmas for the elastic spread of the gel, in mm."""
        rel_w = self.sim_params["deform_pyramid_sigma_rel"][0]
        return tuple(float(s) * self.width_px * self.mm_per_px for s in rel_w)

    @property
    def final_sigma_mm(self) -> float:
        """Taxim's last smoothing of the deformed gel, in mm."""
        return float(self.sim_params["deform_final_sigma_rel"][0]) * self.width_px * self.mm_per_px

    @property
    def contact_scale(self) -> float:
        """Share of the press depth above which the contact is held during the elastic spread."""
        return float(self.sim_params["contact_scale"])


class BallPress(NamedTuple):
    """One real ball press: image (RGB uint8), contact centre (u, v) px and contact radius px."""

    rgb: np.ndarray
    centre_px: np.ndarray
    radius_px: float


@lru_cache(maxsize=1)
def load_gelsight_mini_calibration() -> GelSightMiniCalibration:
    """Load the real GelSight Mini calibration from the installed ``taxim`` package (cached)."""
    folder = calibration_dir()
    poly = np.load(folder / "polycalib.npz")
    # taxim_torch.py: "The order of RGB in the data got mixed up: grad_b and grad_r are switched",
    # so R is grad_b and B is grad_r (our realism validation confirms it, see docs/sensor_sim.md).
    poly_rgb = np.stack([poly["grad_b"], poly["grad_g"], poly["grad_r"]], axis=0).astype(np.float64)
    params = json.loads((folder / "params.json").read_text())
    sensor = params["sensor"]
    bg = _background_rgb(folder)
    if bg.shape != (int(sensor["h"]), int(sensor["w"]), 3):
        raise TacpatError(f"{folder}: background frame {bg.shape} does not match params.json "
                          f"({sensor['h']} x {sensor['w']})")
    for a in (poly_rgb, bg):
        a.setflags(write=False)
    return GelSightMiniCalibration(poly_rgb=poly_rgb, n_bins=int(sensor["num_bins"]), background_rgb=bg,
                                   width_px=int(sensor["w"]), height_px=int(sensor["h"]),
                                   mm_per_px=float(sensor["pixmm"]), sim_params=params["simulator"])


@lru_cache(maxsize=1)
def _data_pack(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "dataPack.npz", allow_pickle=False) as npz:
        return {k: npz[k] for k in ("f0", "imgs", "touch_center", "touch_radius")}


def _background_rgb(folder: Path) -> np.ndarray:
    return np.ascontiguousarray(_data_pack(folder)["f0"][..., ::-1])  # BGR -> RGB


def load_background_rgb() -> np.ndarray:
    """The real no-contact GelSight Mini frame, (480, 640, 3) uint8 RGB."""
    return load_gelsight_mini_calibration().background_rgb.copy()


def load_ball_presses() -> list[BallPress]:
    """The 24 real GelSight Mini ball presses of taxim's dataPack, RGB, with their labels.

    The ball is :data:`BALL_DIAMETER_MM` in diameter, images are 640 x 480 at 0.0295 mm/px.
    """
    d = _data_pack(calibration_dir())
    return [BallPress(rgb=np.ascontiguousarray(img[..., ::-1]),
                      centre_px=np.asarray(c, dtype=float), radius_px=float(r))
            for img, c, r in zip(d["imgs"], d["touch_center"], d["touch_radius"])]


@lru_cache(maxsize=1)
def measure_noise_std_rgb() -> tuple[float, float, float]:
    """Per-pixel sensor noise of the real GelSight Mini, per channel (R, G, B), 0..255 units.

    Measured on the dataPack: each ball-press image minus the background frame, on pixels more than
    three contact radii from the contact (nothing but noise differs there), holds the noise of two
    frames, so its standard deviation is divided by sqrt(2); the mean over the 24 presses.
    """
    d = _data_pack(calibration_dir())
    f0 = d["f0"].astype(np.float64)
    h, w = f0.shape[:2]
    v, u = np.mgrid[:h, :w]
    stds = []
    for img, c, r in zip(d["imgs"], d["touch_center"], d["touch_radius"]):
        far = (u - float(c[0])) ** 2 + (v - float(c[1])) ** 2 > (3.0 * float(r)) ** 2
        stds.append((img.astype(np.float64) - f0)[far].std(axis=0))
    bgr = np.mean(stds, axis=0) / np.sqrt(2.0)
    return tuple(float(s) for s in bgr[::-1])  # BGR -> RGB
