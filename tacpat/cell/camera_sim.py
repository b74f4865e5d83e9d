"""The simulated 3D camera: an Intel RealSense L515 looking down at the table, by ray casting.

Every pixel casts one ray from the camera's *true* pose through open3d's ``RaycastingScene``
(the table plane plus the parts' meshes at their poses); the hit gives the exact depth, the
surface normal and which object was hit. The camera then does to that depth what a real one
does, each nuisance one parameter of ``cell.camera.noise`` (docs/camera.md has the sources):

- range-dependent noise: std = depth_std_at_1m_mm * (range / 1 m) ** depth_std_range_exponent
  for a 95 % reflective target seen head on (the L515 figures: 2.5 mm at 1 m, 15.5 mm at 9 m),
  times sqrt(0.95 / (reflectivity * cos(incidence))): a time-of-flight range is shot-noise
  limited, so its std goes as 1 / sqrt(returned signal), and a Lambertian surface returns
  signal in proportion to reflectivity * cos(incidence) (assumption);
- a per-camera depth scale error, drawn once per camera: depth * (1 + s), |s| <= bias_at_1m / 1 m
  (the L515's "average depth error < 5 mm at 1 m"); it moves points along their rays, so it is a
  lateral error away from the optical axis too;
- missing returns: beyond max_incidence_deg from the normal (grazing walls; the L515 drops
  low-confidence returns), a random dropout_fraction, outside [min_range, max_range];
- depth edges: a pixel next to a depth step > edge_jump_mm is dropped (edge_dropout_fraction)
  or returns a mixed depth between the two sides (flying_pixel_fraction): the beam's footprint
  straddles both surfaces;
- quantisation to depth_unit_mm (the L515's Z16 unit is 0.25 mm);
- a hand-eye calibration error: the camera really sits at the configured pose perturbed once per
  camera by extrinsic_error_mm / _deg (std per axis), while the image carries the configured pose.

Ground truth (which part each pixel saw, the true poses, the true camera pose) travels beside
the image in ``DepthImage.truth``, for evaluation only.
"""

from __future__ import annotations

import time
from typing import Self

import numpy as np
from scipy.spatial.transform import Rotation

from tacpat.cell.camera_types import (
    DepthImage,
    SceneTruth,
    T_base_camera_from_config,
    intrinsics_from_config,
)
from tacpat.errors import TacpatError

_SPEC_REFLECTIVITY = 0.95      # the L515's figures are for a 95 % reflective target
_TABLE_HALF_MM = 10_000.0      # table_extent_mm None: a plane larger than any view


def _neighbour(a: np.ndarray, dv: int, du: int) -> np.ndarray:
    """a[v - dv, u - du] at each pixel; nan where that falls outside the image (no neighbour)."""
    out = np.full_like(a, np.nan)
    h, w = a.shape
    out[max(dv, 0):h + min(dv, 0), max(du, 0):w + min(du, 0)] = \
        a[max(-dv, 0):h + min(-dv, 0), max(-du, 0):w + min(-du, 0)]
    return out


