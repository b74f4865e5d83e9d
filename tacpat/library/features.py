"""Geometric features of a pattern that predict whether a tactile sensor can read it.

A pattern is a set of grid triangles; the gel presses the face around the engraving and only
sags into the recess as far as the surrounding held contact lets it (``docs/sensor_sim.md``), so
what decides whether a piece of the pattern shows in the imprint is how far its inside is from the
face around it. The features here describe that, cheaply enough to check every build candidate:

``pieces``
    Edge-connected groups of triangles (two triangles that touch only at a corner are in different
    pieces: the face reaches the corner from both sides).
``min_piece_triangles``
    Triangles in the smallest piece (1 = the pattern has an isolated triangle).
``min_piece_inradius_mm``
    For each piece the radius of the largest disc that fits inside it (the largest distance from
    any of its points to the face), minimum over the pieces: the pattern's smallest *feature*. A
    lone triangle of the default 4 x 4 grid on 5 mm has 0.39 mm (a half triangle at the square's
    side 0.28 mm); two triangles joined by an edge ~0.56 mm.
``max_piece_inradius_mm``
    The same, maximum over the pieces: the widest recess (the gel sags deepest into it).
``thin_area_fraction``
    Share of the pattern's area farther than ``FEATURE_PROBE_MM`` from any disc of that radius
    inside the pattern (the area a morphological opening by that disc removes): narrow spikes of
    otherwise wide pieces.

Distances come from an exact Euclidean distance transform of the piece rasterised at
``FEATURE_MM_PER_PX`` (0.02 mm/px: the radii are accurate to ~0.02 mm, far below the differences
between grid shapes).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from tacpat.library.grid import TriangleGrid
from tacpat.pattern import rasterize_mask

FEATURE_MM_PER_PX = 0.02
FEATURE_PROBE_MM = 0.3


@dataclass(frozen=True)
class PatternFeatures:
    """Readability features of one pattern (see the module docstring)."""

    n_triangles: int
    n_pieces: int
    min_piece_triangles: int
    n_single_pieces: int
    min_piece_inradius_mm: float
    max_piece_inradius_mm: float
    thin_area_fraction: float

    def as_dict(self) -> dict:
        return {"n_triangles": self.n_triangles, "n_pieces": self.n_pieces,
                "min_piece_triangles": self.min_piece_triangles,
                "n_single_pieces": self.n_single_pieces,
                "min_piece_inradius_mm": self.min_piece_inradius_mm,
                "max_piece_inradius_mm": self.max_piece_inradius_mm,
                "thin_area_fraction": self.thin_area_fraction}


def piece_labels(grid: TriangleGrid, triangle_index) -> np.ndarray:
    """Edge-connected piece of each of the pattern's triangles, labels 0..k-1 (in index order)."""
    idx = np.asarray(triangle_index, dtype=np.int64)
    pos = np.full(grid.n_triangles, -1, dtype=np.int64)
    pos[idx] = np.arange(len(idx))
    e = grid.edge_pairs
    live = (pos[e[:, 0]] >= 0) & (pos[e[:, 1]] >= 0)
    a, b = pos[e[live, 0]], pos[e[live, 1]]
    graph = coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(len(idx), len(idx)))
    _, labels = connected_components(graph, directed=False)
    return labels


