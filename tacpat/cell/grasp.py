"""Simulated grasp physics of a parallel gripper with flat fingers (Hand-E), as the paper relies on.

The part stands upright on the table; the tool points straight down over it. The model, in the
tool's horizontal plane (x closing axis, y along the pads = the paper's Y):

1. Approach: both pads open at x = +-opening/2. A pad that would land on the part is a failed
   grasp; so is a part turned more than ``max_yaw_deg`` against the pads (the flat fingers would
   not square it: they catch an edge).
2. Closing, squaring: the pad with the smaller gap touches first, at the part's extreme point
   along x (a corner of a box). As it pushes, the part turns until its gripped face lies flat on
   the pad. ``squaring_pivot = contact_corner``: it turns about that first contact point, which
   does not slide along the pad (friction against the pad beats friction on the table); this is
   why the paper's Y_ref differs from its Y perturbation by up to ~(half width) x theta.
   ``centre``: it turns about its own centre (no Y shift), the other bound.
   A residual yaw ``residual_yaw_deg`` (uniform +-) may stay (gel compliance); the sensor cannot see it.
3. Centring: both pads move symmetrically, so the part ends centred on the closing axis
   (the midpoint of its extent along x at tool x = 0). Its offset along y (the paper's Y) stays.
4. Lifting: gravity on an off-centre part turns it in the pad plane (about the closing axis) by a
   residual rotation, uniform in +-``residual_rotation_deg``, unknown to the robot; the sensor sees it
   as the imprint's in-plane angle.

Nothing else moves: the part keeps its height (it stood on the table) and its rotation about the
closing axis before lifting is 0 (upright part, vertical tool).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tacpat.cell.transforms import inv, rot_x, rot_z, translation


@dataclass(frozen=True)
class GraspResult:
    ok: bool
    reason: str | None
    T_tool_part: np.ndarray | None = None   # true pose of the part in the gripper after lifting
    width_mm: float | None = None           # pad distance when closed (the part's extent along x)
    yaw_squared_deg: float = 0.0            # how far the fingers turned the part
    pivot_shift_y_mm: float = 0.0           # Y the squaring added (contact-corner pivot)


def hull_points(vertices_part_mm: np.ndarray) -> np.ndarray:
    """Vertices of the part's footprint hull (3D points, part frame): enough for contact along x.

    Compute once per part and keep it (the cell's world does).
    """
    from scipy.spatial import ConvexHull

    v = np.asarray(vertices_part_mm, dtype=float)
    return np.ascontiguousarray(v[ConvexHull(v[:, :2]).vertices])


def close_on_part(T_base_tool: np.ndarray, T_base_part: np.ndarray, hull_part_mm: np.ndarray,
                  T_part_pattern: np.ndarray, finger: str, opening_mm: float, cfg,
                  rng: np.random.Generator) -> GraspResult:
    """Close the gripper at ``T_base_tool`` on a part standing at ``T_base_part``.

    ``hull_part_mm``: footprint hull points of the part (part frame), from :func:`hull_points`;
    ``T_part_pattern``: the engraved face (its z into the part) must face the sensor finger;
    ``cfg``: :class:`tacpat.config.GraspSimConfig`.
    """
    T = inv(T_base_tool) @ np.asarray(T_base_part, float)
    # the face normal into the part must point from the sensor finger to the other: +x for -x
    n = T[:3, :3] @ np.asarray(T_part_pattern, float)[:3, 2]
    want = np.array([1.0, 0.0]) if finger == "-x" else np.array([-1.0, 0.0])
    if abs(n[2]) > 0.2:
        return GraspResult(False, f"grasp: the engraved face is not vertical in the gripper (normal z {n[2]:+.2f})")
    yaw = float(np.degrees(np.arctan2(want[0] * n[1] - want[1] * n[0], want @ n[:2])))
    # yaw = angle from the target direction to n; turning the part by -yaw squares it
    if abs(yaw) > cfg.max_yaw_deg:
        return GraspResult(False, f"grasp: part turned {yaw:+.1f} deg against the pads "
                                  f"(> {cfg.max_yaw_deg} deg): the flat fingers cannot square it")
    pts = (T[:3, :3] @ hull_part_mm.T).T + T[:3, 3]
    half = opening_mm / 2.0
    gap_minus, gap_plus = pts[:, 0].min() + half, half - pts[:, 0].max()
    if min(gap_minus, gap_plus) <= 0:
        return GraspResult(False, f"grasp: a pad lands on the part (gaps {gap_minus:.1f} / {gap_plus:.1f} mm at "
                                  f"{opening_mm:.0f} mm opening)")
    if cfg.squaring_pivot == "contact_corner":
        pivot = pts[np.argmin(pts[:, 0])] if gap_minus <= gap_plus else pts[np.argmax(pts[:, 0])]
    else:
        c = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        pivot = np.array([c[0], c[1], 0.0])
    turn = -yaw + (rng.uniform(-cfg.residual_yaw_deg, cfg.residual_yaw_deg) if cfg.residual_yaw_deg else 0.0)
    about = translation(pivot[0], pivot[1], 0.0) @ rot_z(turn) @ translation(-pivot[0], -pivot[1], 0.0)
    y_before = T[1, 3]
    T = about @ T
    pts = (T[:3, :3] @ hull_part_mm.T).T + T[:3, 3]
    centre_x = 0.5 * (pts[:, 0].min() + pts[:, 0].max())
    width = float(pts[:, 0].max() - pts[:, 0].min())
    T = translation(-centre_x, 0.0, 0.0) @ T
    shift_y = float(T[1, 3] - y_before)
    if cfg.residual_rotation_deg:
        T = rot_x(rng.uniform(-cfg.residual_rotation_deg, cfg.residual_rotation_deg)) @ T
    return GraspResult(True, None, T, width, yaw_squared_deg=-yaw, pivot_shift_y_mm=shift_y)
