"""`line_config.yaml`: the one place the line is configured, loaded into typed, validated config.

Each section belongs to one part of the line. Unknown keys and wrong types are errors that name
the key and the file. Relative paths in the file are resolved against the file's folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from tacpat.errors import TacpatError

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "line_config.yaml"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LibraryConfig(_Section):
    """Pattern library (paper §III-B)."""

    catalog: Path = Path("catalogs/patterns.parquet")
    grid_rows: int = Field(4, ge=2, le=64)
    grid_cols: int = Field(4, ge=2, le=64)
    pattern_size_mm: float = Field(5.0, gt=0)
    depth_mm: float = Field(1.0, gt=0)
    n_triangles_min: int = Field(10, ge=1)
    n_triangles_max: int = Field(20, ge=1)
    alpha: float = Field(0.1, gt=0)
    symmetric_check: bool = True     # also require d(P_j, P_new) > alpha (d is asymmetric)
    min_iou_loss: float = Field(0.0, ge=0, lt=1)  # > 0: also refuse near-duplicate masks
    seed: int = 1095
    size: int = Field(1095, ge=1)

    @model_validator(mode="after")
    def _n_range(self) -> LibraryConfig:
        if self.n_triangles_min > self.n_triangles_max:
            raise ValueError(f"n_triangles_min ({self.n_triangles_min}) > n_triangles_max "
                             f"({self.n_triangles_max})")
        return self


class SimSensorConfig(_Section):
    """The simulated GelSight Mini (physics, optics, nuisances); see docs/sensor_sim.md."""

    press_depth_mm: float = Field(0.5, ge=0, le=3.0)
    noise_std_rgb: list[float] | None = Field(None, min_length=3, max_length=3)  # None: measured
    lighting_drift: float = Field(0.0, gt=-1)
    marker_pitch_mm: float = Field(0.0, ge=0)     # 0: no markers (standard Mini gel)
    marker_radius_mm: float = Field(0.2, gt=0)
    supersample: int = Field(8, ge=1, le=32)
    lookup_reference: Literal["flat", "taxim"] = "flat"
    depth_mode: Literal["reconstructed", "exact"] = "reconstructed"  # exact: diagnosis only
    blur_sigma_mm: float = Field(0.0, ge=0)       # measurement blur of optics and coating
    recess_fill: float | None = Field(None, ge=0, le=1)  # None: the elastic model's own
    noise_scale: float = Field(1.0, ge=0)         # multiplies the measured colour noise
    sensor_model: Literal["mini", "gelsight"] = "mini"   # which real taxim calibration
    calibration_source: Literal["simulated", "real"] = "simulated"  # presses the LUT is made from


class GelSightMiniConfig(_Section):
    """A real GelSight Mini (device, mounting, calibration); see docs/sensor_real.md."""

    device_name: str = "GelSight Mini"          # matched in /sys/class/video4linux/*/name
    device_path: str | None = None              # e.g. /dev/v4l/by-id/usb-...-video-index0
    crop_fraction: float = Field(1 / 7, ge=0, lt=0.5)  # border cut from each side before resize
    flip_horizontal: bool = False               # mounting: mirror image columns
    flip_vertical: bool = False                 # mounting: mirror image rows
    rotation_deg: Literal[0, 90, 180, 270] = 0  # mounting: rotate clockwise, after the flips
    background_frames: int = Field(10, ge=1)    # frames averaged at start for the background
    warmup_frames: int = Field(5, ge=0)         # frames dropped first (auto exposure settles)
    max_read_retries: int = Field(5, ge=0)      # failed reads in a row before giving up
    calibration: Path | None = None             # colour->gradient .npz (tacpat sensor calibrate)


class SensorConfig(_Section):
    """Tactile sensor: the simulated GelSight Mini (default) or a real one."""

    backend: Literal["sim", "gelsight_mini"] = "sim"
    width_px: int = Field(320, ge=16)
    height_px: int = Field(240, ge=16)
    mm_per_px: float = Field(0.0634, gt=0)
    sim: SimSensorConfig = SimSensorConfig()
    gelsight_mini: GelSightMiniConfig = GelSightMiniConfig()


class PerceptionConfig(_Section):
    """Segment -> identify by IoU -> register (paper §III-A); see docs/perception.md."""

    segmenter: Literal["classical", "fastsam"] = "classical"
    fastsam_weights: Path | None = None          # local FastSAM .pt file (optional segmenter)
    contact_sigmas: float = Field(8.0, gt=0)      # contact: colour change > this x the frame's colour noise
    recess_sigmas: float = Field(6.0, gt=0)       # low: below the local face by > this x its height noise
    recess_min_mm: float = Field(0.015, ge=0)     # ... and by more than this
    boundary_fraction: float = Field(0.15, gt=0, lt=1)  # outline: this share of the way to the local floor
    floor_radius_mm: float = Field(0.5, gt=0)     # local floor: lowest relief within this radius
    dilate_mm: float = Field(0.0, ge=0)          # elliptical dilation of library masks
    shortlist: int = Field(200, ge=2)            # descriptor-nearest patterns given an aligned IoU
    max_theta_deg: float = Field(10.0, gt=0, le=180)
    accept_fraction: float = Field(0.5, gt=0, le=0.5)  # loss < accept_fraction x nn separation
    max_loss: float = Field(0.35, gt=0, lt=1)
    max_loss_incomplete: float = Field(0.08, gt=0, lt=1)  # stricter when part is out of view
    min_visible_fraction: float = Field(0.6, ge=0, le=1)  # ... and at least this much of it seen
    min_margin: float = Field(0.05, ge=0, lt=1)
    relative_margin: float = Field(1.0, ge=0)    # ... and >= relative_margin x best loss
    identify_incomplete: bool = True             # try patterns partly outside the view
    full_search_above_loss: float = Field(0.3, ge=0, le=1)  # shortlist result this poor -> try all
    full_search_max_candidates: int = Field(2000, ge=1)   # ... when there are at most this many
    registration: Literal["contour", "filterreg", "icp_point", "icp_generalized"] = "contour"
    voxel_mm: float = Field(0.1, gt=0)
    cache_dir: Path = Path("catalogs/cache")


class AugmentConfig(_Section):
    """Build-job augmentation (carving patterns into parts); see docs/augment.md."""

    offset_from_top_mm: float = Field(1.0, ge=0)    # gap between the face's top edge and the pattern
    margin_mm: float = Field(0.5, ge=0)             # planar face needed all around the pattern
    lease_db: Path = Path("catalogs/leases.sqlite")
    overshoot_mm: float = Field(0.2, gt=0)          # cutter height above the face: a clean cut
    sensor_side: Literal["auto", "+x", "-x", "+y", "-y"] = "auto"  # face the tactile finger touches
    max_face_tilt_deg: float = Field(10.0, ge=0, lt=90)  # side face normal vs the sensor side
    workers: int = Field(2, ge=1, le=64)            # parts carved in parallel (processes)
    cache_dir: Path = Path("catalogs/cache/geometry")  # derived pattern artefacts per library version


class CellConfig(_Section):
    """Robot cell: robot, gripper, 3D camera (simulated by default)."""

    backend: Literal["sim", "real"] = "sim"


class LineConfig(_Section):
    library: LibraryConfig = LibraryConfig()
    sensor: SensorConfig = SensorConfig()
    perception: PerceptionConfig = PerceptionConfig()
    augment: AugmentConfig = AugmentConfig()
    cell: CellConfig = CellConfig()
    source: Path | None = Field(None, exclude=True)

    def resolve(self, path: Path) -> Path:
        """A path from the config, made absolute against the config file's folder."""
        path = Path(path)
        if path.is_absolute() or self.source is None:
            return path
        return (self.source.parent / path).resolve()


def load_line_config(path: str | Path | None = None) -> LineConfig:
    """Load and validate ``line_config.yaml`` (the project's own by default)."""
    path = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    if not path.is_file():
        raise TacpatError(f"{path}: no such config file; pass --config PATH or create it "
                          f"(the project's default is {DEFAULT_CONFIG_PATH})")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise TacpatError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(raw, dict):
        raise TacpatError(f"{path}: the top level must be a mapping of sections, got {type(raw).__name__}")
    if "source" in raw:
        raise TacpatError(f"{path}: 'source' is not a config key")
    try:
        cfg = LineConfig.model_validate(raw)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            key = ".".join(str(p) for p in err["loc"]) or "(top level)"
            msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
            lines.append(f"  {key}: {msg}")
        raise TacpatError(f"{path}: invalid config:\n" + "\n".join(lines)) from None
    return cfg.model_copy(update={"source": path.resolve()})
