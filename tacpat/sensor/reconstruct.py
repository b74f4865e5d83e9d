"""Surface gradients -> relative height map, by Poisson integration, and sphere fitting.

A GelSight image gives, per pixel, the gradient of the gel surface (see
:mod:`tacpat.sensor.calibration`). The height map whose gradient is closest to it in the
least-squares sense solves the Poisson equation ``laplacian(z) = div(g)``. We solve it with a free
(Neumann) boundary, as GelSight's own reconstruction does (gs_sdk ``poisson_dct_neumaan``): the
image border may lie on a pressed face, so nothing is assumed about the depth there. With this
boundary the discrete (5-point, graph) Laplacian is diagonalised by the type-II discrete cosine
transform, so one forward and one inverse DCT solve the least-squares problem exactly in
O(N log N); the denominators are precomputed per image size and the solve runs in float32.

Gradients only fix the height up to a constant, so the result is *relative*: it is offset so that
the image's typical (median) level reads 0, which is the untouched gel around a small contact or
the face of a part pressed evenly over the view. Indentation is positive, so an engraved recess in
a pressed face reads negative (a dip relative to the face). The previous solver (zero depth on the
border, DST-I; :func:`poisson_depth_px_dirichlet`) is kept as the baseline of the benchmark.

Gradients here are dimensionless: ``gx = d(depth_mm)/d(x_mm) = d(depth_px)/d(u_px)``, with x along
image columns and y along image rows (:mod:`tacpat.coordinates`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.fft import dctn, dstn, idctn, idstn

from tacpat.errors import TacpatError

# Every 4th pixel per axis is plenty for the median level (a 320 x 240 image gives 4,800 samples).
_LEVEL_STRIDE_PX = 4


def _check_gradients(gx: np.ndarray, gy: np.ndarray) -> None:
    if gx.shape != gy.shape or gx.ndim != 2 or min(gx.shape) < 3:
        raise TacpatError(
            f"gradients must be two equal (H, W) arrays with H, W >= 3, got "
            f"{np.shape(gx)} and {np.shape(gy)}"
        )


@lru_cache(maxsize=8)
def _neumann_eigenvalues(shape_hw: tuple[int, int]) -> np.ndarray:
    """Eigenvalues of the Neumann 5-point Laplacian in the DCT-II basis (the (0, 0) one set to 1)."""
    h, w = shape_hw
    ky = 2.0 * np.cos(np.pi * np.arange(h) / h) - 2.0
    kx = 2.0 * np.cos(np.pi * np.arange(w) / w) - 2.0
    lam = (ky[:, None] + kx[None, :]).astype(np.float32)
    lam[0, 0] = 1.0  # the constant mode: fixed afterwards by the level offset
    lam.setflags(write=False)
    return lam


def poisson_depth_px(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Integrate a gradient field to a relative height map (pixel units), free boundary.

    Least squares over the pixel grid's edges: the height difference between neighbours should
    equal the mean of their two gradients. The normal equations are a Poisson equation with the
    Neumann Laplacian, solved exactly by DCT-II. The result has mean 0 (see
    :func:`depth_mm_from_gradients` for the level used in frames).

    Parameters
    ----------
    gx, gy : (H, W) float arrays
        d(depth)/du and d(depth)/dv, dimensionless (depth and position in the same unit).

    Returns
    -------
    (H, W) float32 height in pixels (multiply by mm_per_px for mm), mean 0.
    """
    gx = np.asarray(gx, dtype=np.float32)
    gy = np.asarray(gy, dtype=np.float32)
    _check_gradients(gx, gy)
    # gradient on each edge between neighbours: the mean of its two pixels' gradients
    ex = gx[:, :-1] + gx[:, 1:]
    ey = gy[:-1, :] + gy[1:, :]
    ex *= np.float32(0.5)
    ey *= np.float32(0.5)
    div = np.zeros(gx.shape, np.float32)
    div[:, :-1] += ex
    div[:, 1:] -= ex
    div[:-1, :] += ey
    div[1:, :] -= ey
    spectrum = dctn(div, type=2, norm="ortho", overwrite_x=True)
    spectrum /= _neumann_eigenvalues(gx.shape)
    spectrum[0, 0] = 0.0
    return idctn(spectrum, type=2, norm="ortho", overwrite_x=True)


