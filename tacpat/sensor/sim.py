"""The simulated GelSight Mini: the default tactile sensor of the line.

A frame is rendered in three steps, following Taxim (Si & Yuan 2022, "Taxim: an example-based
simulation model for GelSight tactile sensors") with the real GelSight Mini calibration of the
``taxim`` package (:mod:`tacpat.sensor.taxim_data`). Every assumption is listed in
``docs/sensor_sim.md``.

1. Part surface under the gel, as a map ``surface_z_mm`` of the part's z in the sensor frame
   (:mod:`tacpat.coordinates`: z from the camera towards the part, gel surface at rest at z = 0, so the
   part intrudes into the gel where z < 0). It comes either from the pattern geometry (a planar face
   larger than the sensor with the pattern engraved ``pattern.depth_mm`` deep, optionally tilted) or
   from a part mesh by ray casting (:func:`surface_from_mesh`).
2. Gel deformation (Taxim): the gel takes the part's shape where the part presses deeper than
   ``contact_scale`` x the press depth (the contact is *held*); everywhere else the elastic spread of
   the gel is a pyramid of Gaussian blurs (sigmas from Taxim's GelSight Mini ``params.json``, in mm),
   the held contact re-imposed after each blur, then a final small blur. The gel cannot pass
   through the part. The engraved recess is not filled: over it the gel is free and only bulges in
   partially, so the pattern shows as low indentation inside the contact, with rounded corners.
3. Optics (Taxim): the slope of the gel surface gives a normal (tilt, direction), binned to the
   125 x 125 lookup table whose per-pixel quadratic gives the colour change, added to the real
   background frame; then lighting drift, optional marker dots and sensor noise. The real images
   are at 640 x 480 and 0.0295 mm/px; other resolutions are rendered directly on their own pixel
   grid by mapping each pixel's millimetre position onto the calibration (equivalent to rendering
   at the calibration's pitch and resampling, but cheaper).

Public API (others code against it)::

    params = SimParams.from_config(load_line_config().sensor)
    frame = render_pattern_press(pattern, x_mm, y_mm, theta_deg, params=params, seed=0)
    sensor = SimulatedGelSight(params, seed=0); sensor.set_contact(Contact(pattern, ...))
    frame = sensor.capture()
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from tacpat.coordinates import T_from_pose_2d, pose_points_mm, px_from_mm
from tacpat.errors import TacpatError
from tacpat.frame import GroundTruth, TactileFrame
from tacpat.sensor.sim_noise import NoiseModel, measure_noise_model, sample_noise
from tacpat.sensor.taxim_data import (
    GelSightMiniCalibration,
    load_taxim_calibration,
    measure_noise_std_rgb,
)

if TYPE_CHECKING:
    from tacpat.config import SensorConfig
    from tacpat.pattern import Pattern

# cv2.fillPoly takes fixed-point vertices: 8 fractional bits give 1/256 px vertex precision.
_FILL_SHIFT_BITS = 8
# Surface farther than this behind the gel's rest surface cannot touch it; clipping keeps the
# supersampling average finite where rays miss the part.
_FAR_Z_MM = 5.0
# A pixel whose 3 x 3 neighbourhood spans more than this in z gets sub-pixel rays (mesh contacts).
_EDGE_STEP_MM = 0.05
# Indentation below this (0.1 um) is reported as 0: "nothing touches" far from the contact, where
# only the Gaussian tails of the elastic spread remain.
_MIN_INDENTATION_MM = 1e-4
# Marker dots on a GelSight gel are printed dark; they keep this share of the light at their centre.
_MARKER_TRANSMISSION = 0.35
#: Default sensor id of each simulated sensor model.
SENSOR_IDS = {"mini": "sim:gelsight_mini", "gelsight": "sim:gelsight"}


@dataclass(frozen=True)
class SimParams:
    """Everything the simulator needs (see ``docs/sensor_sim.md`` for each assumption).

    Attributes
    ----------
    width_px, height_px : int
        Output image size.
    mm_per_px : float
        Output pixel pitch on the gel.
    press_depth_mm : float
        Default indentation of the deepest point of the part into the gel.
    noise_std_rgb : (3,) tuple of float
        The white noise model's per-pixel std, 0..255 units, per channel (R, G, B); used only with
        ``noise_model`` "white". Default: measured on the real frames of taxim's dataPack of
        ``sensor_model`` (:func:`tacpat.sensor.taxim_data.measure_noise_std_rgb`).
    lighting_drift : float
        Relative brightness change of the LEDs since the background frame was taken (0.05 = 5 %
        brighter). Applied to the frame, not to its ``background_rgb``.
    marker_pitch_mm : float
        Pitch of a square grid of marker dots on the gel; 0 = no markers (the standard Mini gel).
    marker_radius_mm : float
        Radius of a marker dot.
    supersample : int
        Sub-pixels per pixel and axis for the engraving outline (anti-aliasing), and sub-pixel rays
        per axis where a mesh surface steps.
    lookup_reference : "flat" or "taxim"
        "flat": colour change relative to the lookup at zero slope, so an untouched or evenly
        pressed flat gel shows the background exactly (measured closer to the real presses);
        "taxim": the table as Taxim applies it (its zero-slope bin adds a colour everywhere).
    lookup_position : "taxim" or "presses"
        Where on the gel the lookup is evaluated. "taxim": at each pixel's own position (Taxim's
        quadratic in pixel position, over the whole view). The table was fitted on real presses
        near the gel's centre (the Mini's 24 at two spots 15 px apart, their contacts covering
        about a fifth of the image's width), so across most of the view this extrapolates the
        fit; it makes the colour response weak at the view's right and bottom edges (a slope of
        0.2 along x: 3.5-6 levels at the right edge against 17-20 at the centre). "presses": the
        table as at the presses' mean position, at every pixel (the same response everywhere; no
        extrapolation). Neither is measured on a real sensor: a sensitivity of the simulator,
        docs/sensor_sim.md.
    sensor_id : str
        Written into each frame ("" = "sim:gelsight_mini" or "sim:gelsight" by ``sensor_model``).
    depth_mode : "reconstructed" or "exact"
        What goes into ``depth_mm``. "reconstructed" (default): what a real GelSight gives, the
        height map reconstructed from the rendered colour by the same code as a real sensor
        (:mod:`tacpat.sensor.calibration`, a calibration built by the same ``calibrate``; see
        :mod:`tacpat.sensor.sim_calibration`). "exact": the simulator's exact indentation, for
        diagnosis only (no real sensor has it). Either way ``true_depth_mm`` holds the exact one.
    blur_sigma_mm : float
        Measurement blur (Gaussian sigma, mm): the optics and the coating soften what the camera
        sees. Applied to the gel surface the optics shade (so to its slopes and the colour), never
        to the truth (``true_depth_mm``).
    recess_fill : float or None
        How far the gel enters an engraved recess, as a fraction of the press depth (0: the gel
        stays level with the face over the recess, 1: it reaches its rest level). None: the
        elastic model's own (about 0.3 over wide recess areas at 0.5 mm press, less in narrow
        ones).
    noise_scale : float
        Multiplier of the colour noise (the sensor's own noise: its calibration is made with it
        too, as a user calibrates the sensor they have).
    noise_model : "measured" (default) or "white"
        "white": i.i.d. per pixel and channel with std ``noise_std_rgb``. "measured": white plus
        Gaussian-correlated noise fitted at the output's pitch to pairs of the real sensor's frames
        (:mod:`tacpat.sensor.sim_noise`); what the real noise is at the scales perception smooths
        over (the white model of the same per-pixel std has 1/1.6 of it there on the Mini).
    sensor_model : "mini" or "gelsight"
        Which real calibration the optics use (:data:`tacpat.sensor.taxim_data.SENSOR_MODELS`):
        the GelSight Mini (flat gel) or taxim's other GelSight (domed gel, its own lookup table,
        background and noise).
    calibration_source : "simulated" or "real"
        What the reconstruction's colour calibration is built from, by the same ``calibrate`` code:
        "simulated" (default), ball presses of this simulated sensor (what a user does with a real
        sensor: calibrate the sensor you have); "real", the real ball presses of taxim's dataPack
        for ``sensor_model`` resampled to this grid. See ``docs/sensor_sim.md`` for the measured
        choice.
    """

    width_px: int = 320
    height_px: int = 240
    mm_per_px: float = 0.0634
    press_depth_mm: float = 0.5
    noise_std_rgb: tuple[float, float, float] | None = None   # None: measured, per sensor_model
    lighting_drift: float = 0.0
    marker_pitch_mm: float = 0.0
    marker_radius_mm: float = 0.2
    supersample: int = 8
    lookup_reference: Literal["flat", "taxim"] = "flat"
    lookup_position: Literal["taxim", "presses"] = "taxim"
    sensor_id: str = ""
    depth_mode: Literal["reconstructed", "exact"] = "reconstructed"
    blur_sigma_mm: float = 0.0
    recess_fill: float | None = None
    noise_scale: float = 1.0
    sensor_model: Literal["mini", "gelsight"] = "mini"
    calibration_source: Literal["simulated", "real"] = "simulated"
    noise_model: Literal["white", "measured"] = "measured"

    def __post_init__(self) -> None:
        if self.sensor_model not in SENSOR_IDS:
            raise TacpatError(f"simulator parameters: sensor_model must be one of {list(SENSOR_IDS)}, "
                              f"got {self.sensor_model!r} (sensor.sim in line_config.yaml)")
        if self.noise_std_rgb is None:  # the measured noise of the chosen sensor
            object.__setattr__(self, "noise_std_rgb", measure_noise_std_rgb(self.sensor_model))
        if not self.sensor_id:
            object.__setattr__(self, "sensor_id", SENSOR_IDS[self.sensor_model])
        checks = [
            (self.width_px >= 16 and self.height_px >= 16, "width_px and height_px must be >= 16"),
            (self.mm_per_px > 0, "mm_per_px must be > 0"),
            (self.press_depth_mm >= 0, "press_depth_mm must be >= 0"),
            (len(self.noise_std_rgb) == 3 and min(self.noise_std_rgb) >= 0,
             "noise_std_rgb must be three values >= 0"),
            (self.lighting_drift > -1, "lighting_drift must be > -1"),
            (self.marker_pitch_mm >= 0 and self.marker_radius_mm > 0,
             "marker_pitch_mm must be >= 0 and marker_radius_mm > 0"),
            (self.marker_pitch_mm == 0 or self.marker_pitch_mm > 2 * self.marker_radius_mm,
             "marker_pitch_mm must exceed the marker diameter"),
            (1 <= self.supersample <= 32, "supersample must be 1..32"),
            (self.lookup_reference in ("flat", "taxim"), "lookup_reference must be 'flat' or 'taxim'"),
            (self.lookup_position in ("taxim", "presses"), "lookup_position must be 'taxim' or 'presses'"),
            (self.depth_mode in ("reconstructed", "exact"),
             "depth_mode must be 'reconstructed' or 'exact'"),
            (np.isfinite(self.blur_sigma_mm) and self.blur_sigma_mm >= 0, "blur_sigma_mm must be >= 0"),
            (self.recess_fill is None or 0.0 <= self.recess_fill <= 1.0,
             "recess_fill must be None or in 0..1"),
            (np.isfinite(self.noise_scale) and self.noise_scale >= 0, "noise_scale must be >= 0"),
            (self.calibration_source in ("simulated", "real"),
             "calibration_source must be 'simulated' or 'real'"),
            (self.noise_model in ("white", "measured"), "noise_model must be 'white' or 'measured'"),
        ]
        for ok, msg in checks:
            if not ok:
                raise TacpatError(f"simulator parameters: {msg} (sensor.sim in line_config.yaml)")
        object.__setattr__(self, "noise_std_rgb", tuple(float(s) for s in self.noise_std_rgb))

    @property
    def shape_hw(self) -> tuple[int, int]:
        return (self.height_px, self.width_px)

    @classmethod
    def from_config(cls, sensor: SensorConfig) -> SimParams:
        """Parameters from the ``sensor:`` section of ``line_config.yaml`` (its ``sim:`` sub-section)."""
        sim = sensor.sim
        kwargs = {"width_px": sensor.width_px, "height_px": sensor.height_px, "mm_per_px": sensor.mm_per_px,
                  "press_depth_mm": sim.press_depth_mm, "lighting_drift": sim.lighting_drift,
                  "marker_pitch_mm": sim.marker_pitch_mm, "marker_radius_mm": sim.marker_radius_mm,
                  "supersample": sim.supersample, "lookup_reference": sim.lookup_reference,
                  "lookup_position": sim.lookup_position,
                  "depth_mode": sim.depth_mode, "blur_sigma_mm": sim.blur_sigma_mm,
                  "recess_fill": sim.recess_fill, "noise_scale": sim.noise_scale,
                  "sensor_model": sim.sensor_model, "calibration_source": sim.calibration_source,
                  "noise_model": sim.noise_model}
        if sim.noise_std_rgb is not None:
            if sim.noise_model != "white":
                raise TacpatError("sensor.sim.noise_std_rgb sets i.i.d. per-pixel noise: set "
                                  "sensor.sim.noise_model: white with it, or remove it to use the "
                                  "measured noise model (line_config.yaml)")
            kwargs["noise_std_rgb"] = tuple(sim.noise_std_rgb)
        return cls(**kwargs)

    @classmethod
    def calibration_grid(cls, **overrides) -> SimParams:
        """The calibration's own grid: 640 x 480 at 0.0295 mm/px (what the real images use)."""
        cal = load_taxim_calibration(overrides.get("sensor_model", "mini"))
        return cls(**{"width_px": cal.width_px, "height_px": cal.height_px,
                      "mm_per_px": cal.mm_per_px, **overrides})


