"""The 3D camera above the table (Intel RealSense L515 in the paper): depth images and part poses.

- :class:`DepthImage`, :class:`Detection`, the :class:`DepthCamera` protocol (``camera_types``);
- :class:`SimulatedDepthCamera` (``camera_sim``): ray-cast depth of the table and the parts with
  a depth camera's noise, missing returns and quantisation;
- :class:`RealSenseCamera` (``camera_realsense``): pyrealsense2, imported only when configured;
- :func:`detect_parts` (``camera_detect``): plane removal, clustering and registration of the
  part meshes (Open3D), the initial pose of every part on the table;
- :func:`open_camera`: the backend ``cell.camera.backend`` names.

See docs/camera.md.
"""

from __future__ import annotations

import numpy as np

from tacpat.cell.camera_detect import detect_parts
from tacpat.cell.camera_realsense import RealSenseCamera
from tacpat.cell.camera_sim import SimulatedDepthCamera
from tacpat.cell.camera_types import (
    DepthCamera,
    DepthImage,
    Detection,
    SceneTruth,
    T_base_camera_from_config,
    intrinsics_from_config,
    yaw_deg_of,
)
from tacpat.config import CameraConfig
from tacpat.errors import TacpatError

__all__ = ["DepthCamera", "DepthImage", "Detection", "RealSenseCamera", "SceneTruth",
           "SimulatedDepthCamera", "T_base_camera_from_config", "detect_parts",
           "intrinsics_from_config", "open_camera", "yaw_deg_of"]


def open_camera(cfg: CameraConfig, seed: int | np.random.Generator = 0, **sim_options) -> DepthCamera:
    """The camera ``cfg.backend`` names. ``seed`` and ``sim_options`` (table_z_mm,
    table_extent_mm) are for the simulated camera only."""
    if not isinstance(cfg, CameraConfig):
        raise TacpatError(f"open_camera needs the cell.camera section (CameraConfig), "
                          f"got {type(cfg).__name__}")
    if cfg.backend == "sim":
        return SimulatedDepthCamera(cfg, seed, **sim_options)
    if cfg.backend == "realsense":
        return RealSenseCamera(cfg)
    raise TacpatError(f"cell.camera.backend: unknown backend {cfg.backend!r}; use sim or realsense")
