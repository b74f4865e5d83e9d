"""Small 4x4 helpers for the cell (mm, degrees). Naming follows :mod:`tacpat.coordinates`."""

from __future__ import annotations

import numpy as np


def translation(x_mm: float = 0.0, y_mm: float = 0.0, z_mm: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x_mm, y_mm, z_mm)
    return T


def rot_x(deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def rot_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def rot_y(deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    T = np.eye(4)
    T[0, 0], T[0, 2], T[2, 0], T[2, 2] = c, s, -s, c
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def yaw_deg(T: np.ndarray) -> float:
    """Rotation of the frame's x axis about the parent's z, degrees (for upright frames)."""
    return float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))


def angle_about_deg(T: np.ndarray, axis: int) -> float:
    """Small rotation angle of ``T`` about one of its parent's axes (0 x, 1 y, 2 z), degrees."""
    R = T[:3, :3]
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    return float(np.degrees(np.arctan2(R[j, i], R[i, i])))


def tilt_deg(T_base_tool: np.ndarray) -> float:
    """Angle between the tool's approach axis (z) and straight down (base -z), degrees."""
    cos = float(np.clip(-T_base_tool[2, 2], -1.0, 1.0))
    return float(np.degrees(np.arccos(cos)))


def tool_down(x_mm: float, y_mm: float, z_mm: float, yaw: float = 0.0) -> np.ndarray:
    """A tool pose pointing straight down (tool z = base -z), its x axis at ``yaw`` deg about base z."""
    return translation(x_mm, y_mm, z_mm) @ rot_z(yaw) @ rot_x(180.0)
