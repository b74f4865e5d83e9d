"""Identification by IoU loss against library masks, with precise alignment (paper §III-A).

The paper's loss is L = min_j (1 - |I n P_j| / |I u P_j|) between the imprint mask I and each library
mask P_j, the library masks dilated by an elliptical structuring element (the gel rounds the
corners). Two patterns of the library can overlap ~90 % when only their centroids are aligned, so
the alignment before the IoU must be precise: here the pattern is placed by the centroid (the
paper's step), turned by the angle that best correlates the two polar profiles, then refined by a
sub-pixel pattern search in (x, y, theta) on the exact IoU.

Speed for large libraries comes from a :class:`LibraryIndex` precomputed once per library version and
pixel pitch (and cached on disk): every pattern's dilated mask is summarised by a rotation-invariant
descriptor (magnitudes of the angular Fourier series of its polar profile around the centroid,
projected on the library's principal components). A frame is compared with all descriptors in one
matrix product; only the ``shortlist`` nearest patterns get the exact, aligned IoU.

The open-set decision uses the library's own separability: ``nn_loss[j]``, the smallest best-aligned
IoU loss between pattern j and any other pattern (j's imprint against the other's model, or the
other's imprint against j's), computed with the same code (see
:func:`LibraryIndex.separability` and :mod:`tacpat.perception.pipeline`).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from contextlib import nullcontext
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

import cv2
import numba
import numpy as np

from tacpat.atomic import atomic_save_npz
from tacpat.coordinates import mm_from_px, rotation_2d
from tacpat.errors import TacpatError
from tacpat.pattern import Pattern, rasterize_mask

CACHE_FORMAT = 10  # bump when the cached arrays change meaning (10: separability by the wider refinement)
# Sub-pixel offsets (px) at which the library's separability is measured, the minimum kept.
SEPARABILITY_PHASES_PX = ((0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5))
N_PHASE_HARMONICS = 16  # angular harmonics kept with their phase, to estimate the rotation


@dataclass(frozen=True)
class IndexParams:
    """How library masks are drawn and summarised (part of the cache key).

    Attributes
    ----------
    dilate_mm : float
        Radius of the elliptical (here circular) structuring element that dilates library masks.
    ring_mm : float
        Radial step of the polar profile.
    n_rings : int
        Number of rings (ring_mm * n_rings must cover the pattern plus dilation).
    n_angles : int
        Angular samples per ring.
    n_components : int
        Principal components kept of the descriptor.
    edge_band_mm : float
        Tolerance of the imprint's outline: within this distance of a pattern's edge, neither a
        missing nor an extra imprint pixel counts (0: the paper's plain IoU). The gel, the optics and
        the reconstruction move the outline by about a pixel either way (docs/perception.md).
    min_feature_mm : float
        Pattern features narrower than this (thin slivers, sharp corners, a lone small triangle)
        may not imprint: the gel hardly enters a narrow recess. Their absence from the imprint does
        not count against the pattern; likewise narrow gaps of face between recesses may read as
        recess. 0: every pattern pixel must imprint.
    min_sure_piece_mm2 : float
        A separate piece of what surely imprints smaller than this (a lone grid triangle, shrunk
        and opened) is only possible: the gel enters it in some grasps and not at all in others
        (measured: of 51 such pieces of 0.3-0.6 mm2 in 80 default grasps, 47 % not imprinted at
        all; every piece of 0.6 mm2 or more fully). Counted as sure, a pattern whose lone triangle
        did not imprint lost to its twin without one (pattern 450 read as 1057). 0: off.
    """

    dilate_mm: float = 0.0
    ring_mm: float = 0.25
    n_rings: int = 22
    n_angles: int = 64
    n_components: int = 40
    edge_band_mm: float = 0.0
    min_feature_mm: float = 0.0
    min_sure_piece_mm2: float = 0.0

    def dilate_px(self, mm_per_px: float) -> int:
        return round(self.dilate_mm / mm_per_px)


@dataclass(frozen=True)
class ImprintModel:
    """What an imprint of a pattern must and may show, as polygons offset from the pattern's.

    ``sure``: the pattern shrunk by the edge band and opened by half the minimum feature (what is
    left is wide enough for the gel to enter, away from the outline). ``possible``: the pattern
    closed by half the minimum feature and grown by the band. Between the two, neither presence
    nor absence counts. The loss of an imprint I against pattern P is
    ``1 - |I & sure| / (|sure| + |I - possible|)``: the share of the sure pattern that did not
    imprint, with imprint where no pattern can be counted against it. With a zero band and feature
    it is the paper's IoU loss. Offsets are exact (Clipper, through manifold3d), in mm, so the
    model does not depend on the pixel grid; discs are rotation invariant, so the polygons are
    computed once per pattern, tabulated once (:class:`ImprintLut`) and placed like its triangles.
    """

    band_mm: float
    feature_radius_mm: float
    min_sure_piece_mm2: float = 0.0

    @classmethod
    def of(cls, params: IndexParams) -> ImprintModel:
        return cls(float(params.edge_band_mm), 0.5 * float(params.min_feature_mm),
                   float(params.min_sure_piece_mm2))

    @property
    def plain(self) -> bool:
        return self.band_mm <= 0 and self.feature_radius_mm <= 0

    def polygons(self, triangles_mm: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """(sure, possible): lists of closed contours (K, 2) mm in the pattern frame (holes included)."""
        from manifold3d import CrossSection, FillRule, JoinType

        tris = [np.asarray(t, float) for t in triangles_mm]
        shape = CrossSection(tris, FillRule.NonZero)
        r, b = self.feature_radius_mm, self.band_mm

        def offset(cs, delta):
            return cs.offset(delta, JoinType.Round, 2.0, 48) if delta != 0 else cs

        sure = offset(offset(shape, -(r + b)), r)
        if self.min_sure_piece_mm2 > 0:
            # a lone small piece may or may not imprint: only possible (IndexParams.min_sure_piece_mm2)
            sure = CrossSection.compose([p for p in sure.decompose() if p.area() >= self.min_sure_piece_mm2])
        possible = offset(offset(shape, r + b), -r)
        return ([np.asarray(c, float) for c in sure.to_polygons()],
                [np.asarray(c, float) for c in possible.to_polygons()])


# Lookup cells per sensor pixel of the imprint model's table, and the fine raster it is made from.
LUT_CELLS_PER_PX = 4
_LUT_FINE = 2  # fine raster pixels per lookup cell
# L1 growth, fine pixels, on top of fillPoly's own outline (half a fine pixel): 3.5 / 8 px in all. Against
# the polygons drawn per pose, the mean loss differs by +0.0001 with 3 and by -0.0013 with 4 (320
# (imprint, pattern, pose) triples on simulator frames, docs/perception.md).
_LUT_GROW_FINE = 3
LUT_CACHE_PATTERNS = 4096  # unpacked lookup tables kept in memory per index (LibraryIndex.imprint_lut)
_CELLS_PER_BYTE = 4  # the pool holds the 2-bit cell codes packed, 4 to a byte (cell k at bits 2 (k % 4))


@dataclass(frozen=True)
class ImprintLut:
    """A pattern's imprint model as a lookup table in the pattern frame (the scorer's hot loop).

    ``cells`` (H, W) uint8: bit 0 set where the sure polygon is, bit 1 where the possible one is,
    cell (i, j) at pattern-frame point ``origin_mm + (j, i) * step_mm``; at least a pixel of empty
    cells on every side, so a clipped index reads "outside". A sensor pixel is taken to be in a
    polygon when its centre falls in a set cell. The table holds each polygon grown by about half a
    pixel in the L1 norm, which is what OpenCV's ``fillPoly`` does (the scanline fill plus the
    Bresenham outline: measured on squares and diamonds), so the loss keeps the meaning it had when
    the polygons were drawn per pose (docs/perception.md, speed).
    ``sure_px``: the sure polygon's expected pixel count (its grown area in px^2).
    """

    cells: np.ndarray
    origin_mm: tuple[float, float]
    step_mm: float
    sure_px: float

    @classmethod
    def of(cls, sure: list[np.ndarray], possible: list[np.ndarray], mm_per_px: float) -> ImprintLut:
        step = mm_per_px / LUT_CELLS_PER_PX
        fine_step = step / _LUT_FINE
        grow_fine = _LUT_GROW_FINE
        contours = list(sure) + list(possible)
        pts = np.concatenate(contours) if contours else np.zeros((1, 2))
        pad = 1.5 * mm_per_px
        lo = pts.min(axis=0) - pad
        w = int(np.ceil((pts.max(axis=0)[0] + pad - lo[0]) / step)) + 1
        h = int(np.ceil((pts.max(axis=0)[1] + pad - lo[1]) / step)) + 1
        cells = np.zeros((h, w), np.uint8)
        sure_px = 0.0
        for bit, polys in ((1, sure), (2, possible)):
            if not len(polys):
                continue
            fine = np.zeros((h * _LUT_FINE, w * _LUT_FINE), np.uint8)
            # fine pixel centre k <-> pattern-frame lo - step / 2 + (k + 0.5) * fine_step
            fixed = [np.round(((np.asarray(c, float) - lo + step / 2) / fine_step - 0.5) * 256).astype(np.int32)
                     for c in polys]
            cv2.fillPoly(fine, fixed, 1, lineType=cv2.LINE_8, shift=8)
            dist = cv2.distanceTransform((fine == 0).view(np.uint8), cv2.DIST_L1, 3)
            grown = (dist <= grow_fine).astype(np.float32)
            inside = cv2.resize(grown, (w, h), interpolation=cv2.INTER_AREA) >= 0.5
            cells[inside] |= bit
            if bit == 1:
                sure_px = float(inside.sum()) / LUT_CELLS_PER_PX ** 2
        return cls(cells, (float(lo[0]), float(lo[1])), float(step), sure_px)

    @cached_property
    def sure_box_mm(self) -> np.ndarray:
        """(4, 2) corners, pattern-frame mm, of the box around the sure cells."""
        sure = (self.cells & 1).astype(bool)
        i, j = np.flatnonzero(sure.any(axis=1)), np.flatnonzero(sure.any(axis=0))  # rows, columns with sure cells
        if i.size == 0:
            return np.zeros((4, 2))
        x0, x1 = self.origin_mm[0] + (j[0] - 0.5) * self.step_mm, self.origin_mm[0] + (j[-1] + 0.5) * self.step_mm
        y0, y1 = self.origin_mm[1] + (i[0] - 0.5) * self.step_mm, self.origin_mm[1] + (i[-1] + 0.5) * self.step_mm
        return np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])

    @property
    def geometry(self) -> tuple[float, float, int, int]:
        """(origin x mm, origin y mm, rows, columns): where the table sits in the pattern frame."""
        return self.origin_mm[0], self.origin_mm[1], self.cells.shape[0], self.cells.shape[1]

    def place(self, mm_per_px: float, shape_hw: tuple[int, int], x_mm: float, y_mm: float, theta_deg: float,
              bit: int = 1) -> np.ndarray:
        """(H, W) bool image (sensor-frame convention): pixels whose centre falls in a ``bit`` cell."""
        h, w = shape_hw
        v, u = np.mgrid[0:h, 0:w]
        uv_mm = mm_from_px(np.stack([u.ravel(), v.ravel()], axis=1).astype(float), shape_hw, mm_per_px)
        idx = _cell_indices(uv_mm.T.astype(np.float32), self.step_mm, self.geometry, np.array([x_mm], float),
                            np.array([y_mm], float), np.array([theta_deg], float))[0]
        return (self.cells.ravel()[idx] & bit).astype(bool).reshape(h, w)


def pack_cells(cells: np.ndarray) -> np.ndarray:
    """A table's 2-bit cell codes, row-major, 4 to a byte (zero-padded to a whole byte)."""
    flat = cells.ravel()
    n = -(-flat.size // _CELLS_PER_BYTE) * _CELLS_PER_BYTE
    c = np.zeros(n, np.uint8)
    c[:flat.size] = flat
    c = c.reshape(-1, _CELLS_PER_BYTE)
    return c[:, 0] | (c[:, 1] << 2) | (c[:, 2] << 4) | (c[:, 3] << 6)


def unpack_cells(packed: np.ndarray, shape_hw: tuple[int, int]) -> np.ndarray:
    """The (H, W) uint8 cell codes :func:`pack_cells` packed."""
    out = np.empty((packed.size, _CELLS_PER_BYTE), np.uint8)
    for k in range(_CELLS_PER_BYTE):
        out[:, k] = (packed >> (2 * k)) & 3
    h, w = shape_hw
    return out.ravel()[:h * w].reshape(h, w)


def _cell_maps(step_mm: float, geometry: tuple, x_mm: np.ndarray, y_mm: np.ndarray,
               theta_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """How B placed tables map sensor points to cells: ``(a, off, hi, widths)``.

    Row 2k of ``a`` (2B, 2) float32 and ``off`` (2B,) float32 give pose k's cell column of a point
    (u, v) mm, ``a[2k, 0] u + a[2k, 1] v + off[2k]`` (row 2k + 1: its cell row), +0.5 so that
    truncation gives the nearest cell; ``hi`` (2B,) float32 the last column / row, to which the
    argument is clipped (the table's empty border); ``widths`` (B,) int32 the tables' columns.
    ``geometry``: (origin x mm, origin y mm, rows, columns) (:attr:`ImprintLut.geometry`), scalars
    for one table placed at all B poses, or (B,) arrays for B tables, one pose each; the cell pitch
    ``step_mm`` is the same for every table of an index. Sensor point s is pattern point
    R(-theta) (s - (x, y)).
    """
    t = np.deg2rad(theta_deg)
    c, s_ = np.cos(t) / step_mm, np.sin(t) / step_mm
    ox, oy, h, w = geometry
    b = t.size
    a = np.empty((2 * b, 2), np.float32)  # rows: column j of pose k, then row i of pose k
    a[0::2, 0], a[0::2, 1], a[1::2, 0], a[1::2, 1] = c, s_, -s_, c
    off = np.empty(2 * b, np.float32)
    off[0::2] = -(c * x_mm + s_ * y_mm) - np.divide(ox, step_mm) + 0.5
    off[1::2] = s_ * x_mm - c * y_mm - np.divide(oy, step_mm) + 0.5
    hi = np.empty(2 * b, np.float32)
    hi[0::2], hi[1::2] = np.subtract(w, 1), np.subtract(h, 1)
    widths = np.empty(b, np.int32)
    widths[:] = w
    return a, off, hi, widths


def _cell_indices(uv_mm: np.ndarray, step_mm: float, geometry: tuple, x_mm: np.ndarray, y_mm: np.ndarray,
                  theta_deg: np.ndarray) -> np.ndarray:
    """Flat cell indices (B, N) int32 of sensor points ``uv_mm`` (2, N) float32 for B placed tables
    (:func:`_cell_maps`): the nearest cell, clipped to the table's empty border. The scorer's hot
    loop counts the same cells without the (B, N) arrays (:func:`_code_counts`)."""
    a, off, hi, widths = _cell_maps(step_mm, geometry, x_mm, y_mm, theta_deg)
    ji = a[:, :1] * uv_mm[0]
    ji += a[:, 1:] * uv_mm[1]
    ji += off[:, None]
    np.maximum(ji, 0, out=ji)
    np.minimum(ji, hi[:, None], out=ji)
    ji = ji.astype(np.int32)
    return ji[1::2] * widths[:, None] + ji[0::2]


@numba.njit(cache=True, nogil=True)
def _code_counts(u: np.ndarray, v: np.ndarray, step_mm: float, cos_t: np.ndarray, sin_t: np.ndarray,
                 x_mm: np.ndarray, y_mm: np.ndarray, geometry: np.ndarray, table: np.ndarray,
                 start: np.ndarray, packed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per pose, how many of the sensor points (u, v) (N,) float32 mm fall in a sure cell (code
    bit 0) and in a possible one (bit 1): two (B,) int64 counts.

    Pose k: the table turned by theta_k (``cos_t``, ``sin_t``: its cosine and sine) and moved to
    (``x_mm``, ``y_mm``); ``geometry`` (1 or B, 4) float64: the table's (origin x mm, origin y mm,
    rows, columns), one for every pose or one per pose. ``table``: one table's codes (flat uint8,
    ``start`` zeros), or with ``packed`` the index's pool, four 2-bit codes a byte, pose k's table
    from code ``start[k]``. The cells are those of :func:`_cell_indices`, to the bit: the same
    float64 coefficients rounded to float32, the same float32 products and sums in the same
    order, the same clip and truncation (tested). Compiled (Numba) and fused: the NumPy version made
    about ten passes over (2 B, N) float32 arrays per call, and memory, not calls, was its cost.
    """
    n_poses = x_mm.size
    sure = np.zeros(n_poses, np.int64)
    possible = np.zeros(n_poses, np.int64)
    zero = np.float32(0.0)
    for k in range(n_poses):
        g = k if geometry.shape[0] > 1 else 0
        ox, oy, rows, cols = geometry[g, 0], geometry[g, 1], geometry[g, 2], geometry[g, 3]
        c, s_ = cos_t[k] / step_mm, sin_t[k] / step_mm
        # as in _cell_maps: +0.5, so that truncation gives the nearest cell
        a_ju, a_jv = np.float32(c), np.float32(s_)
        a_iu, a_iv = np.float32(-s_), np.float32(c)
        off_j = np.float32(-(c * x_mm[k] + s_ * y_mm[k]) - ox / step_mm + 0.5)
        off_i = np.float32(s_ * x_mm[k] - c * y_mm[k] - oy / step_mm + 0.5)
        hi_j, hi_i = np.float32(cols - 1), np.float32(rows - 1)
        width = np.int64(cols)
        n_sure = 0
        n_possible = 0
        for p in range(u.size):
            j = a_ju * u[p]
            j = j + a_jv * v[p]
            j = j + off_j
            j = min(max(j, zero), hi_j)
            i = a_iu * u[p]
            i = i + a_iv * v[p]
            i = i + off_i
            i = min(max(i, zero), hi_i)
            cell = np.int64(np.int32(i)) * width + np.int64(np.int32(j))
            if packed:
                q = cell + start[k]
                code = (table[q >> 2] >> ((q & 3) << 1)) & 3
            else:
                code = table[cell]
            n_sure += code & 1
            n_possible += code >> 1
        sure[k] = n_sure
        possible[k] = n_possible
    return sure, possible


def structuring_element(radius_px: int) -> np.ndarray | None:
    """OpenCV elliptical structuring element of the given radius (None for radius 0)."""
    if radius_px <= 0:
        return None
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


def library_mask(triangles_mm: np.ndarray, mm_per_px: float, shape_hw: tuple[int, int],
                 x_mm: float, y_mm: float, theta_deg: float, kernel: np.ndarray | None) -> np.ndarray:
    """Dilated library mask (H, W) bool of a pattern at a pose (ROI-centred sensor convention)."""
    m = rasterize_mask(triangles_mm, mm_per_px, shape_hw, x_mm, y_mm, theta_deg)
    if kernel is None:
        return m
    return cv2.dilate(m.view(np.uint8), kernel).view(bool)


def polar_profile(mask: np.ndarray, centre_uv: np.ndarray, mm_per_px: float,
                  params: IndexParams) -> np.ndarray:
    """(n_rings, n_angles) float32: the mask, smoothed, sampled on rings around ``centre_uv`` (px).

    Angle a_k = 2 pi k / n_angles measured from +x towards +y, as in :func:`tacpat.coordinates.rotation_2d`,
    so a pattern turned by theta shifts its profile by theta along the angle axis.
    """
    sigma_px = max(0.5, 0.5 * params.ring_mm / mm_per_px)
    soft = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), sigma_px)
    r_px = (np.arange(params.n_rings) + 0.5) * params.ring_mm / mm_per_px
    a = 2 * np.pi * np.arange(params.n_angles) / params.n_angles
    map_u = (centre_uv[0] + r_px[:, None] * np.cos(a)[None, :]).astype(np.float32)
    map_v = (centre_uv[1] + r_px[:, None] * np.sin(a)[None, :]).astype(np.float32)
    return cv2.remap(soft, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _raw_descriptor(profile: np.ndarray) -> np.ndarray:
    """Rotation-invariant: magnitudes of the angular Fourier series of each ring."""
    return np.abs(np.fft.rfft(profile, axis=1)).ravel().astype(np.float32) / profile.shape[1]


def mask_centroid_uv(mask: np.ndarray) -> np.ndarray:
    """(u, v) centroid of a mask (bool or 0/1) or of a weight image (float), px."""
    if mask.dtype == bool:
        # 0/1 values: the plain moments are the binary ones, and 2-3x faster (measured, 157 x 157)
        m = cv2.moments(mask.view(np.uint8), binaryImage=False)
    else:
        m = cv2.moments(mask, binaryImage=mask.dtype == np.uint8)
    if m["m00"] == 0:
        raise TacpatError("empty mask has no centroid")
    return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])


@dataclass
class LibraryIndex:
    """Per (library version, mm_per_px, params): what identification needs, precomputed.

    Attributes
    ----------
    pattern_ids : (P,) int64
    triangles_mm : list of (N, 3, 2) float arrays, in the order of ``pattern_ids``
    area_px : (P,) float32, area of each dilated mask, px
    centroid_mm : (P, 2) float32, centroid of each dilated mask in the pattern frame, mm
    radius_mm : float, largest distance of a vertex from a pattern origin
    descriptors : (P, n_components) float32, projected rotation-invariant descriptors
    pca_mean, pca_basis : the projection (raw descriptor - mean) @ basis
    harmonics : (P, n_rings, N_PHASE_HARMONICS) complex64, angular Fourier coefficients 1..16 of
        each polar profile (with phase): the rotation is their circular cross-correlation
    nn_loss, nn_id : (P,) separability, NaN until :meth:`separability` ran
    """

    pattern_ids: np.ndarray
    triangles_mm: list
    area_px: np.ndarray
    centroid_mm: np.ndarray
    radius_mm: float
    descriptors: np.ndarray
    pca_mean: np.ndarray
    pca_basis: np.ndarray
    harmonics: np.ndarray
    mm_per_px: float
    params: IndexParams
    version: str
    nn_loss: np.ndarray = field(default=None)  # type: ignore[assignment]
    nn_id: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        n = len(self.pattern_ids)
        if self.nn_loss is None:
            self.nn_loss = np.full(n, np.nan, np.float32)
        if self.nn_id is None:
            self.nn_id = np.full(n, -1, np.int64)
        self._row = {int(p): i for i, p in enumerate(self.pattern_ids)}
        self.kernel = structuring_element(self.params.dilate_px(self.mm_per_px))
        self.model = ImprintModel.of(self.params)
        self._imprint_polys: dict[int, tuple[list, list]] = {}
        self._luts: OrderedDict[int, ImprintLut] = OrderedDict()  # least recently used first
        # every table in one flat array of packed cell codes (:func:`pack_cells`; row r's cells
        # from cell lut_offset[r], a multiple of 4): one gather scores many patterns at once, and
        # 100,000 patterns' tables fit in memory (~2.4 GB; unpacked 4x that)
        self.lut_pool: np.ndarray | None = None
        self.lut_offset: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.pattern_ids)

    def rows(self, ids) -> np.ndarray:
        """Row numbers of pattern ids; unknown ids are a TacpatError."""
        missing = [int(i) for i in ids if int(i) not in self._row]
        if missing:
            raise TacpatError(f"candidate pattern id(s) {missing[:10]} are not in library "
                              f"{self.version}; pass ids from the library (tacpat library ...)")
        return np.array([self._row[int(i)] for i in ids], dtype=np.int64)

    def imprint_polygons(self, row: int) -> tuple[list, list]:
        """(sure, possible) contours of pattern ``row`` (:class:`ImprintModel`), computed once."""
        polys = self._imprint_polys.get(int(row))
        if polys is None:
            polys = self.model.polygons(self.triangles_mm[int(row)])
            self._imprint_polys[int(row)] = polys
        return polys

    def imprint_lut(self, row: int) -> ImprintLut:
        """Pattern ``row``'s imprint model as a lookup table (:class:`ImprintLut`): unpacked from the
        pool, or made from its polygons if there is no pool.

        At most ``LUT_CACHE_PATTERNS`` unpacked tables are kept (~97 kB each at 0.0634 mm/px), the
        recently used ones.
        """
        lut = self._luts.get(int(row))
        if lut is None:
            if self.lut_pool is not None:
                ox, oy, hh, ww, sure_px = (g[int(row)] for g in self._lut_geometry)
                start = int(self.lut_offset[int(row)]) // _CELLS_PER_BYTE
                packed = self.lut_pool[start:start + -(-int(hh * ww) // _CELLS_PER_BYTE)]
                lut = ImprintLut(unpack_cells(packed, (int(hh), int(ww))), (float(ox), float(oy)),
                                 self._lut_step_mm, float(sure_px))
            else:
                lut = ImprintLut.of(*self.imprint_polygons(row), self.mm_per_px)
            self._luts[int(row)] = lut
            while len(self._luts) > LUT_CACHE_PATTERNS:
                self._luts.popitem(last=False)
        else:
            self._luts.move_to_end(int(row))
        return lut

    def pool_luts(self) -> bool:
        """Put every pattern's table into :attr:`lut_pool` (made if missing). True if the pool exists
        (not for the plain model, which has no tables)."""
        if self.lut_pool is None and not self.model.plain:
            luts = [ImprintLut.of(*self.imprint_polygons(r), self.mm_per_px) if r not in self._luts
                    else self._luts[r] for r in range(len(self))]
            self._set_pool(np.concatenate([pack_cells(lut.cells) for lut in luts]),
                           np.array([lut.cells.shape for lut in luts], np.int64),
                           np.array([lut.origin_mm for lut in luts], float), np.array([lut.sure_px for lut in luts]),
                           luts[0].step_mm)
        return self.lut_pool is not None

    def _set_pool(self, packed: np.ndarray, shapes: np.ndarray, origins: np.ndarray, sure_px: np.ndarray,
                  step_mm: float) -> None:
        n_cells = shapes[:, 0] * shapes[:, 1]
        whole = -(-n_cells // _CELLS_PER_BYTE) * _CELLS_PER_BYTE  # each table starts on a byte
        offset = np.concatenate([[0], np.cumsum(whole)]).astype(np.int64)
        if packed.dtype != np.uint8 or packed.size * _CELLS_PER_BYTE != offset[-1]:
            raise ValueError(f"lookup-table pool of {packed.size} bytes does not hold tables of {offset[-1]} cells")
        self._luts.clear()
        self.lut_pool, self.lut_offset = packed, offset[:-1]
        self._lut_step_mm = float(step_mm)
        self._lut_geometry = (origins[:, 0], origins[:, 1], shapes[:, 0], shapes[:, 1], np.asarray(sure_px, float))
        self._lut_geometry_array = np.column_stack([origins, shapes]).astype(float)

    def lut_geometry_rows(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), 4) float64: the tables' (origin x mm, origin y mm, rows, columns) (:func:`_code_counts`)."""
        return self._lut_geometry_array[rows]

    def sure_mask(self, row: int, shape_hw: tuple[int, int], x_mm: float, y_mm: float,
                  theta_deg: float) -> np.ndarray:
        """(H, W) bool: what pattern ``row`` at a pose surely imprints (the mask itself if plain)."""
        if self.model.plain:
            return library_mask(self.triangles_mm[row], self.mm_per_px, shape_hw, x_mm, y_mm, theta_deg,
                                self.kernel)
        return self.imprint_lut(row).place(self.mm_per_px, shape_hw, x_mm, y_mm, theta_deg)

    def describe(self, profile: np.ndarray) -> np.ndarray:
        return (_raw_descriptor(profile) - self.pca_mean) @ self.pca_basis

    @cached_property
    def _descriptor_sq(self) -> np.ndarray:
        return np.einsum("ij,ij->i", self.descriptors.astype(np.float64), self.descriptors.astype(np.float64))

    def descriptor_distances(self, d: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Squared distances from descriptor ``d`` to those of ``rows`` (None: every pattern).

        As |a|^2 - 2 a.d + |d|^2 with the |a|^2 kept: one pass over the descriptors, no (P, n)
        difference array (at 100,000 patterns the difference took ~10 ms a frame)."""
        a = self.descriptors if rows is None else self.descriptors[rows]
        sq = self._descriptor_sq if rows is None else self._descriptor_sq[rows]
        d = np.asarray(d, np.float64)
        return sq - 2.0 * (a @ d.astype(np.float32)).astype(np.float64) + float(d @ d)

    @property
    def has_separability(self) -> bool:
        return bool(np.isfinite(self.nn_loss).all())

    # ----------------------------------------------------------------------------- separability
    def separability(self, progress=None, rows: np.ndarray | None = None,
                     rank: RankParams | None = None) -> None:
        """Fill ``nn_loss``/``nn_id``: each pattern's separation from its closest other pattern, both ways.

        What pattern j surely imprints, drawn at each of :data:`SEPARABILITY_PHASES_PX` in a
        frame-sized image, is identified against the library with the same shortlist and alignment
        as a real frame; the smallest loss is kept, so the separation does not depend on a lucky
        pixel grid (v1's 1031 against 975 measured 0.0007-0.028 over eight random sub-pixel poses).
        The loss is not symmetric (j's imprint against k's model is not k's against j's), and what
        protects a winner k from being read for its neighbour j's imprint is j's imprint against
        k: so every refined rival in j's ranking also lowers that rival's separation.
        """
        rows = np.arange(len(self)) if rows is None else rows
        size = int(np.ceil(2 * (self.radius_mm + 1.0) / self.mm_per_px)) + 8
        for j in rows:
            for du, dv in SEPARABILITY_PHASES_PX:
                x, y = du * self.mm_per_px, dv * self.mm_per_px
                mask = self.sure_mask(j, (size, size), x, y, 0.0)
                if not mask.any():
                    mask = library_mask(self.triangles_mm[j], self.mm_per_px, (size, size), x, y, 0.0, self.kernel)
                stats: dict = {}
                ranked = rank_candidates(self, mask, np.ones_like(mask), None, rank or RankParams(), exclude_row=j,
                                         stats=stats)
                self._lower_separation(j, ranked[0].loss if ranked else 1.0, ranked[0].row if ranked else -1)
                for c in ranked[:stats.get("refined", 0)]:      # exact losses only
                    self._lower_separation(c.row, c.loss, j)
            if progress is not None:
                progress()

    def _lower_separation(self, row: int, loss: float, other_row: int) -> None:
        if not loss >= self.nn_loss[row]:          # NaN (not measured yet) or lower
            self.nn_loss[row] = loss
            self.nn_id[row] = self.pattern_ids[other_row] if other_row >= 0 else -1


# Libraries above this many patterns have their index built by one process per core (~15 ms a
# pattern: 100,000 take ~25 min on one core); smaller ones in this process (a pool costs ~1 s to start).
PARALLEL_BUILD_MIN_PATTERNS = 4096
_BUILD_CHUNK = 500  # patterns per task of a parallel build (the progress steps)


def _describe_patterns(triangles: list[np.ndarray], mm_per_px: float, params: IndexParams, size: int) -> dict:
    """What the index holds of each pattern (build_index's work, for a chunk of patterns)."""
    kernel = structuring_element(params.dilate_px(mm_per_px))
    model = ImprintModel.of(params)
    n = len(triangles)
    out = {"raw": np.empty((n, params.n_rings * (params.n_angles // 2 + 1)), np.float32),
           "harm": np.empty((n, params.n_rings, N_PHASE_HARMONICS), np.complex64),
           "area": np.empty(n, np.float32), "cent": np.empty((n, 2), np.float32), "packed": [],
           "shapes": np.zeros((n, 2), np.int64), "origins": np.zeros((n, 2)), "sure_px": np.zeros(n)}
    for i, tris in enumerate(triangles):
        m = library_mask(tris, mm_per_px, (size, size), 0.0, 0.0, 0.0, kernel)
        out["area"][i] = m.sum()
        # The expected imprint: the sure part always shows, the rest of the pattern about half the
        # time (narrow pieces the gel may not enter); its centroid and profile are what a frame gives.
        if model.plain:
            sure = m
        else:
            lut = ImprintLut.of(*model.polygons(tris), mm_per_px)
            out["packed"].append(pack_cells(lut.cells))
            out["shapes"][i], out["origins"][i], out["sure_px"][i] = lut.cells.shape, lut.origin_mm, lut.sure_px
            sure = lut.place(mm_per_px, (size, size), 0.0, 0.0, 0.0)
        expected = 0.5 * (m.astype(np.float32) + sure.astype(np.float32))
        c_uv = mask_centroid_uv(expected)
        out["cent"][i] = mm_from_px(c_uv, (size, size), mm_per_px)
        prof = polar_profile(expected, c_uv, mm_per_px, params)
        out["raw"][i] = _raw_descriptor(prof)
        out["harm"][i] = np.fft.rfft(prof, axis=1)[:, 1:N_PHASE_HARMONICS + 1]
    return out


def _describe_chunk(args: tuple) -> dict:
    return _describe_patterns(*args)


def build_index(patterns: list[Pattern], version: str, mm_per_px: float,
                params: IndexParams = IndexParams(), workers: int | None = None, progress=None) -> LibraryIndex:
    """Rasterise, dilate and describe every pattern (no separability yet).

    ``workers``: processes (default: one per core above :data:`PARALLEL_BUILD_MIN_PATTERNS`
    patterns, else 1; a daemonic process, such as a pool's worker, builds alone). ``progress(done,
    total)``: called as patterns are done.
    """
    import multiprocessing as mp
    import os

    if not patterns:
        raise TacpatError("the pattern library is empty; build it first (tacpat library build)")
    radius_mm = max(float(np.linalg.norm(p.triangles_mm.reshape(-1, 2), axis=1).max()) for p in patterns)
    if params.n_rings * params.ring_mm < radius_mm + params.dilate_mm:
        raise TacpatError(f"perception descriptor covers {params.n_rings * params.ring_mm} mm but patterns "
                          f"reach {radius_mm:.2f} mm; raise perception.n_rings")
    size = int(np.ceil(2 * (radius_mm + params.dilate_mm + params.ring_mm) / mm_per_px)) + 6
    n = len(patterns)
    triangles = [np.asarray(p.triangles_mm, float) for p in patterns]
    if workers is None:
        workers = (os.cpu_count() or 1) if n > PARALLEL_BUILD_MIN_PATTERNS else 1
    if mp.current_process().daemon:
        workers = 1
    tasks = [(triangles[i:i + _BUILD_CHUNK], mm_per_px, params, size) for i in range(0, n, _BUILD_CHUNK)]
    parts, done = [], 0
    ctx = mp.get_context("fork" if os.name == "posix" else "spawn")
    with ctx.Pool(min(int(workers), len(tasks))) if workers > 1 else nullcontext() as pool:
        for part in (pool.imap if pool is not None else map)(_describe_chunk, tasks):
            parts.append(part)
            done += len(part["area"])
            if progress is not None:
                progress(done, n)
    raw = np.concatenate([q["raw"] for q in parts])
    mean = raw.mean(axis=0)
    k = min(params.n_components, n, raw.shape[1])
    # Principal axes of the library's descriptors: the projection keeps the distances that matter.
    _, _, vt = np.linalg.svd(raw - mean, full_matrices=False)
    basis = vt[:k].T.astype(np.float32)
    index = LibraryIndex(np.array([p.pattern_id for p in patterns], np.int64), triangles,
                         np.concatenate([q["area"] for q in parts]), np.concatenate([q["cent"] for q in parts]),
                         radius_mm, ((raw - mean) @ basis).astype(np.float32), mean, basis,
                         np.concatenate([q["harm"] for q in parts]), float(mm_per_px), params, version)
    packed = [t for q in parts for t in q["packed"]]
    if packed:
        index._set_pool(np.concatenate(packed), np.concatenate([q["shapes"] for q in parts]),
                        np.concatenate([q["origins"] for q in parts]),
                        np.concatenate([q["sure_px"] for q in parts]), mm_per_px / LUT_CELLS_PER_PX)
    return index


# --------------------------------------------------------------------------------------- cache
def cache_key(version: str, mm_per_px: float, params: IndexParams) -> str:
    text = f"{CACHE_FORMAT}|{version}|{mm_per_px:.7f}|{params}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_index(index: LibraryIndex, path: Path) -> Path:
    """Write the index atomically as .npz."""
    tris = np.concatenate(index.triangles_mm).astype(np.float32)
    counts = np.array([len(t) for t in index.triangles_mm], np.int64)
    tables = {}
    if index.pool_luts():  # the imprint model's tables (seconds to make, mostly empty: compressed)
        ox, oy, hh, ww, sure_px = index._lut_geometry
        tables = {"lut_pool": index.lut_pool, "lut_shapes": np.column_stack([hh, ww]).astype(np.int64),
                  "lut_origins": np.column_stack([ox, oy]), "lut_sure_px": sure_px,
                  "lut_step_mm": index._lut_step_mm}
    return atomic_save_npz(
        path, compressed=True, **tables, pattern_ids=index.pattern_ids, tris=tris, counts=counts,
        area_px=index.area_px, centroid_mm=index.centroid_mm, radius_mm=index.radius_mm,
        descriptors=index.descriptors, pca_mean=index.pca_mean, pca_basis=index.pca_basis,
        harmonics=index.harmonics, mm_per_px=index.mm_per_px, version=np.str_(index.version),
        nn_loss=index.nn_loss, nn_id=index.nn_id,
        key=np.str_(cache_key(index.version, index.mm_per_px, index.params)))


def load_index(path: Path, version: str, mm_per_px: float, params: IndexParams) -> LibraryIndex | None:
    """The cached index if it matches (version, pitch, params), else None (a stale cache is ignored)."""
    try:
        with np.load(path, allow_pickle=False) as d:
            if str(d["key"]) != cache_key(version, mm_per_px, params):
                return None
            counts = d["counts"]
            tris = np.split(d["tris"].astype(float), np.cumsum(counts)[:-1])
            index = LibraryIndex(d["pattern_ids"], tris, d["area_px"], d["centroid_mm"], float(d["radius_mm"]),
                                 d["descriptors"], d["pca_mean"], d["pca_basis"], d["harmonics"],
                                 float(d["mm_per_px"]),
                                 params, str(d["version"]), d["nn_loss"].copy(), d["nn_id"].copy())
            if "lut_pool" in d.files:
                index._set_pool(d["lut_pool"], d["lut_shapes"], d["lut_origins"], d["lut_sure_px"],
                                float(d["lut_step_mm"]))
            return index
    except (OSError, KeyError, ValueError):
        return None


# ------------------------------------------------------------------------------ scoring a frame
@dataclass
class Candidate:
    """One library pattern aligned to the imprint."""

    row: int
    loss: float
    x_mm: float
    y_mm: float
    theta_deg: float
    refined: bool = False


class Scorer:
    """IoU loss of the imprint against a library pattern at a pose, on a crop around the imprint."""

    def __init__(self, index: LibraryIndex, mask: np.ndarray, window: np.ndarray, incomplete: bool = False):
        self.index = index
        self.incomplete = incomplete
        self.mm_per_px = index.mm_per_px
        h, w = mask.shape
        c_uv = mask_centroid_uv(mask)
        half = int(np.ceil((index.radius_mm + index.params.dilate_mm + 0.6) / self.mm_per_px)) + 3
        u0, v0 = round(c_uv[0]) - half, round(c_uv[1]) - half
        size = 2 * half + 1
        self.shape = (size, size)
        crop = np.zeros((size, size), bool)
        win = np.zeros((size, size), bool)
        us, vs = max(u0, 0), max(v0, 0)
        ue, ve = min(u0 + size, w), min(v0 + size, h)
        crop[vs - v0:ve - v0, us - u0:ue - u0] = mask[vs:ve, us:ue]
        win[vs - v0:ve - v0, us - u0:ue - u0] = window[vs:ve, us:ue]
        self.crop, self.win = crop, win
        self._crop_u8, self._win_u8 = crop.view(np.uint8), win.view(np.uint8)
        self._buf = np.zeros((size, size), np.uint8)
        self._half_px = (size - 1) / 2.0
        self.all_window = bool(win.all())
        self.n_outside = int(mask.sum() - crop.sum())  # imprint pixels beyond the crop count as union
        self.n_mask = int(mask.sum())
        self._n_crop = int(crop.sum())
        # Sensor-frame mm of the crop's centre: rasterize_mask centres its image there.
        self.centre_mm = mm_from_px(np.array([u0 + half, v0 + half], float), (h, w), self.mm_per_px)
        self.centroid_mm = mm_from_px(c_uv, (h, w), self.mm_per_px)
        self.centroid_uv_crop = c_uv - np.array([u0, v0])
        self.evals = 0
        self._near_imprint: dict[int, np.ndarray] = {}
        self._grid_mm = ((np.arange(size) - half) * self.mm_per_px).astype(np.float32)
        # Crop pixels as points relative to the crop's centre (mm), for the imprint model's tables.
        vi, ui = np.nonzero(crop)
        self._imprint_uv_mm = (np.stack([ui, vi]) - half).astype(np.float32) * np.float32(self.mm_per_px)
        vo, uo = np.nonzero(~win)
        self._unseen_uv_mm = (np.stack([uo, vo]) - half).astype(np.float32) * np.float32(self.mm_per_px)
        # every other pixel row and column, for ranking (coarse_losses)
        sub = ((ui % 2) == 0) & ((vi % 2) == 0)
        self._coarse_uv_mm = np.ascontiguousarray(self._imprint_uv_mm[:, sub])
        self._coarse_weight = float(ui.size) / max(int(sub.sum()), 1)
        sub_o = ((uo % 2) == 0) & ((vo % 2) == 0)
        self._coarse_unseen_uv_mm = np.ascontiguousarray(self._unseen_uv_mm[:, sub_o])
        self._coarse_unseen_weight = float(uo.size) / max(int(sub_o.sum()), 1)

    def losses(self, row: int, x_mm, y_mm, theta_deg, count: bool = True, exact: bool = True) -> np.ndarray:
        """Imprint-model losses of pattern ``row`` at B poses (arrays or scalars), in one pass: (B,).

        ``1 - |I & sure| / (|sure| + |I - possible|)`` (:class:`ImprintModel`): the imprint's pixels
        are looked up in the pattern's :class:`ImprintLut`; ``|sure|`` is the sure polygon's pixel
        count, less what falls outside the sensing window: counted at the pose (``exact``), or the
        polygon's expected count (its area; a few % off on grid-aligned edges, for the search).
        """
        x = np.atleast_1d(np.asarray(x_mm, float))
        y = np.atleast_1d(np.asarray(y_mm, float))
        t = np.atleast_1d(np.asarray(theta_deg, float))
        if count:
            self.evals += x.size
        return self._model_losses(self.index.imprint_lut(row), x, y, t, self._imprint_uv_mm,
                                  self._unseen_uv_mm, exact=exact)

    def row_losses(self, rows, x_mm, y_mm, theta_deg, coarse: bool = False) -> np.ndarray:
        """Imprint-model losses of several patterns, one pose each: (C,).

        ``coarse``: on every other pixel row and column of the imprint, counts scaled (a quarter of
        the work; it ranks candidates, the best are scored again in full). The sure polygon's
        expected count (see :meth:`losses`): these scores rank and start the refinement. The
        tables are read from the index's pool, in one gather.
        """
        self.evals += len(rows)
        self.index.pool_luts()
        args = (np.asarray(x_mm, float), np.asarray(y_mm, float), np.asarray(theta_deg, float))
        rows = np.asarray(rows, np.int64)
        if coarse:
            return self._model_losses(None, *args, self._coarse_uv_mm, self._coarse_unseen_uv_mm,
                                      self._coarse_weight, self._coarse_unseen_weight, rows=rows, exact=False)
        return self._model_losses(None, *args, self._imprint_uv_mm, self._unseen_uv_mm, rows=rows, exact=False)

    def _model_losses(self, lut: ImprintLut | None, x, y, t, imprint_uv, unseen_uv, weight: float = 1.0,
                      unseen_weight: float = 1.0, rows: np.ndarray | None = None, exact: bool = True) -> np.ndarray:
        """Losses at B poses of one table ``lut``, or (``lut`` None) of B pooled patterns ``rows``,
        one pose each (expected ``|sure|`` only)."""
        x = x - self.centre_mm[0]
        y = y - self.centre_mm[1]
        b = x.size
        index = self.index
        r = np.deg2rad(t)
        if rows is None:
            placed = (lut.step_mm, np.cos(r), np.sin(r), x, y, np.array([lut.geometry], float))
            table, start, packed = lut.cells.ravel(), np.zeros(b, np.int64), False
        else:
            if exact:
                raise ValueError("pooled losses count the expected |sure| only (exact=False)")
            placed = (index._lut_step_mm, np.cos(r), np.sin(r), x, y, index.lut_geometry_rows(rows))
            table, start, packed = index.lut_pool, index.lut_offset[rows].astype(np.int64), True
        # per pose, the imprint's pixels in sure (code bit 0) and in possible (bit 1)
        sure, possible = _code_counts(imprint_uv[0], imprint_uv[1], *placed, table, start, packed)
        hit = sure * weight
        in_possible = possible * weight
        if exact:  # |sure| as drawn at each pose (the expected count moves by a few % on grid-aligned edges)
            n_sure = self._sure_counts(lut, x, y, t)
        elif rows is not None:
            n_sure = index._lut_geometry[4][rows]
        else:
            n_sure = np.full(b, lut.sure_px)
        if not exact and unseen_uv.shape[1]:  # what the sensor could not see does not count
            unseen_sure, _ = _code_counts(unseen_uv[0], unseen_uv[1], *placed, table, start, packed)
            n_sure = n_sure - unseen_weight * unseen_sure
        denom = n_sure + (self._n_crop - in_possible + self.n_outside)
        # hit can exceed the expected sure count by a pixel or two (its raster at this pose): loss 0
        loss = 1.0 - hit / np.maximum(denom, 1e-9)
        return np.where(denom > 0, np.clip(loss, 0.0, 1.0), 1.0)

    def _sure_counts(self, lut: ImprintLut, x: np.ndarray, y: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(B,) sensor pixels in the sure polygon (and in the window) at B poses (crop-relative mm):
        the table looked up at every crop pixel of the box the poses place the polygon in."""
        r = np.deg2rad(t)[:, None]
        c, s_ = np.cos(r), np.sin(r)
        box = lut.sure_box_mm
        u = (box[:, 0] * c - box[:, 1] * s_ + x[:, None]) / self.mm_per_px + self._half_px
        v = (box[:, 0] * s_ + box[:, 1] * c + y[:, None]) / self.mm_per_px + self._half_px
        n = self.shape[0]
        u0, u1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())), n - 1)
        v0, v1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())), n - 1)
        if u1 < u0 or v1 < v0:
            return np.zeros(len(x))
        g = self._grid_mm
        uv = np.empty((2, v1 - v0 + 1, u1 - u0 + 1), np.float32)
        uv[0] = g[None, u0:u1 + 1]
        uv[1] = g[v0:v1 + 1, None]
        uv = uv.reshape(2, -1)
        if not self.all_window:  # what the sensor could not see does not count
            uv = np.ascontiguousarray(uv[:, self._win_u8[v0:v1 + 1, u0:u1 + 1].ravel().view(bool)])
        r = np.deg2rad(t)
        sure, _ = _code_counts(uv[0], uv[1], lut.step_mm, np.cos(r), np.sin(r), x, y, np.array([lut.geometry], float),
                               lut.cells.ravel(), np.zeros(len(x), np.int64), False)
        return sure

    def search_loss(self, row: int, x_mm: float, y_mm: float, theta_deg: float) -> float:
        """:meth:`loss` for ranking and search (the imprint model's expected ``|sure|``, see
        :meth:`losses`); the refined candidates are scored exactly."""
        if self.index.model.plain:
            return self.loss(row, x_mm, y_mm, theta_deg)
        return float(self.losses(row, x_mm, y_mm, theta_deg, exact=False)[0])

    def loss(self, row: int, x_mm: float, y_mm: float, theta_deg: float) -> float:
        """Loss of the imprint against pattern ``row`` at pose (x_mm, y_mm, theta_deg).

        The library's :class:`ImprintModel` (plain: the paper's IoU loss of the dilated mask).
        """
        self.evals += 1
        if not self.index.model.plain:
            return float(self.losses(row, x_mm, y_mm, theta_deg, count=False)[0])
        if self.index.kernel is not None:
            p = library_mask(self.index.triangles_mm[row], self.mm_per_px, self.shape, x_mm - self.centre_mm[0],
                             y_mm - self.centre_mm[1], theta_deg, self.index.kernel).view(np.uint8)
        else:
            # The hot loop: the same raster as tacpat.pattern.rasterize_mask (fillPoly,
            # 1/256 px vertices), drawn into a reused buffer, counted by OpenCV.
            t = np.deg2rad(theta_deg)
            c, s_ = np.cos(t), np.sin(t)
            pts = self.index.triangles_mm[row] @ np.array([[c, s_], [-s_, c]])
            pts += (x_mm - self.centre_mm[0], y_mm - self.centre_mm[1])
            pts *= 1.0 / self.mm_per_px
            pts += self._half_px
            p = self._buf
            p.fill(0)
            cv2.fillPoly(p, list(np.round(pts * 256.0).astype(np.int32)), 1, lineType=cv2.LINE_8, shift=8)
        if not self.all_window:
            p = cv2.bitwise_and(p, self._win_u8)  # pattern pixels the sensor could not see do not count
        inter = cv2.countNonZero(cv2.bitwise_and(p, self._crop_u8))
        union = cv2.countNonZero(cv2.bitwise_or(p, self._crop_u8)) + self.n_outside
        return 1.0 - inter / union if union else 1.0

    def initial_pose(self, row: int, theta_deg: float) -> tuple[float, float]:
        """Pattern origin that puts the dilated mask's centroid on the imprint's centroid."""
        off = rotation_2d(theta_deg) @ self.index.centroid_mm[row]
        return float(self.centroid_mm[0] - off[0]), float(self.centroid_mm[1] - off[1])

    def clipped_centroid_pose(self, row: int, theta_deg: float, x_mm: float, y_mm: float,
                              iterations: int = 4) -> tuple[float, float]:
        """Pattern origin whose dilated mask, clipped to the window, has the imprint's centroid.

        For a pattern partly outside the view the imprint's centroid is that of the visible part;
        a fixed-point iteration moves the pattern until its visible part has the same centroid.
        """
        for _ in range(iterations):
            p = library_mask(self.index.triangles_mm[row], self.mm_per_px, self.shape,
                             x_mm - self.centre_mm[0], y_mm - self.centre_mm[1], theta_deg, self.index.kernel)
            p &= self.win
            if not p.any():
                break
            d_px = self.centroid_uv_crop - mask_centroid_uv(p)
            x_mm, y_mm = x_mm + d_px[0] * self.mm_per_px, y_mm + d_px[1] * self.mm_per_px
            if np.hypot(*d_px) < 0.05:
                break
        return x_mm, y_mm

    def trimmed_centroid_pose(self, row: int, theta_deg: float, x_mm: float, y_mm: float,
                              iterations: int = 3, reach_mm: float = 0.3) -> tuple[float, float]:
        """Centroid alignment that ignores pieces present in only one of the two masks.

        An imprint can lose a faint piece (a small recess the gel hardly enters) or show only part
        of the pattern; the plain centroid then shifts the pattern off. Here only imprint pixels
        within ``reach_mm`` of the placed pattern, and pattern pixels within ``reach_mm`` of the
        imprint (and inside the window), are matched, a few times over.
        """
        k = np.ones((2 * int(np.ceil(reach_mm / self.mm_per_px)) + 1,) * 2, np.uint8)
        near_imprint = self._near_imprint.get(k.shape[0])  # the same for every candidate
        if near_imprint is None:
            near_imprint = self._near_imprint[k.shape[0]] = cv2.dilate(self.crop.view(np.uint8), k).view(bool)
        for _ in range(iterations):
            p = library_mask(self.index.triangles_mm[row], self.mm_per_px, self.shape,
                             x_mm - self.centre_mm[0], y_mm - self.centre_mm[1], theta_deg, self.index.kernel)
            p &= self.win
            p_near = p & near_imprint
            i_near = self.crop & cv2.dilate(p.view(np.uint8), k).view(bool)
            if not p_near.any() or not i_near.any():
                break
            d_px = mask_centroid_uv(i_near) - mask_centroid_uv(p_near)
            x_mm, y_mm = x_mm + d_px[0] * self.mm_per_px, y_mm + d_px[1] * self.mm_per_px
            if np.hypot(*d_px) < 0.05:
                break
        return x_mm, y_mm

    def pose_losses(self, row: int, poses: list[tuple[float, float, float]], exact: bool = True) -> list[float]:
        """:meth:`loss` at several poses of one pattern (one pass with the imprint model; see
        :meth:`losses` for ``exact``)."""
        if self.index.model.plain:
            return [self.loss(row, x, y, t) for x, y, t in poses]
        xs, ys, ts = (np.array(c, float) for c in zip(*poses))
        return self.losses(row, xs, ys, ts, exact=exact).tolist()

    def refine(self, cand: Candidate, step_px: float = 2.0, step_deg: float = 1.0,
               levels: int = 4) -> Candidate:
        """Pattern search on the IoU loss in (x, y, theta), halving the steps each level.

        With the imprint model the search runs on the loss with the sure polygon's expected pixel
        count (a quarter of the work) and the loss at the pose found is counted exactly.

        The search starts with steps of 2 px and 1 deg and ends at 0.25 px and 0.125 deg. On an
        imprint grown along one edge the centroid pose can be 3 px off, and the loss is a staircase
        of plateaus there (the imprint model's tolerance bands): steps of 0.5 px stalled on one.
        Measured on Table I's pattern 1,000,002 (the carved cube, its edge in view): 13 of 52 frames
        stalled at 0.05-0.10 where the true pose scored 0.01-0.07; starting at 2 px, 3 stayed above
        the acceptance 0.049 (docs/perception.md).
        """
        search = not self.index.model.plain
        x, y, t = cand.x_mm, cand.y_mm, cand.theta_deg
        best = self.pose_losses(cand.row, [(x, y, t)], exact=False)[0] if search else cand.loss
        # The polar correlation can miss the rotation by a few degrees on nearly symmetric
        # patterns: probe wider turns (re-centred) before the local search. The probes go in
        # order, each from the rotation the previous ones left: the ones after an improvement are
        # scored again from there.
        probes = [-2.0, -1.0, 1.0, 2.0]
        while probes:
            poses = [(*(self.initial_pose(cand.row, t + dt) if not self.incomplete else (x, y)), t + dt)
                     for dt in probes]
            losses = self.pose_losses(cand.row, poses, exact=not search)
            better = next((k for k, li in enumerate(losses) if li < best), None)
            if better is None:
                break
            best, (x, y, t) = losses[better], poses[better]
            probes = probes[better + 1:]
        s_mm, s_deg = step_px * self.mm_per_px, step_deg
        for _ in range(levels):
            for _ in range(8):
                moves = ((s_mm, 0, 0), (-s_mm, 0, 0), (0, s_mm, 0), (0, -s_mm, 0), (0, 0, s_deg), (0, 0, -s_deg))
                losses = self.pose_losses(cand.row, [(x + dx, y + dy, t + dt) for dx, dy, dt in moves],
                                          exact=not search)
                l_new, dx, dy, dt = min((li, *m) for li, m in zip(losses, moves))
                if l_new >= best:
                    break
                best, x, y, t = l_new, x + dx, y + dy, t + dt
            s_mm, s_deg = s_mm / 2, s_deg / 2
        if search:
            best = self.loss(cand.row, x, y, t)
        return Candidate(cand.row, best, x, y, t, refined=True)


@lru_cache(maxsize=8)
def _rotation_basis(max_theta_deg: float, n_harmonics: int) -> tuple[np.ndarray, np.ndarray]:
    grid_deg = np.arange(-max_theta_deg, max_theta_deg + 1e-9, 0.25)
    k = np.arange(1, n_harmonics + 1)
    return grid_deg, np.exp(1j * np.deg2rad(grid_deg)[None, :] * k[:, None])  # (K, G)


def _best_rotations_deg(harm_a: np.ndarray, harm_b: np.ndarray, max_theta_deg: float) -> np.ndarray:
    """Angles theta (deg) that turn each profile b onto profile a, within +-max_theta_deg.

    ``harm_a`` (n_rings, K) and ``harm_b`` (C, n_rings, K) are angular Fourier coefficients 1..K of
    polar profiles; their circular cross-correlation, evaluated on a 0.25 deg grid inside the
    allowed range and refined by a parabola through the peak, is highest at theta.
    """
    cross = np.einsum("rk,crk->ck", harm_a, np.conj(harm_b))  # (C, K)
    grid_deg, basis = _rotation_basis(float(max_theta_deg), cross.shape[1])
    corr = _real_product(cross.astype(basis.dtype), basis)  # (C, G)
    i = np.argmax(corr, axis=1)
    inner = (i > 0) & (i < corr.shape[1] - 1)
    ic = np.clip(i, 1, corr.shape[1] - 2)
    rows = np.arange(len(i))
    cm, c0, cp = corr[rows, ic - 1], corr[rows, ic], corr[rows, ic + 1]
    denom = cm - 2 * c0 + cp
    frac = np.where(inner & (denom < 0), 0.5 * (cm - cp) / np.where(denom < 0, denom, -1.0), 0.0)
    return grid_deg[i] + 0.25 * frac


@numba.njit(cache=True, nogil=True)
def _real_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Real part of the complex matrix product ``a @ b``, (C, K) x (K, G) -> (C, G) float64.

    Only the real part is formed, summed over k in order: the very figures of
    ``np.einsum("ck,kg->cg", a, b).real`` (tested), three times faster at 200 x 16 x 81. Not BLAS:
    waking BLAS threads for this small product took milliseconds on a busy machine (measured).
    """
    n_c, n_k = a.shape
    n_g = b.shape[1]
    out = np.empty((n_c, n_g))
    for c in range(n_c):
        for g in range(n_g):
            acc = 0.0
            for k in range(n_k):
                acc += a[c, k].real * b[k, g].real - a[c, k].imag * b[k, g].imag
            out[c, g] = acc
    return out


@dataclass(frozen=True)
class RankParams:
    """How many candidates get which treatment (see :func:`rank_candidates`).

    shortlist : nearest patterns by descriptor that get an aligned IoU
    max_theta_deg : in-plane rotations searched (the gripper aligns the part to its fingers)
    refine_slack : a coarse loss can drop by up to this much with refinement (measured: see
        docs/perception.md), so every candidate whose coarse loss is within ``refine_slack`` +
        ``margin`` of the best refined loss is refined too, and the second-best loss is exact
    margin : the decision margin (the refinement must cover the competitors inside it)
    full_search_below : candidate sets this small skip the descriptor shortlist
    robust_top : in a robust or incomplete search, the best coarse candidates re-placed by the
        trimmed centroid
    max_refined : at most this many candidates are refined (the best coarse ones): with a loose
        imprint many candidates sit within the slack, and refining them all made the slow tail
    """

    shortlist: int = 24
    max_theta_deg: float = 10.0
    refine_slack: float = 0.12
    margin: float = 0.05
    full_search_below: int = 64
    robust_top: int = 48
    max_refined: int = 8


def _coarse_candidates(scorer: Scorer, rows: np.ndarray, thetas: np.ndarray, params: RankParams) -> list:
    """Every shortlisted pattern at its centroid pose and estimated rotation, scored on a quarter of
    the imprint's pixels; the best ``3 * max_refined`` (at least 24) scored again in full, so what is
    refined (the best in full) is what the full score would pick."""
    t = np.deg2rad(thetas)
    c, s_ = np.cos(t), np.sin(t)
    m = scorer.index.centroid_mm[rows].astype(float)
    # initial_pose for all rows at once: the mask's centroid on the imprint's
    xs = scorer.centroid_mm[0] - (c * m[:, 0] - s_ * m[:, 1])
    ys = scorer.centroid_mm[1] - (s_ * m[:, 0] + c * m[:, 1])
    losses = scorer.row_losses(rows, xs, ys, thetas, coarse=True)
    top = np.argsort(losses, kind="stable")[:max(3 * params.max_refined, 24)]
    losses[top] = scorer.row_losses(rows[top], xs[top], ys[top], thetas[top])
    return [Candidate(int(r), float(lo), float(x), float(y), float(th))
            for r, lo, x, y, th in zip(rows, losses, xs, ys, thetas)]


def rank_candidates(index: LibraryIndex, mask: np.ndarray, window: np.ndarray, rows: np.ndarray | None,
                    params: RankParams = RankParams(), exclude_row: int | None = None,
                    stats: dict | None = None, incomplete: bool = False,
                    robust: bool = False, scorer: Scorer | None = None) -> list[Candidate]:
    """Candidates sorted by aligned IoU loss, best first (the refined ones are exact).

    Parameters
    ----------
    index : the library index at the mask's pixel pitch
    mask : (H, W) bool imprint
    window : (H, W) bool, where the pattern could be seen
    rows : candidate rows of the index (None: the whole library)
    exclude_row : a row never returned (used for the library's own separability)
    incomplete : the imprint touches the edge of the view: its centroid and descriptor are those
        of the visible part, so every candidate is tried (no shortlist) and placed by the clipped
        centroid; the IoU counts only what the sensor could see
    robust : place candidates by the trimmed centroid too (slower; for imprints that lost pieces)
    stats : if given, receives ``shortlist_rows``, ``evals`` and ``refined`` (the first that many
        candidates have exact losses, the rest their coarse ones)
    scorer : a :class:`Scorer` of this mask and window, if the caller has one (it crops the mask once)
    """
    if scorer is None or scorer.incomplete != incomplete:
        scorer = Scorer(index, mask, window, incomplete)
    profile = polar_profile(scorer.crop, scorer.centroid_uv_crop, index.mm_per_px, index.params)
    pool = np.arange(len(index)) if rows is None else np.asarray(rows, np.int64)
    if exclude_row is not None:
        pool = pool[pool != exclude_row]
    if pool.size == 0:
        return []
    if pool.size > max(params.shortlist, params.full_search_below) and not incomplete:
        dist = index.descriptor_distances(index.describe(profile), None if rows is None and exclude_row is None else pool)
        keep = np.argpartition(dist, params.shortlist)[:params.shortlist]
        short = pool[keep[np.argsort(dist[keep])]]
    else:
        short = pool
    harm = np.fft.rfft(profile, axis=1)[:, 1:N_PHASE_HARMONICS + 1]
    thetas = _best_rotations_deg(harm, index.harmonics[short], params.max_theta_deg)
    coarse = []
    if not incomplete and not index.model.plain:
        coarse = _coarse_candidates(scorer, short, thetas, params)
        short_loop = ()
    else:
        short_loop = zip(short, thetas)
    for row, theta in short_loop:
        x, y = scorer.initial_pose(row, theta)
        if incomplete:
            # The visible part's polar profile misleads the rotation estimate: also try the
            # nominal rotation (the gripper aligns the part to its fingers) and keep the better.
            # The clipped centroid alone converges to a biased place when much is out of view;
            # the trimmed centroid then walks the rest of the way (measured: 10 steps needed for a
            # pattern 30 % outside), for every candidate: the true one must not be missed.
            x, y = scorer.clipped_centroid_pose(int(row), theta, x, y, iterations=2)
            x, y = scorer.trimmed_centroid_pose(int(row), theta, x, y, iterations=10)
            first = Candidate(int(row), scorer.search_loss(int(row), x, y, theta), x, y, theta)
            x0, y0 = scorer.clipped_centroid_pose(int(row), 0.0, *scorer.initial_pose(row, 0.0), iterations=2)
            x0, y0 = scorer.trimmed_centroid_pose(int(row), 0.0, x0, y0, iterations=10)
            second = Candidate(int(row), scorer.search_loss(int(row), x0, y0, 0.0), x0, y0, 0.0)
            coarse.append(min(first, second, key=lambda c: c.loss))
            continue
        coarse.append(Candidate(int(row), scorer.search_loss(int(row), x, y, theta), x, y, theta))
    coarse.sort(key=lambda c: c.loss)
    if robust and not incomplete:
        # The trimmed centroid (robust to lost or unseen pieces) for the best coarse candidates.
        for i, c in enumerate(coarse[:params.robust_top]):
            x, y = scorer.trimmed_centroid_pose(c.row, c.theta_deg, c.x_mm, c.y_mm)
            loss = scorer.search_loss(c.row, x, y, c.theta_deg)
            if loss < c.loss:
                coarse[i] = Candidate(c.row, loss, x, y, c.theta_deg)
        coarse.sort(key=lambda c: c.loss)
    # Refine the best; then every candidate that could still come within the margin after refining.
    done: list[Candidate] = []
    for c in coarse:
        best = min((r.loss for r in done), default=np.inf)
        if done and len(done) >= 2 and (c.loss - params.refine_slack > best + params.margin
                                         or len(done) >= params.max_refined):
            break
        done.append(scorer.refine(c))
    rest = [c for c in coarse[len(done):]]
    ranked = sorted(done, key=lambda c: c.loss) + rest
    if stats is not None:
        stats["shortlist_rows"] = short
        stats["evals"] = scorer.evals
        stats["refined"] = len(done)
    return ranked
