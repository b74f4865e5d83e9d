"""What a 3D camera hands the line: a depth image with its intrinsics and pose, and detections.

The camera's optical frame is the RealSense / OpenCV one: x right, y down (image u, v), z out of
the lens along the view. Pixel (u, v) names the pixel centre; a pixel's depth is its z in that
frame, in mm (0 = no return), so a point is  z * K^-1 (u, v, 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from tacpat.errors import TacpatError


@dataclass(frozen=True)
class SceneTruth:
    """What the simulator knows and a real camera does not: for evaluation only.

    ``labels`` (H, W) int16: index into ``names`` of the part each pixel's ray hit, -1 for the
    table or nothing. ``T_base_part``: the true pose of each part.
    """

    names: tuple[str, ...]
    labels: np.ndarray
    T_base_part: dict[str, np.ndarray]
    T_base_camera_true: np.ndarray  # where the camera really is (the image carries the calibrated one)


@dataclass(frozen=True)
class DepthImage:
    """One depth frame: z per pixel in mm (0 = no return), intrinsics, the camera's pose."""

    depth_mm: np.ndarray          # (H, W) float32, z in the optical frame, 0 = no return
    K: np.ndarray                 # (3, 3) intrinsics, px
    T_base_camera: np.ndarray     # (4, 4) mm: the camera's calibrated pose in the robot base
    timestamp_s: float
    camera_id: str
    truth: SceneTruth | None = field(default=None, repr=False)  # simulator only

    def __post_init__(self) -> None:
        d = np.asarray(self.depth_mm)
        if d.ndim != 2 or d.size == 0:
            raise TacpatError(f"DepthImage.depth_mm must be a non-empty (H, W) array, got shape {d.shape}")
        if np.asarray(self.K).shape != (3, 3) or np.asarray(self.T_base_camera).shape != (4, 4):
            raise TacpatError("DepthImage needs K (3, 3) and T_base_camera (4, 4)")

    @property
    def shape_hw(self) -> tuple[int, int]:
        return self.depth_mm.shape

    def points_camera_mm(self, stride_px: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Back-projected points (N, 3) in the optical frame, mm, and their pixel indices (N, 2) (v, u)."""
        d = np.asarray(self.depth_mm, dtype=np.float64)[::stride_px, ::stride_px]
        v, u = np.nonzero(np.isfinite(d) & (d > 0))
        z = d[v, u]
        v_px, u_px = v * stride_px, u * stride_px
        K = np.asarray(self.K, dtype=np.float64)
        x = (u_px - K[0, 2]) / K[0, 0] * z
        y = (v_px - K[1, 2]) / K[1, 1] * z
        return np.column_stack([x, y, z]), np.column_stack([v_px, u_px])

    def points_base_mm(self, stride_px: int = 1) -> np.ndarray:
        """Back-projected points (N, 3) in the robot base frame, mm (pixels with no return left out)."""
        p, _ = self.points_camera_mm(stride_px)
        T = np.asarray(self.T_base_camera, dtype=np.float64)
        return p @ T[:3, :3].T + T[:3, 3]


@dataclass(frozen=True)
class Detection:
    """A part found on the table: which model it matched and its pose in the robot base.

    ``T_base_part`` puts the model's part frame in the base frame (mm). ``fitness``: share of the
    part's points within the ICP distance of the fitted model; ``rmse_mm``: their RMS distance;
    ``n_points``: points in the part's cluster. ``truth_name``: the simulated part these points
    came from (simulator only, for evaluation; never used to estimate anything).
    ``yaw_symmetry_deg``: the model looks the same from above after this turn (90 for a cube,
    360 when no turn does), so the yaw is only known modulo it.
    """

    model: str
    T_base_part: np.ndarray
    fitness: float
    rmse_mm: float
    n_points: int
    truth_name: str | None = None
    yaw_symmetry_deg: float = 360.0


class DepthCamera(Protocol):
    """A 3D camera: a depth frame on request."""

    def capture(self) -> DepthImage: ...

    def close(self) -> None: ...


def intrinsics_from_config(cfg) -> np.ndarray:
    """K (3, 3) from ``cell.camera``: the calibrated values if given, else from the field of view."""
    w, h = cfg.width_px, cfg.height_px
    fx = cfg.fx_px if cfg.fx_px is not None else (w / 2) / np.tan(np.deg2rad(cfg.fov_h_deg) / 2)
    fy = cfg.fy_px if cfg.fy_px is not None else (h / 2) / np.tan(np.deg2rad(cfg.fov_v_deg) / 2)
    cx = cfg.cx_px if cfg.cx_px is not None else (w - 1) / 2
    cy = cfg.cy_px if cfg.cy_px is not None else (h - 1) / 2
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def T_from_xyz_rpy(position_mm, rpy_deg) -> np.ndarray:
    """4x4 from a position (mm) and roll, pitch, yaw (deg) about the fixed x, y, z axes."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = position_mm
    return T


def T_base_camera_from_config(cfg) -> np.ndarray:
    """The camera's configured (calibrated) pose in the robot base, 4x4 mm."""
    return T_from_xyz_rpy(cfg.position_mm, cfg.rpy_deg)


def yaw_deg_of(T: np.ndarray) -> float:
    """Rotation about the base z axis of a pose whose z is (close to) vertical, deg."""
    R = np.asarray(T)[:3, :3]
    return float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
