"""Colour -> surface-gradient calibration of a GelSight sensor from ball presses (the standard one).

Method (Johnson & Adelson 2009; Yuan et al. 2017; the calibration Taxim and gsrobotics use):

1. Press a ball of known radius ``R`` into the gel a number of times, and take one no-contact
   background frame.
2. For each press, find the contact circle (centre ``c``, radius ``a`` in px): from labels when the
   data has them, else :func:`locate_ball_contact` finds it from the colour change.
3. Inside the contact the gel takes the ball's shape, so its gradient is known (trusted from
   ``radius_reduction_mm`` inside the labelled edge, as GelSight's own calibration does): at a
   pixel ``p`` at distance ``d = |p - c|`` (px), with ``R_px = R / mm_per_px``,
   ``grad(depth) = -(p - c) / sqrt(R_px^2 - d^2)`` (depth is largest at the centre). Far outside
   the contact the gel is flat: gradient 0.
4. Each such pixel's colour *difference* to the background (RGB, signed) is binned in a 3-D lookup
   table; each cell stores the mean gradient of the pixels that fell in it. Cells no press
   reached take the value of the nearest reached cell (colour-space nearest neighbour).
5. The colour of a slope also depends on where on the gel it is (the light's brightness, and its
   direction seen from different places): the change is flat-fielded by the background's local
   brightness, and beside the global table each anchor of a grid over the image has a table of
   its own, made from the samples weighted by their distance to it (:func:`calibrate`,
   ``anchors``); a pixel blends the four anchors around it.

At run time each pixel's colour difference is looked up to get its gradient, and
:mod:`tacpat.sensor.reconstruct` integrates the gradients to depth.

Assumptions (stated, not hidden): the colour change depends on the surface gradient and the position
only, and varies slowly enough across the gel for anchors ~40 px apart (at 320 x 240); where no
press came near an anchor, its table is the nearest presses' (press all over the gel); the ball
is rigid and the gel conforms to it exactly inside the contact; the background frame was taken
under the same lighting as the presses.

Calibration file (``.npz``, written atomically by :func:`save_calibration`): ``table_gxy``
(Nr, Ng, Nb, 2) float32 gradients, ``diff_lo`` (3,) float32 colour difference of cell 0,
``bin_size`` float, ``mm_per_px`` float, ``shape_hw`` (2,) int, ``ball_radius_mm`` float,
``n_presses`` int, ``blur_sigma_px`` float, ``noise_diff`` float, ``flat_field`` bool (optional,
absent = False), ``anchor_tables`` (Av, Au, Nr, Ng, Nb, 2) float32 (optional, absent = one table for
every position),
``format`` = "tacpat.colour_lut.v1".
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import cv2
import numba
import numpy as np
from scipy import ndimage

from tacpat.atomic import atomic_save_npz
from tacpat.errors import TacpatError
from tacpat.sensor.reconstruct import depth_mm_from_gradients

CALIBRATION_FORMAT = "tacpat.colour_lut.v1"
#: A press's labelled contact circle is trusted only this far inside its edge (GelSight's own
#: calibration, gs_sdk ``prepare_data.py``, reduces the labelled radius by 4 px at the Mini's
#: 0.0634 mm/px). Near the edge the gel leaves the ball: the ball's slope there is not the gel's.
RADIUS_REDUCTION_MM = 0.25
#: Anchor positions of a new calibration's position-dependent tables, (rows, columns).
ANCHORS = (7, 9)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
BACKGROUND_STEMS = ("background", "bg", "f0")


# --------------------------------------------------------------------------------------------
# Ball-press data
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BallPresses:
    """Images of a ball pressed into the gel, the no-contact background, optional contact labels.

    ``rgb`` (N, H, W, 3) uint8 RGB; ``background_rgb`` (H, W, 3) uint8; ``centre_px`` (N, 2)
    float (u, v) and ``radius_px`` (N,) float, the labelled contact circles, or None; ``names``
    one name per press (file name or index) for messages.
    """

    rgb: np.ndarray
    background_rgb: np.ndarray
    centre_px: np.ndarray | None = None
    radius_px: np.ndarray | None = None
    names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        n = len(self.rgb)
        if self.rgb.ndim != 4 or self.rgb.shape[3] != 3 or self.rgb.dtype != np.uint8:
            raise TacpatError(
                f"ball presses must be (N, H, W, 3) uint8 RGB, got "
                f"{self.rgb.dtype} {self.rgb.shape}"
            )
        if self.background_rgb.shape != self.rgb.shape[1:] or self.background_rgb.dtype != np.uint8:
            raise TacpatError(
                f"background must be uint8 {self.rgb.shape[1:]}, got "
                f"{self.background_rgb.dtype} {self.background_rgb.shape}"
            )
        if (self.centre_px is None) != (self.radius_px is None):
            raise TacpatError("contact labels need both centres and radii, or neither")
        if self.centre_px is not None and (
            self.centre_px.shape != (n, 2) or self.radius_px.shape != (n,)
        ):
            raise TacpatError(
                f"contact labels must be centres (N, 2) and radii (N,) for N={n} "
                f"presses, got {self.centre_px.shape} and {self.radius_px.shape}"
            )
        if not self.names:
            object.__setattr__(self, "names", tuple(f"press {i}" for i in range(n)))

    def __len__(self) -> int:
        return len(self.rgb)

    @property
    def shape_hw(self) -> tuple[int, int]:
        return (int(self.rgb.shape[1]), int(self.rgb.shape[2]))

    def subset(self, indices) -> BallPresses:
        """The presses at ``indices`` (same background)."""
        idx = np.asarray(indices, dtype=int)
        return replace(
            self,
            rgb=self.rgb[idx],
            centre_px=None if self.centre_px is None else self.centre_px[idx],
            radius_px=None if self.radius_px is None else self.radius_px[idx],
            names=tuple(self.names[i] for i in idx),
        )


def load_ball_presses(path: str | Path, background: str | Path | None = None) -> BallPresses:
    """Read ball presses from a folder of images or an ``.npz``.

    Folder: every image file (png/jpg/bmp/tif) is one press, in name order, except the background,
    which is ``background`` (or the file named background.*, bg.* or f0.* in the folder).
    Unreadable images are refused with their name. A folder of tacpat frame files (``.npz``,
    e.g. from ``tacpat sensor capture --no-depth``) works too; their ``background_rgb`` is used.

    ``.npz``: either tacpat's layout, ``rgb`` (N, H, W, 3) uint8 RGB and ``background_rgb``
    (H, W, 3), optional ``centre_px`` (N, 2) (u, v) and ``radius_px`` (N,); or Taxim's
    ``dataPack.npz`` layout, ``imgs`` and ``f0`` in OpenCV's BGR order with labels
    ``touch_center`` (N, 2) (u, v) and ``touch_radius`` (N,).
    """
    path = Path(path)
    if path.is_dir():
        return _load_press_folder(path, background)
    if not path.is_file():
        raise TacpatError(f"{path}: no such folder or .npz of ball presses")
    try:
        npz = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise TacpatError(f"{path}: not a readable .npz of ball presses ({exc})") from exc
    with npz:
        keys = set(npz.files)
        if {"imgs", "f0"} <= keys:  # Taxim dataPack, written with OpenCV: BGR
            rgb = npz["imgs"][..., ::-1]
            bg = npz["f0"][..., ::-1]
            centre = npz["touch_center"].astype(float) if "touch_center" in keys else None
            radius = npz["touch_radius"].astype(float) if "touch_radius" in keys else None
        elif {"rgb", "background_rgb"} <= keys:
            rgb, bg = npz["rgb"], npz["background_rgb"]
            centre = npz["centre_px"].astype(float) if "centre_px" in keys else None
            radius = npz["radius_px"].astype(float) if "radius_px" in keys else None
        else:
            raise TacpatError(
                f"{path}: expected keys rgb + background_rgb (tacpat) or imgs + f0 "
                f"(Taxim dataPack), found {sorted(keys)}"
            )
    if rgb.ndim == 3:  # a single press
        rgb = rgb[None]
    return BallPresses(
        np.ascontiguousarray(rgb),
        np.ascontiguousarray(bg),
        centre,
        radius,
        names=tuple(f"{path.name}[{i}]" for i in range(len(rgb))),
    )


def _load_frame_folder(frame_files: list[Path]) -> BallPresses:
    """Frames recorded with ``tacpat sensor capture --no-depth``: each carries its background."""
    imgs, bg = [], None
    for p in frame_files:
        one = load_ball_presses(p)
        if len(one) != 1:
            raise TacpatError(f"{p}: holds {len(one)} presses; a folder of frames needs one each")
        if bg is None:
            bg = one.background_rgb
        elif one.background_rgb.shape != bg.shape:
            raise TacpatError(
                f"{p}: frame size {one.background_rgb.shape[:2]} differs from "
                f"{frame_files[0].name}'s {bg.shape[:2]}; use frames of one sensor setting"
            )
        imgs.append(one.rgb[0])
    # The first frame's background: all frames of one capture session share it.
    return BallPresses(np.stack(imgs), bg, names=tuple(p.name for p in frame_files))


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise TacpatError(f"{path}: not a readable image; remove it or replace it")
    return bgr[..., ::-1]


def _load_press_folder(folder: Path, background: str | Path | None) -> BallPresses:
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    frame_files = sorted(folder.glob("*.npz"))
    if not files and frame_files and background is None:
        return _load_frame_folder(frame_files)
    if background is None:
        bg_files = [p for p in files if p.stem.lower() in BACKGROUND_STEMS]
        if not bg_files:
            raise TacpatError(
                f"{folder}: no background image; name the no-contact frame "
                f"background.png (or pass --background FILE)"
            )
        bg_path = bg_files[0]
    else:
        bg_path = Path(background)
    press_files = [
        p
        for p in files
        if p.resolve() != bg_path.resolve() and p.stem.lower() not in BACKGROUND_STEMS
    ]
    if not press_files:
        raise TacpatError(f"{folder}: no ball-press images found ({', '.join(IMAGE_SUFFIXES)})")
    bg = _read_rgb(bg_path)
    imgs = []
    for p in press_files:
        img = _read_rgb(p)
        if img.shape != bg.shape:
            raise TacpatError(
                f"{p}: image is {img.shape[1]}x{img.shape[0]} but the background "
                f"{bg_path.name} is {bg.shape[1]}x{bg.shape[0]}; all images must "
                f"come from the same sensor setting"
            )
        imgs.append(img)
    return BallPresses(
        np.stack(imgs), np.ascontiguousarray(bg), names=tuple(p.name for p in press_files)
    )


# --------------------------------------------------------------------------------------------
# Contact from colour
# --------------------------------------------------------------------------------------------


#: Every n-th pixel per axis feeds the lighting fit (4,800 samples at 320 x 240: plenty for 2 numbers).
_LIGHTING_STRIDE_PX = 4
#: Pixels at these levels are clipped by the camera; they say nothing about the gain.
_CLIPPED_LEVELS = (0, 255)


def lighting_gain_offset(
    rgb: np.ndarray, background_rgb: np.ndarray, rounds: int = 6
) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel ``(gain, offset)``, each (3,) float32, with ``rgb ~ gain * background + offset``.

    Why: the background frame is taken once (at start, or when the sensor was calibrated); when the
    LEDs warm up or age, or the camera's exposure moves, every later frame is brighter or darker
    than it. Seen against the stale background, that change is a colour change at every pixel, and
    the gradient lookup turns it into a slope everywhere, which the Poisson solve integrates into
    millimetres of phantom depth. A change of the lighting scales each channel's light (gain) and
    may shift the camera's black level (offset), the same way at every pixel; a contact changes
    the colour of the pixels it bends, in no relation to the background's own colour. So the fit
    is made on the whole frame (every 4th pixel) and made robust: least squares per channel, then
    only the pixels that all three channels' fits explain within 3 robust sigmas (first of the
    residuals, then, once the lighting change is out, of the frame's own pixel noise), a few
    rounds. The gel the part does not bend (around a small contact, or under a flat face pressed
    evenly, which shows the background) decides the fit; a broad, gentle colour change (a domed
    gel pressed over half the view) changes at least one channel and stays out. Nothing here is
    sensor specific: the background's own spread of levels over the image (vignetting, the LED
    colours) separates gain from offset.
    """
    s = _LIGHTING_STRIDE_PX
    # channels as contiguous rows (3, N): the per-channel reductions below run along them
    x = np.ascontiguousarray(background_rgb[::s, ::s].reshape(-1, 3).T, dtype=np.float32)
    y = np.ascontiguousarray(rgb[::s, ::s].reshape(-1, 3).T, dtype=np.float32)
    gain = np.ones((3, 1), np.float32)
    offset = np.zeros((3, 1), np.float32)
    # per-channel pixel noise of the frame: neighbouring pixels differ by sqrt(2) x the noise
    step = np.abs(y[:, 1:] - y[:, :-1])
    noise = 1.4826 * _row_median(step) / np.sqrt(2.0) + 0.5
    valid = ((y > _CLIPPED_LEVELS[0]) & (y < _CLIPPED_LEVELS[1]) & (x < _CLIPPED_LEVELS[1])).all(axis=0)
    if valid.sum() < 16:
        return gain.ravel(), offset.ravel()  # a black or saturated frame: unusable_reason says so
    x, y = x[:, valid], y[:, valid]
    # start from a pure offset (the median change), so that the contact's pixels, a minority,
    # are out of the first fit already
    offset = _row_median(y - x)
    for k in range(rounds):
        deviation = np.abs(y - (gain * x + offset))
        if k < rounds // 2:
            cut = 3.0 * (1.4826 * _row_median(deviation) + 0.5)
        else:  # the lighting change is out: keep what the pixel noise explains (mode seeking)
            cut = 1.5 * noise
        close = deviation < cut
        inliers = close[0] & close[1] & close[2]  # all three channels (.all(axis=0) took 7x as long)
        n = int(np.count_nonzero(inliers))
        if n < 16:
            break
        wgt = inliers.astype(np.float32)  # (weights, not indexing: 5 x faster here)
        mx = (x @ wgt)[:, None] / n
        my = (y @ wgt)[:, None] / n
        dx = x - mx
        var = ((dx * dx) @ wgt)[:, None] / n
        cov = ((dx * (y - my)) @ wgt)[:, None] / n
        # a flat background channel cannot tell gain from offset: an offset only
        gain = np.where(var < 1.0, 1.0, cov / np.maximum(var, 1.0)).astype(np.float32)
        offset = (my - gain * mx).astype(np.float32)
    return gain.ravel(), offset.ravel()


