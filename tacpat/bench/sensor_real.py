"""Depth from colour on the 24 real GelSight Mini ball presses of taxim's dataPack.

Calibrate on one half of the presses, reconstruct the other half from colour alone, compare with
the hand labels (contact centre and radius, px) and the known ball (radius 2.0 mm); then swap.
Baselines in the same run: the same measurement on the calibration presses themselves (in-sample:
what the labels allow at best), and the contact found from colour alone without depth.
Speed: the DCT (Neumann) Poisson solver against a sparse direct solve of the same equations, and
the whole reconstruction of a frame (colour -> gradients -> Poisson) against the previous one
(float64 lookup, zero-border DST solve, clipped at 0), interleaved frame by frame in the same run.

Assumptions (the data does not record them): the ball is 4.00 mm in diameter (Taxim's calibration
procedure), images are 640 x 480 at 0.0295 mm/px (taxim's params.json).
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from tacpat.sensor.calibration import (
    BallPresses,
    calibrate,
    evaluate_on_presses,
    load_ball_presses,
    locate_ball_contact,
    summarise,
)
from tacpat.sensor.reconstruct import poisson_depth_px, poisson_depth_px_dirichlet
from tacpat.sensor.taxim_data import calibration_dir

BALL_RADIUS_MM = 2.0
MM_PER_PX = 0.0295
HALVES = {"A": list(range(12)), "B": list(range(12, 24))}


def _downsample(presses: BallPresses, factor: int) -> BallPresses:
    """The presses at 1/factor resolution (area filter), labels scaled: pixel centres move."""
    h, w = presses.shape_hw
    size = (w // factor, h // factor)

    def shrink(img):
        return cv2.resize(img, size, interpolation=cv2.INTER_AREA)

    # Pixel centre u at full resolution is (u + 0.5) / factor - 0.5 at the reduced one.
    return BallPresses(
        np.stack([shrink(i) for i in presses.rgb]),
        shrink(presses.background_rgb),
        (presses.centre_px + 0.5) / factor - 0.5,
        presses.radius_px / factor,
        presses.names,
    )


def _sparse_poisson_px(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Baseline: the same Neumann least-squares problem solved with a sparse direct solver.

    The edge-difference operator D (one row per pair of neighbours) and the normal equations
    D^T D z = D^T g, with one pixel pinned (the constant is free); the result is offset to mean 0.
    """
    h, w = gx.shape

    def diff1(n):
        return sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n))

    dx = sp.kron(sp.eye(h), diff1(w))
    dy = sp.kron(diff1(h), sp.eye(w))
    d = sp.vstack([dx, dy]).tocsr()
    g = np.concatenate([(0.5 * (gx[:, :-1] + gx[:, 1:])).ravel(), (0.5 * (gy[:-1, :] + gy[1:, :])).ravel()])
    a = (d.T @ d).tolil()
    b = d.T @ g
    a[0, :] = 0
    a[0, 0] = 1
    b[0] = 0
    z = spla.spsolve(a.tocsc(), b).reshape(h, w)
    return z - z.mean()


def _previous_depth_mm(cal, rgb: np.ndarray, background_rgb: np.ndarray) -> np.ndarray:
    """Baseline: the reconstruction before issue 8 (float64 lookup, zero-border DST, clip at 0)."""
    from tacpat.sensor.calibration import colour_difference

    diff = colour_difference(rgb, background_rgb, cal.blur_sigma_px)
    n_bins = np.array(cal.table_gxy.shape[:3])
    idx = np.clip(np.floor((diff - cal.diff_lo) / cal.bin_size).astype(np.int64), 0, n_bins - 1)
    g = cal.table_gxy[idx[..., 0], idx[..., 1], idx[..., 2]]
    g[np.linalg.norm(diff, axis=2) < 3.0 * cal.noise_diff] = 0.0
    depth = poisson_depth_px_dirichlet(g[..., 0], g[..., 1]) * cal.mm_per_px
    return np.clip(depth, 0.0, None).astype(np.float32)


