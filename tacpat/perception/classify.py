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

The open-set decision uses the library's own separability: ``nn_loss[j]``, the best-aligned IoU loss
between pattern j's ideal mask and its closest other pattern, computed with the same code (see
:func:`LibraryIndex.separability` and :mod:`tacpat.perception.pipeline`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from tacpat.atomic import atomic_save_npz
from tacpat.coordinates import mm_from_px, rotation_2d
from tacpat.errors import TacpatError
from tacpat.pattern import Pattern, rasterize_mask

CACHE_FORMAT = 5  # bump when the cached arrays change meaning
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
    computed once per pattern and placed like its triangles.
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


def sure_mask(model: ImprintModel, triangles_mm: np.ndarray, mm_per_px: float, shape_hw: tuple[int, int],
              x_mm: float, y_mm: float, theta_deg: float, sure_polys: list | None = None) -> np.ndarray:
    """(H, W) bool: what a pattern at a pose (sensor-frame convention) surely imprints."""
    from tacpat.coordinates import pose_points_mm, px_from_mm

    polys = model.polygons(triangles_mm)[0] if sure_polys is None else sure_polys
    img = np.zeros(shape_hw, np.uint8)
    fixed = [np.round(px_from_mm(pose_points_mm(c, x_mm, y_mm, theta_deg), shape_hw, mm_per_px) * 256.0)
             .astype(np.int32) for c in polys]
    if fixed:
        cv2.fillPoly(img, fixed, 1, lineType=cv2.LINE_8, shift=8)
    return img.view(bool)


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
        mask = mask.view(np.uint8)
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
        self._packed: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}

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

    def packed_imprint_polygons(self, row: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Pattern ``row``'s sure and possible contours as one (M, 2) array, the split points and the
        number of sure contours: placed at a pose by one matrix product (the scorer's hot loop)."""
        packed = self._packed.get(int(row))
        if packed is None:
            sure, possible = self.imprint_polygons(row)
            contours = list(sure) + list(possible)
            pts = np.concatenate(contours) if contours else np.zeros((0, 2))
            packed = (pts, np.cumsum([len(c) for c in contours])[:-1], len(sure))
            self._packed[int(row)] = packed
        return packed

    def sure_mask(self, row: int, shape_hw: tuple[int, int], x_mm: float, y_mm: float,
                  theta_deg: float) -> np.ndarray:
        """(H, W) bool: what pattern ``row`` at a pose surely imprints (the mask itself if plain)."""
        if self.model.plain:
            return library_mask(self.triangles_mm[row], self.mm_per_px, shape_hw, x_mm, y_mm, theta_deg,
                                self.kernel)
        return sure_mask(self.model, self.triangles_mm[row], self.mm_per_px, shape_hw, x_mm, y_mm, theta_deg,
                         self.imprint_polygons(row)[0])

    def describe(self, profile: np.ndarray) -> np.ndarray:
        return (_raw_descriptor(profile) - self.pca_mean) @ self.pca_basis

    @property
    def has_separability(self) -> bool:
        return bool(np.isfinite(self.nn_loss).all())

    # ----------------------------------------------------------------------------- separability
    def separability(self, progress=None, rows: np.ndarray | None = None,
                     rank: RankParams | None = None) -> None:
        """Fill ``nn_loss``/``nn_id``: each pattern's best-aligned IoU loss to its closest other pattern.

        The ideal (dilated) mask of pattern j, drawn at a sub-pixel pose in a frame-sized image, is
        identified against the library with the same shortlist and alignment as a real frame.
        """
        rows = np.arange(len(self)) if rows is None else rows
        rng = np.random.default_rng(0)
        for j in rows:
            size = int(np.ceil(2 * (self.radius_mm + 1.0) / self.mm_per_px)) + 8
            # A random sub-pixel pose: the separation must not depend on a lucky pixel grid.
            x, y = rng.uniform(-0.5, 0.5, 2) * self.mm_per_px
            # What pattern j surely imprints is what another pattern must not be confused with.
            mask = self.sure_mask(j, (size, size), x, y, 0.0)
            if not mask.any():
                mask = library_mask(self.triangles_mm[j], self.mm_per_px, (size, size), x, y, 0.0, self.kernel)
            ranked = rank_candidates(self, mask, np.ones_like(mask), None, rank or RankParams(), exclude_row=j)
            self.nn_loss[j] = ranked[0].loss if ranked else 1.0
            self.nn_id[j] = self.pattern_ids[ranked[0].row] if ranked else -1
            if progress is not None:
                progress()


def build_index(patterns: list[Pattern], version: str, mm_per_px: float,
                params: IndexParams = IndexParams()) -> LibraryIndex:
    """Rasterise, dilate and describe every pattern (no separability yet)."""
    if not patterns:
        raise TacpatError("the pattern library is empty; build it first (tacpat library build)")
    radius_mm = max(float(np.linalg.norm(p.triangles_mm.reshape(-1, 2), axis=1).max()) for p in patterns)
    if params.n_rings * params.ring_mm < radius_mm + params.dilate_mm:
        raise TacpatError(f"perception descriptor covers {params.n_rings * params.ring_mm} mm but patterns "
                          f"reach {radius_mm:.2f} mm; raise perception.n_rings")
    kernel = structuring_element(params.dilate_px(mm_per_px))
    model = ImprintModel.of(params)
    size = int(np.ceil(2 * (radius_mm + params.dilate_mm + params.ring_mm) / mm_per_px)) + 6
    n = len(patterns)
    raw = np.empty((n, params.n_rings * (params.n_angles // 2 + 1)), np.float32)
    harm = np.empty((n, params.n_rings, N_PHASE_HARMONICS), np.complex64)
    area = np.empty(n, np.float32)
    cent = np.empty((n, 2), np.float32)
    polys: dict[int, tuple[list, list]] = {}  # the imprint model's polygons, handed to the index
    for i, p in enumerate(patterns):
        m = library_mask(p.triangles_mm, mm_per_px, (size, size), 0.0, 0.0, 0.0, kernel)
        area[i] = m.sum()
        # The expected imprint: the sure part always shows, the rest of the pattern about half the
        # time (narrow pieces the gel may not enter); its centroid and profile are what a frame gives.
        if model.plain:
            sure = m
        else:
            polys[i] = model.polygons(p.triangles_mm)
            sure = sure_mask(model, p.triangles_mm, mm_per_px, (size, size), 0.0, 0.0, 0.0, polys[i][0])
        expected = 0.5 * (m.astype(np.float32) + sure.astype(np.float32))
        c_uv = mask_centroid_uv(expected)
        cent[i] = mm_from_px(c_uv, (size, size), mm_per_px)
        prof = polar_profile(expected, c_uv, mm_per_px, params)
        raw[i] = _raw_descriptor(prof)
        harm[i] = np.fft.rfft(prof, axis=1)[:, 1:N_PHASE_HARMONICS + 1]
    mean = raw.mean(axis=0)
    k = min(params.n_components, n, raw.shape[1])
    # Principal axes of the library's descriptors: the projection keeps the distances that matter.
    _, _, vt = np.linalg.svd(raw - mean, full_matrices=False)
    basis = vt[:k].T.astype(np.float32)
    index = LibraryIndex(np.array([p.pattern_id for p in patterns], np.int64),
                         [np.asarray(p.triangles_mm, float) for p in patterns], area, cent, radius_mm,
                         ((raw - mean) @ basis).astype(np.float32), mean, basis, harm, float(mm_per_px),
                         params, version)
    index._imprint_polys.update(polys)
    return index


# --------------------------------------------------------------------------------------- cache
def cache_key(version: str, mm_per_px: float, params: IndexParams) -> str:
    text = f"{CACHE_FORMAT}|{version}|{mm_per_px:.7f}|{params}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_index(index: LibraryIndex, path: Path) -> Path:
    """Write the index atomically as .npz."""
    tris = np.concatenate(index.triangles_mm).astype(np.float32)
    counts = np.array([len(t) for t in index.triangles_mm], np.int64)
    return atomic_save_npz(
        path, compressed=False, pattern_ids=index.pattern_ids, tris=tris, counts=counts,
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
            return LibraryIndex(d["pattern_ids"], tris, d["area_px"], d["centroid_mm"], float(d["radius_mm"]),
                                d["descriptors"], d["pca_mean"], d["pca_basis"], d["harmonics"],
                                float(d["mm_per_px"]),
                                params, str(d["version"]), d["nn_loss"].copy(), d["nn_id"].copy())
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


class _Scorer:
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
        self._buf2 = np.zeros((size, size), np.uint8)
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

    def loss(self, row: int, x_mm: float, y_mm: float, theta_deg: float) -> float:
        """Loss of the imprint against pattern ``row`` at pose (x_mm, y_mm, theta_deg).

        The library's :class:`ImprintModel` (plain: the paper's IoU loss of the dilated mask).
        """
        self.evals += 1
        if not self.index.model.plain:
            pts_mm, splits, n_sure = self.index.packed_imprint_polygons(row)
            t = np.deg2rad(theta_deg)
            c, s_ = np.cos(t), np.sin(t)
            scale = 256.0 / self.mm_per_px
            # rotate, move, to 1/256 px in one affine product (the raster of rasterize_mask)
            a = np.array([[c * scale, s_ * scale], [-s_ * scale, c * scale]])
            b = ((x_mm - self.centre_mm[0]) * scale + 256.0 * self._half_px,
                 (y_mm - self.centre_mm[1]) * scale + 256.0 * self._half_px)
            fixed = np.split((pts_mm @ a + b).round().astype(np.int32), splits)
            sure, possible = self._buf, self._buf2
            sure.fill(0)
            possible.fill(0)
            if n_sure:
                cv2.fillPoly(sure, fixed[:n_sure], 1, lineType=cv2.LINE_8, shift=8)
            if len(fixed) > n_sure:
                cv2.fillPoly(possible, fixed[n_sure:], 1, lineType=cv2.LINE_8, shift=8)
            if not self.all_window:
                sure = cv2.bitwise_and(sure, self._win_u8)  # what the sensor could not see does not count
            hit = cv2.countNonZero(cv2.bitwise_and(sure, self._crop_u8))
            stray = self._n_crop - cv2.countNonZero(cv2.bitwise_and(possible, self._crop_u8)) + self.n_outside
            denom = cv2.countNonZero(sure) + stray
            return 1.0 - hit / denom if denom else 1.0
        if self.index.kernel is not None:
            p = library_mask(self.index.triangles_mm[row], self.mm_per_px, self.shape, x_mm - self.centre_mm[0],
                             y_mm - self.centre_mm[1], theta_deg, self.index.kernel).view(np.uint8)
        else:
            # The hot loop: the same raster as tacpat.pattern.rasterize_mask (pixel centres,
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
        near_imprint = cv2.dilate(self.crop.view(np.uint8), k).view(bool)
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

    def refine(self, cand: Candidate, step_px: float = 0.5, step_deg: float = 0.5,
               levels: int = 2) -> Candidate:
        """Pattern search on the exact IoU loss in (x, y, theta), halving the steps each level."""
        x, y, t, best = cand.x_mm, cand.y_mm, cand.theta_deg, cand.loss
        # The polar correlation can miss the rotation by a few degrees on nearly symmetric
        # patterns: probe wider turns (re-centred) before the local search.
        for dt in (-2.0, -1.0, 1.0, 2.0):
            xi, yi = self.initial_pose(cand.row, t + dt) if not self.incomplete else (x, y)
            li = self.loss(cand.row, xi, yi, t + dt)
            if li < best:
                best, x, y, t = li, xi, yi, t + dt
        s_mm, s_deg = step_px * self.mm_per_px, step_deg
        for _ in range(levels):
            for _ in range(8):
                moves = ((s_mm, 0, 0), (-s_mm, 0, 0), (0, s_mm, 0), (0, -s_mm, 0), (0, 0, s_deg), (0, 0, -s_deg))
                trials = [(self.loss(cand.row, x + dx, y + dy, t + dt), dx, dy, dt) for dx, dy, dt in moves]
                l_new, dx, dy, dt = min(trials)
                if l_new >= best:
                    break
                best, x, y, t = l_new, x + dx, y + dy, t + dt
            s_mm, s_deg = s_mm / 2, s_deg / 2
        return Candidate(cand.row, best, x, y, t, refined=True)


def pose_loss(index: LibraryIndex, mask: np.ndarray, window: np.ndarray, row: int, x_mm: float, y_mm: float,
              theta_deg: float, incomplete: bool = False) -> float:
    """The loss identification uses, of the imprint ``mask`` against pattern ``row`` at one pose."""
    return _Scorer(index, mask, window, incomplete).loss(int(row), x_mm, y_mm, theta_deg)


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
    corr = (cross @ basis).real  # (C, G)
    i = np.argmax(corr, axis=1)
    inner = (i > 0) & (i < corr.shape[1] - 1)
    ic = np.clip(i, 1, corr.shape[1] - 2)
    rows = np.arange(len(i))
    cm, c0, cp = corr[rows, ic - 1], corr[rows, ic], corr[rows, ic + 1]
    denom = cm - 2 * c0 + cp
    frac = np.where(inner & (denom < 0), 0.5 * (cm - cp) / np.where(denom < 0, denom, -1.0), 0.0)
    return grid_deg[i] + 0.25 * frac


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


def rank_candidates(index: LibraryIndex, mask: np.ndarray, window: np.ndarray, rows: np.ndarray | None,
                    params: RankParams = RankParams(), exclude_row: int | None = None,
                    stats: dict | None = None, incomplete: bool = False,
                    robust: bool = False) -> list[Candidate]:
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
    stats : if given, receives ``shortlist_rows`` and ``evals``
    """
    scorer = _Scorer(index, mask, window, incomplete)
    profile = polar_profile(scorer.crop, scorer.centroid_uv_crop, index.mm_per_px, index.params)
    pool = np.arange(len(index)) if rows is None else np.asarray(rows, np.int64)
    if exclude_row is not None:
        pool = pool[pool != exclude_row]
    if pool.size == 0:
        return []
    if pool.size > max(params.shortlist, params.full_search_below) and not incomplete:
        d = index.describe(profile)
        dist = ((index.descriptors[pool] - d) ** 2).sum(axis=1)
        keep = np.argpartition(dist, params.shortlist)[:params.shortlist]
        short = pool[keep[np.argsort(dist[keep])]]
    else:
        short = pool
    harm = np.fft.rfft(profile, axis=1)[:, 1:N_PHASE_HARMONICS + 1]
    thetas = _best_rotations_deg(harm, index.harmonics[short], params.max_theta_deg)
    coarse = []
    for row, theta in zip(short, thetas):
        x, y = scorer.initial_pose(row, theta)
        if incomplete:
            # The visible part's polar profile misleads the rotation estimate: also try the
            # nominal rotation (the gripper aligns the part to its fingers) and keep the better.
            # The clipped centroid alone converges to a biased place when much is out of view;
            # the trimmed centroid then walks the rest of the way (measured: 10 steps needed for a
            # pattern 30 % outside), for every candidate: the true one must not be missed.
            x, y = scorer.clipped_centroid_pose(int(row), theta, x, y, iterations=2)
            x, y = scorer.trimmed_centroid_pose(int(row), theta, x, y, iterations=10)
            first = Candidate(int(row), scorer.loss(int(row), x, y, theta), x, y, theta)
            x0, y0 = scorer.clipped_centroid_pose(int(row), 0.0, *scorer.initial_pose(row, 0.0), iterations=2)
            x0, y0 = scorer.trimmed_centroid_pose(int(row), 0.0, x0, y0, iterations=10)
            second = Candidate(int(row), scorer.loss(int(row), x0, y0, 0.0), x0, y0, 0.0)
            coarse.append(min(first, second, key=lambda c: c.loss))
            continue
        coarse.append(Candidate(int(row), scorer.loss(int(row), x, y, theta), x, y, theta))
    coarse.sort(key=lambda c: c.loss)
    if robust and not incomplete:
        # The trimmed centroid (robust to lost or unseen pieces) for the best coarse candidates.
        for i, c in enumerate(coarse[:params.robust_top]):
            x, y = scorer.trimmed_centroid_pose(c.row, c.theta_deg, c.x_mm, c.y_mm)
            loss = scorer.loss(c.row, x, y, c.theta_deg)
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
    return ranked
