"""Taxim's own renderer, transcribed to numpy: the reference our simulator is measured against.

The ``taxim`` package ships its renderer only for torch and jax (``taxim_torch.py``,
``taxim_jax.py``), neither of which the project installs. This module follows
``TaximTorch._render_impl`` step by step, in numpy/OpenCV, so that the real ball presses can be
rendered by *Taxim's method as its authors implemented it* and scored with the project's metric
(:mod:`tacpat.sensor.validate_sim`). It is a measuring tool, not part of the line: nothing else in
``tacpat`` uses it.

What it does, as Taxim (``taxim_torch.py``; line references are to that file's methods):

- ``__process_initial_frame``: the background is ``0.15 x blur(f0, 50 px) + 0.85 x f0`` (the
  ``diff_threshold`` of 5 is compared with a difference in 0..1 units, so it always passes);
- ``__compute_gel_pad_deformation``: contact held where the part presses deeper than
  ``contact_scale`` x the press depth, the pyramid of six Gaussian blurs (kernels truncated where
  the weight falls below 1e-5, reflecting borders), then the final blur;
- ``__generate_normals``: central differences of the indentation in pixels, tilt ``arctan(|g|)``
  and direction ``arctan2(d/drow, d/dcol)`` (0 where the slope is exactly 0), edges replicated;
- the lookup: bin ``floor(tilt / (pi/2/(n-1)))``, ``floor((dir + pi) / (2 pi/(n-1)))``, the
  table's quadratic in the pixel position *added in full* (its zero-tilt bin included) to the
  background, R and B of the table exchanged ("grad_b and grad_r are switched");
- with ``with_shadow`` (Taxim's default): the shadow pass (a ring around the contact, rays along
  each direction of ``shadowTable.npz``, the colour change capped by the table's shadow values),
  the shadow blur, the background added, the final blur of the whole image.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from tacpat.sensor.taxim_data import calibration_dir


def _kernel_size(sigma: float) -> int:
    """Taxim's kernel size: the outermost weight below 1e-5, odd."""
    eps = 1e-5
    return int(np.round(np.sqrt(-2 * np.log(eps * np.sqrt(2 * np.pi) * sigma)) * sigma)) // 2 * 2 + 1


def _gaussian_blur(img: np.ndarray, sigma_wh: tuple[float, float]) -> np.ndarray:
    """Taxim's ``__gaussian_blur``: separable kernel, reflect padding (torch 'reflect' = OpenCV 101)."""
    sx, sy = float(sigma_wh[0]), float(sigma_wh[1])
    kx, ky = _kernel_size(sx), _kernel_size(sy)

    def k1d(sigma: float, size: int) -> np.ndarray:
        x = np.linspace(-(size - 1) * 0.5, (size - 1) * 0.5, size)
        pdf = np.exp(-0.5 * (x / sigma) ** 2)
        return pdf / pdf.sum()

    return cv2.sepFilter2D(np.asarray(img, np.float32), -1, k1d(sx, kx).astype(np.float32),
                           k1d(sy, ky).astype(np.float32), borderType=cv2.BORDER_REFLECT_101)


@dataclass(frozen=True)
class TaximReference:
    """Taxim's calibration and parameters for one sensor folder, prepared as Taxim prepares them."""

    poly: np.ndarray            # (3, n, n, 6) RGB, 0..1 units
    background: np.ndarray      # (H, W, 3) float32 RGB 0..1, Taxim's processed initial frame
    gel_map_mm: np.ndarray      # (H, W) gel height, max 0
    sim: dict                   # params.json["simulator"]
    pixmm: float
    n_bins: int
    shadow_dirs: np.ndarray     # (63,) directions of the shadow table
    shadow_table: np.ndarray    # (3, 63, heights + 1, steps) RGB, 0..1, inf padded

    def sigma(self, key: str, shape_hw: tuple[int, int]):
        """A ``*_rel`` parameter in pixels: (sigma along x, sigma along y)."""
        w_rel, h_rel = self.sim[key]
        h, w = shape_hw
        if isinstance(w_rel, list):
            return [(a * w, b * h) for a, b in zip(w_rel, h_rel)]
        return (w_rel * w, h_rel * h)


