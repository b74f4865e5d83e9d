"""Depth from colour on the 24 real GelSight Mini ball presses of taxim's dataPack.

Calibrate on one half of the presses, reconstruct the other half from colour alone, compare with
the hand labels (contact centre and radius, px) and the known ball (radius 2.0 mm); then swap.
Baselines in the same run: the same measurement on the calibration presses themselves (in-sample:
what the labels allow at best), and the contact found from colour alone without depth.
Speed: the DST Poisson solver against a sparse direct solve of the same equations.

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
from tacpat.sensor.reconstruct import poisson_depth_px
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
    """Baseline: the same Dirichlet Poisson problem solved with a sparse direct solver."""
    div = np.zeros_like(gx)
    div[:, 1:-1] += 0.5 * (gx[:, 2:] - gx[:, :-2])
    div[1:-1, :] += 0.5 * (gy[2:, :] - gy[:-2, :])
    h, w = gx.shape[0] - 2, gx.shape[1] - 2

    def lap1(n):
        return sp.diags([np.ones(n - 1), -2 * np.ones(n), np.ones(n - 1)], [-1, 0, 1])

    lap = sp.kron(sp.eye(h), lap1(w)) + sp.kron(lap1(h), sp.eye(w))
    z = np.zeros_like(gx)
    z[1:-1, 1:-1] = spla.spsolve(lap.tocsc(), div[1:-1, 1:-1].ravel()).reshape(h, w)
    return z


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
        f"\n{'speed':>10} {'calibrate s':>12} {'depth/frame ms':>15} {'DST ms':>8} "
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
            "poisson_dst_ms": round(1e3 * t_dst, 1),
            "poisson_sparse_direct_ms": round(1e3 * t_sparse, 1),
            "dst_speedup_vs_sparse": round(t_sparse / t_dst, 1),
            "dst_vs_sparse_max_diff_px": same,
        }
        print(
            f"{name:>10} {t_cal:12.2f} {1e3 * t_depth:15.1f} {1e3 * t_dst:8.1f} "
            f"{1e3 * t_sparse:10.1f} {t_sparse / t_dst:6.1f}x"
        )
    return figures