def _canvas(triangles_mm: np.ndarray, mm_per_px: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Triangles shifted to the centre of a canvas that holds them with a 3 px margin."""
    pts = np.asarray(triangles_mm, dtype=float).reshape(-1, 2)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = 0.5 * (lo + hi)
    w = int(np.ceil((hi[0] - lo[0]) / mm_per_px)) + 7
    h = int(np.ceil((hi[1] - lo[1]) / mm_per_px)) + 7
    return np.asarray(triangles_mm, dtype=float) - centre, (h | 1, w | 1)


def _inradius_mm(mask: np.ndarray, mm_per_px: float) -> float:
    """Radius of the largest disc inside a boolean mask, mm (distance to the nearest outside pixel
    centre, less half a pixel for the boundary between them)."""
    if not mask.any():
        return 0.0
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return max(0.0, (float(dist.max()) - 0.5) * mm_per_px)


def pattern_features(grid: TriangleGrid, triangle_index, triangles_mm: np.ndarray,
                     mm_per_px: float = FEATURE_MM_PER_PX,
                     probe_mm: float | None = FEATURE_PROBE_MM) -> PatternFeatures:
    """The readability features of one pattern.

    Parameters
    ----------
    grid : the grid the pattern was drawn from
    triangle_index : (N,) grid triangle numbers
    triangles_mm : (N, 3, 2) the same triangles in any frame, mm (in ``triangle_index`` order)
    probe_mm : disc radius for ``thin_area_fraction`` (None: skip it, NaN; the rest is cached
        per piece and ~20x cheaper)
    """
    idx = np.asarray(triangle_index, dtype=np.int64)
    labels = piece_labels(grid, idx)
    sizes = np.bincount(labels)
    # Each piece rasterised in the grid's own frame, as the build rule does (same numbers).
    radii = [_piece_inradius_mm(grid, tuple(idx[labels == k])) for k in range(len(sizes))]
    thin = float("nan")
    if probe_mm is not None:
        tris, shape = _canvas(triangles_mm, mm_per_px)
        whole = rasterize_mask(tris, mm_per_px, shape).astype(np.uint8)
        r_px = max(1, round(probe_mm / mm_per_px))
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_px + 1, 2 * r_px + 1))
        opened = cv2.morphologyEx(whole, cv2.MORPH_OPEN, disc)
        area = int(whole.sum())
        thin = float(1.0 - opened.sum() / area) if area else 0.0
    return PatternFeatures(n_triangles=len(labels), n_pieces=len(sizes),
                           min_piece_triangles=int(sizes.min()),
                           n_single_pieces=int((sizes == 1).sum()),
                           min_piece_inradius_mm=float(min(radii)),
                           max_piece_inradius_mm=float(max(radii)), thin_area_fraction=thin)


def piece_sizes(grid: TriangleGrid, selected: np.ndarray) -> list[np.ndarray]:
    """Triangles in each edge-connected piece of each pattern; ``selected`` is (B, T) bool."""
    selected = np.asarray(selected, dtype=bool)
    B, T = selected.shape
    e0, e1 = grid.edge_pairs[:, 0], grid.edge_pairs[:, 1]
    b_idx, e_idx = np.nonzero(selected[:, e0] & selected[:, e1])
    n = B * T
    graph = coo_matrix((np.ones(len(b_idx), dtype=np.int8),
                        (b_idx * T + e0[e_idx], b_idx * T + e1[e_idx])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    labels = labels.reshape(B, T)
    return [np.unique(labels[b][selected[b]], return_counts=True)[1] for b in range(B)]


@dataclass(frozen=True)
class ReadabilityRule:
    """A build rule that refuses patterns a tactile sensor cannot read (docs/library.md).

    Attributes
    ----------
    min_piece_triangles : int
        Every edge-connected piece has at least this many triangles (1 = off; 2 refuses isolated
        triangles and triangles joined to the rest only at a corner).
    min_feature_mm : float
        Every piece holds a disc of this radius, mm (0 = off; see ``min_piece_inradius_mm``).
    """

    min_piece_triangles: int = 1
    min_feature_mm: float = 0.0

    @property
    def active(self) -> bool:
        return self.min_piece_triangles > 1 or self.min_feature_mm > 0

    def spec(self) -> dict:
        return {"min_piece_triangles": int(self.min_piece_triangles),
                "min_feature_mm": float(self.min_feature_mm),
                "feature_mm_per_px": FEATURE_MM_PER_PX}

    def admits(self, grid: TriangleGrid, selected: np.ndarray) -> np.ndarray:
        """(B,) bool: which of the (B, T) candidate selections pass the rule."""
        selected = np.asarray(selected, dtype=bool)
        out = np.ones(len(selected), dtype=bool)
        if not self.active or len(selected) == 0:
            return out
        sizes = piece_sizes(grid, selected)
        out &= np.array([s.min() >= self.min_piece_triangles for s in sizes])
        if self.min_feature_mm > 0:
            for b in np.nonzero(out)[0]:
                idx = np.nonzero(selected[b])[0]
                labels = piece_labels(grid, idx)
                out[b] = all(_piece_inradius_mm(grid, tuple(idx[labels == k])) >= self.min_feature_mm
                             for k in range(labels.max() + 1))
        return out


_INRADIUS_CACHE: dict = {}


def _piece_inradius_mm(grid: TriangleGrid, piece: tuple[int, ...]) -> float:
    """Largest disc inside one piece of grid triangles (cached: pieces recur across candidates)."""
    key = (grid.rows, grid.cols, grid.size_mm, piece)
    r = _INRADIUS_CACHE.get(key)
    if r is None:
        tris, shape = _canvas(grid.triangles_mm[list(piece)], FEATURE_MM_PER_PX)
        r = _inradius_mm(rasterize_mask(tris, FEATURE_MM_PER_PX, shape), FEATURE_MM_PER_PX)
        if len(_INRADIUS_CACHE) < 200_000:
            _INRADIUS_CACHE[key] = r
    return r


def library_features(library, thin_area: bool = True) -> pd.DataFrame:  # noqa: F821
    """One row of features per pattern of a library (``pattern_id`` first): ~3 ms per pattern,
    ~0.1 ms without ``thin_area_fraction`` (``thin_area=False``)."""
    import pandas as pd

    grid = library.grid
    rows = []
    probe = FEATURE_PROBE_MM if thin_area else None
    for p in library.patterns:
        f = pattern_features(grid, p.meta["triangle_index"], p.triangles_mm, probe_mm=probe)
        rows.append({"pattern_id": int(p.pattern_id),
                     "achieved_connectivity": int(p.meta["achieved_connectivity"]), **f.as_dict()})
    return pd.DataFrame(rows)
