"""Exact Hu moments of triangle patterns and the paper's dispersion distance d(Pi, Pj) (§III-B).

A pattern is a union of non-overlapping triangles, so its raw moments m_pq (p + q <= 3) are the
sums of the triangles' moments, and each triangle's moments are integrated exactly: the 4-point
Strang-Fix rule is exact for polynomials of degree <= 3. No raster is involved (raster moments at
tactile resolution are noisier than alpha = 0.1, see the architecture guide).

Log transform and clamp
    H_m = -sign(h_m) * log10(max(|h_m|, HU_CLAMP)), with sign(h_m) taken as +1 when |h_m| < HU_CLAMP.
    Hu moments of (nearly) symmetric patterns are ~0 (h_7 is exactly 0 for a mirror-symmetric
    pattern, up to rounding at ~1e-22): without the clamp the log is undefined or rounding noise
    decides it. HU_CLAMP = 1e-12 is ten orders above rounding and below the moments of all but
    (nearly) mirror-symmetric patterns: in the default library only 3 patterns have an h_7 below
    it and no other moment is (the smallest, an h_5, is 6.6e-12). Every moment below it maps to
    the same H = 12 with sign +.

Distance
    d(Pi, Pj) = sum_m |H_m,i - H_m,j| / |H_m,i|, with Pi the NEW pattern: d is asymmetric.
    (OpenCV's matchShapes is a different measure; it is not used.)
"""

from __future__ import annotations

import numpy as np

HU_CLAMP = 1e-12

# Raw moment order used throughout: m00, m10, m01, m20, m11, m02, m30, m21, m12, m03.
MOMENT_PQ = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3))

# Strang-Fix 4-point rule on a triangle, exact for degree 3: barycentric points and weights.
_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [0.6, 0.2, 0.2], [0.2, 0.6, 0.2], [0.2, 0.2, 0.6]])
_WEIGHTS = np.array([-27 / 48, 25 / 48, 25 / 48, 25 / 48])


def triangle_raw_moments(triangles: np.ndarray) -> np.ndarray:
    """Exact raw moments of each triangle.

    Parameters
    ----------
    triangles : (..., 3, 2) float array
        Triangle vertices (any length unit L, any orientation).

    Returns
    -------
    (..., 10) float array
        m_pq = integral of x^p y^q over each triangle, in the order of ``MOMENT_PQ`` (units L^(2+p+q)).
    """
    t = np.asarray(triangles, dtype=float)
    a, b, c = t[..., 0, :], t[..., 1, :], t[..., 2, :]
    area = 0.5 * np.abs((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1])
                        - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]))
    q = np.einsum("kv,...vd->...kd", _BARY, t)  # (..., 4, 2) quadrature points
    x, y = q[..., 0], q[..., 1]
    out = np.empty(t.shape[:-2] + (len(MOMENT_PQ),))
    for i, (p, r) in enumerate(MOMENT_PQ):
        out[..., i] = area * ((x ** p * y ** r) @ _WEIGHTS)
    return out


def pattern_raw_moments(triangles: np.ndarray) -> np.ndarray:
    """Raw moments (10,) of a union of non-overlapping triangles (N, 3, 2)."""
    return triangle_raw_moments(triangles).sum(axis=-2)


def hu_from_raw(m: np.ndarray) -> np.ndarray:
    """Seven Hu invariants from raw moments.

    Parameters
    ----------
    m : (..., 10) float array
        Raw moments in the order of ``MOMENT_PQ``; m00 > 0.

    Returns
    -------
    (..., 7) float array
        h_1 .. h_7 (dimensionless: translation, scale and rotation invariant; h_7 changes sign
        under mirroring).
    """
    m = np.asarray(m, dtype=float)
    m00, m10, m01, m20, m11, m02, m30, m21, m12, m03 = np.moveaxis(m, -1, 0)
    xc, yc = m10 / m00, m01 / m00
    mu20 = m20 - xc * m10
    mu02 = m02 - yc * m01
    mu11 = m11 - xc * m01
    mu30 = m30 - 3 * xc * m20 + 2 * xc ** 2 * m10
    mu03 = m03 - 3 * yc * m02 + 2 * yc ** 2 * m01
    mu21 = m21 - 2 * xc * m11 - yc * m20 + 2 * xc ** 2 * m01
    mu12 = m12 - 2 * yc * m11 - xc * m02 + 2 * yc ** 2 * m10
    s2, s3 = m00 ** 2, m00 ** 2.5
    n20, n02, n11 = mu20 / s2, mu02 / s2, mu11 / s2
    n30, n03, n21, n12 = mu30 / s3, mu03 / s3, mu21 / s3, mu12 / s3
    a, b = n30 + n12, n21 + n03
    c, e = n30 - 3 * n12, 3 * n21 - n03
    h = np.stack([
        n20 + n02,
        (n20 - n02) ** 2 + 4 * n11 ** 2,
        c ** 2 + e ** 2,
        a ** 2 + b ** 2,
        c * a * (a ** 2 - 3 * b ** 2) + e * b * (3 * a ** 2 - b ** 2),
        (n20 - n02) * (a ** 2 - b ** 2) + 4 * n11 * a * b,
        e * a * (a ** 2 - 3 * b ** 2) - c * b * (3 * a ** 2 - b ** 2),
    ], axis=-1)
    return h


def hu_moments(triangles: np.ndarray) -> np.ndarray:
    """Exact Hu invariants (7,) of a pattern given as (N, 3, 2) non-overlapping triangles."""
    return hu_from_raw(pattern_raw_moments(triangles))


def log_hu(h: np.ndarray, clamp: float = HU_CLAMP) -> np.ndarray:
    """Log-transformed Hu moments H = -sign(h) log10(max(|h|, clamp)); sign +1 below the clamp."""
    h = np.asarray(h, dtype=float)
    mag = np.abs(h)
    sign = np.where(mag < clamp, 1.0, np.sign(h))
    return -sign * np.log10(np.maximum(mag, clamp))


def dispersion(H_new: np.ndarray, H_lib: np.ndarray) -> np.ndarray:
    """The paper's d(P_new, P_j) for each library pattern j.

    Parameters
    ----------
    H_new : (7,) float array
        Log-Hu moments of the new pattern P_i (the divisor).
    H_lib : (n, 7) float array
        Log-Hu moments of the library patterns P_j.

    Returns
    -------
    (n,) float array
    """
    H_new = np.asarray(H_new, dtype=float)
    return np.abs(np.asarray(H_lib, dtype=float) - H_new) @ (1.0 / np.abs(H_new))


def dispersion_matrix(H_a: np.ndarray, H_b: np.ndarray) -> np.ndarray:
    """d(P_a, P_b) for every pair: (na, nb), dividing by the moments of the row pattern P_a."""
    H_a = np.asarray(H_a, dtype=float)
    H_b = np.asarray(H_b, dtype=float)
    diff = np.abs(H_a[:, None, :] - H_b[None, :, :])
    return (diff / np.abs(H_a)[:, None, :]).sum(axis=-1)