class SimulatedDepthCamera:
    """A simulated L515: ``set_scene(parts)`` then ``capture()``; seeded, reproducible."""

    def __init__(self, cfg, seed: int | np.random.Generator = 0, *, table_z_mm: float = 0.0,
                 table_extent_mm: tuple[float, float, float, float] | None = None) -> None:
        self.cfg = cfg
        self._rng = np.random.default_rng(seed)
        self.K = intrinsics_from_config(cfg)
        self.T_base_camera = T_base_camera_from_config(cfg)
        noise = cfg.noise
        # Drawn once per camera: the calibration error and the depth scale error are properties of
        # this camera and its mounting, the same in every frame.
        dT = np.eye(4)
        dT[:3, :3] = Rotation.from_euler(
            "xyz", self._rng.normal(0.0, noise.extrinsic_error_deg, 3), degrees=True).as_matrix()
        dT[:3, 3] = self._rng.normal(0.0, noise.extrinsic_error_mm, 3)
        self.T_base_camera_true = self.T_base_camera @ dT
        self.depth_scale_error = float(self._rng.uniform(-1.0, 1.0) * noise.depth_bias_at_1m_mm / 1000.0)
        self.table_z_mm = float(table_z_mm)
        self.table_extent_mm = table_extent_mm
        self._parts: list[tuple[str, object, np.ndarray]] = []
        self._frame = 0

    # -- scene -----------------------------------------------------------------------------
    def set_scene(self, parts: list[tuple[str, object, np.ndarray]]) -> None:
        """The parts on the table: (name, mesh in mm in its part frame, T_base_part 4x4 mm)."""
        checked = []
        for item in parts:
            try:
                name, mesh, T = item
            except (TypeError, ValueError):
                raise TacpatError("set_scene takes a list of (name, mesh, T_base_part) tuples") from None
            T = np.asarray(T, dtype=float)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise TacpatError(f"part {name!r}: T_base_part must be a finite 4x4 transform")
            v = np.asarray(getattr(mesh, "vertices", None), dtype=float)
            f = np.asarray(getattr(mesh, "faces", None))
            if v.ndim != 2 or v.shape[1:] != (3,) or f.ndim != 2 or len(f) == 0:
                raise TacpatError(f"part {name!r}: mesh must be a triangle mesh (trimesh.Trimesh)")
            checked.append((str(name), mesh, T))
        names = [n for n, _, _ in checked]
        if len(set(names)) != len(names):
            raise TacpatError(f"set_scene: part names must be unique, got {names}")
        self._parts = checked

    # -- capture -----------------------------------------------------------------------------
    def _cast(self) -> dict[str, np.ndarray]:
        import open3d as o3d  # heavy import, only needed to render

        scene = o3d.t.geometry.RaycastingScene()
        if self.table_extent_mm is None:
            cx, cy = self.T_base_camera_true[:2, 3]
            x0, x1, y0, y1 = cx - _TABLE_HALF_MM, cx + _TABLE_HALF_MM, cy - _TABLE_HALF_MM, cy + _TABLE_HALF_MM
        else:
            x0, x1, y0, y1 = self.table_extent_mm
        z = self.table_z_mm
        table_v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], np.float32)
        table_f = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
        scene.add_triangles(o3d.core.Tensor(table_v), o3d.core.Tensor(table_f))  # geometry id 0
        for _, mesh, T in self._parts:                                               # ids 1..n
            v = np.asarray(mesh.vertices, float) @ T[:3, :3].T + T[:3, 3]
            scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                                o3d.core.Tensor(np.asarray(mesh.faces).astype(np.uint32)))
        h, w = self.cfg.height_px, self.cfg.width_px
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        K = self.K
        d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        R, t = self.T_base_camera_true[:3, :3], self.T_base_camera_true[:3, 3]
        d_base = d_cam @ R.T  # z_cam = 1: the ray parameter is the pixel's depth
        rays = np.concatenate([np.broadcast_to(t, d_base.shape), d_base], -1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        z = hit["t_hit"].numpy().astype(np.float64)
        ids = hit["geometry_ids"].numpy().astype(np.int64)
        normals = hit["primitive_normals"].numpy().astype(np.float64)
        miss = ~np.isfinite(z)
        ids[miss] = -1
        ray_len = np.linalg.norm(d_cam, axis=-1)
        cos_inc = np.abs(np.einsum("hwk,hwk->hw", normals, d_base)) / ray_len
        cos_inc[miss] = 0.0
        return {"z": np.where(miss, 0.0, z), "ids": ids, "cos": cos_inc, "ray_len": ray_len}

    def capture(self) -> DepthImage:
        """One depth frame of the current scene, with the camera's nuisances."""
        noise = self.cfg.noise
        rng = self._rng
        c = self._cast()
        z_true, ids, cos_inc = c["z"], c["ids"], c["cos"]
        hit = z_true > 0
        range_mm = z_true * c["ray_len"]

        # Edge pixels (from the true depth: the beam footprint sees both sides of the step).
        z_edge = np.where(hit, z_true, np.inf)  # a miss next to a surface is a step too
        jump = np.zeros_like(z_true)
        other = np.zeros_like(z_true)
        for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            nb = _neighbour(z_edge, dv, du)
            step = np.where(np.isnan(nb), 0.0,
                            np.abs(np.where(np.isfinite(nb), nb, 1e9) - z_true))
            bigger = hit & (step > jump)
            jump = np.where(bigger, step, jump)
            other = np.where(bigger, nb, other)
        edge = hit & (jump > noise.edge_jump_mm)

        # Range noise, shot-noise limited: std ~ 1 / sqrt(signal), signal ~ reflectivity * cos.
        reflect = np.where(ids >= 1, noise.part_reflectivity, noise.table_reflectivity)
        signal = np.clip(reflect * cos_inc, 1e-3, None)
        std = (noise.depth_std_at_1m_mm * (range_mm / 1000.0) ** noise.depth_std_range_exponent
               * np.sqrt(_SPEC_REFLECTIVITY / signal))
        z = z_true * (1.0 + self.depth_scale_error) + rng.normal(0.0, 1.0, z_true.shape) * std

        draw = rng.random(z_true.shape)
        flying = edge & (draw >= noise.edge_dropout_fraction) & \
            (draw < noise.edge_dropout_fraction + noise.flying_pixel_fraction) & np.isfinite(other)
        mix = rng.random(z_true.shape)
        z = np.where(flying, z + mix * (np.where(np.isfinite(other), other, z) - z), z)

        missing = ~hit
        missing |= edge & (draw < noise.edge_dropout_fraction)
        missing |= cos_inc < np.cos(np.deg2rad(noise.max_incidence_deg))
        missing |= rng.random(z_true.shape) < noise.dropout_fraction
        range_meas = z * c["ray_len"]
        missing |= (range_meas < self.cfg.min_range_mm) | (range_meas > self.cfg.max_range_mm)
        unit = self.cfg.depth_unit_mm
        depth_mm = np.where(missing, 0.0, np.round(z / unit) * unit).astype(np.float32)

        names = tuple(n for n, _, _ in self._parts)
        labels = np.where(ids >= 1, ids - 1, -1).astype(np.int16)
        truth = SceneTruth(names=names, labels=labels,
                           T_base_part={n: T.copy() for n, _, T in self._parts},
                           T_base_camera_true=self.T_base_camera_true.copy())
        self._frame += 1
        return DepthImage(depth_mm=depth_mm, K=self.K.copy(), T_base_camera=self.T_base_camera.copy(),
                          timestamp_s=time.time(), camera_id=self.cfg.camera_id, truth=truth)

    def close(self) -> None:
        self._parts = []

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
