"""Segmentation: the pattern mask from one tactile frame (paper §III-A, first step).

The engraved pattern is a 1 mm recess that the gel does not fill, so inside the contact it is a
region of LOW indentation surrounded by the pressed flat face. The classical segmenter works on
the frame's depth map:

1. contact: pixels pressed deeper than ``contact_min_depth_mm``; none -> "no contact";
2. the face: a plane fitted robustly to the contact's depth (the part may be tilted, so the face
   depth varies across the image); refitted on the pixels near the plane so the pattern's
   shallow pixels do not pull it;
3. the sensing window: where the fitted face is pressed at least ``min_face_depth_mm`` (a pattern
   can only be seen where the face touches the gel), less the region where the part is absent
   although the plane says it should press (an edge of the part in view) and the gel dragged
   down towards it;
4. the pattern: window pixels whose depth is below ``edge_fraction`` x the face depth (the
   sharp edge of the recess in the simulated gel), cleaned of specks, keeping the components that lie
   within one pattern diameter of the largest one.

Any segmenter implements :class:`Segmenter` (``segment(frame) -> Segmentation``); a learned one
(FastSAM, the paper's SAM family) plugs in behind the same interface, see :class:`FastSamSegmenter`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from tacpat.errors import TacpatError
from tacpat.frame import TactileFrame

# Below this share of the face depth the part cannot be there: over an engraved recess the gel is
# pressed >= 0.31 x the face depth in the simulator (its measured minimum).
ABSENT_FRACTION = 0.2


@dataclass(frozen=True)
class Segmentation:
    """What a segmenter found in a frame.

    Attributes
    ----------
    mask : (H, W) bool
        The imprint of the pattern (low indentation inside the contact).
    window : (H, W) bool
        Where the sensor could have seen the pattern (the face is pressed there). Pixels of the
        pattern outside ``window`` are unknown, not absent.
    reason : str or None
        Why no usable mask was found ("no contact", ...), None when ``mask`` is usable.
    incomplete : bool
        The mask touches the edge of ``window``: part of the pattern may be outside the view.
    face_depth_mm : float
        Median indentation of the face (the press depth), mm.
    face_plane : (3,) float
        The fitted face: depth_mm = a * u + b * v + c at pixel (u, v).
    """

    mask: np.ndarray
    window: np.ndarray
    reason: str | None = None
    incomplete: bool = False
    face_depth_mm: float = 0.0
    face_plane: tuple = (0.0, 0.0, 0.0)


@runtime_checkable
class Segmenter(Protocol):
    """Anything that turns a frame into a pattern mask."""

    name: str

    def segment(self, frame: TactileFrame) -> Segmentation:
        ...


@dataclass(frozen=True)
class ClassicalSegmenter:
    """Depth-map segmenter (the default; see the module docstring for the steps).

    Parameters
    ----------
    contact_min_depth_mm : float
        A pixel pressed deeper than this touches the part.
    min_contact_fraction : float
        Less contact than this share of the image is "no contact".
    min_face_depth_mm : float
        The face must be pressed at least this deep for the pattern to show there.
    edge_fraction : float
        Pattern pixels are pressed less than this share of the local face depth.
    min_component_mm2 : float
        Connected pieces of the mask smaller than this are noise.
    pattern_diameter_mm : float
        Pieces farther than this from the largest piece are not part of the same pattern.
    """

    contact_min_depth_mm: float = 0.02
    min_contact_fraction: float = 0.05
    min_face_depth_mm: float = 0.08
    edge_fraction: float = 0.995
    min_component_mm2: float = 0.05
    pattern_diameter_mm: float = 7.5
    name: str = "classical"

    def segment(self, frame: TactileFrame) -> Segmentation:
        depth = frame.depth_mm.astype(np.float32)
        h, w = depth.shape
        empty = np.zeros((h, w), bool)
        contact = depth > self.contact_min_depth_mm
        if contact.mean() < self.min_contact_fraction:
            return Segmentation(empty, empty, reason="no contact")
        plane = _fit_face_plane(depth, contact)
        face = _plane_image(plane, (h, w))
        window = face >= self.min_face_depth_mm
        # Erode the window by a pixel: at its very edge the gel is barely touched, depth is noise.
        window = cv2.erode(window.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        low_all = depth < self.edge_fraction * face
        # Where the plane says the face should press but nothing touches, the part is not there
        # (its edge is in view, as on a part engraved 1 mm below its top edge): that region and the
        # gel dragged down towards it are not the pattern.
        # "Absent": nothing touches, or far less than the gel over a recess ever is (>= 0.31 x the
        # press depth, docs/sensor_sim.md), as in the gel dragged down beyond an edge near the
        # border of the view.
        absent = window & (~contact | (depth < ABSENT_FRACTION * face))
        window &= ~_off_part(low_all, absent)
        if window.mean() < self.min_contact_fraction:
            return Segmentation(empty, window, reason="no contact")
        low = window & low_all
        mask = _clean(low, frame.mm_per_px, self.min_component_mm2, self.pattern_diameter_mm)
        face_depth = float(np.median(depth[window & ~mask])) if (window & ~mask).any() else 0.0
        if not mask.any():
            return Segmentation(mask, window, "no pattern in the contact", False, face_depth, plane)
        outside = ~window
        outside[0, :] = outside[-1, :] = outside[:, 0] = outside[:, -1] = True
        touching = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & outside
        return Segmentation(mask, window, None, bool(touching.any()), face_depth, plane)


def _off_part(low: np.ndarray, absent: np.ndarray) -> np.ndarray:
    """The pieces of ``low`` (less pressed than the face) that reach a pixel where the part is absent.

    The engraving is a recess *inside* the face, ringed by pressed face (at least the augmentation's
    margin), so it never joins such a piece; what lies beyond an edge of the part always does.
    4-connectivity keeps a diagonal pixel of noise from bridging the ring.
    """
    if not absent.any():
        return np.zeros_like(low)
    _, labels = cv2.connectedComponents(low.astype(np.uint8), connectivity=4)
    hit = np.unique(labels[absent & low])
    hit = hit[hit > 0]
    return np.isin(labels, hit)


def _plane_image(plane: tuple, shape_hw: tuple[int, int], v0: int = 0, u0: int = 0) -> np.ndarray:
    """Face depth of the fitted plane on rows v0.. and columns u0.. of a (H, W) window."""
    v, u = np.mgrid[v0:v0 + shape_hw[0], u0:u0 + shape_hw[1]]
    return (plane[0] * u + plane[1] * v + plane[2]).astype(np.float32)


def _fit_face_plane(depth: np.ndarray, contact: np.ndarray) -> tuple:
    """(a, b, c) of the face depth a * u + b * v + c, mm: a plane fitted robustly to the pressed face."""
    h, w = depth.shape
    step = max(1, round(np.sqrt(h * w / 20000.0)))  # ~20k samples are plenty for 3 unknowns
    vv, uu = np.mgrid[0:h:step, 0:w:step]
    d = depth[::step, ::step]
    keep = contact[::step, ::step]
    coef = np.array([0.0, 0.0, float(np.median(d[keep]))])
    for _ in range(3):
        # Fit on pixels pressed at least 80 % of the current face estimate: the pattern's shallow
        # pixels and the barely touched rim do not pull the plane.
        pred = coef[0] * uu + coef[1] * vv + coef[2]
        sel = keep & (d > 0.8 * pred)
        if sel.sum() < 3:
            break
        a = np.column_stack([uu[sel], vv[sel], np.ones(int(sel.sum()))]).astype(float)
        coef, *_ = np.linalg.lstsq(a, d[sel].astype(float), rcond=None)
    return tuple(float(c) for c in coef)


def _clean(low: np.ndarray, mm_per_px: float, min_component_mm2: float,
           pattern_diameter_mm: float) -> np.ndarray:
    """Drop specks and pieces far from the main pattern piece."""
    n, labels, stats, cents = cv2.connectedComponentsWithStats(low.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(low)
    areas_mm2 = stats[1:, cv2.CC_STAT_AREA] * mm_per_px ** 2
    big = np.nonzero(areas_mm2 >= min_component_mm2)[0] + 1
    if big.size == 0:
        return np.zeros_like(low)
    main = big[np.argmax(stats[big, cv2.CC_STAT_AREA])]
    near = np.linalg.norm(cents[big] - cents[main], axis=1) * mm_per_px <= pattern_diameter_mm / 2
    keep = np.zeros(n, bool)
    keep[big[near]] = True
    return keep[labels]


@dataclass(frozen=True)
class FastSamSegmenter:
    """Optional learned segmenter (FastSAM, the SAM family the paper uses), never required.

    It needs the ``ultralytics`` package and a local weights file; neither ships with tacpat. The
    mask it returns is the segment that best covers the low-indentation region, so the rest of the
    pipeline is unchanged. Without weights it raises a TacpatError saying what to install.
    """

    weights: Path
    name: str = "fastsam"

    def segment(self, frame: TactileFrame) -> Segmentation:
        if not Path(self.weights).is_file():
            raise TacpatError(f"FastSAM weights {self.weights} not found; put a FastSAM .pt file there "
                              "or set perception.segmenter: classical in line_config.yaml")
        try:
            from ultralytics import FastSAM
        except ImportError as exc:
            raise TacpatError("the fastsam segmenter needs the 'ultralytics' package; install it or set "
                              "perception.segmenter: classical") from exc
        base = ClassicalSegmenter().segment(frame)  # window + a prior to choose among segments
        if base.reason is not None:
            return base
        result = FastSAM(str(self.weights))(frame.rgb, retina_masks=True, verbose=False)[0]
        if result.masks is None:
            return Segmentation(np.zeros_like(base.mask), base.window, "no segment found")
        masks = result.masks.data.cpu().numpy().astype(bool)
        inter = (masks & base.mask).sum(axis=(1, 2))
        union = (masks | base.mask).sum(axis=(1, 2))
        best = masks[int(np.argmax(inter / np.maximum(union, 1)))] & base.window
        return Segmentation(best, base.window, None, base.incomplete, base.face_depth_mm)


def make_segmenter(name: str, weights: Path | None = None) -> Segmenter:
    """The segmenter named in the config ("classical" or "fastsam")."""
    if name == "classical":
        return ClassicalSegmenter()
    if name == "fastsam":
        if weights is None:
            raise TacpatError("perception.segmenter is 'fastsam' but perception.fastsam_weights is not set")
        return FastSamSegmenter(Path(weights))
    raise TacpatError(f"unknown segmenter {name!r}; use 'classical' or 'fastsam'")


def imprint_contour_mm(frame: TactileFrame, seg: Segmentation, edge_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) sub-pixel outline of the imprint in the sensor frame, mm, and its (K, 2) unit normals.

    Marching squares (skimage) on depth / face depth at ``edge_fraction``, the level that defines
    the mask, on a crop around the mask; only outline points next to the mask and inside the
    sensing window are kept (the window's own edge is not the pattern's).
    """
    from skimage.measure import find_contours

    from tacpat.coordinates import mm_from_px

    v, u = np.nonzero(seg.mask)
    h, w = seg.mask.shape
    v0, v1 = max(v.min() - 3, 0), min(v.max() + 4, h)
    u0, u1 = max(u.min() - 3, 0), min(u.max() + 4, w)
    depth = frame.depth_mm[v0:v1, u0:u1].astype(np.float64)
    face = _plane_image(seg.face_plane, (v1 - v0, u1 - u0), v0, u0)
    ratio = depth / np.maximum(face, 1e-6)
    near = cv2.dilate(seg.mask[v0:v1, u0:u1].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    inner = cv2.erode(seg.window[v0:v1, u0:u1].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    ratio = np.where(near, ratio, 1.0)  # other low regions do not make contours
    pts, tangents = [], []
    for c in find_contours(ratio, edge_fraction):
        if len(c) < 3:
            continue
        closed = np.allclose(c[0], c[-1])
        nxt = np.roll(c, -1, axis=0) if closed else np.vstack([c[1:], c[-1:]])
        prv = np.roll(c, 1, axis=0) if closed else np.vstack([c[:1], c[:-1]])
        pts.append(c)
        tangents.append(nxt - prv)
    if not pts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    rc, tg = np.concatenate(pts), np.concatenate(tangents)
    ri = np.clip(np.round(rc[:, 0]).astype(int), 0, v1 - v0 - 1)
    ci = np.clip(np.round(rc[:, 1]).astype(int), 0, u1 - u0 - 1)
    keep = inner[ri, ci] & (np.hypot(tg[:, 0], tg[:, 1]) > 1e-9)
    rc, tg = rc[keep], tg[keep]
    uv = np.column_stack([rc[:, 1] + u0, rc[:, 0] + v0])
    normal = np.column_stack([-tg[:, 0], tg[:, 1]])  # (u, v) normal: tangent (du, dv) turned by 90 deg
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return mm_from_px(uv, (h, w), frame.mm_per_px), normal
