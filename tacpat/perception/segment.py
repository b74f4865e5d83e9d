"""Segmentation: the pattern mask from one tactile frame (paper §III-A, first step).

What a real GelSight gives is a colour image, its no-contact background, and a height map
integrated from the surface slopes the colours encode. That height is *relative*: a flat face
pressed evenly over the whole gel leaves the slopes unchanged, so it reads as flat (about 0), and
the engraved recess, which the gel only partly enters, shows as a dip *below the face around it*.
Nothing here compares with an absolute press depth. The segmenter works locally:

1. contact, from colour (GelSight's own "flat" contact mode): pixels whose colour differs from the
   background by clearly more than the frame's own colour noise, after removing a global lighting
   change (gain and offset per channel, fitted robustly: the same correction the sensor's depth was
   reconstructed with) and the change's broad trend (a domed gel bends the whole contact gently);
   none -> "no contact". Without a background, contact is read from the depth's own relief.
2. the face: the upper envelope of the height map, a plane fitted robustly to the pixels not below
   it, corrected by the envelope of a large ball rolled over it from above, so a curved (domed) or
   tilted face, or a slow drift of the reconstruction, does not read as relief, while the gel
   beyond a cliff (the part's edge) stays below it;
3. relief: ``rel = depth - face``; pixels below the face by more than ``recess_sigmas`` x its
   fine-detail noise (and ``recess_min_mm``) are low;
4. the pattern outline: with ``top`` and ``bottom`` the highest and lowest relief within
   ``floor_radius_mm``, pattern pixels lie ``boundary_fraction`` of the way down from the local
   face to the local floor. A symmetric blur of the imprint (optics, coating, the colour lookup,
   the Poisson solve) leaves such a relative level nearly in place, where a level near the face
   grows the mask by the blur's width. Only relief next to colour contact counts (the
   reconstruction's halo has height but no slope); solid pieces of colour contact the relief
   missed (small recesses the gel hardly enters) join, filled. Where the sensing window ends (the
   view's border cutting the imprint, or the part's edge, step 5), the reconstruction bends the
   face down beside it, a halo the level would take: there pixels nearer the face than the floor
   whose slope is below ``min_wall_slope_fraction`` of the steepest nearby are not pattern;
5. the part's edge: a deep low region, or a piece of relief the outline rule took, that touches the
   image border and is larger than any pattern (``pattern_diameter_mm``) is where the part is
   absent (its edge in view, or the free gel beyond the contact of a tilted face); it, the pieces
   touching it and a band around it are outside the sensing window. A recess floor it took where a
   pattern runs into the end of the contact (a domed gel's rim) is given back: inside the convex
   hull of the pattern's walls and the face around them, ringed by those walls;
6. the floor: relief that step 4's colour rule dropped comes back where it is as deep as a floor
   and lies between the confirmed walls (the gel flat along a weak press's arm: no slope, no
   colour), or, inside the confirmed mask's convex hull, forms a piece touching it and not the
   window's edge (a wide floor whose far walls a tilted face pressed too lightly to show colour);
   holes of the outline that lie nearer the floor than the face are filled;
7. cleaning: small holes filled, specks removed, pieces far from the main piece dropped.

Any segmenter implements :class:`Segmenter` (``segment(frame) -> Segmentation``); a learned one
(FastSAM, the paper's SAM family) plugs in behind the same interface, see :class:`FastSamSegmenter`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numba
import numpy as np

from tacpat.errors import TacpatError
from tacpat.frame import TactileFrame
from tacpat.sensor.calibration import kept_colour_difference


@dataclass(frozen=True)
class Segmentation:
    """What a segmenter found in a frame.

    Attributes
    ----------
    mask : (H, W) bool
        The imprint of the pattern (below the face around it).
    window : (H, W) bool
        Where the sensor could have seen the pattern (the part is there). Pixels of the pattern
        outside ``window`` are unknown, not absent.
    reason : str or None
        Why no usable mask was found ("no contact", ...), None when ``mask`` is usable.
    incomplete : bool
        The mask touches the edge of ``window``: part of the pattern may be outside the view.
    face_depth_mm : float
        Median height of the face in the frame's depth map, mm (relative: its own zero).
    face_plane : (3,) float
        The face's plane: depth_mm = a * u + b * v + c at pixel (u, v) (before the local correction).
    boundary : (H, W) float32 or None
        ``relief - (top - boundary_fraction * (top - bottom))``: negative inside the pattern; the
        pattern's outline is its zero level (for sub-pixel contours). Set positive where the halo
        beside a cut imprint was left out (``min_wall_slope_fraction``).
    recess_depth_mm : float
        Median depth of the local floor below the face inside the mask, mm (as reconstructed).
    contact : (H, W) bool or None
        Where the colour differs from the background beyond the noise (None: no background).
    """

    mask: np.ndarray
    window: np.ndarray
    reason: str | None = None
    incomplete: bool = False
    face_depth_mm: float = 0.0
    face_plane: tuple = (0.0, 0.0, 0.0)
    boundary: np.ndarray | None = None
    recess_depth_mm: float = 0.0
    contact: np.ndarray | None = None


@runtime_checkable
class Segmenter(Protocol):
    """Anything that turns a frame into a pattern mask."""

    name: str

    def segment(self, frame: TactileFrame) -> Segmentation:
        ...


@dataclass(frozen=True)
class ClassicalSegmenter:
    """Relative-height segmenter with colour contact (the default; steps in the module docstring).

    Parameters
    ----------
    contact_sigmas : float
        A pixel is in contact when its colour change exceeds this many times the frame's own
        colour noise (median change magnitude), so no sensor's colours are built in.
    contact_trend_mm : float
        The colour change's trend over this scale (a running median, which keeps the step along
        the part's edge a step) is taken out before the threshold: a domed gel's broad, gentle
        change is not the pattern (:func:`colour_change`).
    min_contact_mm2 : float
        Less changed area than this is "no contact".
    recess_sigmas, recess_min_mm : float
        Relief below the face by more than max(recess_sigmas x the face's height noise,
        recess_min_mm) is low.
    boundary_fraction : float
        The pattern's outline lies this share of the way from the local face down to the local floor
        (measured best at 0.15 against the true raster, docs/perception.md).
    floor_radius_mm : float
        The local face and floor are the highest and lowest relief within this radius (larger than
        any blur considered).
    min_step_fraction : float
        A pattern's step (local face minus floor) is at least this share of the frame's strongest
        steps (99th percentile), which leaves out the reconstruction's shallow halo.
    face_ball_radius_mm, face_reach_mm : float
        The face's local correction is the envelope of a ball of this radius rolled over the
        height map from above, within this reach: it follows any face curved less than the ball
        (a domed gel's cap, a gently curved part) and bridges a recess (sagging by width^2 / 8R,
        0.02 mm over 4 mm), but lets the height fall from a cliff (the part's edge in view, or
        the end of a domed gel's contact) only along the ball, so the gel beyond lies below it.
    min_component_mm2 : float
        Connected pieces of the mask smaller than this are noise.
    min_island_mm2 : float
        Holes in the mask smaller than this are filled (a pattern's island of face, one grid
        triangle, is larger).
    pattern_diameter_mm : float
        No pattern is larger: pieces farther than half of it from the largest piece are not part of
        it, and a low region touching the border that is larger is where the part is absent.
    second_imprint_mm2 : float
        A piece that far away and at least this large (about one grid triangle of a 5 mm pattern,
        0.68 mm2) is a second imprint: a part carries one pattern, so the frame is rejected
        ("two imprints in view") rather than read as one of them.
    absent_band_mm : float
        Band around the absent region that is not sensing window either (gel dragged down there).
    absent_step_fraction : float
        The absent region lies below the face by at least this share of the frame's strongest
        steps (99th percentile of the local contrast).
    min_wall_slope_fraction : float
        In a piece of the outline where the sensing window ends (the view's border, the part's
        edge), a pixel nearer the local face than the
        floor whose slope is below this share of the steepest within ``floor_radius_mm`` is the
        reconstruction's halo, not pattern (0: off). 0.3-0.4 fitted the true pattern best on seed
        1's outside-the-view grasps, 0.5 worse (docs/perception.md, twelfth session).
    """

    contact_sigmas: float = 8.0
    contact_trend_mm: float = 2.5
    min_contact_mm2: float = 0.2
    recess_sigmas: float = 6.0
    recess_min_mm: float = 0.010
    boundary_fraction: float = 0.15
    floor_radius_mm: float = 0.5
    min_step_fraction: float = 0.05
    min_colour_share: float = 0.3
    face_ball_radius_mm: float = 100.0
    face_reach_mm: float = 10.0
    min_component_mm2: float = 0.05
    min_island_mm2: float = 0.15
    pattern_diameter_mm: float = 7.5
    second_imprint_mm2: float = 0.5
    absent_band_mm: float = 0.3
    absent_step_fraction: float = 0.5
    min_wall_slope_fraction: float = 0.35
    name: str = "classical"

    def segment(self, frame: TactileFrame) -> Segmentation:
        depth = frame.depth_mm.astype(np.float32)
        mpp = float(frame.mm_per_px)
        h, w = depth.shape
        empty = np.zeros((h, w), bool)
        colour = None
        if frame.background_rgb is not None:
            mag, colour_noise = colour_change(frame.rgb, frame.background_rgb,
                                              trend_px=self.contact_trend_mm / mpp)
            colour = (mag, colour_noise)
        face, plane, noise_mm = face_surface(depth, mpp, self.face_ball_radius_mm, self.recess_min_mm,
                                             self.face_reach_mm)
        rel = depth - face
        thr = max(self.recess_sigmas * noise_mm, self.recess_min_mm)
        low = rel < -thr
        radius_px = max(1, round(self.floor_radius_mm / mpp))
        top, bottom = _local_range(rel, low, radius_px)
        contrast = top - bottom
        # A recess is a step of a size comparable to the frame's strongest steps; the gentle dips of
        # the reconstruction's halo around a recess are not.
        strong = float(np.percentile(contrast[low], 99)) if low.any() else thr
        relief = low & (contrast > max(thr, self.min_step_fraction * strong))
        contact = None
        relief_candidate = None
        if colour is not None:
            mag, colour_noise = colour
            contact = mag > self.contact_sigmas * colour_noise
            contact = cv2.morphologyEx(contact.view(np.uint8), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8)).view(bool)
            if contact.sum() * mpp ** 2 < self.min_contact_mm2:
                return Segmentation(empty, empty, reason="no contact", contact=contact)
        elif relief.sum() * mpp ** 2 < self.min_contact_mm2:
            return Segmentation(empty, empty, reason="no contact", face_plane=plane)
        boundary = (rel - (top - np.float32(self.boundary_fraction) * contrast)).astype(np.float32)
        candidate = (boundary < 0) & relief
        if contact is not None:
            # A recess bends the gel, so its piece shows in colour too; a dip of the
            # reconstruction alone (ripple, halo) does not.
            near = cv2.dilate(contact.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
            relief_candidate = candidate
            candidate = _confirmed(candidate & near, contact, self.min_colour_share)
            # A small recess the gel hardly enters bends it enough to show in colour, but its relief
            # is lost in the reconstruction: such a closed piece of contact joins the mask, filled.
            candidate |= _colour_only_pieces(contact, candidate, mpp, self.min_component_mm2, rel, bottom, thr)
        # Where the part is absent the gel lies as far below the face as a recess floor or farther;
        # the reconstruction's shallow halo around a recess does not, nor the gentle sag of a
        # curved face (a domed gel) that the face model leaves: deep is at least half the
        # strongest step (a pattern's recess floor, or the part's edge).
        step = float(np.median(contrast[relief])) if relief.any() else thr
        deep = rel < -max(thr, self.boundary_fraction * step, self.absent_step_fraction * strong)
        # The free gel beyond the part's edge may also read no deeper than a recess floor (the
        # reconstruction underestimates a cliff's height); as a piece of the outline's relief it is
        # still larger than any pattern (measured on the carved cube: a 2 mm strip along the view's
        # top read 0.04-0.17 mm low against a 0.48 mm step, and refused 6 of 25 grasps as "two
        # imprints").
        absent = (_absent(deep, mpp, self.pattern_diameter_mm)
                  | _absent(candidate, mpp, self.pattern_diameter_mm))
        window = np.ones((h, w), bool)
        if absent.any():
            # A pattern running into the end of the contact is pressed, not absent.
            pressed = _swallowed_recesses(absent, low, candidate, mpp, self.pattern_diameter_mm)
            absent &= ~pressed
            # The slope of the gel at the part's edge joins the absent region: not the pattern.
            absent |= _touching(candidate | deep, absent) & ~pressed
            r = max(1, round(self.absent_band_mm / mpp))
            window = ~cv2.dilate(absent.view(np.uint8), _disc(r)).view(bool)
        # At the very border of the view the reconstruction has no neighbours: not window.
        window[0, :] = window[-1, :] = window[:, 0] = window[:, -1] = False
        face_level = float(np.median(depth[window & ~low])) if (window & ~low).any() else 0.0
        if window.mean() < 0.05:
            return Segmentation(empty, window, "no contact: the part covers too little of the view",
                                face_depth_mm=face_level, face_plane=plane, contact=contact)
        candidate &= window
        if self.min_wall_slope_fraction > 0:
            # Where the view cuts the imprint, the reconstruction bends the face down beside it
            # (a halo 0.05 mm deep 0.1-0.2 mm out, against 0.00 in full view), which the level
            # above takes as pattern: such pixels lie nearer the face than the floor and have
            # little slope, where a wall's pixels are steep.
            halo = _cut_imprint_halo(candidate, window, depth, rel, top, contrast, radius_px,
                                     self.min_wall_slope_fraction)
            candidate &= ~halo
            boundary[halo] = np.float32(thr)  # the outline (registration contour) follows the mask
        if relief_candidate is not None:
            # The colour gate drops the recess floor where the gel lies flat in it (no slope, so no
            # colour change): in a weak press the gel sags into each arm of the pattern and its
            # lowest line runs along the arm, an open crease that no hole filling closes (measured
            # at 0.2 mm: 28-37 % of the pattern missed, 9 of 25 refused). Relief the gate dropped
            # comes back where it lies between confirmed walls (in their closing over the local
            # radius), at least half a pattern's step deep, nearer the local floor than the face; a
            # face sagging beside the pattern (a stair's lower face) lies outside that closing.
            between = cv2.morphologyEx(candidate.view(np.uint8), cv2.MORPH_CLOSE, _disc(radius_px)).view(bool)
            dropped = relief_candidate & window & ~candidate & (rel < 0.5 * bottom) & (rel < -0.5 * step)
            # A wide floor whose far walls show too little colour (a tilted face presses one side
            # of the pattern less: 40-76 % of the pattern missed in the tilt campaign's refusals)
            # is not between confirmed walls. Inside the confirmed mask's convex hull, a piece of
            # such floor that touches the mask and not the window's edge (the face sagging beyond
            # a stair's edge does) comes back; beyond the hull, the reconstruction's dips beside a
            # strong wall (no slope, no colour) stay out (fill 0.9, 10 % outside the view: taking
            # them cost a grasp each).
            candidate |= (_touching(dropped & between, candidate)
                          | _touching(dropped & _filled_hull(candidate), candidate, avoid=~window, connectivity=8))
        # Inside a wide recess the gel floor is flat again (no colour change): such a hole of the
        # outline lies below its rim; an island of face inside the pattern does not.
        candidate = _fill_recess_holes(candidate, rel, bottom, window, mpp, self.min_island_mm2,
                                       np.pi / 4 * self.pattern_diameter_mm ** 2)
        mask, far_mm2 = _clean(candidate, mpp, self.min_component_mm2, self.pattern_diameter_mm, ~window)
        if far_mm2 >= self.second_imprint_mm2:
            return Segmentation(np.zeros_like(mask), window,
                                f"two imprints in view: a second one of {far_mm2:.2f} mm2 lies beyond "
                                f"the pattern's {self.pattern_diameter_mm} mm", False, face_level,
                                plane, boundary, contact=contact)
        if not mask.any():
            return Segmentation(mask, window, "no pattern in the contact", False, face_level, plane, boundary,
                                contact=contact)
        recess = float(-np.median(bottom[mask]))
        outside = ~window
        touching = cv2.dilate(mask.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool) & outside
        return Segmentation(mask, window, None, bool(touching.any()), face_level, plane, boundary, recess, contact)


def _cut_imprint_halo(candidate: np.ndarray, window: np.ndarray, depth: np.ndarray, rel: np.ndarray,
                      top: np.ndarray, contrast: np.ndarray, radius_px: int,
                      min_slope_fraction: float) -> np.ndarray:
    """The reconstruction's halo in the pieces of ``candidate`` that the sensing window cuts.

    A halo pixel lies in the upper half of the local range (nearer the face than the floor) and
    its slope is below ``min_slope_fraction`` of the steepest slope within ``radius_px``: the
    face bent down beside a wall, not the wall. Only pieces within a pixel of where the window
    ends count: the view's border (its outer ring is never window), or the part's edge, beside
    whose cliff the reconstruction sags the face the same way (carved cube: the exact depth flat
    at 0.5 mm, the reconstruction 0.05 mm low at the edge and 0.02 mm low 1.2 mm in). In full view
    the halo is an order of magnitude smaller and the level is left alone.
    """
    cut = _touching(candidate, ~window, connectivity=8)  # within a pixel of the window's end
    if not cut.any():
        return cut
    sy, sx = np.gradient(cv2.GaussianBlur(depth, (0, 0), 1.0))
    slope = np.hypot(sx, sy)
    steepest = cv2.dilate(slope, _disc(radius_px))
    shallow = (top - rel) < np.float32(0.5) * contrast
    flat_shallow = shallow & (slope < np.float32(min_slope_fraction) * steepest)
    return flat_shallow & cut


def _confirmed(candidate: np.ndarray, contact: np.ndarray, min_share: float) -> np.ndarray:
    """The 8-connected pieces of ``candidate`` of which at least ``min_share`` changed colour."""
    n, labels = cv2.connectedComponents(candidate.view(np.uint8), connectivity=8)
    if n <= 1:
        return candidate
    total = np.bincount(labels.ravel(), minlength=n)
    hit = np.bincount(labels[contact], minlength=n)
    keep = hit >= min_share * np.maximum(total, 1)
    keep[0] = False
    return keep[labels]


def _colour_only_pieces(contact: np.ndarray, candidate: np.ndarray, mm_per_px: float,
                        min_area_mm2: float, rel: np.ndarray, bottom: np.ndarray,
                        low_mm: float) -> np.ndarray:
    """Solid pieces of colour contact (holes filled, less a pixel) that the relief missed.

    The pixel taken off compensates the contact's spread (the colour change passes the noise
    threshold a little outside the recess edge); an opening drops the slivers along pieces the
    relief found; pieces touching the view's border are left to the relief (the part's edge).
    A piece must lie below the face (by ``low_mm``) and nearer the local floor than the face: an
    island of face inside the pattern is also a hole of the colour contact (flat, no slope), and
    filling it read a pattern with an island as its twin without one.
    """
    c8 = contact.view(np.uint8)
    contours, _ = cv2.findContours(c8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(c8)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    extra = cv2.erode(filled, np.ones((3, 3), np.uint8)).view(bool) & ~candidate
    extra = cv2.morphologyEx(extra.view(np.uint8), cv2.MORPH_OPEN, _disc(2))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(extra, connectivity=8)
    if n <= 1:
        return np.zeros_like(contact)
    h, w = contact.shape
    x0, y0 = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
    x1, y1 = x0 + stats[:, cv2.CC_STAT_WIDTH], y0 + stats[:, cv2.CC_STAT_HEIGHT]
    border = (x0 == 0) | (y0 == 0) | (x1 == w) | (y1 == h)
    keep = ~border & (stats[:, cv2.CC_STAT_AREA] * mm_per_px ** 2 >= min_area_mm2)
    keep[0] = False
    for k in np.nonzero(keep)[0]:
        piece = labels == k
        level = float(np.median(rel[piece]))
        keep[k] = level < -low_mm and level < 0.5 * float(np.median(bottom[piece]))
    return keep[labels]


def _touching(region: np.ndarray, seed: np.ndarray, avoid: np.ndarray | None = None,
              connectivity: int = 4) -> np.ndarray:
    """The pieces of ``region`` that touch ``seed`` and, if given, not ``avoid`` (each dilated by a pixel)."""
    n, labels = cv2.connectedComponents(region.view(np.uint8), connectivity=connectivity)
    k3 = np.ones((3, 3), np.uint8)
    keep = np.zeros(n, bool)  # per label (a table lookup: np.isin sorted the whole image)
    keep[labels[cv2.dilate(seed.view(np.uint8), k3).view(bool) & region]] = True
    if avoid is not None:
        keep[labels[cv2.dilate(avoid.view(np.uint8), k3).view(bool) & region]] = False
    keep[0] = False
    return keep[labels]


def _filled_hull(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: the convex hull of ``mask``'s pixels, filled (all False for an empty mask)."""
    hull = np.zeros(mask.shape, np.uint8)
    if mask.any():
        cv2.fillPoly(hull, [cv2.convexHull(cv2.findNonZero(mask.view(np.uint8)))], 1)
    return hull.view(bool)


