"""A real Intel RealSense depth camera (the paper's L515) through pyrealsense2.

pyrealsense2 is imported only when this backend is opened (``pip install 'tacpat[realsense]'``).
At this boundary the camera's units become tacpat's: depth in the device's units (Z16 x the depth
scale the device reports: 0.25 mm on the L515) becomes mm, the stream's intrinsics become K,
the device's timestamp (ms) becomes seconds. The camera's pose in the robot base is the calibrated
one from ``cell.camera`` (position_mm, rpy_deg), written by whoever did the hand-eye calibration.
"""

from __future__ import annotations

import importlib
from typing import Self

import numpy as np

from tacpat.cell.camera_types import DepthImage, T_base_camera_from_config
from tacpat.errors import TacpatError


def _import_pyrealsense2():
    try:
        return importlib.import_module("pyrealsense2")
    except ImportError:
        raise TacpatError("cell.camera.backend is 'realsense' but pyrealsense2 is not installed: "
                          "pip install 'tacpat[realsense]' (or set cell.camera.backend: sim)") from None


class RealSenseCamera:
    """Depth frames from a RealSense camera, in mm, with K and the configured pose."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        rs = _import_pyrealsense2()
        self._rs = rs
        rcfg = cfg.realsense
        self._pipeline = rs.pipeline()
        config = rs.config()
        if rcfg.serial:
            config.enable_device(rcfg.serial)
        config.enable_stream(rs.stream.depth, cfg.width_px, cfg.height_px, rs.format.z16, rcfg.fps)
        which = f"serial {rcfg.serial}" if rcfg.serial else "the first device"
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as exc:
            raise TacpatError(f"RealSense ({which}): cannot start a {cfg.width_px}x{cfg.height_px} "
                              f"depth stream at {rcfg.fps} fps: {exc}; check the USB connection, "
                              f"cell.camera.realsense.serial and width_px/height_px "
                              f"(L515: 1024x768 or 640x480)") from None
        self._started = True
        try:
            sensor = profile.get_device().first_depth_sensor()
            self.depth_unit_mm = float(sensor.get_depth_scale()) * 1000.0
            intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
            coeffs = [float(c) for c in getattr(intr, "coeffs", [])]
            if any(abs(c) > 1e-9 for c in coeffs):
                # Back-projection below is the pinhole model; a distorted stream would bend the table.
                raise TacpatError(f"RealSense ({which}): the depth stream reports distortion "
                                  f"coefficients {coeffs}; tacpat back-projects with a pinhole model "
                                  f"only (the L515's depth stream has none)")
            self.K = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]])
            self.T_base_camera = T_base_camera_from_config(cfg)
            for _ in range(rcfg.warmup_frames):
                self._pipeline.wait_for_frames(rcfg.timeout_ms)
        except BaseException:
            self.close()
            raise

    def capture(self) -> DepthImage:
        """One depth frame: mm, 0 where the camera had no return or outside the working range."""
        try:
            frames = self._pipeline.wait_for_frames(self.cfg.realsense.timeout_ms)
        except RuntimeError as exc:
            raise TacpatError(f"RealSense: no frame within {self.cfg.realsense.timeout_ms} ms: {exc}; "
                              "check the USB connection (cell.camera.realsense.timeout_ms)") from None
        depth = frames.get_depth_frame()
        if not depth:
            raise TacpatError("RealSense: the frame set has no depth frame")
        raw = np.asanyarray(depth.get_data())
        if raw.shape != (self.cfg.height_px, self.cfg.width_px):
            raise TacpatError(f"RealSense: depth frame is {raw.shape[1]}x{raw.shape[0]}, configured "
                              f"{self.cfg.width_px}x{self.cfg.height_px}")
        depth_mm = raw.astype(np.float32) * np.float32(self.depth_unit_mm)
        out_of_range = (depth_mm < self.cfg.min_range_mm) | (depth_mm > self.cfg.max_range_mm)
        depth_mm[out_of_range] = 0.0
        return DepthImage(depth_mm=depth_mm, K=self.K.copy(), T_base_camera=self.T_base_camera.copy(),
                          timestamp_s=float(depth.get_timestamp()) / 1000.0,
                          camera_id=self.cfg.camera_id)

    def close(self) -> None:
        if getattr(self, "_started", False):
            self._started = False
            self._pipeline.stop()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
