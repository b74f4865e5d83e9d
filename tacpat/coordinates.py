"""Coordinate frames and the pixel <-> millimetre convention, written down once.

Sensor frame (the tactile image)
    Origin at the image centre on the undeformed gel surface, x along image columns (u, rightwards),
    y along image rows (v, downwards), z = x cross y, i.e. from the camera towards the part. A point
    of the gel pressed in by ``depth_mm`` (positive, the frame's depth map) sits at z = -depth_mm.
    Pixel index (u, v) names the *centre* of pixel column u, row v, so the image centre of a
    W x H image is at (u, v) = ((W - 1) / 2, (H - 1) / 2), and
        u = (W - 1) / 2 + x_mm / mm_per_px,     v = (H - 1) / 2 + y_mm / mm_per_px.

Pattern frame
    Origin at the area centroid of the pattern on the part face, x/y in the face plane, z INTO the
    part (the direction the sensor looks when it touches the face), so the engraved recess occupies
    0 < z <= depth_mm. Seen from outside the part, x is to the right and y downwards: a sensor
    touching the face at pose (0, 0, 0) has its frame equal to the pattern frame, which is what
    makes the image convention below physical (an outward z would show every pattern mirrored).
    A pattern at pose (x_mm, y_mm, theta_deg) in the sensor frame maps a pattern-frame point p to
    R(theta) @ p + (x_mm, y_mm)  with R the usual 2D rotation (x towards y, which on the image with
    v downwards looks clockwise); in 3D, T_sensor_pattern = T_from_pose_2d(x, y, theta) with the
    face at the sensor's z = -press depth.

Transforms are named ``T_<to>_<from>`` (4x4, millimetres) so that ``T_part_pattern @ p_pattern``
gives a point in the part frame.
"""

from __future__ import annotations

import numpy as np


def rotation_2d(theta_deg: float) -> np.ndarray:
    """2x2 rotation matrix for an in-plane angle in degrees."""
    t = np.deg2rad(theta_deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s], [s, c]])


def pose_points_mm(points_mm: np.ndarray, x_mm: float = 0.0, y_mm: float = 0.0,
                   theta_deg: float = 0.0) -> np.ndarray:
    """Move pattern-frame points (..., 2) to the sensor frame at pose (x_mm, y_mm, theta_deg)."""
    pts = np.asarray(points_mm, dtype=float)
    return pts @ rotation_2d(theta_deg).T + np.array([x_mm, y_mm])


def px_from_mm(points_mm: np.ndarray, shape_hw: tuple[int, int], mm_per_px: float) -> np.ndarray:
    """Sensor-frame points in mm (..., 2) -> pixel coordinates (u, v) (..., 2), float."""
    h, w = shape_hw
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    return np.asarray(points_mm, dtype=float) / mm_per_px + centre


def mm_from_px(points_px: np.ndarray, shape_hw: tuple[int, int], mm_per_px: float) -> np.ndarray:
    """Pixel coordinates (u, v) (..., 2) -> sensor-frame points in mm (..., 2)."""
    h, w = shape_hw
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    return (np.asarray(points_px, dtype=float) - centre) * mm_per_px


def T_from_pose_2d(x_mm: float, y_mm: float, theta_deg: float) -> np.ndarray:
    """4x4 transform for an in-plane pose (rotation about z, then translation in x/y)."""
    T = np.eye(4)
    T[:2, :2] = rotation_2d(theta_deg)
    T[:2, 3] = (x_mm, y_mm)
    return T
