"""Simulated GelSight Mini: speed, realism against the 24 real ball presses, resampling check.

Run: ``.venv/bin/python -m tacpat.bench sensor_sim`` (part of ``make bench``).

- Speed: frames per second of :func:`render_pattern_press` (library patterns at random poses, tilt
  and noise) at 320 x 240 (0.0634 mm/px) and 640 x 480 (0.0295 mm/px), against the plain
  implementation (every blur at full resolution, the lookup at every pixel) on the same frames,
  interleaved frame by frame in the same command (speed-up = median of per-frame ratios), and
  against the real sensor's 25 fps.
- Realism: :func:`tacpat.sensor.validate_sim.validate` on all 24 presses, both lookup references,
  with the unshaded background as the baseline.
- Slope-scale check: the same presses with every slope scaled by k (k = 1 should fit best).
- Resampling: rendering directly on a coarse grid against rendering at the calibration's pitch and
  area-downsampling, same field of view (640 x 480 at 0.0295 -> 320 x 240 at 0.059 mm/px).
- Recess contrast: the gel's indentation over the engraving relative to the press depth.
- Reconstruction and the calibration choice: for both sensor models and both calibration sources
  (simulated presses of the simulated sensor, or taxim's real presses), the depth error of the
  reconstruction on pattern frames (against the exact indentation relative to its median) and on
  held-out simulated and on real ball presses (:func:`reconstruction_agreement`).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import numpy as np

from tacpat.library.catalog import load_library
from tacpat.pattern import rasterize_mask
from tacpat.sensor.sim import (
    SimParams,
    render_grid,
    render_pattern_press,
    render_surface,
    surface_from_pattern,
)
from tacpat.sensor.validate_sim import reconstruction_agreement, slope_scale_sensitivity, validate

REAL_SENSOR_FPS = 25.0


def _poses(n: int, seed: int) -> list[tuple[float, float, float, float, float]]:
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(-2.5, 2.5)), float(rng.uniform(-2.5, 2.5)), float(rng.uniform(-180, 180)),
             float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1))) for _ in range(n)]


def _render(params: SimParams, grid, pattern, pose, seed: int, reference: bool) -> None:
    x, y, th, tx, ty = pose
    if reference:
        face, cover = surface_from_pattern(pattern, x, y, th, grid, params.supersample, tx, ty)
        render_surface(face, params=params, seed=seed, press_depth_mm=params.press_depth_mm,
                       recess_fraction=cover, recess_depth_mm=pattern.depth_mm, reference_impl=True)
    else:
        render_pattern_press(pattern, x, y, th, params=params, seed=seed, tilt_x_deg=tx, tilt_y_deg=ty)


def _time_frames(params: SimParams, patterns, poses) -> tuple[np.ndarray, np.ndarray]:
    """Seconds per frame, fast path and plain implementation, interleaved frame by frame so that
    the load of a shared machine affects both alike."""
    grid = render_grid(params)
    fast, plain = [], []
    for i, (pattern, pose) in enumerate(zip(patterns, poses)):
        for reference, times in ((False, fast), (True, plain)):
            t0 = time.perf_counter()
            _render(params, grid, pattern, pose, i, reference)
            times.append(time.perf_counter() - t0)
    return np.asarray(fast), np.asarray(plain)


def _speed(patterns) -> dict:
    out = {}
    for label, params, n in (("320x240", SimParams(), 200), ("640x480", SimParams.calibration_grid(), 40)):
        poses = _poses(n, seed=1)
        pats = [patterns[i % len(patterns)] for i in range(n)]
        _time_frames(params, pats[:3], poses[:3])  # warm caches
        fast, plain = _time_frames(params, pats, poses)
        out[label] = {
            "frames": n, "median_ms": round(1e3 * float(np.median(fast)), 2),
            "best_ms": round(1e3 * float(fast.min()), 2),
            "p95_ms": round(1e3 * float(np.percentile(fast, 95)), 2),
            "fps": round(1.0 / float(np.median(fast)), 1),
            "plain_median_ms": round(1e3 * float(np.median(plain)), 2),
            "speedup_vs_plain": round(float(np.median(plain / fast)), 2),
            "ratio_vs_real_sensor_25fps": round(1.0 / float(np.median(fast)) / REAL_SENSOR_FPS, 1),
        }
    # OpenCV's own threads do not help a frame this small and fight for the cores of a busy machine
    # (and with worker processes): the same 320 x 240 frames with cv2.setNumThreads(1).
    params, n = SimParams(), 200
    poses, pats = _poses(n, seed=1), [patterns[i % len(patterns)] for i in range(n)]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        grid = render_grid(params)
        single, cpu = [], []
        for i, (pattern, pose) in enumerate(zip(pats, poses)):
            t0, c0 = time.perf_counter(), time.process_time()
            _render(params, grid, pattern, pose, i, False)
            single.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)  # CPU time: what the frame costs, load or not
    finally:
        cv2.setNumThreads(threads)
    out["320x240_cv2_one_thread"] = {"frames": n, "median_ms": round(1e3 * float(np.median(single)), 2),
                                     "best_ms": round(1e3 * float(np.min(single)), 2),
                                     "cpu_median_ms": round(1e3 * float(np.median(cpu)), 2),
                                     "fps": round(1.0 / float(np.median(single)), 1)}
    return out


def _resampling(patterns) -> dict:
    """Direct render at 0.059 mm/px against 0.0295 mm/px rendered and area-downsampled by 2."""
    fine = SimParams.calibration_grid()
    coarse = SimParams(width_px=320, height_px=240, mm_per_px=2 * fine.mm_per_px)
    rgb_err, depth_err = [], []
    for pattern, (x, y, th, tx, ty) in zip(patterns[:10], _poses(10, seed=2)):
        a = render_pattern_press(pattern, x, y, th, params=fine, noise_scale=0.0, tilt_x_deg=tx, tilt_y_deg=ty)
        b = render_pattern_press(pattern, x, y, th, params=coarse, noise_scale=0.0, tilt_x_deg=tx, tilt_y_deg=ty)
        a_rgb = cv2.resize(a.rgb.astype(np.float32), (320, 240), interpolation=cv2.INTER_AREA)
        a_depth = cv2.resize(a.true_depth_mm, (320, 240), interpolation=cv2.INTER_AREA)
        rgb_err.append(np.abs(a_rgb - b.rgb).mean(axis=(0, 1)))
        depth_err.append(np.abs(a_depth - b.true_depth_mm).mean())
    return {"rgb_mae": np.mean(rgb_err, axis=0).round(3).tolist(),
            "depth_mae_mm": round(float(np.mean(depth_err)), 5)}


def _recess_contrast(patterns) -> dict:
    params = SimParams()
    ratios, mins = [], []
    for pattern in patterns[:20]:
        f = render_pattern_press(pattern, params=params, noise_scale=0.0)
        mask = rasterize_mask(pattern.triangles_mm, params.mm_per_px, params.shape_hw)
        ratios.append(f.true_depth_mm[mask].mean() / params.press_depth_mm)
        mins.append(f.true_depth_mm[mask].min() / params.press_depth_mm)
    return {"press_depth_mm": params.press_depth_mm,
            "mean_recess_indentation_over_press": round(float(np.mean(ratios)), 3),
            "min_recess_indentation_over_press": round(float(np.min(mins)), 3)}


def _pattern_depth_errors(patterns, params: SimParams, n: int = 20) -> dict:
    """Reconstructed depth on pattern frames against the exact indentation, both local.

    Flat faces (no tilt) at random poses within the view. Near the pattern (within 2 mm of it) both
    maps are taken relative to the face around it (their medians over a ring 0.3 to 2 mm from the
    pattern): the depth error (MAE) and correlation there, and the recess dip (mean over the
    pattern minus the face) of the reconstruction over that of the truth.
    """
    mae, corr, dip = [], [], []
    mm = params.mm_per_px
    near_k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(2.0 / mm) + 1,) * 2)
    edge_k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(0.3 / mm) + 1,) * 2)
    for pattern, (x, y, th, _, _) in zip(patterns[:n], _poses(n, seed=4)):
        f = render_pattern_press(pattern, x, y, th, params=params, seed=1)
        mask = rasterize_mask(pattern.triangles_mm, mm, params.shape_hw, x, y, th)
        if not f.usable or not mask.any():
            continue
        m8 = mask.astype(np.uint8)
        near = cv2.dilate(m8, near_k).astype(bool)
        ring = near & ~cv2.dilate(m8, edge_k).astype(bool)
        rec = f.depth_mm - np.median(f.depth_mm[ring])
        tru = f.true_depth_mm - np.median(f.true_depth_mm[ring])
        mae.append(float(np.abs(rec[near] - tru[near]).mean()))
        corr.append(float(np.corrcoef(rec[near], tru[near])[0, 1]))
        dip.append(float(rec[mask].mean() / tru[mask].mean()))
    return {"frames": len(mae), "depth_mae_mm": round(float(np.mean(mae)), 4),
            "correlation_mean": round(float(np.mean(corr)), 3),
            "recess_dip_ratio_mean": round(float(np.mean(dip)), 3)}


def calibration_choice(patterns) -> dict:
    """Both calibration sources, both sensors: pattern frames, simulated and real presses."""
    out = {}
    for model in ("mini", "gelsight"):
        for source in ("simulated", "real"):
            params = SimParams(sensor_model=model, calibration_source=source)
            row = {"pattern_frames": _pattern_depth_errors(patterns, params),
                   **reconstruction_agreement(params)}
            out[f"{model}/{source}"] = row
            pf, sp, rp = row["pattern_frames"], row["simulated_presses"], row["real_presses"]
            print(f"  {model:8s} calibrated on {source:9s} presses: pattern frames depth MAE "
                  f"{pf['depth_mae_mm']:.3f} mm, corr {pf['correlation_mean']:.3f}, recess dip x"
                  f"{pf['recess_dip_ratio_mean']:.2f}; ball cap MAE simulated {sp['cap_depth_mae_mm']:.3f} / "
                  f"real {rp['cap_depth_mae_mm']:.3f} mm, peak error {sp['peak_depth_error_mm_mean']:+.3f} / "
                  f"{rp['peak_depth_error_mm_mean']:+.3f} mm, sphere R {sp['sphere_radius_mm_mean']:.2f} / "
                  f"{rp['sphere_radius_mm_mean']:.2f} mm", flush=True)
    return out


def run(out_dir: Path) -> dict:
    lib = load_library()
    patterns = lib.patterns[:50]
    speed = _speed(patterns)
    print(f"{'grid':10s} {'median ms':>10s} {'best ms':>8s} {'p95 ms':>8s} {'fps':>7s} {'plain ms':>9s} "
          f"{'speedup':>8s} {'x real 25 fps':>14s}")
    for label, s in speed.items():
        if "plain_median_ms" not in s:
            print(f"{label}: median {s['median_ms']:.2f} ms, best {s['best_ms']:.2f} ms, {s['fps']:.1f} fps, "
                  f"CPU time median {s['cpu_median_ms']:.2f} ms")
            continue
        print(f"{label:10s} {s['median_ms']:10.2f} {s['best_ms']:8.2f} {s['p95_ms']:8.2f} {s['fps']:7.1f} "
              f"{s['plain_median_ms']:9.2f} {s['speedup_vs_plain']:8.2f} {s['ratio_vs_real_sensor_25fps']:14.1f}")
    print(f"(load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores)")
    realism = {ref: validate(ref) for ref in ("flat", "taxim")}
    realism["flat_320x240"] = validate("flat", downsample=2)
    print("\nrealism on the 24 real ball presses (MAE 0..255 per channel R,G,B; SSIM)")
    for ref, r in realism.items():
        for kind in ("sim", "background"):
            m = r[kind]
            print(f"  {ref:12s} {kind:10s} frame MAE {m['mae_rgb']}  contact MAE {m['mae_contact_rgb']}  "
                  f"SSIM {m['ssim']:.4f}  contact SSIM {m['ssim_contact']:.4f}")
    slopes = slope_scale_sensitivity()
    print("slope-scale check (all slopes x k; k = 1 should fit best): " + ", ".join(
        f"k={k}: contact MAE {v['mae_contact_rgb']}" for k, v in slopes.items()))
    resampling = _resampling(patterns)
    print(f"\ndirect 320x240 render vs 640x480 render area-downsampled: RGB MAE {resampling['rgb_mae']}, "
          f"depth MAE {resampling['depth_mae_mm']} mm")
    contrast = _recess_contrast(patterns)
    print(f"recess indentation / press depth ({contrast['press_depth_mm']} mm): mean "
          f"{contrast['mean_recess_indentation_over_press']}, min {contrast['min_recess_indentation_over_press']}")
    print("\nreconstruction (depth from colour) by calibration source:")
    choice = calibration_choice(patterns)
    example = render_pattern_press(patterns[0], 0.8, -0.4, 25.0, params=SimParams(), seed=0)

    def grey(d):
        return cv2.cvtColor((255 * (d - d.min()) / max(1e-6, float(d.max() - d.min()))).astype(np.uint8),
                            cv2.COLOR_GRAY2RGB)

    cv2.imwrite(str(out_dir / "sensor_sim_example.png"), np.concatenate(
        [example.rgb, grey(example.depth_mm), grey(example.true_depth_mm)], axis=1)[..., ::-1])
    return {"speed": speed, "load_average": list(os.getloadavg()), "cpu_count": os.cpu_count(),
            "realism": {ref: {k: r[k] for k in ("sim", "background", "n_presses", "ball_diameter_mm", "shape_hw",
                                                "mm_per_px")}
                        for ref, r in realism.items()},
            "slope_scale_check": slopes, "resampling": resampling, "recess_contrast": contrast,
            "calibration_choice": choice}