def _fill_recess_holes(mask: np.ndarray, rel: np.ndarray, bottom: np.ndarray, window: np.ndarray,
                       mm_per_px: float, min_island_mm2: float, max_hole_mm2: float = np.inf) -> np.ndarray:
    """``mask`` with its holes filled where the hole is tiny or lies nearer the recess floor than the face.

    A hole in the middle of a wide recess is its flat floor (no slope, so no colour change and no
    local contrast): it lies about as deep as the floor next to it. An island of face inside the
    pattern lies near the face (relief ~0), however shallow the recess rim around it; comparing it
    with the rim instead (the gel rises to the face there) filled islands of face and read a
    pattern with an island as its twin without one.

    A hole may run into the view's outermost pixel ring (never window: the reconstruction has no
    neighbours there): a pattern that runs off the view has its flat floor cut by the view's edge,
    bounded by the mask and that ring. Holes are therefore taken inside the ring, and one touching
    it is judged like any other. Measured on the outside20 campaign (exact indentation, so not the
    reconstruction): the floor along the view's edge was left out as a crease of 130-180 px, and
    the true pattern fitted at IoU loss 0.09-0.11. Pieces larger than any pattern
    (``max_hole_mm2``) are the face around it, and pieces reaching unseen pixels other than the
    ring (the part's edge) are left alone; a tiny one at the ring may be a sliver of face between
    the pattern and the view's edge, so it is judged by its depth too.
    """
    h, w = mask.shape
    inner = np.zeros((h, w), bool)
    inner[1:-1, 1:-1] = True
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~mask & inner).view(np.uint8), connectivity=4)
    if n <= 2:
        return mask
    out = mask.copy()
    ring_k = np.ones((5, 5), np.uint8)
    area_mm2 = stats[:, cv2.CC_STAT_AREA] * mm_per_px ** 2
    x0, y0 = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
    at_ring = ((x0 == 1) | (y0 == 1) | (x0 + stats[:, cv2.CC_STAT_WIDTH] == w - 1)
               | (y0 + stats[:, cv2.CC_STAT_HEIGHT] == h - 1))
    for k in range(1, n):
        if area_mm2[k] > max_hole_mm2:
            continue
        hole = labels == k
        if not window[hole].all():
            continue
        if area_mm2[k] < min_island_mm2 and not at_ring[k]:
            out |= hole  # smaller than any island of face a pattern can hold
            continue
        ring = cv2.dilate(hole.view(np.uint8), ring_k).view(bool) & mask
        if ring.any() and np.median(rel[hole]) < 0.5 * np.median(bottom[ring]):
            out |= hole
    return out


