"""The simulated sensor's colour noise, measured on a real sensor's frames with its spatial correlation.

A real GelSight's frame-to-frame noise is not independent per pixel: the camera's demosaicing,
compression and its own downscaling spread it over neighbouring pixels, and the gel and LEDs add
slow variation. Perception smooths the colour change (a 1 px Gaussian) and the reconstruction
integrates slopes, so what matters is the noise at those scales, which i.i.d. per-pixel noise of
the same per-pixel std underestimates: on taxim's real Mini frames resampled to the line's 320 x 240
the noise after a 1 / 2 / 4 px blur is 1.3-1.5 / 1.4-1.7 / 1.5-1.8 x that of the i.i.d. model (per
channel), on taxim's other GelSight 1.1-1.6 / 1.9-2.7 / 3.1-4.4 x (``tacpat sim validate``).

The model: per channel, white noise of std ``white_std_rgb`` plus a Gaussian-correlated field of
std ``correlated_std_rgb`` and correlation length ``correlation_mm`` (the sigma of the Gaussian that
makes it from white noise). It is fitted, at the output's pixel pitch, to the noise of pairs of real
ball-press frames (their difference, far from both contacts, / sqrt 2, which cancels the background
and whatever in it is static) after blurs of 0, 1, 2 and 4 px.

Assumptions: the real images of taxim's dataPack resampled by area to the output pitch stand for
the sensor's own output at that resolution; the noise is stationary over the view (measured away
from the contacts) and the same in every frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from scipy.optimize import nnls

from tacpat.errors import TacpatError
from tacpat.sensor.taxim_data import load_ball_presses

#: Blurs (Gaussian sigma, px) at which the real noise is measured and the model fitted.
FIT_BLURS_PX = (0.0, 1.0, 2.0, 4.0)
_CORRELATION_GRID_PX = tuple(float(v) for v in np.geomspace(0.5, 24.0, 28))
_FAR_RADII = 3.0       # pixels this many contact radii from both contacts are noise only
_CALIBRATION_MM_PER_PX = 0.0295


@dataclass(frozen=True)
class NoiseModel:
    """Per-channel (R, G, B) colour noise, 0..255 units: white plus Gaussian-correlated."""

    white_std_rgb: tuple[float, float, float]
    correlated_std_rgb: tuple[float, float, float]
    correlation_mm: float
    measured_std_rgb: tuple[tuple[float, float, float], ...] = ()   # real, per FIT_BLURS_PX

    @property
    def per_pixel_std_rgb(self) -> np.ndarray:
        """(3,) std of one pixel's noise: the two parts are independent, their variances add."""
        return np.hypot(self.white_std_rgb, self.correlated_std_rgb)

    def scaled(self, factor: float) -> NoiseModel:
        return NoiseModel(tuple(float(s) * factor for s in self.white_std_rgb),
                          tuple(float(s) * factor for s in self.correlated_std_rgb), self.correlation_mm)

    def key(self) -> dict:
        """What a cached calibration rendered with this noise depends on."""
        return {"white_std_rgb": [round(s, 6) for s in self.white_std_rgb],
                "correlated_std_rgb": [round(s, 6) for s in self.correlated_std_rgb],
                "correlation_mm": round(self.correlation_mm, 6)}