@dataclass(frozen=True)
class Contact:
    """What touches the gel and how (the robot cell sets this; see :class:`SimulatedGelSight`).

    Either a pattern engraved in a flat face (``pattern`` at pose ``x_mm, y_mm, theta_deg`` in the
    sensor frame, the face tilted by ``tilt_x_deg`` about the sensor x axis and ``tilt_y_deg`` about
    its y axis, through the pattern's centre) or a part mesh (``part_mesh``, a trimesh.Trimesh in mm,
    placed by ``T_sensor_part``); with a mesh, ``pattern`` only names the ground truth.
    ``press_depth_mm`` is the indentation of the deepest point (None: the parameters' default); for a
    mesh with ``press_depth_mm=None`` the mesh's pose alone sets the indentation.
    """

    pattern: Pattern | None = None
    x_mm: float = 0.0
    y_mm: float = 0.0
    theta_deg: float = 0.0
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0
    press_depth_mm: float | None = None
    part_mesh: object | None = None
    T_sensor_part: np.ndarray | None = None


# ---------------------------------------------------------------------------------------------
# Grids


@dataclass(frozen=True)
class RenderGrid:
    """The render grid: the output image plus a margin so the elastic spread sees beyond the view."""

    shape_hw: tuple[int, int]     # output image
    margin_px: int
    mm_per_px: float

    @property
    def padded_hw(self) -> tuple[int, int]:
        return (self.shape_hw[0] + 2 * self.margin_px, self.shape_hw[1] + 2 * self.margin_px)

    def crop(self, a: np.ndarray) -> np.ndarray:
        m = self.margin_px
        return a[m:a.shape[0] - m, m:a.shape[1] - m]