def _row_median(a: np.ndarray) -> np.ndarray:
    """(R, 1) median of each row of a (R, N) array (upper median; np.median is 20 x slower here)."""
    k = a.shape[1] // 2
    return np.partition(a, k, axis=1)[:, k:k + 1]


def lighting_corrected(rgb: np.ndarray, background_rgb: np.ndarray) -> np.ndarray:
    """The frame (H, W, 3) float32 as it would look under the background's lighting.

    ``(rgb - offset) / gain`` per channel with :func:`lighting_gain_offset`; a frame taken under
    the background's own lighting comes back unchanged within the fit's noise (a few hundredths of
    a level).
    """
    gain, offset = lighting_gain_offset(rgb, background_rgb)
    out = rgb.astype(np.float32)
    out -= offset
    out *= np.float32(1.0) / gain
    return out


def colour_difference(
    rgb: np.ndarray,
    background_rgb: np.ndarray,
    blur_sigma_px: float = 1.0,
    correct_lighting: bool = True,
    flat_field: bool = False,
) -> np.ndarray:
    """Signed colour change (H, W, 3) float32 of a frame against its background, lightly blurred.

    With ``correct_lighting`` (default) the frame is first brought to the background's lighting
    (:func:`lighting_corrected`): a uniform brightness or black-level change since the background
    was taken is not a colour change. The blur (Gaussian, ``blur_sigma_px``) removes pixel noise
    before the lookup; it is small against any contact feature. With ``flat_field`` the change is
    divided by the background's local brightness relative to its mean, per channel
    (:func:`flat_field_gain`): the LEDs light the gel unevenly, and a slope's colour change scales
    with the light that falls there.
    """
    diff, background_key = kept_colour_difference(rgb, background_rgb, blur_sigma_px, correct_lighting)
    diff = diff.copy()
    if flat_field:
        diff *= _kept_flat_field_gain(background_key, background_rgb)
    return diff


