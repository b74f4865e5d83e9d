"""The pattern type shared by the library, geometry, the sensor simulator and perception.

A pattern is a set of non-overlapping triangles in the pattern frame (millimetres, origin at the
pattern's area centroid; see :mod:`tacpat.coordinates`). The library (:mod:`tacpat.library`) creates
and stores them; everything downstream only needs ``triangles_mm``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from tacpat.coordinates import pose_points_mm, px_from_mm

# cv2.fillPoly takes fixed-point vertices: 8 fractional bits give 1/256 px vertex precision.
_FILL_SHIFT_BITS = 8


@dataclass(frozen=True)
class Pattern:
    """One engraving pattern.

    Attributes
    ----------
    pattern_id : int
        Stable id; never reused or renumbered (printed parts carry it).
    triangles_mm : (N, 3, 2) float array
        Triangle vertices in the pattern frame, mm, origin at the area centroid.
    depth_mm : float
        Engraving depth.
    """

    pattern_id: int
    triangles_mm: np.ndarray
    depth_mm: float = 1.0
    meta: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def n_triangles(self) -> int:
        return int(self.triangles_mm.shape[0])

    @property
    def area_mm2(self) -> float:
        return float(triangle_areas_mm2(self.triangles_mm).sum())


def triangle_areas_mm2(triangles_mm: np.ndarray) -> np.ndarray:
    """Unsigned areas of (N, 3, 2) triangles."""
    t = np.asarray(triangles_mm, dtype=float)
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    return 0.5 * np.abs(cross)


def rasterize_mask(triangles_mm: np.ndarray, mm_per_px: float, shape_hw: tuple[int, int],
                   x_mm: float = 0.0, y_mm: float = 0.0, theta_deg: float = 0.0) -> np.ndarray:
    """Boolean mask (H, W) of the pattern at a pose in the sensor frame.

    OpenCV's ``fillPoly`` with 1/256 px vertex precision: the pixels whose centres lie inside a
    triangle, plus each triangle's outline drawn as 8-connected lines between its vertices rounded
    to whole pixels, so the mask reaches up to about a pixel beyond the outer edges (measured on 40
    library patterns at 0.0634 mm/px: 5.8 % more pixels than the centres inside). The library's
    index, descriptors and separability are built from the same raster, so it is the model, not an
    error; the mask follows the sensor-frame convention of :mod:`tacpat.coordinates`.
    """
    if mm_per_px <= 0:
        raise ValueError(f"mm_per_px must be > 0, got {mm_per_px}")
    pts_mm = pose_points_mm(np.asarray(triangles_mm, dtype=float), x_mm, y_mm, theta_deg)
    pts_px = px_from_mm(pts_mm, shape_hw, mm_per_px)
    fixed = np.round(pts_px * (1 << _FILL_SHIFT_BITS)).astype(np.int32)
    img = np.zeros(shape_hw, dtype=np.uint8)
    cv2.fillPoly(img, list(fixed), 1, lineType=cv2.LINE_8, shift=_FILL_SHIFT_BITS)
    return img.view(bool)  # 0/1 values: the buffer is the mask (no copy)