@lru_cache(maxsize=2)
def load_reference(model: str = "mini") -> TaximReference:
    folder = calibration_dir(model)
    params = json.loads((folder / "params.json").read_text())
    sim, sensor = params["simulator"], params["sensor"]
    data = np.load(folder / "polycalib.npz")
    poly = np.stack([data["grad_b"], data["grad_g"], data["grad_r"]], axis=0) / 255.0
    shape = (int(sensor["h"]), int(sensor["w"]))
    ref = TaximReference(poly, np.zeros(()), np.zeros(()), sim, float(sensor["pixmm"]),
                         int(sensor["num_bins"]), np.zeros(()), np.zeros(()))
    gel = np.load(folder / "gelmap.npy").astype(np.float32)
    gel = _gaussian_blur(gel, ref.sigma("deform_final_sigma_rel", shape)) * ref.pixmm
    gel = gel - gel.max()
    with np.load(folder / "dataPack.npz", allow_pickle=False) as npz:
        f0 = npz["f0"][..., ::-1].astype(np.float32) / 255.0   # BGR -> RGB
    blurred = _gaussian_blur(f0, ref.sigma("initial_frame_sigma_rel", shape))
    d_i = (blurred - f0).mean(axis=2)
    mix = float(sim["frame_mixing_percentage"])
    bg = np.where((d_i < sim["diff_threshold"])[..., None], mix * blurred + (1 - mix) * f0, f0)
    shadow = np.load(folder / "shadowTable.npz", allow_pickle=True)
    table = shadow["shadowTable"][::-1]                      # BGR -> RGB, as Taxim
    n_h, n_d = table.shape[1], table.shape[2]
    longest = max(len(e) for e in table.reshape(-1))
    padded = np.full((3, n_h, n_d + 1, longest), np.inf)
    for c in range(3):
        for i in range(n_h):
            for j in range(n_d):
                e = list(table[c, i, j])
                padded[c, i, j, :len(e)] = e
    return TaximReference(poly, bg.astype(np.float32), gel.astype(np.float32), sim, ref.pixmm,
                          ref.n_bins, shadow["shadowDirections"].astype(np.float64), padded / 255.0)