def kept_colour_difference(rgb: np.ndarray, background_rgb: np.ndarray, blur_sigma_px: float,
                            correct_lighting: bool) -> tuple[np.ndarray, tuple]:
    """:func:`colour_difference` without the flat field, read-only, and the background's key.

    A frame's change is asked for twice, by the depth reconstruction and by the segmenter's colour
    contact: the last one is kept (by content, 0.2 ms to hash against ~5 ms for the lighting fit
    and the blur at 320 x 240).
    """
    if rgb.shape != background_rgb.shape or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise TacpatError(
            f"frame {rgb.shape} and background {background_rgb.shape} must both be "
            f"(H, W, 3) of the same size"
        )
    background_key = _content_key(background_rgb)
    key = (_content_key(rgb), background_key, float(blur_sigma_px), bool(correct_lighting))
    diff = _KEPT_COLOUR_CHANGE.get(
        key, lambda: _colour_change(rgb, background_rgb, blur_sigma_px, correct_lighting))
    return diff, background_key


def _colour_change(rgb: np.ndarray, background_rgb: np.ndarray, blur_sigma_px: float,
                   correct_lighting: bool) -> np.ndarray:
    if correct_lighting:
        diff = lighting_corrected(rgb, background_rgb)
        diff -= background_rgb.astype(np.float32)
    else:
        diff = cv2.subtract(rgb, background_rgb, dtype=cv2.CV_32F)  # signed, float32
    if blur_sigma_px > 0:
        diff = cv2.GaussianBlur(diff, (0, 0), blur_sigma_px)
    return diff