def poisson_depth_px_dirichlet(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """The previous solver (benchmark baseline): zero depth on the image border, DST-I, float64."""
    gx = np.asarray(gx, dtype=float)
    gy = np.asarray(gy, dtype=float)
    _check_gradients(gx, gy)
    div = np.zeros_like(gx)
    div[:, 1:-1] += 0.5 * (gx[:, 2:] - gx[:, :-2])
    div[1:-1, :] += 0.5 * (gy[2:, :] - gy[:-2, :])
    inner = div[1:-1, 1:-1]
    h, w = inner.shape
    ky = 2.0 * np.cos(np.pi * np.arange(1, h + 1) / (h + 1)) - 2.0
    kx = 2.0 * np.cos(np.pi * np.arange(1, w + 1) / (w + 1)) - 2.0
    spectrum = dstn(inner, type=1) / (ky[:, None] + kx[None, :])
    depth = np.zeros_like(gx)
    depth[1:-1, 1:-1] = idstn(spectrum, type=1)
    return depth


def relative_level(height: np.ndarray) -> float:
    """The image's typical level: the median of a regular subsample of the pixels."""
    return float(np.median(height[::_LEVEL_STRIDE_PX, ::_LEVEL_STRIDE_PX]))


def depth_mm_from_gradients(gx: np.ndarray, gy: np.ndarray, mm_per_px: float) -> np.ndarray:
    """Relative height map in mm (float32, signed, indentation positive) from gradients.

    The level is set so that the median pixel reads 0 (:func:`relative_level`); nothing is
    clipped, so a recess in a pressed face keeps its negative depth.
    """
    if not (mm_per_px > 0):
        raise TacpatError(f"mm_per_px must be positive, got {mm_per_px!r}")
    z = poisson_depth_px(gx, gy)
    z -= np.float32(relative_level(z))
    z *= np.float32(mm_per_px)
    return z


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares (algebraic) sphere through (M, 3) points: returns (centre (3,), radius).

    Solves ``|p|^2 = 2 c.p + (r^2 - |c|^2)`` linearly; exact for points on a sphere and a good
    start for noisy caps. Needs at least 4 points not on one plane.
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4:
        raise TacpatError(f"a sphere fit needs at least 4 points (M, 3), got shape {p.shape}")
    a = np.column_stack([2.0 * p, np.ones(len(p))])
    b = (p**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    centre = sol[:3]
    r2 = sol[3] + centre @ centre
    if not np.isfinite(r2) or r2 <= 0:
        raise TacpatError("sphere fit failed: the points do not lie near a sphere")
    return centre, float(np.sqrt(r2))


@dataclass(frozen=True)
class BallFit:
    """A ball press measured on a reconstructed depth map."""

    centre_px: np.ndarray  # (u, v) of the fitted sphere's axis
    contact_radius_px: float  # where the radial slope of the gel peaks (the contact edge)
    sphere_radius_mm: float  # radius of the sphere fitted to the deepest part of the cap
    max_depth_mm: float


def measure_ball_press(
    depth_mm: np.ndarray, mm_per_px: float, core_fraction: float = 0.5
) -> BallFit:
    """Fit a sphere to a ball press's reconstructed depth and find its contact edge.

    The sphere is fitted (:func:`fit_sphere`) to the pixels deeper than ``core_fraction`` of the
    maximum depth, which lie inside the contact where the gel takes the ball's shape. The contact
    edge is where the gel is steepest: inside the contact the slope of a sphere grows outwards,
    outside it the free gel flattens again, so the radius of the largest azimuthally averaged
    radial slope around the sphere's axis is the contact radius.
    """
    depth = np.asarray(depth_mm, dtype=float)
    peak = float(depth.max())
    if peak <= 0:
        raise TacpatError("no contact: the depth map is zero everywhere")
    core = depth > core_fraction * peak
    v, u = np.nonzero(core)
    pts = np.column_stack([u * mm_per_px, v * mm_per_px, -depth[core]])
    centre, radius_mm = fit_sphere(pts)
    cu, cv = centre[0] / mm_per_px, centre[1] / mm_per_px
    gv, gu = np.gradient(depth)
    vv, uu = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    ru, rv = uu - cu, vv - cv
    r = np.hypot(ru, rv)
    radial_slope = -(gu * ru + gv * rv) / np.maximum(r, 1e-9)
    r_bin = np.round(r).astype(int)
    n_bins = int(min(r.max(), 4 * np.sqrt(core.sum() / np.pi) + 10))
    keep = r_bin < n_bins
    sums = np.bincount(r_bin[keep], weights=radial_slope[keep], minlength=n_bins)
    counts = np.bincount(r_bin[keep], minlength=n_bins)
    profile = sums / np.maximum(counts, 1)
    k = int(np.argmax(profile[1:])) + 1
    # Sub-pixel peak by a parabola through the three bins around the maximum.
    if 1 <= k < n_bins - 1:
        a, b, c = profile[k - 1], profile[k], profile[k + 1]
        denom = a - 2 * b + c
        k = k + (0.5 * (a - c) / denom if denom < 0 else 0.0)
    return BallFit(np.array([cu, cv]), float(k), radius_mm, peak)