def _disc(radius_px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


def colour_contact(rgb: np.ndarray, background_rgb: np.ndarray, sigmas: float = 8.0) -> np.ndarray:
    """(H, W) bool: where the colour differs from the background beyond the frame's own noise."""
    mag, noise = colour_change(rgb, background_rgb)
    changed = (mag > sigmas * noise).view(np.uint8)
    # Single noisy pixels are not contact (an opening); gs_sdk dilates and erodes the same way.
    return cv2.morphologyEx(changed, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8)).view(bool)


def colour_change(rgb: np.ndarray, background_rgb: np.ndarray, blur_sigma_px: float = 1.0,
                  trend_px: float = 0.0) -> tuple[np.ndarray, float]:
    """(H, W) float32 magnitude of the colour change to the background, and its noise scale.

    A change of the lighting since the background was taken (LED drift, a stale background) is a
    gain and an offset per channel against the background's own colour; the sensor's colour
    difference removes it first, fitted robustly on the gel the part does not bend
    (:func:`tacpat.sensor.calibration.lighting_gain_offset`, the same correction the depth was
    reconstructed with). With ``trend_px`` the change's broad trend (over that many
    pixels) is taken out too: a face pressed on a domed gel bends the whole contact gently, which
    is contact but says nothing of the pattern, and would otherwise raise the noise scale above
    the pattern's own change. The trend is a running median (:func:`_robust_trend`), not a
    Gaussian: the part's edge in view is a sharp step of colour that must stay out of the residual.
    The noise scale is the median change magnitude after that, so the
    rule holds for any sensor's colours.
    """
    diff, _ = kept_colour_difference(rgb, background_rgb, blur_sigma_px, True)  # read-only
    trend = _robust_trend(diff, trend_px) if trend_px > 0 else np.zeros((1, 1, 3), np.float32)
    mag = _change_magnitude(diff, trend, trend_px > 0)
    # A change below half a grey level is no change, however clean the image (quantisation).
    return mag, max(float(np.median(mag)), 0.5)


