"""The tactile frame: one image from a GelSight-type sensor, real or simulated.

File format (``.npz``, written by :func:`save_frame`, read by :func:`load_frame`); any tool may
write it, the keys are fixed:

===================  ==================  ====================================================
key                  type                meaning
===================  ==================  ====================================================
``rgb``              (H, W, 3) uint8     the image, RGB channel order
``depth_mm``         (H, W) float32      the sensor's reconstructed height map of the gel (mm):
                                         relative (the image's typical level, e.g. the
                                         untouched gel or an evenly pressed face, reads
                                         ~0), signed, indentation positive, so a recess in
                                         a pressed face is a dip (negative) relative to
                                         the face. Finite everywhere.
``mm_per_px``        float scalar        pixel pitch on the gel
``timestamp_s``      float scalar        capture time, seconds (Unix time or sensor clock)
``sensor_id``        str scalar          which sensor (serial, or "sim:<name>")
``background_rgb``   (H, W, 3) uint8     optional: the no-contact frame of the same sensor
``unusable_reason``  str scalar          optional: set when the frame must not be used
``depth_kind``       str scalar          optional: "reconstructed" (from colour, what a real
                                         GelSight gives; every frame tacpat writes now) or
                                         "exact" (the simulator's exact indentation, >= 0,
                                         0 where nothing touches; diagnosis only). Files
                                         without it were written before the key existed;
                                         their depth was the exact indentation: "exact".
``true_depth_mm``    (H, W) float32      optional, simulated frames: the simulator's exact
                                         indentation (mm, >= 0); evaluation only, perception
                                         never reads it
``true_pattern_id``  int scalar          optional, simulated frames: ground-truth pattern
``true_x_mm``        float scalar        optional, simulated frames: ground-truth pose ...
``true_y_mm``        float scalar        ... of the pattern in the sensor frame
``true_theta_deg``   float scalar        ... (see :mod:`tacpat.coordinates`)
===================  ==================  ====================================================

Ground truth (the ``true_*`` keys, :attr:`TactileFrame.truth` and
:attr:`TactileFrame.true_depth_mm`) travels beside the measurement for evaluation only; nothing
that identifies or registers a part may read it.

The image obeys the sensor-frame convention of :mod:`tacpat.coordinates`: a pattern at pose (0, 0, 0)
is centred with its x along image columns and y along image rows. A real sensor's mounting is
corrected by its driver before a frame is made.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tacpat.atomic import atomic_save_npz
from tacpat.coordinates import mm_from_px
from tacpat.errors import TacpatError

REQUIRED_KEYS = ("rgb", "depth_mm", "mm_per_px", "timestamp_s", "sensor_id")
TRUTH_KEYS = ("true_pattern_id", "true_x_mm", "true_y_mm", "true_theta_deg")
OPTIONAL_KEYS = ("background_rgb", "unusable_reason", "depth_kind", "true_depth_mm") + TRUTH_KEYS
#: What ``depth_mm`` holds: the reconstruction from colour (real sensors, the simulator's default)
#: or the simulator's exact indentation (diagnosis; also every file written before the key).
DEPTH_KINDS = ("reconstructed", "exact")


@dataclass(frozen=True)
class GroundTruth:
    """What a simulator knows about a frame it rendered."""

    pattern_id: int
    x_mm: float
    y_mm: float
    theta_deg: float


@dataclass(frozen=True)
class TactileFrame:
    """One tactile image with its height map (see the module docstring).

    ``depth_kind`` says what ``depth_mm`` is ("reconstructed" or "exact"; the default "exact" is
    what a frame without the key always was). ``truth`` and ``true_depth_mm`` are the simulator's
    ground truth, for evaluation only.
    """

    rgb: np.ndarray
    depth_mm: np.ndarray
    mm_per_px: float
    timestamp_s: float
    sensor_id: str
    background_rgb: np.ndarray | None = None
    unusable_reason: str | None = None
    truth: GroundTruth | None = field(default=None, compare=False)
    depth_kind: str = "exact"
    true_depth_mm: np.ndarray | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        _check_arrays(self.rgb, self.depth_mm, self.background_rgb, self.mm_per_px, "frame")
        _check_depth_extras(self.depth_kind, self.true_depth_mm, self.rgb.shape[:2], "frame")

    @property
    def shape_hw(self) -> tuple[int, int]:
        return (int(self.depth_mm.shape[0]), int(self.depth_mm.shape[1]))

    @property
    def usable(self) -> bool:
        return self.unusable_reason is None

    def point_cloud_mm(self, mask: np.ndarray | None = None, min_depth_mm: float = 0.0) -> np.ndarray:
        """(M, 3) points of the gel surface in the sensor frame, mm.

        Each pixel gives (x_mm, y_mm, -depth_mm). Only pixels where ``mask`` is set (if given) and
        whose depth exceeds ``min_depth_mm`` are returned.
        """
        keep = self.depth_mm > min_depth_mm if min_depth_mm > 0 else np.ones(self.shape_hw, bool)
        if mask is not None:
            if mask.shape != self.shape_hw:
                raise TacpatError(f"mask shape {mask.shape} does not match frame {self.shape_hw}")
            keep &= mask.astype(bool)
        v, u = np.nonzero(keep)
        xy = mm_from_px(np.stack([u, v], axis=1), self.shape_hw, self.mm_per_px)
        z = -self.depth_mm[v, u].astype(float)
        return np.column_stack([xy, z])


def _check_arrays(rgb, depth_mm, background_rgb, mm_per_px, source: str) -> None:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise TacpatError(f"{source}: 'rgb' must be an (H, W, 3) uint8 array, got "
                          f"{_describe(rgb)}; save images as RGB uint8")
    if (not isinstance(depth_mm, np.ndarray) or depth_mm.dtype != np.float32
            or depth_mm.shape != rgb.shape[:2]):
        raise TacpatError(f"{source}: 'depth_mm' must be an (H, W) float32 array matching rgb "
                          f"{rgb.shape[:2]}, got {_describe(depth_mm)}")
    if not np.all(np.isfinite(depth_mm)):
        bad = int(np.size(depth_mm) - np.count_nonzero(np.isfinite(depth_mm)))
        raise TacpatError(f"{source}: 'depth_mm' has {bad} non-finite value(s) (NaN or inf); a "
                          "height map must be finite everywhere (reconstruct again, or mark the "
                          "frame unusable with depth 0)")
    if background_rgb is not None and (not isinstance(background_rgb, np.ndarray)
                                       or background_rgb.dtype != np.uint8
                                       or background_rgb.shape != rgb.shape):
        raise TacpatError(f"{source}: 'background_rgb' must be uint8 of shape {rgb.shape}, got "
                          f"{_describe(background_rgb)}")
    if not (isinstance(mm_per_px, float) and np.isfinite(mm_per_px) and mm_per_px > 0):
        raise TacpatError(f"{source}: 'mm_per_px' must be a positive float, got {mm_per_px!r}")


def _check_depth_extras(depth_kind, true_depth_mm, shape_hw, source: str) -> None:
    if depth_kind not in DEPTH_KINDS:
        raise TacpatError(f"{source}: 'depth_kind' must be one of {list(DEPTH_KINDS)}, got "
                          f"{depth_kind!r}")
    if true_depth_mm is None:
        return
    if (not isinstance(true_depth_mm, np.ndarray) or true_depth_mm.dtype != np.float32
            or true_depth_mm.shape != tuple(shape_hw)):
        raise TacpatError(f"{source}: 'true_depth_mm' must be an (H, W) float32 array matching rgb "
                          f"{tuple(shape_hw)}, got {_describe(true_depth_mm)}")
    if not np.all(np.isfinite(true_depth_mm)):
        raise TacpatError(f"{source}: 'true_depth_mm' has non-finite values; the simulator's "
                          "indentation must be finite")


def _describe(a) -> str:
    if isinstance(a, np.ndarray):
        return f"{a.dtype} array of shape {a.shape}"
    return type(a).__name__


def save_frame(frame: TactileFrame, path: str | Path) -> Path:
    """Write a frame as ``.npz`` atomically (a crash leaves no half-written file)."""
    path = Path(path)
    data: dict[str, np.ndarray] = {
        "rgb": frame.rgb,
        "depth_mm": frame.depth_mm,
        "mm_per_px": np.float64(frame.mm_per_px),
        "timestamp_s": np.float64(frame.timestamp_s),
        "sensor_id": np.str_(frame.sensor_id),
        "depth_kind": np.str_(frame.depth_kind),
    }
    if frame.true_depth_mm is not None:
        data["true_depth_mm"] = frame.true_depth_mm
    if frame.background_rgb is not None:
        data["background_rgb"] = frame.background_rgb
    if frame.unusable_reason is not None:
        data["unusable_reason"] = np.str_(frame.unusable_reason)
    if frame.truth is not None:
        data.update(true_pattern_id=np.int64(frame.truth.pattern_id),
                    true_x_mm=np.float64(frame.truth.x_mm), true_y_mm=np.float64(frame.truth.y_mm),
                    true_theta_deg=np.float64(frame.truth.theta_deg))
    return atomic_save_npz(path, **data)


def load_frame(path: str | Path) -> TactileFrame:
    """Read a frame file in the documented format; anything else is refused with a clear error."""
    path = Path(path)
    if not path.is_file():
        raise TacpatError(f"{path}: no such frame file")
    try:
        npz = np.load(path, allow_pickle=False)
    except Exception as exc:  # zipfile/ValueError/OSError: not an npz at all
        raise TacpatError(f"{path}: not a readable .npz frame file ({exc})") from exc
    with npz:
        keys = set(npz.files)
        missing = [k for k in REQUIRED_KEYS if k not in keys]
        if missing:
            raise TacpatError(f"{path}: missing key(s) {missing}; a frame needs {list(REQUIRED_KEYS)}")
        unknown = sorted(keys - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
        if unknown:
            raise TacpatError(f"{path}: unknown key(s) {unknown}; allowed keys are "
                              f"{list(REQUIRED_KEYS + OPTIONAL_KEYS)}")
        d = {k: npz[k] for k in keys}
    src = str(path)

    def scalar(key, kind):
        a = d[key]
        if a.shape != ():
            raise TacpatError(f"{src}: '{key}' must be a scalar, got shape {a.shape}")
        try:
            return kind(a.item())
        except (TypeError, ValueError) as exc:
            raise TacpatError(f"{src}: '{key}' must be {kind.__name__}, got {a.dtype}") from exc

    for key in ("sensor_id", "unusable_reason", "depth_kind"):
        if key in d and d[key].dtype.kind != "U":
            raise TacpatError(f"{src}: '{key}' must be a string, got {d[key].dtype}")
    truth = None
    present = [k for k in TRUTH_KEYS if k in d]
    if present and len(present) != len(TRUTH_KEYS):
        raise TacpatError(f"{src}: ground truth needs all of {list(TRUTH_KEYS)}, has {present}")
    if present:
        truth = GroundTruth(scalar("true_pattern_id", int), scalar("true_x_mm", float),
                            scalar("true_y_mm", float), scalar("true_theta_deg", float))
    rgb, depth, bg = d["rgb"], d["depth_mm"], d.get("background_rgb")
    mm_per_px = scalar("mm_per_px", float)
    _check_arrays(rgb, depth, bg, mm_per_px, src)
    # A file without depth_kind predates the key: its depth was the simulator's exact indentation.
    depth_kind = scalar("depth_kind", str) if "depth_kind" in d else "exact"
    true_depth = d.get("true_depth_mm")
    _check_depth_extras(depth_kind, true_depth, rgb.shape[:2], src)
    return TactileFrame(rgb=rgb, depth_mm=depth, mm_per_px=mm_per_px,
                        timestamp_s=scalar("timestamp_s", float), sensor_id=scalar("sensor_id", str),
                        background_rgb=bg,
                        unusable_reason=scalar("unusable_reason", str) if "unusable_reason" in d else None,
                        truth=truth, depth_kind=depth_kind, true_depth_mm=true_depth)