def reconstruction_speed(n_frames: int = 60, seed: int = 3) -> dict:
    """Per-frame reconstruction at 320 x 240 on simulated pattern presses: now vs before.

    Both run on the same frames, interleaved (a busy machine slows both alike); ratio = median of
    the per-frame time ratios.
    """
    from tacpat.library import load_library
    from tacpat.sensor.sim import SimParams, render_pattern_press
    from tacpat.sensor.sim_calibration import sensor_calibration

    params = SimParams()
    cal = sensor_calibration(params)
    lib = load_library()
    rng = np.random.default_rng(seed)
    frames = [render_pattern_press(lib.patterns[int(rng.integers(len(lib.patterns)))],
                                   *rng.uniform(-2, 2, 2), float(rng.uniform(-180, 180)),
                                   params=params, seed=k) for k in range(n_frames)]
    now, before, solve_now, solve_before, cpu_now, cpu_before = [], [], [], [], [], []
    for f in frames:
        for fn, out, cpu in ((cal.depth_mm, now, cpu_now),
                             (lambda a, b: _previous_depth_mm(cal, a, b), before, cpu_before)):
            t0, c0 = time.perf_counter(), time.process_time()
            fn(f.rgb, f.background_rgb)
            out.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)  # CPU time: what it costs, load or not
        gx, gy = cal.gradients(f.rgb, f.background_rgb)
        for fn, out in ((poisson_depth_px, solve_now), (poisson_depth_px_dirichlet, solve_before)):
            t0 = time.perf_counter()
            fn(gx, gy)
            out.append(time.perf_counter() - t0)
    now, before = np.asarray(now), np.asarray(before)
    solve_now, solve_before = np.asarray(solve_now), np.asarray(solve_before)
    return {
        "frames": n_frames, "shape_hw": [240, 320],
        "reconstruct_median_ms": round(1e3 * float(np.median(now)), 2),
        "reconstruct_p95_ms": round(1e3 * float(np.percentile(now, 95)), 2),
        "previous_median_ms": round(1e3 * float(np.median(before)), 2),
        "reconstruct_cpu_median_ms": round(1e3 * float(np.median(cpu_now)), 2),
        "previous_cpu_median_ms": round(1e3 * float(np.median(cpu_before)), 2),
        "speedup_vs_previous": round(float(np.median(before / now)), 2),
        "poisson_dct_median_ms": round(1e3 * float(np.median(solve_now)), 2),
        "poisson_dst_previous_median_ms": round(1e3 * float(np.median(solve_before)), 2),
        "poisson_speedup": round(float(np.median(solve_before / solve_now)), 2),
    }