class _KeptLast:
    """The last result of a computation and its key (one pair, replaced whole: thread-safe).

    The result is made read-only: callers that change it take a copy.
    """

    def __init__(self) -> None:
        self._last: tuple | None = None

    def get(self, key, compute):
        last = self._last
        if last is not None and last[0] == key:
            return last[1]
        value = compute()
        value.setflags(write=False)
        self._last = (key, value)
        return value


_KEPT_COLOUR_CHANGE = _KeptLast()
_KEPT_FLAT_FIELD_GAIN = _KeptLast()


def _content_key(a: np.ndarray) -> tuple:
    """An array's shape, type and a SHA-256 of its bytes (what a memo compares).

    SHA-256, not BLAKE2b: 2.8x faster on this machine (202 against 568 us for a 320 x 240 colour
    frame; CPUs with SHA instructions), and a frame is hashed four times on its way through
    perception.
    """
    a = np.ascontiguousarray(a)
    return a.shape, a.dtype.str, hashlib.sha256(memoryview(a).cast("B")).digest()


def flat_field_gain(background_rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32: the background's mean brightness over its local brightness, per channel.

    Local = a Gaussian over 1/64 of the image's larger side (5 px at 320 x 240): the lighting's
    slow change across the gel, not the background's own noise or texture. Every frame of a sensor
    shares its background, so the gain is kept for the last background seen (by content: a 0.2 ms
    hash against the 4.4 ms blur at 320 x 240). Read-only.
    """
    return _kept_flat_field_gain(_content_key(background_rgb), background_rgb)


def _kept_flat_field_gain(background_key: tuple, background_rgb: np.ndarray) -> np.ndarray:
    """:func:`flat_field_gain` for a background whose content key the caller has already."""
    return _KEPT_FLAT_FIELD_GAIN.get(background_key, lambda: _flat_field_gain(background_rgb))


def _flat_field_gain(background_rgb: np.ndarray) -> np.ndarray:
    sigma_px = max(background_rgb.shape[:2]) / 64.0
    local = cv2.GaussianBlur(background_rgb.astype(np.float32), (0, 0), sigma_px)
    np.maximum(local, np.float32(1.0), out=local)
    return local.reshape(-1, 3).mean(axis=0) / local


def noise_level(diff: np.ndarray) -> float:
    """Robust per-pixel noise of a colour difference (median absolute deviation, all channels)."""
    mag = np.linalg.norm(diff, axis=2)
    return float(np.median(mag) * 1.4826 + 1e-6)


def locate_ball_contact(
    rgb: np.ndarray, background_rgb: np.ndarray, min_radius_px: float = 3.0
) -> tuple[np.ndarray, float]:
    """Contact circle of a ball press from the colour change alone: ((u, v) px, radius px).

    The region that changed colour clearly (more than 35 % of the strongest change and well above
    the noise) is taken; its largest connected part is the contact, summarised by its centroid and
    the radius of the circle of equal area. Raises TacpatError when nothing touches.
    """
    diff = colour_difference(rgb, background_rgb, blur_sigma_px=2.0)
    mag = np.linalg.norm(diff, axis=2)
    noise = noise_level(diff)
    peak = float(np.percentile(mag, 99.95))
    if peak < 8.0 * noise or peak < 10.0:
        raise TacpatError(
            f"no contact found: the strongest colour change ({peak:.1f}) is at the "
            f"noise level ({noise:.1f}); press the ball into the gel"
        )
    mask = mag > max(0.35 * peak, 6.0 * noise)
    labels, n = ndimage.label(mask)
    sizes = ndimage.sum(mask, labels, index=np.arange(1, n + 1))
    region = labels == (1 + int(np.argmax(sizes)))
    radius = float(np.sqrt(region.sum() / np.pi))
    if radius < min_radius_px:
        raise TacpatError(f"no contact found: the changed region is only {radius:.1f} px across")
    v, u = np.nonzero(region)
    return np.array([u.mean(), v.mean()]), radius


# --------------------------------------------------------------------------------------------
# The lookup table
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ColourCalibration:
    """Colour difference -> surface gradient lookup table (see the module docstring)."""

    table_gxy: np.ndarray
    diff_lo: np.ndarray
    bin_size: float
    mm_per_px: float
    shape_hw: tuple[int, int]
    ball_radius_mm: float
    n_presses: int
    blur_sigma_px: float = 1.0
    noise_diff: float = 0.0
    flat_field: bool = False   # colour change flat-fielded by the background (calibrate's default)
    #: (Av, Au, Nr, Ng, Nb, 2) float32 or None: the table as seen around each of a grid of anchor
    #: positions spread evenly over the image (corners included); a pixel's gradient blends the
    #: four anchors around it bilinearly. None: one table for every position.
    anchor_tables: np.ndarray | None = field(default=None, repr=False)

    def gradients(
        self, rgb: np.ndarray, background_rgb: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel gradient (gx, gy) of the indentation depth, dimensionless, from colour."""
        self._check_shape(rgb.shape[:2])
        # the kept change itself (read-only, no copy); the flat field is applied in the lookup
        diff, background_key = kept_colour_difference(rgb, background_rgb, self.blur_sigma_px, True)
        gain = (_kept_flat_field_gain(background_key, background_rgb)
                if self.flat_field else np.ones((1, 1, 1), np.float32))
        tx, ty, cell_max, strides = self._flat_tables
        # Pixels whose colour did not change beyond the noise are flat gel: no gradient, so that
        # noise and slow lighting drift do not integrate into phantom depth. They look up the
        # extra all-zero cell at the end of the tables.
        still_below = np.float32((3.0 * self.noise_diff) ** 2)
        if self.anchor_tables is None:
            offsets, weights = np.zeros((1, 1, 1), np.int64), np.ones((1, 1, 1), np.float32)
        else:
            offsets, weights = self._anchor_blend_arrays
        return _lookup_gradients(diff, gain, self.flat_field, self.diff_lo, np.float32(1.0 / self.bin_size), cell_max,
                                 strides[0], strides[1], still_below, self.table_gxy[..., 0].size, tx, ty, offsets,
                                 weights, self.anchor_tables is not None)

    @cached_property
    def _anchor_blend_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """:attr:`_anchor_blend` as (4, H, W) int64 table offsets and (4, H, W) float32 weights."""
        return (np.stack([off for off, _ in self._anchor_blend]).astype(np.int64),
                np.stack([w for _, w in self._anchor_blend]))

    @cached_property
    def _flat_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
        """The gradient tables flattened, each followed by a zero cell, the last cell per channel,
        strides. With anchors, the anchors' tables one after the other (anchor k's cell c at
        k * (cells + 1) + c)."""
        nr, ng, nb = self.table_gxy.shape[:3]
        tables = self.table_gxy[None] if self.anchor_tables is None else self.anchor_tables.reshape(-1, nr, ng, nb, 2)
        flat = np.concatenate([tables.reshape(len(tables), -1, 2),
                               np.zeros((len(tables), 1, 2), np.float32)], axis=1).reshape(-1, 2)
        tx = np.ascontiguousarray(flat[:, 0], np.float32)
        ty = np.ascontiguousarray(flat[:, 1], np.float32)
        cell_max = np.array([nr - 1, ng - 1, nb - 1], np.float32)
        return tx, ty, cell_max, (ng * nb, nb)

    @cached_property
    def _anchor_blend(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """For each of the four anchors around a pixel: (H, W) offset of its table, (H, W) weight."""
        av, au = self.anchor_tables.shape[:2]
        h, w = self.shape_hw
        n_cells = self.table_gxy[..., 0].size + 1
        fu = np.linspace(0.0, au - 1.0, w, dtype=np.float32)[None, :].repeat(h, 0)
        fv = np.linspace(0.0, av - 1.0, h, dtype=np.float32)[:, None].repeat(w, 1)
        u0 = np.minimum(fu.astype(np.int32), au - 2)
        v0 = np.minimum(fv.astype(np.int32), av - 2)
        tu, tv = fu - u0, fv - v0
        blend = []
        for dv, du, weight in ((0, 0, (1 - tu) * (1 - tv)), (0, 1, tu * (1 - tv)),
                               (1, 0, (1 - tu) * tv), (1, 1, tu * tv)):
            blend.append((((v0 + dv) * au + (u0 + du)) * n_cells, weight.astype(np.float32)))
        return tuple(blend)

    def depth_mm(self, rgb: np.ndarray, background_rgb: np.ndarray) -> np.ndarray:
        """Indentation depth (H, W) float32 mm from a frame and its background."""
        gx, gy = self.gradients(rgb, background_rgb)
        return depth_mm_from_gradients(gx, gy, self.mm_per_px)

    def _check_shape(self, shape_hw) -> None:
        if tuple(shape_hw) != tuple(self.shape_hw):
            raise TacpatError(
                f"frame is {shape_hw[1]}x{shape_hw[0]} px but the calibration was "
                f"made at {self.shape_hw[1]}x{self.shape_hw[0]}; calibrate at the "
                f"sensor's configured resolution"
            )


def ball_gradients(
    shape_hw: tuple[int, int], centre_px, contact_radius_px: float, ball_radius_px: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gradient (gx, gy) of the depth of a ball press inside its contact, and the contact mask."""
    if contact_radius_px >= ball_radius_px:
        raise TacpatError(
            f"contact radius {contact_radius_px:.1f} px is not smaller than the ball "
            f"radius {ball_radius_px:.1f} px; check --ball-radius-mm and --mm-per-px"
        )
    h, w = shape_hw
    v, u = np.mgrid[0:h, 0:w].astype(float)
    du, dv = u - centre_px[0], v - centre_px[1]
    d2 = du**2 + dv**2
    inside = d2 < contact_radius_px**2
    root = np.sqrt(np.clip(ball_radius_px**2 - d2, 1e-9, None))
    gx = np.where(inside, -du / root, 0.0)
    gy = np.where(inside, -dv / root, 0.0)
    return gx, gy, inside


@numba.njit(cache=True, nogil=True)
def _lookup_gradients(diff, gain, flat_field, diff_lo, inv_bin, cell_max, stride_r, stride_g, still_below,
                      n_cells, tx, ty, offsets, weights, blended):
    """(gx, gy) (H, W) float32 of :meth:`ColourCalibration.gradients`, one pass over the pixels.

    Per pixel, as the NumPy formula did it to the bit (tested): with ``flat_field`` the change
    times ``gain`` (H, W, 3) (:func:`flat_field_gain`), then each channel's cell
    ``trunc(clip((diff - diff_lo) * inv_bin, 0, cell_max))``, the cell ``r * stride_r + g * stride_g
    + b``; a pixel whose squared change (summed over the channels in order) is below
    ``still_below`` reads the zero cell ``n_cells``; with ``blended`` the four anchors' tables
    (``offsets``, ``weights``, (4, H, W)) are summed in order, else the one table.
    """
    h, w = diff.shape[0], diff.shape[1]
    gx = np.empty((h, w), np.float32)
    gy = np.empty((h, w), np.float32)
    for i in range(h):
        for j in range(w):
            d0, d1, d2 = diff[i, j, 0], diff[i, j, 1], diff[i, j, 2]
            if flat_field:
                d0, d1, d2 = d0 * gain[i, j, 0], d1 * gain[i, j, 1], d2 * gain[i, j, 2]
            q0 = min(max((d0 - diff_lo[0]) * inv_bin, 0.0), cell_max[0])
            q1 = min(max((d1 - diff_lo[1]) * inv_bin, 0.0), cell_max[1])
            q2 = min(max((d2 - diff_lo[2]) * inv_bin, 0.0), cell_max[2])
            cell = np.int64(np.int32(q0)) * stride_r + np.int64(np.int32(q1)) * stride_g + np.int64(np.int32(q2))
            if d0 * d0 + d1 * d1 + d2 * d2 < still_below:
                cell = n_cells
            if blended:
                sx = np.float32(0.0)
                sy = np.float32(0.0)
                for a in range(offsets.shape[0]):
                    at = cell + offsets[a, i, j]
                    sx += tx[at] * weights[a, i, j]
                    sy += ty[at] * weights[a, i, j]
                gx[i, j] = sx
                gy[i, j] = sy
            else:
                gx[i, j] = tx[cell]
                gy[i, j] = ty[cell]
    return gx, gy


@dataclass(frozen=True)
class CalibrationReport:
    """What :func:`calibrate` used and skipped."""

    calibration: ColourCalibration
    used: tuple[str, ...]
    skipped: tuple[tuple[str, str], ...]  # (press name, reason)
    n_samples: int
    n_cells_filled: int


def calibrate(
    presses: BallPresses,
    ball_radius_mm: float,
    mm_per_px: float,
    bin_size: float = 4.0,
    blur_sigma_px: float = 1.0,
    flat_ring_factor: float = 2.0,
    flat_stride_px: int = 4,
    flat_field: bool = True,
    anchors: tuple[int, int] | None = ANCHORS,
    anchor_prior: float = 2.0,
    radius_reduction_mm: float = RADIUS_REDUCTION_MM,
) -> CalibrationReport:
    """Build the colour -> gradient lookup table from ball presses of a known radius.

    Parameters
    ----------
    presses : the ball presses and background; labelled contact circles are used when present,
        otherwise each contact is located from the colour change.
    ball_radius_mm : radius of the pressed ball (mm), e.g. 2.0 for a 4 mm ball.
    mm_per_px : pixel pitch on the gel (mm/px) at the images' resolution.
    bin_size : width of a lookup-table cell in colour-difference units (0..255 scale).
    blur_sigma_px : Gaussian blur of the colour difference before binning (and at lookup).
    flat_ring_factor : pixels farther than this many contact radii from the centre are taken as
        flat gel (gradient 0); the ring between the contact and this distance, where the gel bends
        outside the contact in an unknown way, is not used.
    flat_stride_px : take every n-th flat pixel in u and v, so that flat gel does not dominate.
    flat_field : look up the colour change flat-fielded by the background (:func:`colour_difference`),
        so that one table serves the dim and the bright parts of the gel. Measured on the simulated
        Mini (whose colour response varies over the gel as Taxim's real per-pixel calibration
        does): pose error theta p95 0.33 -> 0.24 deg, xy p95 0.021 -> 0.013 mm (docs/perception.md).
    anchors : (rows, columns) of anchor positions spread evenly over the image, corners included,
        each with a table of its own (None: one table for all positions). A slope's colour depends
        on where on the gel it is, beyond the lighting's brightness (the light's direction varies),
        as GelSight's own reconstruction models by taking the pixel position as an input. An
        anchor's cell is the mean gradient of the samples in it weighted by a Gaussian of their
        distance to the anchor (sigma: the anchors' spacing), plus ``anchor_prior`` samples' worth
        of the global table's value, which a cell the presses near the anchor did not reach keeps.
        Press all over the gel: where no press came near, the table is the global one.
    radius_reduction_mm : only pixels at least this far inside the labelled contact circle are
        taken as the ball's slope (the ring between them and ``flat_ring_factor`` radii is not
        used). The gel leaves the ball before the contact's edge, so there the ball's slope is
        steeper than the gel's, and those samples would teach the table that gentle-slope colours
        mean steep slopes. Default: GelSight's own 4 px at 0.0634 mm/px. Measured in
        docs/sensor_sim.md ("The labels near the contact's edge").

    A press whose contact cannot be found or is implausible is skipped (and reported), the
    others go on; at least one usable press is needed.
    """
    if not (ball_radius_mm > 0 and mm_per_px > 0 and bin_size > 0):
        raise TacpatError(
            f"ball radius ({ball_radius_mm} mm), mm per px ({mm_per_px}) and bin "
            f"size ({bin_size}) must be positive"
        )
    if not radius_reduction_mm >= 0:
        raise TacpatError(f"radius reduction ({radius_reduction_mm} mm) must be >= 0")
    ball_radius_px = ball_radius_mm / mm_per_px
    radius_reduction_px = radius_reduction_mm / mm_per_px
    h, w = presses.shape_hw
    vv, uu = np.mgrid[0:h, 0:w]
    stride = (uu % flat_stride_px == 0) & (vv % flat_stride_px == 0)
    diffs, grads, where, used, skipped = [], [], [], [], []
    noises = []
    for i, name in enumerate(presses.names):
        rgb = presses.rgb[i]
        try:
            if presses.centre_px is not None:
                centre, radius = presses.centre_px[i], float(presses.radius_px[i])
            else:
                centre, radius = locate_ball_contact(rgb, presses.background_rgb)
            gx, gy, _ = ball_gradients((h, w), centre, radius, ball_radius_px)
            if radius - radius_reduction_px < 2.0:
                raise TacpatError(
                    f"contact radius {radius:.1f} px leaves no trusted pixels after the "
                    f"{radius_reduction_mm} mm radius reduction; press deeper")
        except TacpatError as exc:
            skipped.append((name, str(exc)))
            continue
        diff = colour_difference(rgb, presses.background_rgb, blur_sigma_px, flat_field=flat_field)
        d2 = (uu - centre[0]) ** 2 + (vv - centre[1]) ** 2
        far = d2 > (flat_ring_factor * radius) ** 2
        flat = far & stride
        noises.append(noise_level(diff[far][:, None, :]))
        trusted = d2 < (radius - radius_reduction_px) ** 2   # inside the contact, off its edge
        take = trusted | flat
        diffs.append(diff[take])
        grads.append(np.column_stack([gx[take], gy[take]]))
        where.append(np.column_stack([uu[take], vv[take]]).astype(np.float32))
        used.append(name)
    if not used:
        raise TacpatError("no usable ball press: " + "; ".join(f"{n}: {r}" for n, r in skipped))
    diff_all = np.concatenate(diffs)
    grad_all = np.concatenate(grads)
    diff_lo = np.floor(diff_all.min(axis=0) / bin_size) * bin_size - bin_size
    n_bins = np.ceil((diff_all.max(axis=0) - diff_lo) / bin_size).astype(int) + 2
    idx = np.clip(np.floor((diff_all - diff_lo) / bin_size).astype(int), 0, n_bins - 1)
    flat_idx = np.ravel_multi_index(idx.T, n_bins)
    n_cells = int(np.prod(n_bins))
    count = np.bincount(flat_idx, minlength=n_cells)
    table = np.zeros((n_cells, 2))
    for k in range(2):
        table[:, k] = np.bincount(flat_idx, weights=grad_all[:, k], minlength=n_cells)
    filled = count > 0
    table[filled] /= count[filled, None]
    table = table.reshape(*n_bins, 2)
    # Unreached cells take the nearest reached cell's gradient (nearest in colour space).
    _, nearest = ndimage.distance_transform_edt(~filled.reshape(n_bins), return_indices=True)
    table = table[nearest[0], nearest[1], nearest[2]]
    anchor_tables = None
    if anchors is not None:
        anchor_tables = _anchor_tables(anchors, (h, w), np.concatenate(where), flat_idx, grad_all,
                                       table.reshape(-1, 2), anchor_prior).reshape(*anchors, *n_bins, 2)
    cal = ColourCalibration(
        table_gxy=table.astype(np.float32),
        diff_lo=diff_lo.astype(np.float32),
        bin_size=float(bin_size),
        mm_per_px=float(mm_per_px),
        shape_hw=(h, w),
        ball_radius_mm=float(ball_radius_mm),
        n_presses=len(used),
        blur_sigma_px=float(blur_sigma_px),
        noise_diff=float(np.median(noises)),
        flat_field=bool(flat_field),
        anchor_tables=anchor_tables,
    )
    return CalibrationReport(cal, tuple(used), tuple(skipped), len(diff_all), int(filled.sum()))


def _anchor_tables(anchors: tuple[int, int], shape_hw: tuple[int, int], where_uv: np.ndarray,
                   cell: np.ndarray, grad: np.ndarray, global_table: np.ndarray,
                   prior: float) -> np.ndarray:
    """(Av * Au, cells, 2) float32: each anchor's table (see :func:`calibrate`, ``anchors``)."""
    av, au = anchors
    if av < 2 or au < 2:
        raise TacpatError(f"anchors {anchors}: need at least 2 x 2 anchor positions (or none)")
    h, w = shape_hw
    us, vs = np.linspace(0.0, w - 1.0, au), np.linspace(0.0, h - 1.0, av)
    sigma = max(us[1] - us[0], vs[1] - vs[0])
    n_cells = len(global_table)
    out = np.empty((av * au, n_cells, 2), np.float32)
    for k, (v, u) in enumerate((v, u) for v in vs for u in us):
        weight = np.exp(-((where_uv[:, 0] - u) ** 2 + (where_uv[:, 1] - v) ** 2) / (2.0 * sigma * sigma))
        total = np.bincount(cell, weights=weight, minlength=n_cells) + prior
        for c in range(2):
            out[k, :, c] = (np.bincount(cell, weights=weight * grad[:, c], minlength=n_cells)
                            + prior * global_table[:, c]) / total
    return out


# --------------------------------------------------------------------------------------------
# File
# --------------------------------------------------------------------------------------------


def save_calibration(cal: ColourCalibration, path: str | Path) -> Path:
    """Write a calibration ``.npz`` atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {
        "format": np.str_(CALIBRATION_FORMAT),
        "table_gxy": cal.table_gxy,
        "diff_lo": cal.diff_lo,
        "bin_size": np.float64(cal.bin_size),
        "mm_per_px": np.float64(cal.mm_per_px),
        "shape_hw": np.asarray(cal.shape_hw, dtype=np.int64),
        "ball_radius_mm": np.float64(cal.ball_radius_mm),
        "n_presses": np.int64(cal.n_presses),
        "blur_sigma_px": np.float64(cal.blur_sigma_px),
        "noise_diff": np.float64(cal.noise_diff),
        "flat_field": np.bool_(cal.flat_field),
    }
    if cal.anchor_tables is not None:
        data["anchor_tables"] = cal.anchor_tables
    return atomic_save_npz(path, **data)


def load_calibration(path: str | Path) -> ColourCalibration:
    """Read a calibration written by :func:`save_calibration`; anything else is refused."""
    path = Path(path)
    if not path.is_file():
        raise TacpatError(
            f"{path}: no such calibration file; make one with "
            f"`tacpat sensor calibrate PRESSES --ball-radius-mm R --out {path.name}`"
        )
    try:
        with np.load(path, allow_pickle=False) as npz:
            d = {k: npz[k] for k in npz.files}
    except Exception as exc:
        raise TacpatError(f"{path}: not a readable calibration .npz ({exc})") from exc
    if d.get("format", np.str_("")).item() != CALIBRATION_FORMAT:
        raise TacpatError(
            f"{path}: not a tacpat colour calibration (format "
            f"{CALIBRATION_FORMAT!r} expected); recreate it with `tacpat sensor "
            f"calibrate`"
        )
    table = d["table_gxy"]
    if table.ndim != 4 or table.shape[3] != 2 or not np.isfinite(table).all():
        raise TacpatError(
            f"{path}: 'table_gxy' must be a finite (Nr, Ng, Nb, 2) array, got {table.shape}"
        )
    return ColourCalibration(
        table_gxy=table.astype(np.float32),
        diff_lo=d["diff_lo"].astype(np.float32),
        bin_size=float(d["bin_size"]),
        mm_per_px=float(d["mm_per_px"]),
        shape_hw=tuple(int(x) for x in d["shape_hw"]),
        ball_radius_mm=float(d["ball_radius_mm"]),
        n_presses=int(d["n_presses"]),
        blur_sigma_px=float(d["blur_sigma_px"]),
        noise_diff=float(d["noise_diff"]),
        flat_field=bool(d["flat_field"]) if "flat_field" in d else False,   # files before it: off
        anchor_tables=_loaded_anchor_tables(path, d.get("anchor_tables"), table.shape),
    )


def _loaded_anchor_tables(path: Path, anchor_tables: np.ndarray | None, table_shape) -> np.ndarray | None:
    """A file's anchor tables, checked (files before them have none: one table for all positions)."""
    if anchor_tables is None:
        return None
    if (anchor_tables.ndim != 6 or anchor_tables.shape[2:] != tuple(table_shape)
            or min(anchor_tables.shape[:2]) < 2 or not np.isfinite(anchor_tables).all()):
        raise TacpatError(f"{path}: 'anchor_tables' must be a finite (Av, Au) + {tuple(table_shape)} "
                          f"array with Av, Au >= 2, got {anchor_tables.shape}; recreate the file with "
                          "`tacpat sensor calibrate`")
    return anchor_tables.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Evaluation against labelled presses
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PressResult:
    """One labelled ball press reconstructed with a calibration and measured."""

    name: str
    label_centre_px: np.ndarray
    label_radius_px: float
    centre_px: np.ndarray
    contact_radius_px: float
    sphere_radius_mm: float
    max_depth_mm: float

    @property
    def centre_error_px(self) -> float:
        return float(np.hypot(*(self.centre_px - self.label_centre_px)))

    @property
    def radius_error_px(self) -> float:
        """Measured minus labelled contact radius (signed)."""
        return float(self.contact_radius_px - self.label_radius_px)


def evaluate_on_presses(cal: ColourCalibration, presses: BallPresses) -> list[PressResult]:
    """Reconstruct each labelled press's depth from colour alone and measure the ball on it.

    The labels are used only for comparison: centre and contact radius come from the depth map
    (:func:`tacpat.sensor.reconstruct.measure_ball_press`).
    """
    from tacpat.sensor.reconstruct import measure_ball_press

    if presses.centre_px is None:
        raise TacpatError("evaluation needs presses labelled with contact centre and radius")
    results = []
    for i, name in enumerate(presses.names):
        depth = cal.depth_mm(presses.rgb[i], presses.background_rgb)
        try:
            fit = measure_ball_press(depth, cal.mm_per_px)
        except TacpatError as exc:
            raise TacpatError(f"{name}: {exc}; leave this press out (--select)") from exc
        results.append(
            PressResult(
                name,
                presses.centre_px[i].astype(float),
                float(presses.radius_px[i]),
                fit.centre_px,
                fit.contact_radius_px,
                fit.sphere_radius_mm,
                fit.max_depth_mm,
            )
        )
    return results


def summarise(results: list[PressResult], ball_radius_mm: float) -> dict:
    """Mean/median/max of the errors of :func:`evaluate_on_presses` (px, mm)."""
    ce = np.array([r.centre_error_px for r in results])
    re = np.array([r.radius_error_px for r in results])
    rs = np.array([r.sphere_radius_mm for r in results])
    return {
        "n": len(results),
        "centre_error_px_mean": round(float(ce.mean()), 2),
        "centre_error_px_median": round(float(np.median(ce)), 2),
        "centre_error_px_max": round(float(ce.max()), 2),
        "radius_error_px_mean": round(float(re.mean()), 2),
        "radius_error_px_mean_abs": round(float(np.abs(re).mean()), 2),
        "sphere_radius_mm_mean": round(float(rs.mean()), 3),
        "sphere_radius_mm_std": round(float(rs.std()), 3),
        "sphere_radius_error_mm_mean_abs": round(float(np.abs(rs - ball_radius_mm).mean()), 3),
    }
