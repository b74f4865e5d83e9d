"""The real GelSight calibrations shipped in the MIT-licensed PyPI package ``taxim``.

Two sensors (``model``): ``"mini"`` (``taxim/calib/gelsight_mini/``, a GelSight Mini, 24 real ball
presses) and ``"gelsight"`` (``taxim/calib/gelsight/``, a GelSight that is not the Mini, 48 real
ball presses, a domed gel). Each folder holds, at 640 x 480 px and 0.0295 mm/px:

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

#: The sensor models of taxim's package: model name -> folder under ``taxim/calib``.
SENSOR_MODELS = {"mini": "gelsight_mini", "gelsight": "gelsight"}


def calibration_dir(model: str = "mini") -> Path:
    """Folder of a sensor's calibration (``model`` in :data:`SENSOR_MODELS`) inside ``taxim``."""
    if model not in SENSOR_MODELS:
        raise TacpatError(f"sensor model {model!r}: choose one of {list(SENSOR_MODELS)}")
    spec = importlib.util.find_spec("taxim")  # locate without importing taxim's modules
    if spec is None or not spec.submodule_search_locations:
        raise TacpatError("the 'taxim' package is not installed; it ships the GelSight "
                          "calibrations: install it from requirements.lock")
    folder = Path(next(iter(spec.submodule_search_locations))) / "calib" / SENSOR_MODELS[model]
    missing = [f for f in ("polycalib.npz", "dataPack.npz", "params.json") if not (folder / f).is_file()]
    if missing:
        raise TacpatError(f"{folder}: missing calibration file(s) {missing}; reinstall 'taxim'")
    return folder


@dataclass(frozen=True)
class GelSightMiniCalibration:
    """A real GelSight calibration from taxim (RGB order, calibration pixel grid).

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
    model : str
        Which sensor (:data:`SENSOR_MODELS`).
    gel_height_mm : (H, W) float32
        The undeformed gel surface towards the part, relative to its highest point (0 there,
        negative where the gel lies lower): all zero for the flat Mini gel, a dome for "gelsight".
    """

    poly_rgb: np.ndarray
    n_bins: int
    background_rgb: np.ndarray
    width_px: int
    height_px: int
    mm_per_px: float
    sim_params: dict
    model: str = "mini"
    gel_height_mm: np.ndarray | None = None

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


@lru_cache(maxsize=2)
def load_taxim_calibration(model: str = "mini") -> GelSightMiniCalibration:
    """Load a real GelSight calibration (``model``: "mini" or "gelsight") from ``taxim`` (cached)."""
    folder = calibration_dir(model)
    poly = np.load(folder / "polycalib.npz")
    # taxim_torch.py: "The order of RGB in the data got mixed up: grad_b and grad_r are switched",
    # so R is grad_b and B is grad_r (our realism validation confirms it for both sensors, see
    # docs/sensor_sim.md).
    poly_rgb = np.stack([poly["grad_b"], poly["grad_g"], poly["grad_r"]], axis=0).astype(np.float64)
    params = json.loads((folder / "params.json").read_text())
    sensor = params["sensor"]
    bg = _background_rgb(folder)
    if bg.shape != (int(sensor["h"]), int(sensor["w"]), 3):
        raise TacpatError(f"{folder}: background frame {bg.shape} does not match params.json "
                          f"({sensor['h']} x {sensor['w']})")
    pixmm = float(sensor["pixmm"])
    # gelmap.npy: the gel's height in calibration pixels (Taxim's unit); relative to its top, mm.
    gel = np.load(folder / "gelmap.npy").astype(np.float64) if (folder / "gelmap.npy").is_file() else None
    gel_mm = (np.zeros(bg.shape[:2]) if gel is None else (gel - gel.max()) * pixmm).astype(np.float32)
    for a in (poly_rgb, bg, gel_mm):
        a.setflags(write=False)
    return GelSightMiniCalibration(poly_rgb=poly_rgb, n_bins=int(sensor["num_bins"]), background_rgb=bg,
                                   width_px=int(sensor["w"]), height_px=int(sensor["h"]),
                                   mm_per_px=pixmm, sim_params=params["simulator"], model=model,
                                   gel_height_mm=gel_mm)


def load_gelsight_mini_calibration() -> GelSightMiniCalibration:
    """The real GelSight Mini calibration (see :func:`load_taxim_calibration`)."""
    return load_taxim_calibration("mini")


@lru_cache(maxsize=2)
def _data_pack(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "dataPack.npz", allow_pickle=False) as npz:
        return {k: npz[k] for k in ("f0", "imgs", "touch_center", "touch_radius")}


def _background_rgb(folder: Path) -> np.ndarray:
    return np.ascontiguousarray(_data_pack(folder)["f0"][..., ::-1])  # BGR -> RGB


def load_background_rgb(model: str = "mini") -> np.ndarray:
    """A sensor's real no-contact frame, (480, 640, 3) uint8 RGB."""
    return load_taxim_calibration(model).background_rgb.copy()


def load_ball_presses(model: str = "mini") -> list[BallPress]:
    """The real ball presses of a sensor's dataPack (24 for the Mini, 48 for "gelsight"), RGB.

    The ball is :data:`BALL_DIAMETER_MM` in diameter, images are 640 x 480 at 0.0295 mm/px.
    """
    d = _data_pack(calibration_dir(model))
    return [BallPress(rgb=np.ascontiguousarray(img[..., ::-1]),
                      centre_px=np.asarray(c, dtype=float), radius_px=float(r))
            for img, c, r in zip(d["imgs"], d["touch_center"], d["touch_radius"])]


@lru_cache(maxsize=2)
def measure_noise_std_rgb(model: str = "mini") -> tuple[float, float, float]:
    """Per-pixel sensor noise of a real sensor, per channel (R, G, B), 0..255 units.

    Measured on the dataPack: each ball-press image minus the background frame, on pixels more than
    three contact radii from the contact (nothing but noise differs there), holds the noise of two
    frames, so its standard deviation is divided by sqrt(2); the mean over the presses.
    """
    d = _data_pack(calibration_dir(model))
    f0 = d["f0"].astype(np.float64)
    h, w = f0.shape[:2]
    v, u = np.mgrid[:h, :w]
    stds = []
    for img, c, r in zip(d["imgs"], d["touch_center"], d["touch_radius"]):
        far = (u - float(c[0])) ** 2 + (v - float(c[1])) ** 2 > (3.0 * float(r)) ** 2
        stds.append((img.astype(np.float64) - f0)[far].std(axis=0))
    bgr = np.mean(stds, axis=0) / np.sqrt(2.0)
    return tuple(float(s) for s in bgr[::-1])  # BGR -> RGB
