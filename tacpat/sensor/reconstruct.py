"""Surface gradients -> indentation depth, by Poisson integration, and sphere fitting.

A GelSight image gives, per pixel, the gradient of the gel surface (see
:mod:`tacpat.sensor.calibration`). The depth map whose gradient is closest to it in the
least-squares sense solves the Poisson equation ``laplacian(z) = d(gx)/dx + d(gy)/dy``. We solve
it with zero depth on the image border (Dirichlet): the border of a GelSight image never touches anything, and with
this boundary the discrete Laplacian is diagonalised by the type-I discrete sine transform, so one
forward and one inverse DST solve it exactly in O(N log N) (the "fast Poisson solver" of
GelSight's own reconstruction code).

Gradients here are dimensionless: ``gx = d(depth_mm)/d(x_mm) = d(depth_px)/d(u_px)``, with x along
image columns and y along image rows (:mod:`tacpat.coordinates`). Depth is the indentation into the gel,
positive where pressed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.fft import dstn, idstn

from tacpat.errors import TacpatError


def poisson_depth_px(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Integrate a gradient field to a depth map (in pixel units), zero on the image border.

    Parameters
    ----------
    gx, gy : (H, W) float arrays
        d(depth)/du and d(depth)/dv, dimensionless (depth and position in the same unit).

    Returns
    -------
    (H, W) float64 depth in pixels (multiply by mm_per_px for mm). Border pixels are 0.
    """
    gx = np.asarray(gx, dtype=float)
    gy = np.asarray(gy, dtype=float)
    if gx.shape != gy.shape or gx.ndim != 2 or min(gx.shape) < 3:
        raise TacpatError(
            f"gradients must be two equal (H, W) arrays with H, W >= 3, got "
            f"{gx.shape} and {gy.shape}"
        )
    # Gradients are sampled at pixel centres; averaging neighbours puts them on the half-pixel
    # grid of the 5-point Laplacian, i.e. a central-difference divergence. No half-pixel shift.
    div = np.zeros_like(gx)
    div[:, 1:-1] += 0.5 * (gx[:, 2:] - gx[:, :-2])
    div[1:-1, :] += 0.5 * (gy[2:, :] - gy[:-2, :])
    inner = div[1:-1, 1:-1]
    h, w = inner.shape
    # Eigenvalues of the 5-point Laplacian with zero Dirichlet boundary, diagonal in DST-I.
    ky = 2.0 * np.cos(np.pi * np.arange(1, h + 1) / (h + 1)) - 2.0
    kx = 2.0 * np.cos(np.pi * np.arange(1, w + 1) / (w + 1)) - 2.0
    spectrum = dstn(inner, type=1) / (ky[:, None] + kx[None, :])
    depth = np.zeros_like(gx)
    depth[1:-1, 1:-1] = idstn(spectrum, type=1)
    return depth


def depth_mm_from_gradients(gx: np.ndarray, gy: np.ndarray, mm_per_px: float) -> np.ndarray:
    """Poisson-integrated indentation depth in mm (float32, >= 0) from dimensionless gradients.

    Small negative values (integration ripple where nothing touches) are clipped to 0 so that
    the result obeys the frame format (``depth_mm >= 0``).
    """
    if not (mm_per_px > 0):
        raise TacpatError(f"mm_per_px must be positive, got {mm_per_px!r}")
    depth_mm = poisson_depth_px(gx, gy) * float(mm_per_px)
    return np.clip(depth_mm, 0.0, None).astype(np.float32)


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