def render_grid(params: SimParams) -> RenderGrid:
    """The grid a surface map for :func:`render_surface` must use (output + margin, see ``padded_hw``)."""
    cal = load_taxim_calibration(params.sensor_model)
    # Two of the largest elastic sigmas: the gel beyond the view still pulls on the view's edge.
    margin_px = int(np.ceil(2.0 * max(cal.elastic_sigmas_mm) / params.mm_per_px))
    return RenderGrid(params.shape_hw, margin_px, params.mm_per_px)


# ---------------------------------------------------------------------------------------------
# 1. Part surface


def _coverage(triangles_mm: np.ndarray, pose: tuple[float, float, float], shape_hw: tuple[int, int],
              mm_per_px: float, supersample: int) -> np.ndarray:
    """Share (0..1, float32) of each pixel covered by the triangles at a pose (sensor frame).

    The triangles are filled on a ``supersample`` times finer grid over their bounding box only, and
    block-averaged. OpenCV's fill takes every sub-pixel an edge touches, so the outline grows by
    about half a sub-pixel (0.03 px at 16 x); the position error is of the same order.
    """
    s = int(supersample)
    h, w = shape_hw
    cover = np.zeros(shape_hw, np.float32)
    pts_px = px_from_mm(pose_points_mm(np.asarray(triangles_mm, float), *pose), shape_hw, mm_per_px)
    u0 = max(0, int(np.floor(pts_px[..., 0].min())) - 1)
    u1 = min(w, int(np.ceil(pts_px[..., 0].max())) + 2)
    v0 = max(0, int(np.floor(pts_px[..., 1].min())) - 1)
    v1 = min(h, int(np.ceil(pts_px[..., 1].max())) + 2)
    if u1 <= u0 or v1 <= v0:
        return cover  # wholly outside the grid
    # pixel (u, v) spans u - 0.5 .. u + 0.5; its s sub-pixels have centres at u - 0.5 + (k + 0.5) / s
    fine_pts = (pts_px - np.array([u0, v0]) + 0.5) * s - 0.5
    fixed = np.round(fine_pts * (1 << _FILL_SHIFT_BITS)).astype(np.int32)
    fine = np.zeros(((v1 - v0) * s, (u1 - u0) * s), np.float32)
    cv2.fillPoly(fine, list(fixed), 1.0, lineType=cv2.LINE_8, shift=_FILL_SHIFT_BITS)
    if s > 1:
        fine = cv2.resize(fine, (u1 - u0, v1 - v0), interpolation=cv2.INTER_AREA)
    cover[v0:v1, u0:u1] = fine
    return cover


@lru_cache(maxsize=8)
def grid_xy_mm(padded_hw: tuple[int, int], mm_per_px: float) -> tuple[np.ndarray, np.ndarray]:
    h, w = padded_hw
    x = ((np.arange(w) - (w - 1) / 2.0) * mm_per_px).astype(np.float32)
    y = ((np.arange(h) - (h - 1) / 2.0) * mm_per_px).astype(np.float32)
    return x[None, :], y[:, None]


