"""Does the part go into its shadow box? Decided from the geometry of the real meshes.

The part, held at its *true* pose in the gripper, is brought over the hole by the commanded tool
pose and lowered straight down along the box's -z. Assumptions (docs/cell.md, "insertion"):

* The descent is vertical and the part keeps its pose in the gripper until it is in: what
  must pass through the opening is the part's lowest ``depth_mm`` (in the box frame, tilted as it
  hangs), so its *silhouette* is the projection of that portion onto the box's xy plane
  (exact polygon geometry with manifold3d: the mesh trimmed at the depth, projected; shapely is
  not installed and not needed).
* Without a chamfer (``chamfer_mm: 0``) the part goes in iff its silhouette lies inside the hole's
  outline (an area outside of at most ``AREA_TOL_MM2``: numerical noise, about 1 um of protrusion). Any overlap is a crash
  on the box's top edge: no compliance, no search motion, as in the paper's Table I.
* With a chamfer of width c the opening is the hole grown by c (rounded corners): a silhouette
  inside that mouth touches the chamfer and is pushed sideways (the gel and the Hand-E's fingers
  give laterally) by at most c towards the hole's centre; it goes in iff, after that shift, it
  lies inside the hole. Tilt is never corrected by the chamfer.
* The hole is rigid, the part is rigid at its nominal CAD size (MJF tolerances are not modelled),
  friction is not modelled beyond "a part that fits, slides in".
"""

from __future__ import annotations

from dataclasses import dataclass

import manifold3d
import numpy as np

AREA_TOL_MM2 = 1e-5   # mm2 outside the hole still counted as inside (numerical; ~1 um of protrusion)
_CIRCLE_SEGMENTS = 360    # circumscribed: the polygon lies at most 0.6 um outside a D31.5 circle
_SEARCH_MAX_MM = 20.0


@dataclass(frozen=True)
class InsertionResult:
    inserted: bool
    reason: str
    margin_mm: float          # > 0: clearance left all round (min), < 0: how far the part sticks out
    shift_mm: float = 0.0     # lateral push by the chamfer


def hole_outline(hole) -> manifold3d.CrossSection:
    """The hole's outline in the box frame (:class:`tacpat.config.HoleConfig`)."""
    if hole.shape == "rect":
        lx, ly = hole.size_mm
        return manifold3d.CrossSection.square((lx, ly), center=True)
    if hole.shape == "circle":
        # circumscribed polygon, so the hole is never smaller than its diameter
        r = hole.diameter_mm / 2.0 / np.cos(np.pi / _CIRCLE_SEGMENTS)
        return manifold3d.CrossSection.circle(r, _CIRCLE_SEGMENTS)
    pts = np.asarray(hole.points_mm, float)
    return manifold3d.CrossSection([pts], manifold3d.FillRule.Positive)


def part_manifold(mesh) -> manifold3d.Manifold:
    """A trimesh part as a manifold solid (mm, part frame)."""
    return manifold3d.Manifold(manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint64)))


def silhouette(part: manifold3d.Manifold, T_box_part: np.ndarray, depth_mm: float) -> manifold3d.CrossSection:
    """Outline, on the box's xy plane, of the part's lowest ``depth_mm`` at pose ``T_box_part``."""
    m = part.transform(np.asarray(T_box_part, float)[:3, :4])
    z_min = m.bounding_box()[2]
    low = m.trim_by_plane((0.0, 0.0, -1.0), -(z_min + depth_mm))
    proj = low.project()
    return manifold3d.CrossSection(proj.to_polygons(), manifold3d.FillRule.Positive)


def _outside(s: manifold3d.CrossSection, h: manifold3d.CrossSection) -> float:
    return float((s - h).area())


def _centre(cs: manifold3d.CrossSection) -> np.ndarray:
    b = cs.bounds()
    return np.array([(b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0])


def _margin_mm(s: manifold3d.CrossSection, h: manifold3d.CrossSection) -> float:
    """Signed distance: largest d with s inside h shrunk by d (> 0), or -(smallest d with s in h grown)."""
    inside = _outside(s, h) <= AREA_TOL_MM2
    lo, hi = 0.0, _SEARCH_MAX_MM
    for _ in range(16):       # 20 mm / 2^16: 0.3 um
        mid = 0.5 * (lo + hi)
        grown = h.offset(-mid if inside else mid, manifold3d.JoinType.Miter if inside else manifold3d.JoinType.Round)
        ok = _outside(s, grown) <= AREA_TOL_MM2
        if inside == ok:   # inside: still fits after shrinking -> more; outside: still out -> more
            lo = mid
        else:
            hi = mid
    return lo if inside else -hi


def check_insertion(part: manifold3d.Manifold, T_box_part: np.ndarray, box) -> InsertionResult:
    """Insert ``part`` (part frame) held at ``T_box_part`` (box frame) into ``box`` (BoxConfig)."""
    hole = hole_outline(box.hole)
    s = silhouette(part, T_box_part, box.depth_mm)
    if s.is_empty():
        return InsertionResult(False, "insertion: the part has no outline below the opening", -np.inf)
    if _outside(s, hole) <= AREA_TOL_MM2:
        m = _margin_mm(s, hole)
        return InsertionResult(True, f"fits: {m:.3f} mm clearance left", m)
    margin = _margin_mm(s, hole)
    c = float(box.chamfer_mm)
    if c > 0:
        mouth = hole.offset(c, manifold3d.JoinType.Round)
        if _outside(s, mouth) <= AREA_TOL_MM2:
            t = _centre(hole) - _centre(s)
            n = float(np.hypot(*t))
            if n > c:
                t = t * (c / n)
            moved = s.translate(tuple(t))
            if _outside(moved, hole) <= AREA_TOL_MM2:
                return InsertionResult(True, f"guided by the {c} mm chamfer (pushed {np.hypot(*t):.3f} mm)",
                                       margin, float(np.hypot(*t)))
            return InsertionResult(False, f"crash: caught in the chamfer but does not fit the hole "
                                          f"(sticks out {-margin:.3f} mm)", margin)
    return InsertionResult(False, f"crash on the box edge: the part sticks out {-margin:.3f} mm past the hole",
                           margin)