def blur(a: np.ndarray, sigma_px: float) -> np.ndarray:
    """``a`` blurred by a Gaussian of ``sigma_px`` (reflected at the border), as the noise is measured."""
    return a if sigma_px <= 0 else cv2.GaussianBlur(a, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


@lru_cache(maxsize=64)
def _unit_field_std(correlation_px: float) -> float:
    """Std of unit white noise blurred by ``correlation_px`` (what the correlated field is divided by)."""
    field = np.random.default_rng(12345).standard_normal((512, 512)).astype(np.float32)
    return float(blur(field, correlation_px)[32:-32, 32:-32].std())


@lru_cache(maxsize=64)
def _variance_after_blurs(correlation_px: float) -> np.ndarray:
    """Variance of a unit-std field (white: ``correlation_px`` 0) after each of FIT_BLURS_PX."""
    field = np.random.default_rng(54321).standard_normal((512, 512)).astype(np.float32)
    if correlation_px > 0:
        field = blur(field, correlation_px) / np.float32(_unit_field_std(correlation_px))
    return np.array([float(blur(field, b)[32:-32, 32:-32].var()) for b in FIT_BLURS_PX])


def measured_noise_std_after_blurs(model: str, mm_per_px: float) -> np.ndarray:
    """(len(FIT_BLURS_PX), 3) real frame-to-frame noise std per channel after each blur, at the pitch."""
    presses = load_ball_presses(model)
    if len(presses) < 2:
        raise TacpatError(f"{model}: at least two real presses are needed to measure the noise")
    factor = _CALIBRATION_MM_PER_PX / float(mm_per_px)
    h0, w0 = presses[0].rgb.shape[:2]
    size = (max(16, round(w0 * factor)), max(16, round(h0 * factor)))
    v, u = np.mgrid[:size[1], :size[0]]
    stds = []
    for a, b in zip(presses[0::2], presses[1::2]):
        ia, ib = (cv2.resize(p.rgb.astype(np.float32), size, interpolation=cv2.INTER_AREA) for p in (a, b))
        far = np.ones(size[::-1], bool)
        for p in (a, b):
            c, r = p.centre_px * factor, p.radius_px * factor
            far &= (u - c[0]) ** 2 + (v - c[1]) ** 2 > (_FAR_RADII * r) ** 2
        # a band along the view's border and the far mask's edge is left out of every blur level
        band = 2 * int(np.ceil(3 * max(FIT_BLURS_PX))) + 1
        far = cv2.erode(far.view(np.uint8), np.ones((band, band), np.uint8)).view(bool)
        far[:band // 2] = far[-(band // 2):] = False
        far[:, :band // 2] = far[:, -(band // 2):] = False
        if far.sum() < 1000:
            continue
        diff = ia - ib
        row = []
        for blur_px in FIT_BLURS_PX:
            d = blur(diff, blur_px)[far]
            row.append((d - np.median(d, axis=0)).std(axis=0) / np.sqrt(2.0))
        stds.append(row)
    if not stds:
        raise TacpatError(f"{model}: no pair of real presses leaves enough pixels far from the contacts")
    return np.mean(np.asarray(stds), axis=0)


@lru_cache(maxsize=8)
def measure_noise_model(model: str = "mini", mm_per_px: float = 0.0634) -> NoiseModel:
    """The noise model of a real sensor at an output pitch, fitted to its real frames (cached)."""
    measured = measured_noise_std_after_blurs(model, mm_per_px)
    var = measured ** 2
    white = _variance_after_blurs(0.0)
    best = None
    for ell in _CORRELATION_GRID_PX:
        corr = _variance_after_blurs(ell)
        design = np.column_stack([white, corr])
        sol, err = [], 0.0
        for c in range(3):
            w = 1.0 / var[:, c]  # every blur level counts alike (relative error)
            coef, res = nnls(design * w[:, None], var[:, c] * w)
            sol.append(coef)
            err += res ** 2
        if best is None or err < best[0]:
            best = (err, ell, np.asarray(sol))
    _, ell, sol = best
    return NoiseModel(white_std_rgb=tuple(float(np.sqrt(s)) for s in sol[:, 0]),
                      correlated_std_rgb=tuple(float(np.sqrt(s)) for s in sol[:, 1]),
                      correlation_mm=float(ell * mm_per_px),
                      measured_std_rgb=tuple(tuple(float(x) for x in r) for r in measured))


def sample_noise(shape_hw: tuple[int, int], noise: NoiseModel, mm_per_px: float,
                 rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) float32 colour noise drawn from the model."""
    h, w = shape_hw
    out = rng.standard_normal((h, w, 3), dtype=np.float32)
    out *= np.asarray(noise.white_std_rgb, np.float32)
    if max(noise.correlated_std_rgb) > 0 and noise.correlation_mm > 0:
        ell = noise.correlation_mm / mm_per_px
        field = blur(rng.standard_normal((h, w, 3), dtype=np.float32), ell)
        field *= np.asarray(noise.correlated_std_rgb, np.float32) / np.float32(_unit_field_std(ell))
        out += field
    return out