def _face_z_mm(grid: RenderGrid, x0_mm: float, y0_mm: float, tilt_x_deg: float,
               tilt_y_deg: float) -> np.ndarray:
    """z of a planar face through (x0, y0, 0) tilted about the sensor x then y axes (padded grid)."""
    x, y = grid_xy_mm(grid.padded_hw, grid.mm_per_px)
    if tilt_x_deg == 0.0 and tilt_y_deg == 0.0:
        return np.zeros(grid.padded_hw, np.float32)
    ax, ay = np.deg2rad(tilt_x_deg), np.deg2rad(tilt_y_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    n = ry @ rx @ np.array([0.0, 0.0, 1.0])
    if n[2] < 0.2:
        raise TacpatError(f"tilt ({tilt_x_deg}, {tilt_y_deg}) deg is too steep for a face contact; "
                          "use a tilt below ~78 deg")
    # plane n . (p - p0) = 0  ->  z = -(n_x (x - x0) + n_y (y - y0)) / n_z
    return (-(n[0] * (x - x0_mm) + n[1] * (y - y0_mm)) / n[2]).astype(np.float32)


def surface_from_pattern(pattern: Pattern, x_mm: float, y_mm: float, theta_deg: float,
                         grid: RenderGrid, supersample: int, tilt_x_deg: float = 0.0,
                         tilt_y_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A flat part face with the pattern engraved, before pressing (face through z = 0).

    Returns the face's z (mm, padded grid) and the share of each pixel over the recess (0..1, from
    ``supersample`` x ``supersample`` sub-pixels); the recess is ``pattern.depth_mm`` deeper along z
    with vertical walls. Tilt foreshortening of the outline (cos(tilt), < 1.5 % below 10 deg) is
    neglected.
    """
    face = _face_z_mm(grid, x_mm, y_mm, tilt_x_deg, tilt_y_deg)
    cover = _coverage(pattern.triangles_mm, (x_mm, y_mm, theta_deg), grid.padded_hw, grid.mm_per_px,
                      supersample)
    return face, cover


def T_sensor_part_face_on_gel(T_part_pattern: np.ndarray, x_mm: float = 0.0, y_mm: float = 0.0,
                              theta_deg: float = 0.0) -> np.ndarray:
    """Rigid pose of a part whose engraved face lies on the gel with its pattern at a 2D pose.

    The pattern frame (:mod:`tacpat.coordinates`: z into the part, y down the face) is the sensor frame
    of a sensor touching the face, so the pattern origin goes to (x_mm, y_mm, 0), its z along the
    sensor's +z (away from the camera, into the part) and its x to angle ``theta_deg``: the imprint
    then equals ``render_pattern_press`` of the same pattern at the same pose (tested).

    Parameters
    ----------
    T_part_pattern : (4, 4) array
        The pattern frame in the part frame (mm), e.g. the augmentation's placement.
    """
    return T_from_pose_2d(x_mm, y_mm, theta_deg) @ np.linalg.inv(np.asarray(T_part_pattern, float))


@dataclass(frozen=True)
class SubPixelZ:
    """The part surface's sub-pixel samples where it steps within a pixel (engraving walls, edges).

    ``z[i]`` holds the ``supersample``² sub-ray z values (mm) of pixel (``rows[i]``, ``cols[i]``)
    of a surface map; the map itself holds their mean there. The gel holds each sub-pixel part of
    such a pixel on its own (:func:`gel_indentation_mm`), as it holds an engraving's covered share
    of a pixel in a flat face (``recess_fraction``), so a wall keeps its sub-pixel position instead
    of snapping to the pixel grid.
    """

    rows: np.ndarray   # (n,) int
    cols: np.ndarray   # (n,) int
    z: np.ndarray      # (n, k) float32

    def shifted(self, dz: np.ndarray | float) -> SubPixelZ:
        """The samples with ``dz`` added (a scalar, or a per-pixel map of the surface's grid)."""
        d = np.asarray(dz, np.float32)
        d = d[self.rows, self.cols][:, None] if d.ndim == 2 else d
        return SubPixelZ(self.rows, self.cols, (self.z + d).astype(np.float32))


def surface_from_mesh(part_mesh, T_sensor_part: np.ndarray, shape_hw: tuple[int, int],
                      mm_per_px: float, supersample: int = 1) -> tuple[np.ndarray, SubPixelZ | None]:
    """z (mm, sensor frame) of the part surface seen from the camera, by ray casting the mesh,
    and its sub-pixel samples where it steps (None with ``supersample`` 1).

    One ray per (sub-)pixel along +z (from the camera towards the part) through open3d's
    ``RaycastingScene``; where a ray misses the part, z is far (no contact).

    Parameters
    ----------
    part_mesh : trimesh.Trimesh
        The (carved) part, mm, part frame.
    T_sensor_part : (4, 4) array
        Pose of the part in the sensor frame, mm.
    shape_hw : (int, int)
        Grid size, pixels; centred on the sensor origin.
    mm_per_px : float
        Grid pitch.
    """
    import open3d as o3d  # heavy import, only needed for mesh contacts

    T = np.asarray(T_sensor_part, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise TacpatError(f"T_sensor_part must be a finite 4x4 transform, got shape {T.shape}")
    vertices = np.asarray(getattr(part_mesh, "vertices", None), dtype=float)
    faces = np.asarray(getattr(part_mesh, "faces", None))
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or len(faces) == 0:
        raise TacpatError("part_mesh must be a triangle mesh (trimesh.Trimesh) with faces")
    v_sensor = vertices @ T[:3, :3].T + T[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v_sensor.astype(np.float32)),
                        o3d.core.Tensor(faces.astype(np.uint32)))
    z0 = float(v_sensor[:, 2].min()) - 1.0  # start every ray in front of the whole part

    def cast(x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        rays = np.zeros(x_mm.shape + (6,), np.float32)
        rays[..., 0], rays[..., 1], rays[..., 2], rays[..., 5] = x_mm, y_mm, z0, 1.0
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return np.minimum(z0 + t_hit, _FAR_Z_MM).astype(np.float32)  # misses (inf) -> far

    x, y = grid_xy_mm(shape_hw, mm_per_px)
    xx, yy = np.broadcast_arrays(x, y)
    z = cast(xx, yy)
    s = int(supersample)
    sub = None
    if s > 1:
        # Sub-pixel rays only where the surface steps within a pixel's neighbourhood (engraving
        # walls, part edges): elsewhere the pixel centre's z is the pixel's mean to < 1 um.
        kernel = np.ones((3, 3), np.uint8)
        edge = (cv2.dilate(z, kernel) - cv2.erode(z, kernel)) > _EDGE_STEP_MM
        v_i, u_i = np.nonzero(edge)
        if v_i.size:
            offsets = ((np.arange(s) + 0.5) / s - 0.5) * mm_per_px  # sub-pixel centres
            ox, oy = np.meshgrid(offsets, offsets)
            rays = cast(xx[v_i, u_i][:, None] + ox.ravel()[None, :],
                        yy[v_i, u_i][:, None] + oy.ravel()[None, :])
            z[v_i, u_i] = rays.mean(axis=1)
            sub = SubPixelZ(v_i, u_i, rays)
    return z, sub


# ---------------------------------------------------------------------------------------------
# 2. Gel deformation


# Wide blurs run on a grid coarsened so that sigma stays >= this many coarse pixels: the result is
# smooth at that scale, so coarsening changes it by < 0.5 % of the press depth (tested) at a
# fraction of the cost (the widest elastic sigma is 14 px at 320 x 240, 30 px at 640 x 480).
_COARSE_SIGMA_PX = 4.0


def _blur(a: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur (reflecting edges); wide ones on a coarser grid (see _COARSE_SIGMA_PX)."""
    if sigma_px < 0.3:  # below a third of a pixel a Gaussian does nothing measurable
        return a
    factor = int(sigma_px // _COARSE_SIGMA_PX)
    if factor < 2:
        return cv2.GaussianBlur(a, (0, 0), sigmaX=sigma_px, sigmaY=sigma_px,
                                borderType=cv2.BORDER_REFLECT)
    h, w = a.shape
    small = cv2.resize(a, (-(-w // factor), -(-h // factor)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigmaX=sigma_px / factor, sigmaY=sigma_px / factor,
                             borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _blur_exact(a: np.ndarray, sigma_px: float) -> np.ndarray:
    """Full-resolution Gaussian blur (the reference the coarse path is tested against)."""
    if sigma_px < 0.3:
        return a
    return cv2.GaussianBlur(a, (0, 0), sigmaX=sigma_px, sigmaY=sigma_px, borderType=cv2.BORDER_REFLECT)


def gel_indentation_mm(surface_z_mm: np.ndarray, mm_per_px: float,
                       calibration: GelSightMiniCalibration | None = None,
                       exact_blur: bool = False, recess_fraction: np.ndarray | None = None,
                       recess_depth_mm: float = 0.0, recess_fill: float | None = None,
                       subpixel_z: SubPixelZ | None = None) -> np.ndarray:
    """Indentation of the gel (mm, >= 0) under a part surface, Taxim's elastic model.

    Parameters
    ----------
    surface_z_mm : (H, W) float32
        z of the part surface in the sensor frame (< 0 where it intrudes into the gel). With
        ``recess_fraction``, z of the face around an engraving.
    mm_per_px : float
        Grid pitch; Taxim's sigmas are converted from the calibration's pixels to mm to this grid.
    exact_blur : bool
        Blur at full resolution even for wide sigmas (slower; for checking the fast path).
    recess_fraction : (H, W) float32 in [0, 1], optional
        Share of each pixel over an engraving ``recess_depth_mm`` deeper than the face. The held
        contact then covers fractions of pixels, so the engraving's edges keep sub-pixel positions
        (a hard per-pixel hold would snap them to the pixel grid).
    recess_fill : float or None
        Impose how far the gel enters the recess, as a fraction of the local press (the face's
        intrusion): over the recess, where the face is in contact, the gel is held at
        ``(1 - recess_fill)`` x the face's intrusion (never deeper than the recess floor allows).
        None: the elastic model decides (the recess is free gel).
    subpixel_z : SubPixelZ, optional
        Sub-pixel samples of ``surface_z_mm`` (the same z convention) where it steps (a mesh's
        engraving walls and edges; not with ``recess_fraction``): each sample is held, or not, on
        its own, and a pixel is held in the share of its samples that are (without them a pixel is
        held whole or not at all, and a wall snaps to the pixel grid).
    """
    blur = _blur_exact if exact_blur else _blur
    cal = calibration or load_taxim_calibration("mini")
    intrusion = -np.asarray(surface_z_mm, np.float32)        # > 0 where the part is in the gel
    zero = np.float32(0.0)
    if recess_fraction is None:
        lower = np.maximum(intrusion, zero)                   # the gel conforms to the part ...
        press_mm = float(lower.max())
        if press_mm <= 0.0:
            return np.zeros_like(lower)
        thr = np.float32(cal.contact_scale * press_mm)
        hold = intrusion > thr                                # ... and is held where pressed firmly
        held, free = None, None
        if subpixel_z is not None:
            # the same hold, sample by sample, for the pixels that straddle a step
            r, c = subpixel_z.rows, subpixel_z.cols
            intr_k = -np.asarray(subpixel_z.z, np.float32)
            held_k = intr_k > thr
            lower[r, c] = np.maximum(intr_k, zero).mean(axis=1)
            held = np.where(hold, lower, zero)
            free = (~hold).astype(np.float32)
            held[r, c] = np.where(held_k, intr_k, zero).mean(axis=1)
            free[r, c] = 1.0 - held_k.mean(axis=1)
            hold = None
    else:
        f = np.asarray(recess_fraction, np.float32)
        deeper = intrusion - np.float32(recess_depth_mm)
        face_share = np.float32(1.0) - f
        press_mm = float(intrusion.max())
        thr = np.float32(cal.contact_scale * press_mm)
        if recess_fill is not None:
            # the gel over the recess is held where the face around it is held, at the imposed
            # fill (it cannot go past the recess floor)
            deeper = np.maximum(np.float32(1.0 - recess_fill) * intrusion, deeper)
            recess_held = f * (intrusion > thr)
        else:
            recess_held = f * (deeper > thr)
        lower = face_share * np.maximum(intrusion, zero) + f * np.maximum(deeper, zero)
        if press_mm <= 0.0:
            return np.zeros_like(lower)
        face_held = face_share * (intrusion > thr)
        held = face_held * intrusion + recess_held * deeper   # held parts keep the part's shape
        free = np.float32(1.0) - face_held - recess_held      # the rest follows the elastic spread
        hold = None
    out = lower
    for sigma_mm in cal.elastic_sigmas_mm:                    # elastic spread, contact held
        out = blur(out, sigma_mm / mm_per_px)
        if hold is not None:
            np.copyto(out, lower, where=hold)
        else:
            out *= free
            out += held
    out = blur(out, cal.final_sigma_mm / mm_per_px)
    # The gel cannot pass through the part (the last blur would otherwise lift sharp edges).
    np.maximum(out, lower, out=out)
    return out


# ---------------------------------------------------------------------------------------------
# 3. Optics


@dataclass(frozen=True)
class _Optics:
    """Per-grid precomputation: background, lookup features, marker mask (cropped to the output)."""

    background: np.ndarray        # (H, W, 3) float32, 0..255, RGB
    background_rgb: np.ndarray    # (H, W, 3) uint8: what the sensor sees with nothing touching
    features: np.ndarray          # (H*W, 6) float32: x^2, y^2, xy, x, y, 1 in calibration pixels
    table: np.ndarray             # (n_bins*n_bins, 3, 6) float32
    marker_gain: np.ndarray | None  # (H, W, 1) float32 multiplier, None without markers
    n_bins: int
    zero_tilt_is_zero: bool       # the table's zero-tilt bins are 0 ("flat" reference)


@lru_cache(maxsize=8)
def _optics(shape_hw: tuple[int, int], mm_per_px: float, lookup_reference: str,
            marker_pitch_mm: float, marker_radius_mm: float, sensor_model: str = "mini",
            lookup_position: str = "taxim") -> _Optics:
    cal = load_taxim_calibration(sensor_model)
    h, w = shape_hw
    x_mm, y_mm = grid_xy_mm(shape_hw, mm_per_px)
    # each output pixel's position on the calibration image, calibration pixels (u, v)
    u_cal = np.broadcast_to(x_mm / cal.mm_per_px + (cal.width_px - 1) / 2.0, (h, w)).astype(np.float32)
    v_cal = np.broadcast_to(y_mm / cal.mm_per_px + (cal.height_px - 1) / 2.0, (h, w)).astype(np.float32)
    bg = cal.background_rgb.astype(np.float32)
    # The background frame carries one realisation of sensor noise; smooth it (the noise is added
    # afresh per frame) and, when the output pitch is coarser, low-pass before resampling.
    scale = mm_per_px / cal.mm_per_px
    bg = cv2.GaussianBlur(bg, (0, 0), sigmaX=max(1.0, 0.5 * scale), borderType=cv2.BORDER_REFLECT)
    bg = cv2.remap(bg, u_cal, v_cal, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # Taxim evaluates the quadratic at pixel positions 0..W-1 of the calibration grid (pixel index).
    xf, yf = u_cal.ravel().astype(np.float64), v_cal.ravel().astype(np.float64)
    if lookup_position == "presses":  # the table as where it was fitted, everywhere (SimParams)
        from tacpat.sensor.taxim_data import load_ball_presses

        u0, v0 = np.mean([p.centre_px for p in load_ball_presses(sensor_model)], axis=0)
        xf, yf = np.full_like(xf, u0), np.full_like(yf, v0)
    features = np.stack([xf * xf, yf * yf, xf * yf, xf, yf, np.ones_like(xf)], axis=1)
    n = cal.n_bins
    poly = cal.poly_rgb
    if lookup_reference == "flat":
        # Colour change against the zero-tilt bin of the same direction: a flat gel (untouched or
        # evenly pressed) shows the background exactly. Taxim's table puts a colour of its own in
        # the zero-tilt bins (e.g. +30 in B at the centre) which real untouched pixels do not show.
        poly = poly - poly[:, :1, :, :]
    table = np.ascontiguousarray(np.moveaxis(poly, 0, 2).reshape(n * n, 3, 6))
    marker_gain = None
    if marker_pitch_mm > 0:
        # dots on a square grid centred on the sensor origin, soft edge over one pixel
        dx = (x_mm + 0.5 * marker_pitch_mm) % marker_pitch_mm - 0.5 * marker_pitch_mm
        dy = (y_mm + 0.5 * marker_pitch_mm) % marker_pitch_mm - 0.5 * marker_pitch_mm
        r_px = np.sqrt(dx * dx + dy * dy) / mm_per_px
        dot = np.clip(marker_radius_mm / mm_per_px + 0.5 - r_px, 0.0, 1.0)
        marker_gain = (1.0 - (1.0 - _MARKER_TRANSMISSION) * dot).astype(np.float32)[..., None]
    bg_seen = bg if marker_gain is None else bg * marker_gain  # markers show in the background too
    return _Optics(background=bg, background_rgb=_to_uint8(bg_seen), features=features.astype(np.float32),
                   table=table.astype(np.float32),
                   marker_gain=marker_gain, n_bins=n, zero_tilt_is_zero=lookup_reference == "flat")


def optics_for(params: SimParams) -> _Optics:
    """The optics (background, lookup) ``params`` render with (cached per distinct optics)."""
    return _optics(params.shape_hw, params.mm_per_px, params.lookup_reference, params.marker_pitch_mm,
                   params.marker_radius_mm, params.sensor_model, params.lookup_position)


def shading_rgb(indentation_mm: np.ndarray, mm_per_px: float, optics: _Optics,
                margin_px: int = 0, all_pixels: bool = False) -> np.ndarray:
    """Colour change (H, W, 3) float32, 0..255 units, of the gel's slopes via the lookup table.

    ``indentation_mm`` may carry ``margin_px`` extra pixels on each side (the slopes at the output's
    edge then use real neighbours); the result has the output size.
    """
    g = np.asarray(indentation_mm, np.float32)
    m = margin_px
    h, w = g.shape[0] - 2 * m, g.shape[1] - 2 * m
    if m == 0:  # replicate the edge like Taxim
        g = np.pad(g, 1, mode="edge")
        m = 1
    # central differences of the indentation, mm/mm (Taxim: dz along rows, dz along columns)
    dz_dv = (g[m + 1:m + 1 + h, m:m + w] - g[m - 1:m - 1 + h, m:m + w]).ravel()
    dz_du = (g[m:m + h, m + 1:m + 1 + w] - g[m:m + h, m - 1:m - 1 + w]).ravel()
    inv_step = np.float32(0.5 / mm_per_px)
    n = optics.n_bins
    tilt_bin_rad = 0.5 * np.pi / (n - 1)
    slope2 = (dz_dv * dz_dv + dz_du * dz_du) * inv_step * inv_step
    colour = np.zeros((h * w, 3), np.float32)
    # With the "flat" reference the zero-tilt bins are 0: only pixels with some slope need the table.
    pick = (np.flatnonzero(slope2 >= np.float32(np.tan(tilt_bin_rad) ** 2))
            if optics.zero_tilt_is_zero and not all_pixels else np.arange(h * w))
    if pick.size:
        tilt = np.arctan(np.sqrt(slope2[pick]))                           # [0, pi/2)
        direction = np.arctan2(dz_dv[pick], dz_du[pick])                  # [-pi, pi]
        i_tilt = np.minimum((tilt * np.float32(1.0 / tilt_bin_rad)).astype(np.int32), n - 1)
        i_dir = np.minimum(((direction + np.float32(np.pi)) * np.float32((n - 1) / (2 * np.pi)))
                           .astype(np.int32), n - 1)
        coef = optics.table[i_tilt * n + i_dir]                           # (P, 3, 6)
        colour[pick] = np.einsum("pck,pk->pc", coef, optics.features[pick])
    return colour.reshape(h, w, 3)


# ---------------------------------------------------------------------------------------------
# Frames


def render_surface(surface_z_mm: np.ndarray, *, params: SimParams, seed: int | np.random.Generator | None = 0,
                   press_depth_mm: float | None = None, noise_scale: float = 1.0,
                   lighting_drift: float | None = None, margin_px: int | None = None,
                   timestamp_s: float = 0.0, truth: GroundTruth | None = None,
                   recess_fraction: np.ndarray | None = None, recess_depth_mm: float = 0.0,
                   reference_impl: bool = False, subpixel_z: SubPixelZ | None = None) -> TactileFrame:
    """Render a frame from a part surface map (sensor frame, padded by ``margin_px`` per side).

    The frame is what the sensor gives: colour, and ``depth_mm`` reconstructed from that colour
    against the background by the sensor's colour calibration (``params.depth_mode``
    "reconstructed", the default), or the exact indentation ("exact", diagnosis only). The exact
    indentation always travels as ``true_depth_mm`` (truth, for evaluation only).

    Parameters
    ----------
    surface_z_mm : (H + 2m, W + 2m) float32
        z (mm) of the part surface in the sensor frame, on the output grid plus ``margin_px`` (m)
        pixels per side (default: the simulator's margin for ``params``). With ``recess_fraction``:
        z of the face around an engraving ``recess_depth_mm`` deep that covers that share of each
        pixel (see :func:`gel_indentation_mm`; :func:`surface_from_pattern` gives both). With
        ``subpixel_z`` (:func:`surface_from_mesh` gives both): its sub-pixel samples where it steps.
    press_depth_mm : float or None
        If given, the surface is shifted along z so that its deepest point intrudes this far into
        the gel (Taxim's convention); None uses the surface as it is.
    seed : int, Generator or None
        Randomness of the sensor noise.
    noise_scale, lighting_drift : float
        Multiplier of the sensor noise on top of ``params.noise_scale`` (0: none; the calibration
        is unaffected); brightness change against the stale background (None: from ``params``).
    reference_impl : bool
        Use the plain implementation (every blur at full resolution, the lookup at every pixel), the
        baseline the fast path is tested and benchmarked against.
    """
    colour = render_colour(surface_z_mm, params=params, seed=seed, press_depth_mm=press_depth_mm,
                           noise_scale=noise_scale, lighting_drift=lighting_drift, margin_px=margin_px,
                           recess_fraction=recess_fraction, recess_depth_mm=recess_depth_mm,
                           reference_impl=reference_impl, subpixel_z=subpixel_z)
    if params.depth_mode == "exact":  # diagnosis: the simulator's own indentation
        depth = colour.true_depth_mm
        reason = None if depth.max() > 0 else "no contact: nothing touches the gel"
    else:
        # exactly what the real driver does with a frame (tacpat/sensor/gelsight_mini.py)
        from tacpat.sensor.gelsight_mini import unusable_reason
        from tacpat.sensor.sim_calibration import sensor_calibration

        reason = unusable_reason(colour.rgb, colour.background_rgb)
        depth = (sensor_calibration(params).depth_mm(colour.rgb, colour.background_rgb)
                 if reason is None else np.zeros(params.shape_hw, np.float32))
    return TactileFrame(rgb=colour.rgb, depth_mm=depth, mm_per_px=float(params.mm_per_px),
                        timestamp_s=float(timestamp_s), sensor_id=params.sensor_id,
                        background_rgb=colour.background_rgb.copy(), unusable_reason=reason,
                        truth=truth, depth_kind=params.depth_mode, true_depth_mm=colour.true_depth_mm)


@dataclass(frozen=True)
class RenderedColour:
    """What the simulated camera sees, with the simulator's exact indentation beside it."""

    rgb: np.ndarray             # (H, W, 3) uint8
    background_rgb: np.ndarray  # (H, W, 3) uint8, the stale no-contact frame (taken before drift)
    true_depth_mm: np.ndarray   # (H, W) float32, exact indentation, 0 where nothing touches


def render_colour(surface_z_mm: np.ndarray, *, params: SimParams,
                  seed: int | np.random.Generator | None = 0, press_depth_mm: float | None = None,
                  noise_scale: float = 1.0, lighting_drift: float | None = None,
                  margin_px: int | None = None, recess_fraction: np.ndarray | None = None,
                  recess_depth_mm: float = 0.0, reference_impl: bool = False,
                  subpixel_z: SubPixelZ | None = None) -> RenderedColour:
    """The physics and optics of :func:`render_surface` without the reconstruction."""
    grid = render_grid(params)
    if margin_px is not None:
        grid = replace(grid, margin_px=int(margin_px))
    z = np.asarray(surface_z_mm, np.float32)
    if z.shape != grid.padded_hw:
        raise TacpatError(f"surface map shape {z.shape} does not match the render grid "
                          f"{grid.padded_hw} (output {params.shape_hw} + {grid.margin_px} px margin)")
    if not np.all(np.isfinite(z)):
        raise TacpatError("surface map has non-finite values; use a large z where nothing touches")
    cal = load_taxim_calibration(params.sensor_model)
    gel_z = _gel_rest_z_mm(grid.padded_hw, params.mm_per_px, params.sensor_model)
    if gel_z is not None:  # a domed gel: the part meets its top first
        z = z - gel_z
        subpixel_z = None if subpixel_z is None else subpixel_z.shifted(-gel_z)
    if press_depth_mm is not None:
        if press_depth_mm < 0:
            raise TacpatError(f"press_depth_mm must be >= 0, got {press_depth_mm}")
        # the deepest point within the view intrudes press_depth_mm
        shift = -(grid.crop(z).min() + np.float32(press_depth_mm))
        z = z + shift
        subpixel_z = None if subpixel_z is None else subpixel_z.shifted(shift)
    if recess_fraction is not None and np.shape(recess_fraction) != z.shape:
        raise TacpatError(f"recess_fraction shape {np.shape(recess_fraction)} does not match the "
                          f"surface map {z.shape}")
    indentation = gel_indentation_mm(z, params.mm_per_px, cal, exact_blur=reference_impl,
                                     recess_fraction=recess_fraction, recess_depth_mm=recess_depth_mm,
                                     recess_fill=params.recess_fill, subpixel_z=subpixel_z)
    optics = optics_for(params)
    seen = indentation
    if params.blur_sigma_mm > 0:
        # measurement blur: what the camera sees of the gel is softened, the gel itself is not
        seen = _blur_exact(indentation, params.blur_sigma_mm / params.mm_per_px)
    colour = shading_rgb(seen, params.mm_per_px, optics, grid.margin_px, all_pixels=reference_impl)
    colour += optics.background
    if optics.marker_gain is not None:
        colour *= optics.marker_gain
    drift = params.lighting_drift if lighting_drift is None else lighting_drift
    if drift:
        # the LEDs changed after the background frame was taken: the frame drifts, background_rgb
        # (and the calibration) stay as they were
        colour *= np.float32(1.0 + drift)
    if noise_scale < 0:
        raise TacpatError(f"noise_scale must be >= 0, got {noise_scale}")
    scale = float(noise_scale) * params.noise_scale
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if scale > 0 and params.noise_model == "measured":
        colour += sample_noise(params.shape_hw, noise_model(params).scaled(scale), params.mm_per_px, rng)
    elif scale > 0 and max(params.noise_std_rgb) > 0:
        std = np.asarray(params.noise_std_rgb, np.float32) * np.float32(scale)
        noise = rng.standard_normal(colour.shape, dtype=np.float32)
        noise *= std
        colour += noise
    depth = np.array(grid.crop(indentation), dtype=np.float32)
    depth[depth < _MIN_INDENTATION_MM] = 0.0  # the Gaussian tails far from any contact
    return RenderedColour(rgb=_to_uint8(colour), background_rgb=optics.background_rgb, true_depth_mm=depth)


def noise_model(params: SimParams) -> NoiseModel:
    """The measured noise model of ``params``' sensor at its output pitch (unscaled)."""
    return measure_noise_model(params.sensor_model, float(params.mm_per_px))


@lru_cache(maxsize=8)
def _gel_rest_z_mm(padded_hw: tuple[int, int], mm_per_px: float, sensor_model: str) -> np.ndarray | None:
    """z of the undeformed gel surface on a grid (0 at its top, negative towards the camera).

    None for a flat gel (the Mini). The calibration's gel map is resampled by millimetre position
    and continued beyond its image by its edge values.
    """
    cal = load_taxim_calibration(sensor_model)
    if cal.gel_height_mm is None or not np.any(cal.gel_height_mm):
        return None
    h, w = padded_hw
    x_mm, y_mm = grid_xy_mm(padded_hw, mm_per_px)
    u = np.broadcast_to(x_mm / cal.mm_per_px + (cal.width_px - 1) / 2.0, (h, w)).astype(np.float32)
    v = np.broadcast_to(y_mm / cal.mm_per_px + (cal.height_px - 1) / 2.0, (h, w)).astype(np.float32)
    gel = cv2.remap(np.ascontiguousarray(cal.gel_height_mm), u, v, interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    gel.setflags(write=False)
    return gel


def _to_uint8(a: np.ndarray) -> np.ndarray:
    """Round to the nearest level and saturate at 0 and 255."""
    return cv2.convertScaleAbs(np.maximum(a, np.float32(0.0)))


def render_pattern_press(pattern: Pattern, x_mm: float = 0.0, y_mm: float = 0.0, theta_deg: float = 0.0,
                         *, params: SimParams | None = None, seed: int | np.random.Generator | None = 0,
                         tilt_x_deg: float = 0.0, tilt_y_deg: float = 0.0,
                         press_depth_mm: float | None = None, noise_scale: float = 1.0,
                         lighting_drift: float | None = None, timestamp_s: float = 0.0,
                         press_reference: str = "deepest") -> TactileFrame:
    """A frame of a flat part face with ``pattern`` engraved, pressed into the gel.

    Parameters
    ----------
    pattern : Pattern
        Triangles in the pattern frame (mm), engraved ``pattern.depth_mm`` deep.
    x_mm, y_mm, theta_deg : float
        Pose of the pattern in the sensor frame (:mod:`tacpat.coordinates`); (0, 0, 0) is centred with the
        pattern's x along image columns and y along image rows. A pattern partly or wholly outside
        the view is allowed (the face still presses the gel).
    params : SimParams
        Sensor and simulator parameters (default: ``SimParams()``, 320 x 240 at 0.0634 mm/px).
    seed : int, Generator or None
        Randomness of the sensor noise.
    tilt_x_deg, tilt_y_deg : float
        Tilt of the face about the sensor x and y axes through the pattern centre; with tilt only
        part of the face touches (the deepest point is pressed ``press_depth_mm``).
    press_depth_mm : float or None
        Indentation of the deepest point of the face (None: ``params.press_depth_mm``).
    noise_scale : float
        Multiplier of the sensor noise (0: none).
    lighting_drift : float or None
        Brightness change against the background frame (None: ``params.lighting_drift``).
    press_reference : "deepest" or "centre"
        Where the face is indented ``press_depth_mm``: at its deepest point in view (a close that
        stops when the leading edge has gone that deep), or at the view's centre (a close to the
        force that presses an untilted face that deep: a plane tilted about the view's centre and
        touching all of it keeps the mean indentation, so the same force puts the centre at the
        same depth). The same for an untilted face.

    Returns
    -------
    TactileFrame
        ``rgb``, ``depth_mm`` (gel indentation), ``background_rgb`` and ``truth`` (pattern id, pose).
    """
    params = params or default_params()
    grid = render_grid(params)
    depth = params.press_depth_mm if press_depth_mm is None else float(press_depth_mm)
    if press_reference not in ("deepest", "centre"):
        raise TacpatError(f"press_reference must be 'deepest' or 'centre', got {press_reference!r}")
    face_z, cover = surface_from_pattern(pattern, x_mm, y_mm, theta_deg, grid, params.supersample,
                                         tilt_x_deg, tilt_y_deg)
    if press_reference == "centre":
        face = grid.crop(face_z)
        depth += float(face[face.shape[0] // 2, face.shape[1] // 2] - face.min())
    truth = GroundTruth(int(pattern.pattern_id), float(x_mm), float(y_mm), float(theta_deg))
    return render_surface(face_z, params=params, seed=seed, press_depth_mm=depth, noise_scale=noise_scale,
                          lighting_drift=lighting_drift, timestamp_s=timestamp_s, truth=truth,
                          recess_fraction=cover, recess_depth_mm=float(pattern.depth_mm))


@lru_cache(maxsize=1)
def default_params() -> SimParams:
    return SimParams()


class SimulatedGelSight:
    """A simulated GelSight Mini implementing :class:`tacpat.sensor.base.TactileSensor`.

    The robot cell calls :meth:`set_contact` when the gripper closes on a part (or with None when it
    opens) and :meth:`capture` to read a frame. Timestamps follow a simulated clock at ``fps``.
    """

    def __init__(self, params: SimParams | None = None, seed: int | None = 0, fps: float = 25.0) -> None:
        self.params = params or default_params()
        self.sensor_id = self.params.sensor_id
        self._rng = np.random.default_rng(seed)
        self._contact: Contact | None = None
        self._period_s = 1.0 / float(fps)
        self._n_frames = 0
        self._closed = False

    def set_contact(self, contact: Contact | None) -> None:
        """What touches the gel from now on (None: nothing)."""
        if contact is not None and contact.pattern is None and contact.part_mesh is None:
            raise TacpatError("a Contact needs a pattern or a part_mesh; use set_contact(None) for "
                              "no contact")
        self._contact = contact

    def capture(self) -> TactileFrame:
        if self._closed:
            raise TacpatError(f"{self.sensor_id}: sensor is closed")
        t = self._n_frames * self._period_s
        self._n_frames += 1
        c, p = self._contact, self.params
        if c is None:
            z = np.full(render_grid(p).padded_hw, _FAR_Z_MM, np.float32)
            return render_surface(z, params=p, seed=self._rng, timestamp_s=t)
        truth = (GroundTruth(int(c.pattern.pattern_id), float(c.x_mm), float(c.y_mm), float(c.theta_deg))
                 if c.pattern is not None else None)
        if c.part_mesh is not None:
            if c.T_sensor_part is None:
                raise TacpatError("a mesh Contact needs T_sensor_part (pose of the part in the sensor frame)")
            z, sub = surface_from_mesh(c.part_mesh, c.T_sensor_part, render_grid(p).padded_hw,
                                       p.mm_per_px, p.supersample)
            return render_surface(z, params=p, seed=self._rng, press_depth_mm=c.press_depth_mm,
                                  timestamp_s=t, truth=truth, subpixel_z=sub)
        return render_pattern_press(c.pattern, c.x_mm, c.y_mm, c.theta_deg, params=p, seed=self._rng,
                                    tilt_x_deg=c.tilt_x_deg, tilt_y_deg=c.tilt_y_deg,
                                    press_depth_mm=c.press_depth_mm, timestamp_s=t)

    def close(self) -> None:
        self._closed = True
