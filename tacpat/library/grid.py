"""The triangle grid patterns are drawn from: a Delaunay triangulation of staggered rows (paper §III-B).

Points are sampled in ``rows + 1`` horizontal rows over a square of ``rows x cols`` cells. Even rows
hold ``cols + 1`` points at whole-cell spacing; odd rows are shifted by half a cell and get an extra
point on each side edge so that the triangulation covers the whole square. The Delaunay
triangulation of these points (scipy/Qhull) is the grid: for the paper's 4 x 4 grid it has
27 points and 36 triangles, most of them isosceles with a base of one cell and a height of one
row. The square is scaled to ``size_mm`` across (the paper's 5 mm).

Triangles are numbered by their centroid (row by row, left to right), not in Qhull's order, so that
triangle indices stored in a catalog stay meaningful and stable across scipy versions.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.spatial import Delaunay

from tacpat.errors import TacpatError

GRID_KIND = "staggered_delaunay"


@dataclass(frozen=True, eq=False)
class TriangleGrid:
    """A triangulated square; patterns are subsets of its triangles.

    Attributes
    ----------
    rows, cols : int
        Cells per column and per row of the square.
    size_mm : float
        Side of the square, mm.
    points_mm : (V, 2) float array
        Grid points, mm, origin at the square's lower-left corner.
    triangles : (T, 3) int array
        Point indices of each triangle, counter-clockwise.
    edge_pairs : (E, 2) int array
        Pairs of triangle indices that share an edge (the adjacency used for connectivity).
    """

    rows: int
    cols: int
    size_mm: float
    points_mm: np.ndarray
    triangles: np.ndarray
    edge_pairs: np.ndarray

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def triangles_mm(self) -> np.ndarray:
        """(T, 3, 2) triangle vertices in mm."""
        return self.points_mm[self.triangles]

    def spec(self) -> dict:
        """The grid as plain values, as stored in the catalog."""
        return {"grid_kind": GRID_KIND, "grid_rows": self.rows, "grid_cols": self.cols,
                "pattern_size_mm": self.size_mm}


def staggered_grid(rows: int = 4, cols: int = 4, size_mm: float = 5.0) -> TriangleGrid:
    """The Delaunay grid of staggered rows over a ``size_mm`` square of ``rows x cols`` cells.

    Parameters
    ----------
    rows, cols : int
        Number of cells vertically and horizontally (>= 2 each).
    size_mm : float
        Side of the square, mm (> 0).
    """
    if int(rows) != rows or int(cols) != cols or rows < 2 or cols < 2:
        raise TacpatError(f"grid {rows}x{cols}: rows and cols must be whole numbers >= 2 "
                          "(library.grid_rows / library.grid_cols)")
    if not np.isfinite(size_mm) or size_mm <= 0:
        raise TacpatError(f"pattern size {size_mm} mm: must be a positive number of mm "
                          "(library.pattern_size_mm)")
    return _staggered_grid(int(rows), int(cols), float(size_mm))


@lru_cache(maxsize=16)
def _staggered_grid(rows: int, cols: int, size_mm: float) -> TriangleGrid:
    pts = []
    for r in range(rows + 1):
        if r % 2 == 0:
            xs = np.arange(cols + 1, dtype=float)
        else:
            xs = np.concatenate([[0.0], np.arange(cols) + 0.5, [float(cols)]])
        pts.extend((x, float(r)) for x in xs)
    pts_cells = np.array(pts)
    tri = Delaunay(pts_cells).simplices.astype(np.int64)
    # Counter-clockwise vertex order, then a stable numbering by centroid (row-major).
    a, b, c = (pts_cells[tri[:, k]] for k in range(3))
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri[cross < 0] = tri[cross < 0][:, [0, 2, 1]]
    cen = pts_cells[tri].mean(axis=1)
    order = np.lexsort((np.round(cen[:, 0], 9), np.round(cen[:, 1], 9)))
    tri = tri[order]
    # Triangles sharing an edge: map each sorted vertex pair to the triangles that contain it.
    owners: dict[tuple[int, int], list[int]] = {}
    for t, (i, j, k) in enumerate(tri):
        for e in ((i, j), (j, k), (k, i)):
            owners.setdefault((min(e), max(e)), []).append(t)
    pairs = sorted(tuple(v) for v in owners.values() if len(v) == 2)
    # The square is size_mm across in both directions (cells are rectangles if rows != cols).
    points_mm = pts_cells * np.array([size_mm / cols, size_mm / rows])
    points_mm.setflags(write=False)
    tri.setflags(write=False)
    edge_pairs = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    edge_pairs.setflags(write=False)
    return TriangleGrid(rows, cols, size_mm, points_mm, tri, edge_pairs)