def _deformation(ref: TaximReference, height_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``__compute_gel_pad_deformation``: the deformed gel's height map (mm) and the held mask."""
    shape = height_map.shape
    press = -float(height_map.min())
    contact = height_map < 0
    joined = np.minimum(height_map, ref.gel_map_mm)
    mask = (joined - ref.gel_map_mm < -press * ref.sim["contact_scale"]) & contact
    out = joined
    for sigma in ref.sigma("deform_pyramid_sigma_rel", shape):
        out = _gaussian_blur(out, sigma)
        out[mask] = joined[mask]
    return _gaussian_blur(out, ref.sigma("deform_final_sigma_rel", shape)), mask


def _normals(height_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``__generate_normals`` on the full-resolution grid."""
    dzdx = (height_px[2:, 1:-1] - height_px[:-2, 1:-1]) / 2.0    # along rows
    dzdy = (height_px[1:-1, 2:] - height_px[1:-1, :-2]) / 2.0    # along columns
    mag_tan = np.sqrt(dzdx ** 2 + dzdy ** 2)
    grad_mag = np.arctan(mag_tan)
    grad_dir = np.where(mag_tan != 0, np.arctan2(dzdx, dzdy), 0.0)
    return np.pad(grad_mag, 1, mode="edge"), np.pad(grad_dir, 1, mode="edge")


def render(height_map_mm: np.ndarray, press_depth_mm: float | None = None, with_shadow: bool = True,
           model: str = "mini", lookup_zero_bin: bool = True, shadow_cap: bool = True) -> np.ndarray:
    """Taxim's image (H, W, 3) uint8 RGB of a height map on the calibration grid.

    ``height_map_mm``: Taxim's convention, the object's distance to the gel's highest point (mm),
    in contact where <= 0; with ``press_depth_mm`` it is shifted so its lowest point is that deep.
    ``lookup_zero_bin=False`` subtracts the table's zero-tilt bin (tacpat's "flat" reference), to
    measure that one difference inside Taxim's pipeline; ``shadow_cap=False`` keeps the shadow
    path's two blurs but not the shadow itself (to separate the two).
    """
    ref = load_reference(model)
    hm = np.asarray(height_map_mm, np.float32)
    if press_depth_mm is not None:
        hm = hm - hm.min() - np.float32(press_depth_mm)
    h, w = hm.shape
    gel, mask = _deformation(ref, hm)
    gel_px = gel / ref.pixmm
    grad_mag, grad_dir = _normals(-gel_px)
    n = ref.n_bins
    idx_mag = np.floor(grad_mag / (0.5 * np.pi / (n - 1))).astype(np.int64)
    idx_dir = np.floor((grad_dir + np.pi) / (2 * np.pi / (n - 1))).astype(np.int64)
    poly = ref.poly if lookup_zero_bin else ref.poly - ref.poly[:, :1]
    coef = poly[:, idx_mag, idx_dir]                                  # (3, H, W, 6)
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    feats = np.stack([xx * xx, yy * yy, xx * yy, xx, yy, np.ones_like(xx)], axis=-1)
    sim_r = np.einsum("chwk,hwk->hwc", coef, feats).astype(np.float32)
    if not with_shadow:
        return _to_uint8(sim_r + ref.background)
    if shadow_cap:
        sim_r = _shadow(ref, sim_r, gel, gel_px, mask, grad_dir)
    sim_r = _gaussian_blur(sim_r, ref.sigma("shadow_blur_sigma_rel", (h, w)))
    img = _gaussian_blur(sim_r + ref.background, ref.sigma("deform_final_sigma_rel", (h, w)))
    return _to_uint8(img)


def _shadow(ref: TaximReference, sim_r: np.ndarray, gel: np.ndarray, gel_px: np.ndarray,
            mask: np.ndarray, grad_dir: np.ndarray) -> np.ndarray:
    """Taxim's shadow pass: the colour change near the contact capped by the shadow table."""
    h, w = mask.shape
    ks = np.array(ref.sigma("shadow_attachment_kernel_size_rel", (h, w)))
    total = np.round(ks * 2).astype(int)
    first = total // 2
    dil = mask.astype(np.float32)
    for k in (first, total - first):
        kx, ky = int(max(1, k[0])), int(max(1, k[1]))
        # torch conv2d padding="same" with an even kernel pads (k-1)//2 before, k//2 after
        kernel = np.ones((ky, kx), np.float32)
        dil = cv2.filter2D(dil, -1, kernel, anchor=((kx - 1) // 2, (ky - 1) // 2),
                           borderType=cv2.BORDER_CONSTANT)
    ring = (dil != 0) & ~mask
    y_c, x_c = np.nonzero(ring)
    if y_c.size == 0:
        return sim_r
    norm_idx = np.floor((grad_dir[ring] + np.pi) / ref.sim["discretize_precision"]).astype(int)
    contact_h_mm = ref.gel_map_mm[ring] - gel[ring]
    height_idx = np.floor((contact_h_mm - 0.4) / ref.sim["height_precision"]).astype(int) + 6
    max_idx = ref.shadow_table.shape[2] - 1
    height_idx[(height_idx < 0) | (height_idx >= max_idx)] = max_idx
    norm_idx = np.clip(norm_idx, 0, ref.shadow_table.shape[1] - 1)
    table = ref.shadow_table[:, norm_idx, height_idx]                 # (3, P, steps)
    fan = ref.sim["fan_angle"]
    n_fan = int(fan * 2 / ref.sim["fan_precision"])
    thetas = ref.shadow_dirs[norm_idx][:, None] + np.linspace(-fan, fan, n_fan)[None, :]  # (P, F)
    steps = np.arange(table.shape[-1])
    step_w, step_h = ref.sigma("shadow_step_rel", (h, w))
    sx = (x_c[:, None, None] + step_h * (steps[None, None, :] + 1) * np.cos(thetas)[..., None]).astype(int)
    sy = (y_c[:, None, None] + step_w * (steps[None, None, :] + 1) * np.sin(thetas)[..., None]).astype(int)
    sxc, syc = np.clip(sx, 0, w - 1), np.clip(sy, 0, h - 1)
    valid = ((sx >= 0) & (sx < w) & (sy >= 0) & (sy < h)
             & (gel_px[y_c, x_c][:, None, None] < gel_px[syc, sxc]))
    p_i, _, s_i = np.nonzero(valid)
    flat = sy[valid] * w + sx[valid]
    out = sim_r.reshape(-1, 3).copy()
    for c in range(3):
        cap = np.full(h * w, np.inf)
        np.minimum.at(cap, flat, table[c, p_i, s_i])
        out[:, c] = np.minimum(out[:, c], cap)
    return out.reshape(h, w, 3)


def _to_uint8(img01: np.ndarray) -> np.ndarray:
    return np.round(np.clip(img01, 0.0, 1.0) * 255.0).astype(np.uint8)


def ball_height_map_mm(centre_px, radius_px: float, ball_diameter_mm: float, shape_hw=(480, 640),
                       pixmm: float = 0.0295) -> tuple[np.ndarray, float]:
    """Taxim's height map of a ball whose contact circle is the label, and its press depth (mm)."""
    r = 0.5 * ball_diameter_mm
    a = float(radius_px) * pixmm
    press = r - np.sqrt(r * r - a * a)
    v, u = np.mgrid[:shape_hw[0], :shape_hw[1]]
    rho2 = ((u - centre_px[0]) ** 2 + (v - centre_px[1]) ** 2) * pixmm * pixmm
    cap = r - np.sqrt(np.clip(r * r - rho2, 0.0, None))
    hm = np.where(rho2 < r * r, cap, r + 5.0)     # far beyond the ball: no contact
    return hm.astype(np.float32), float(press)