def _timed(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _split_figures(presses: BallPresses, mm_per_px: float, label: str) -> dict:
    figures = {}
    print(f"\n{label}: calibrate on one half, reconstruct the other (errors against the labels)")
    print(
        f"{'calibrate->test':>16} {'centre err px':>22} {'radius err px':>22} "
        f"{'sphere R mm (2.0)':>18}"
    )
    print(f"{'':>16} {'median  mean   max':>22} {'mean  mean|.|':>22} {'mean   std':>18}")
    for train, test in (("A", "B"), ("B", "A"), ("A", "A"), ("B", "B")):
        cal = calibrate(presses.subset(HALVES[train]), BALL_RADIUS_MM, mm_per_px).calibration
        results = evaluate_on_presses(cal, presses.subset(HALVES[test]))
        s = summarise(results, BALL_RADIUS_MM)
        kind = "held-out" if train != test else "in-sample"
        s["per_press"] = [
            {
                "press": r.name,
                "centre_error_px": round(r.centre_error_px, 2),
                "radius_error_px": round(r.radius_error_px, 2),
                "sphere_radius_mm": round(r.sphere_radius_mm, 3),
                "max_depth_mm": round(r.max_depth_mm, 3),
            }
            for r in results
        ]
        figures[f"{train}->{test}"] = s
        print(
            f"{train + '->' + test + ' ' + kind:>16} {s['centre_error_px_median']:8.1f}"
            f"{s['centre_error_px_mean']:7.1f}{s['centre_error_px_max']:7.1f} "
            f"{s['radius_error_px_mean']:10.1f}{s['radius_error_px_mean_abs']:10.1f}  "
            f"{s['sphere_radius_mm_mean']:8.3f}{s['sphere_radius_mm_std']:8.3f}"
        )
    return figures


def run(out_dir: Path) -> dict:
    presses = load_ball_presses(calibration_dir() / "dataPack.npz")
    figures: dict = {
        "assumptions": {
            "ball_radius_mm": BALL_RADIUS_MM,
            "mm_per_px": MM_PER_PX,
            "halves": {"A": "presses 0-11", "B": "presses 12-23"},
        }
    }
    figures["640x480"] = _split_figures(presses, MM_PER_PX, "640x480 at 0.0295 mm/px")

    # The line runs at 320x240 (~0.0634 mm/px): the same presses at half resolution.
    half = _downsample(presses, 2)
    figures["320x240"] = _split_figures(half, 2 * MM_PER_PX, "320x240 at 0.059 mm/px")

    # Baseline without depth: the contact found from the colour change alone.
    ce, re = [], []
    for i in range(len(presses)):
        c, r = locate_ball_contact(presses.rgb[i], presses.background_rgb)
        ce.append(float(np.hypot(*(c - presses.centre_px[i]))))
        re.append(r - float(presses.radius_px[i]))
    figures["colour_only_contact_640x480"] = {
        "centre_error_px_median": round(float(np.median(ce)), 2),
        "centre_error_px_mean": round(float(np.mean(ce)), 2),
        "radius_error_px_mean": round(float(np.mean(re)), 2),
        "radius_error_px_mean_abs": round(float(np.mean(np.abs(re))), 2),
    }
    print(
        f"\ncolour-only contact (no depth), all 24: centre error median "
        f"{np.median(ce):.1f} px, mean {np.mean(ce):.1f} px; radius error mean {np.mean(re):.1f} px"
    )

    # Unlabelled calibration (as from a folder of photos): contacts located from colour.
    unlabelled = BallPresses(presses.rgb[:12], presses.background_rgb)
    cal = calibrate(unlabelled, BALL_RADIUS_MM, MM_PER_PX).calibration
    s = summarise(evaluate_on_presses(cal, presses.subset(HALVES["B"])), BALL_RADIUS_MM)
    figures["unlabelled_A->B_640x480"] = s
    print(
        f"calibrated without labels on A, tested on B: centre error median "
        f"{s['centre_error_px_median']:.1f} px, sphere R {s['sphere_radius_mm_mean']:.3f} mm"
    )

    # Speed at both resolutions: calibration, depth per frame, DST vs sparse direct Poisson.
    print(
        f"\n{'speed':>10} {'calibrate s':>12} {'depth/frame ms':>15} {'DCT ms':>8} "
        f"{'sparse ms':>10} {'ratio':>7}"
    )
    for name, p, mmpp in (("640x480", presses, MM_PER_PX), ("320x240", half, 2 * MM_PER_PX)):
        a = p.subset(HALVES["A"])
        t_cal = _timed(lambda a=a, mmpp=mmpp: calibrate(a, BALL_RADIUS_MM, mmpp), 2)
        cal = calibrate(a, BALL_RADIUS_MM, mmpp).calibration
        img = p.rgb[18]
        t_depth = _timed(lambda cal=cal, img=img, p=p: cal.depth_mm(img, p.background_rgb), 5)
        gx, gy = cal.gradients(img, p.background_rgb)
        t_dst = _timed(lambda gx=gx, gy=gy: poisson_depth_px(gx, gy), 5)
        t_sparse = _timed(lambda gx=gx, gy=gy: _sparse_poisson_px(gx, gy), 1)
        same = float(np.abs(poisson_depth_px(gx, gy) - _sparse_poisson_px(gx, gy)).max())
        figures[f"speed_{name}"] = {
            "calibrate_12_presses_s": round(t_cal, 3),
            "depth_per_frame_ms": round(1e3 * t_depth, 1),
            "frames_per_s": round(1 / t_depth, 1),
            "poisson_dct_ms": round(1e3 * t_dst, 1),
            "poisson_sparse_direct_ms": round(1e3 * t_sparse, 1),
            "dct_speedup_vs_sparse": round(t_sparse / t_dst, 1),
            "dct_vs_sparse_max_diff_px": same,
        }
        print(
            f"{name:>10} {t_cal:12.2f} {1e3 * t_depth:15.1f} {1e3 * t_dst:8.1f} "
            f"{1e3 * t_sparse:10.1f} {t_sparse / t_dst:6.1f}x"
        )
    r = reconstruction_speed()
    figures["reconstruction_speed_320x240"] = r
    print(
        f"\nreconstruction per 320x240 frame ({r['frames']} simulated pattern presses): median "
        f"{r['reconstruct_median_ms']} ms (p95 {r['reconstruct_p95_ms']}), previous "
        f"{r['previous_median_ms']} ms: {r['speedup_vs_previous']}x; Poisson DCT "
        f"{r['poisson_dct_median_ms']} ms vs DST {r['poisson_dst_previous_median_ms']} ms: "
        f"{r['poisson_speedup']}x; CPU time median {r['reconstruct_cpu_median_ms']} ms vs "
        f"{r['previous_cpu_median_ms']} ms"
    )
    return figures