@numba.njit(cache=True, nogil=True)
def _change_magnitude(diff: np.ndarray, trend: np.ndarray, detrend: bool) -> np.ndarray:
    """(H, W) float32 |diff - trend| over the channels (``detrend``), else |diff|: one pass.

    The same float32 differences, squares and sum order as NumPy's ``sqrt(((d - t) ** 2).sum(2))``
    ((c0 + c1) + c2), so the figures are NumPy's to the bit (tested)."""
    h, w = diff.shape[0], diff.shape[1]
    out = np.empty((h, w), np.float32)
    for i in range(h):
        for j in range(w):
            e0, e1, e2 = diff[i, j, 0], diff[i, j, 1], diff[i, j, 2]
            if detrend:
                e0, e1, e2 = e0 - trend[i, j, 0], e1 - trend[i, j, 1], e2 - trend[i, j, 2]
            out[i, j] = np.sqrt((e0 * e0 + e1 * e1) + e2 * e2)
    return out


def _robust_trend(a: np.ndarray, scale_px: float) -> np.ndarray:
    """(H, W, C) float32: the broad trend of ``a``, a running median over +-``scale_px``.

    A median keeps a step a step: the sharp colour change along the part's edge in view stays in
    the trend, where a Gaussian spread it over a band its own width wide, and the residual there
    (as large as the step) raised the frame's colour noise scale six-fold in the cell's grasps,
    which cut the pattern's own contact to a third. A pattern covers less than half of the window,
    so the median passes over it too. Computed on a grid of about scale / 8 (the trend is smooth),
    to the nearest grey level.
    """
    h, w = a.shape[:2]
    step = max(1, int(scale_px // 8))
    small = cv2.resize(a, (max(w // step, 1), max(h // step, 1)), interpolation=cv2.INTER_AREA)
    k = 2 * max(1, round(scale_px / step)) + 1
    # OpenCV's large-aperture median (constant time per pixel) takes 8-bit images: the change in
    # grey levels, offset to 128, rounded to a level (below the noise floor of half a level).
    levels = np.clip(np.rint(small + 128.0), 0, 255).astype(np.uint8)
    trend = cv2.medianBlur(levels, k).astype(np.float32) - np.float32(128.0)
    return cv2.resize(trend, (w, h), interpolation=cv2.INTER_LINEAR).reshape(a.shape)


def face_surface(depth: np.ndarray, mm_per_px: float, ball_radius_mm: float = 100.0,
                 min_mm: float = 0.010, reach_mm: float = 10.0) -> tuple[np.ndarray, tuple, float]:
    """The face under the gel: (H, W) float32 height, the plane (a, b, c), and the height noise, mm.

    The face is the upper envelope of the height map (recesses and the free gel beyond the part are
    below it): a plane fitted to the pixels not clearly below the current estimate, a few times
    over, then corrected by the envelope of a ball of ``ball_radius_mm`` rolled over the residual
    from above (a grey closing with a paraboloid, :func:`_ball_closing`). The ball touches every
    point of a face curved less than itself (a tilted or domed face, a slow drift of the
    reconstruction), bridges a recess, and leaves a cliff only along its own curve, so the gel
    beyond the part's edge stays below the face for several millimetres. A Gaussian average of the
    face pixels (the previous correction) could not follow a domed gel: on a slope, the average at
    the edge of the pixels it keeps lies above them, so each round dropped more of the face.
    Computed on a ~0.25 mm grid (the face is smooth).
    """
    h, w = depth.shape
    step = max(1, round(0.25 / mm_per_px))
    hs, ws = max(h // step, 2), max(w // step, 2)
    small = cv2.resize(depth, (ws, hs), interpolation=cv2.INTER_AREA)
    # Pixel coordinates (full resolution) of the small grid's cells.
    vv, uu = np.mgrid[0:hs, 0:ws].astype(np.float32)
    uu, vv = (uu + 0.5) * (w / ws) - 0.5, (vv + 0.5) * (h / hs) - 0.5
    # The height noise: spread of the fine detail (what a smooth face does not explain), robust
    # to the few pixels of relief; large-scale shape (a domed gel, tilt, drift) does not count.
    detail = depth - cv2.GaussianBlur(depth, (0, 0), 2.0)
    noise = 1.4826 * float(np.median(np.abs(detail[::2, ::2] - np.median(detail[::2, ::2])))) + 1e-6
    tol = max(3.0 * noise, min_mm)
    coef = np.array([0.0, 0.0, float(np.median(small))])
    keep = np.ones(small.shape, bool)
    for _ in range(4):
        res = small - (coef[0] * uu + coef[1] * vv + coef[2])
        keep = res > -tol if keep.sum() < keep.size else res > np.median(res) - tol
        if keep.sum() < 3:
            break
        a = np.column_stack([uu[keep], vv[keep], np.ones(int(keep.sum()), np.float32)])
        coef, *_ = np.linalg.lstsq(a, small[keep], rcond=None)
    res = (small - (coef[0] * uu + coef[1] * vv + coef[2])).astype(np.float32)
    cell_mm = step * mm_per_px
    corr = _ball_closing(res, cell_mm, ball_radius_mm, reach_mm)
    # the envelope is flat-topped over a bridged recess; a light smoothing rounds its corners
    corr = cv2.GaussianBlur(corr, (0, 0), max(0.5 / cell_mm, 0.5))
    plane = tuple(float(c) for c in coef)
    face = _plane_image(plane, (h, w)) + cv2.resize(corr, (w, h), interpolation=cv2.INTER_LINEAR)
    return face.astype(np.float32), plane, noise


def _ball_closing(height: np.ndarray, cell_mm: float, radius_mm: float, reach_mm: float) -> np.ndarray:
    """Grey closing of ``height`` (mm) by a paraboloid of ``radius_mm``: a ball rolled over it from above.

    The paraboloid ``(dx^2 + dy^2) / 2R`` is separable, so dilation and erosion are two 1-D passes
    each, over offsets up to ``reach_mm``; the image border neither adds nor removes height.
    """
    k_max = max(1, round(reach_mm / cell_mm))
    a = height.astype(np.float32)
    for dilate in (True, False):
        for axis in (0, 1):
            k_axis = min(k_max, a.shape[axis] - 1)
            drops = np.array([(k * cell_mm) ** 2 / (2.0 * radius_mm) for k in range(k_axis + 1)], np.float32)
            if axis == 0:
                a = _parabola_pass_rows(a, drops, dilate)
            else:  # the same pass on the transpose: the inner loop runs along memory
                a = np.ascontiguousarray(_parabola_pass_rows(np.ascontiguousarray(a.T), drops, dilate).T)
    return a


# No NaN or infinity reaches here (a face height in mm), so max / min may be the CPU's own.
@numba.njit(cache=True, nogil=True, fastmath={"nnan", "ninf", "nsz"})
def _parabola_pass_rows(a: np.ndarray, drops: np.ndarray, dilate: bool) -> np.ndarray:
    """One 1-D pass along axis 0: ``out[i] = max_k a[i + k] - drops[|k|]`` over the rows inside the
    image (dilation), or ``min_k a[i + k] + drops[|k|]`` (erosion). float32 throughout, so the
    result is the one of the same sums in NumPy to the bit (a max or min is exact)."""
    h, w = a.shape
    out = a.copy()
    for i in range(h):
        for k in range(1, drops.size):
            d = drops[k]
            for src in (i - k, i + k):
                if src < 0 or src >= h:
                    continue
                if dilate:
                    for j in range(w):
                        out[i, j] = max(out[i, j], a[src, j] - d)
                else:
                    for j in range(w):
                        out[i, j] = min(out[i, j], a[src, j] + d)
    return out


def _absent(low: np.ndarray, mm_per_px: float, pattern_diameter_mm: float) -> np.ndarray:
    """Low regions touching the image border that are larger than any pattern: the part is not there.

    Beyond the part's edge in view (or beyond the contact of a tilted face) the gel is free and
    lies below the face, like a recess; but a recess is a pattern's piece, never larger than the
    pattern, and ringed by face except where it leaves the view.
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats(low.view(np.uint8), connectivity=4)
    if n <= 1:
        return np.zeros_like(low)
    h, w = low.shape
    x0, y0 = stats[1:, cv2.CC_STAT_LEFT], stats[1:, cv2.CC_STAT_TOP]
    x1, y1 = x0 + stats[1:, cv2.CC_STAT_WIDTH], y0 + stats[1:, cv2.CC_STAT_HEIGHT]
    border = (x0 == 0) | (y0 == 0) | (x1 == w) | (y1 == h)
    extent_mm = np.hypot(x1 - x0, y1 - y0) * mm_per_px
    big = np.nonzero(border & (extent_mm > pattern_diameter_mm))[0] + 1
    if big.size == 0:
        return np.zeros_like(low)
    keep = np.zeros(n, bool)
    keep[big] = True
    return keep[labels]


def _swallowed_recesses(absent: np.ndarray, low: np.ndarray, candidate: np.ndarray, mm_per_px: float,
                        pattern_diameter_mm: float) -> np.ndarray:
    """(H, W) bool: recess floors the absent region took, with the walls around them.

    A flat face touches the gel over a convex region: the whole view on a flat gel, a disc on a
    domed one, cut straight by a tilt. A pattern near the end of that contact can run into it; its
    recess floor and the free gel beyond are then one low region, larger than a pattern, and the
    whole pattern read as absent (the second GelSight's domed gel, patterns 3.5 mm from the view's
    centre: 2 of 25 grasps "no pattern in the contact"). Inside the convex hull of the pattern's
    walls (candidate pieces no larger than a pattern, outside the absent region) and the face
    around them the gel is pressed, and a piece of the absent region there that is no larger than a
    pattern and ringed mostly by those walls is a recess floor (measured: 77-83 % of its ring; the
    slope along a curved part's edge, which bulges into the hull, 0-1 %). The walls belong in the
    hull: where the pattern notches the end of the contact, the face's hull alone stops at the
    chord across the notch and left the floor beyond it absent (second GelSight, 200 grasps: 6
    refused with 24-58 % of the pattern in the window).
    """
    h, w = low.shape
    none = np.zeros((h, w), bool)
    _, lab_c, st_c, _ = cv2.connectedComponentsWithStats(candidate.view(np.uint8), connectivity=8)
    small = np.hypot(st_c[:, cv2.CC_STAT_WIDTH], st_c[:, cv2.CC_STAT_HEIGHT]) * mm_per_px <= pattern_diameter_mm
    small[0] = False
    walls = small[lab_c] & ~absent
    n, labels = cv2.connectedComponents((~low).view(np.uint8), connectivity=4)
    near = cv2.dilate(walls.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    borders = np.bincount(labels[near & ~low], minlength=n)
    borders[0] = 0
    if borders.max() == 0:
        return none
    inside = absent & _filled_hull((borders > 0)[labels] | walls)
    n_in, lab_in, st_in, _ = cv2.connectedComponentsWithStats(inside.view(np.uint8), connectivity=4)
    if n_in <= 1:
        return none
    # each piece's ring: the pixels next to it (the piece a ring pixel touches, by a dilation of the labels)
    ring_of = cv2.dilate(lab_in.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int64)
    ring = (ring_of > 0) & ~inside
    ring_px = np.bincount(ring_of[ring], minlength=n_in)
    walled_px = np.bincount(ring_of[ring & walls], minlength=n_in)
    extent_mm = np.hypot(st_in[:, cv2.CC_STAT_WIDTH], st_in[:, cv2.CC_STAT_HEIGHT]) * mm_per_px
    floor = (extent_mm <= pattern_diameter_mm) & (walled_px >= 0.5 * np.maximum(ring_px, 1))
    floor[0] = False
    if not floor.any():
        return none
    floors = floor[lab_in]
    touched = np.unique(lab_c[cv2.dilate(floors.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool) & walls])
    return floors | (np.isin(lab_c, touched[touched > 0]) & walls)


def _local_range(rel: np.ndarray, low: np.ndarray, radius_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(top, bottom), (H, W) float32: the highest and lowest relief within ``radius_px`` of each pixel.

    Grey dilation and erosion with a disc, on the bounding box of the low pixels only (elsewhere
    both are the relief itself: no contrast).
    """
    top, bottom = rel.copy(), rel.copy()
    if not low.any():
        return top, bottom
    v, u = np.nonzero(low)
    h, w = low.shape
    v0, v1 = max(v.min() - 2 * radius_px, 0), min(v.max() + 2 * radius_px + 1, h)
    u0, u1 = max(u.min() - 2 * radius_px, 0), min(u.max() + 2 * radius_px + 1, w)
    crop = np.ascontiguousarray(rel[v0:v1, u0:u1], dtype=np.float32)
    disc = _disc(radius_px)
    top[v0:v1, u0:u1] = cv2.dilate(crop, disc, borderType=cv2.BORDER_REPLICATE)
    bottom[v0:v1, u0:u1] = cv2.erode(crop, disc, borderType=cv2.BORDER_REPLICATE)
    return top, bottom


def _plane_image(plane: tuple, shape_hw: tuple[int, int], v0: int = 0, u0: int = 0) -> np.ndarray:
    """Height of the plane on rows v0.. and columns u0.. of a (H, W) window."""
    v = np.arange(v0, v0 + shape_hw[0])[:, None]  # broadcast: the same sums as on a full grid
    u = np.arange(u0, u0 + shape_hw[1])[None, :]
    return (plane[0] * u + plane[1] * v + plane[2]).astype(np.float32)


def _clean(low: np.ndarray, mm_per_px: float, min_component_mm2: float,
           pattern_diameter_mm: float, outside: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Drop specks and pieces far from the main pattern piece.

    Returns the mask and the area (mm2) of the largest piece dropped for lying too far away that
    could be a second imprint: a piece touching ``outside`` (not sensing window: the part's edge,
    the end of the contact) is the gel bending there, not an imprint (measured in the cell: the
    corner of a cylinder's flat, 0.58 mm2, refused a whole grasp as "two imprints").
    """
    n, labels, stats, cents = cv2.connectedComponentsWithStats(low.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(low), 0.0
    areas_mm2 = stats[1:, cv2.CC_STAT_AREA] * mm_per_px ** 2
    big = np.nonzero(areas_mm2 >= min_component_mm2)[0] + 1
    if big.size == 0:
        return np.zeros_like(low), 0.0
    main = big[np.argmax(stats[big, cv2.CC_STAT_AREA])]
    near = np.linalg.norm(cents[big] - cents[main], axis=1) * mm_per_px <= pattern_diameter_mm / 2
    keep = np.zeros(n, bool)
    keep[big[near]] = True
    far = big[~near]
    if outside is not None and far.size:
        edge = cv2.dilate(outside.view(np.uint8), np.ones((5, 5), np.uint8)).view(bool)
        far = far[~np.isin(far, np.unique(labels[edge]))]
    far_mm2 = float(areas_mm2[far - 1].max()) if far.size else 0.0
    return keep[labels], far_mm2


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
        return Segmentation(best, base.window, None, base.incomplete, base.face_depth_mm, base.face_plane,
                            base.boundary, base.recess_depth_mm, base.contact)


def make_segmenter(name: str, weights: Path | None = None) -> Segmenter:
    """The segmenter named in the config ("classical" or "fastsam")."""
    if name == "classical":
        return ClassicalSegmenter()
    if name == "fastsam":
        if weights is None:
            raise TacpatError("perception.segmenter is 'fastsam' but perception.fastsam_weights is not set")
        return FastSamSegmenter(Path(weights))
    raise TacpatError(f"unknown segmenter {name!r}; use 'classical' or 'fastsam'")


def imprint_contour_mm(frame: TactileFrame, seg: Segmentation) -> np.ndarray:
    """(K, 2) sub-pixel outline of the imprint in the sensor frame, mm.

    Marching squares (skimage) on the segmentation's ``boundary`` field at 0 (the level that
    defines the mask, ``boundary_fraction`` of the way from face to floor), on a crop around the
    mask; only outline points next to the mask and inside the sensing window are kept (the
    window's own edge is not the pattern's).
    """
    from skimage.measure import find_contours

    from tacpat.coordinates import mm_from_px

    v, u = np.nonzero(seg.mask)
    h, w = seg.mask.shape
    v0, v1 = max(v.min() - 3, 0), min(v.max() + 4, h)
    u0, u1 = max(u.min() - 3, 0), min(u.max() + 4, w)
    field = seg.boundary[v0:v1, u0:u1].astype(np.float64)
    near = cv2.dilate(seg.mask[v0:v1, u0:u1].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    inner = cv2.erode(seg.window[v0:v1, u0:u1].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    field = np.where(near, field, 1.0)  # other low regions do not make contours
    pts, tangents = [], []
    for c in find_contours(field, 0.0):
        if len(c) < 3:
            continue
        closed = np.allclose(c[0], c[-1])
        nxt = np.roll(c, -1, axis=0) if closed else np.vstack([c[1:], c[-1:]])
        prv = np.roll(c, 1, axis=0) if closed else np.vstack([c[:1], c[:-1]])
        pts.append(c)
        tangents.append(nxt - prv)
    if not pts:
        return np.zeros((0, 2))
    rc, tg = np.concatenate(pts), np.concatenate(tangents)
    ri = np.clip(np.round(rc[:, 0]).astype(int), 0, v1 - v0 - 1)
    ci = np.clip(np.round(rc[:, 1]).astype(int), 0, u1 - u0 - 1)
    keep = inner[ri, ci] & (np.hypot(tg[:, 0], tg[:, 1]) > 1e-9)  # a repeated point has no direction
    rc = rc[keep]
    uv = np.column_stack([rc[:, 1] + u0, rc[:, 0] + v0])
    return mm_from_px(uv, (h, w), frame.mm_per_px)
