"""The realism investigation of issue 8, rerunnable: ``python -m tacpat.bench.sensor_realism``.

Not part of ``make bench`` (about 10 min on an idle 2-core machine). Writes
``out/realism/realism.json`` and the profile figure ``out/realism/profiles_remeasured.png``.
Every figure of docs/sensor_sim.md "Second look" that is not printed by ``tacpat sim validate``:

- held-out refit of the lookup table (fit on the even presses at remeasured labels, score on the
  odd ones) against Taxim's table;
- ball diameter at remeasured labels, on both halves;
- Taxim's own renderer with its switches one at a time (dataset labels);
- real vs simulated colour change along lines through the remeasured centres (figure).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

import tacpat.sensor.validate_sim as vs
from tacpat.sensor.sim import SimParams, gel_indentation_mm, render_colour, render_grid
from tacpat.sensor.taxim_data import BallPress, load_ball_presses, load_taxim_calibration

_N_TILT, _N_DIR, _TILT_MAX_RAD = 60, 36, np.deg2rad(45.0)


def _slope_bins(press: BallPress, params: SimParams):
    """Tilt and direction bins of the simulated gel's slopes under a labelled ball press."""
    cal = load_taxim_calibration("mini")
    grid = render_grid(params)
    m, mm = grid.margin_px, params.mm_per_px
    z, depth = vs.ball_surface_z_mm(press.centre_px, press.radius_px, params)
    g = gel_indentation_mm(z - (grid.crop(z).min() + depth), mm, cal)
    h, w = params.shape_hw
    dv = (g[m + 1:m + 1 + h, m:m + w] - g[m - 1:m - 1 + h, m:m + w]) / (2 * mm)
    du = (g[m:m + h, m + 1:m + 1 + w] - g[m:m + h, m - 1:m - 1 + w]) / (2 * mm)
    tilt = np.arctan(np.hypot(du, dv))
    i_t = np.minimum((tilt / _TILT_MAX_RAD * _N_TILT).astype(int), _N_TILT - 1)
    i_d = np.minimum(((np.arctan2(dv, du) + np.pi) / (2 * np.pi) * _N_DIR).astype(int), _N_DIR - 1)
    return i_t, i_d, tilt > 1e-3


def refit_lookup_held_out(params: SimParams | None = None) -> dict:
    """A position-independent table fitted on presses A (even) at remeasured labels, scored on B."""
    params = params or SimParams.calibration_grid()
    presses = load_ball_presses("mini")
    labels = vs.remeasure_labels(presses, params)
    bg = render_colour(np.full(render_grid(params).padded_hw, 5.0, np.float32), params=params,
                       noise_scale=0.0).background_rgb.astype(np.float32)
    v, u = np.mgrid[:params.height_px, :params.width_px]
    total, count = np.zeros((_N_TILT, _N_DIR, 3)), np.zeros((_N_TILT, _N_DIR))
    for press, lab in list(zip(presses, labels))[0::2]:
        i_t, i_d, sloped = _slope_bins(lab, params)
        c = lab.centre_px
        use = sloped & ((u - c[0]) ** 2 + (v - c[1]) ** 2 <= (3 * lab.radius_px) ** 2)
        np.add.at(total, (i_t[use], i_d[use]), (press.rgb.astype(np.float32) - bg)[use])
        np.add.at(count, (i_t[use], i_d[use]), 1)
    table = total / np.maximum(count, 1)[..., None]

    def render_refit(lab):
        i_t, i_d, sloped = _slope_bins(lab, params)
        return np.clip(np.round(bg + np.where(sloped[..., None], table[i_t, i_d], 0.0)), 0, 255).astype(np.uint8)

    out = {"bins_filled": round(float((count > 0).mean()), 3)}
    for half, sl in (("A_fit", slice(0, None, 2)), ("B_held_out", slice(1, None, 2))):
        pairs = list(zip(presses, labels))[sl]
        taxim = [vs.score(vs.render_ball_press(lab, params), p, region=lab) for p, lab in pairs]
        refit = [vs.score(render_refit(lab), p, region=lab) for p, lab in pairs]
        out[half] = {kind: {"mae_contact_rgb": np.mean([s.mae_contact_rgb for s in sc], 0).round(2).tolist(),
                            "ssim_contact": round(float(np.mean([s.ssim_contact for s in sc])), 4)}
                     for kind, sc in (("taxim_table", taxim), ("refit_table", refit))}
    return out


def ball_diameter_held_out(diameters=(4.0, 8.0, 12.7, 19.0)) -> dict:
    """Contact MAE at remeasured labels (remeasured for each ball) on both halves."""
    params = SimParams.calibration_grid()
    presses = load_ball_presses("mini")
    saved = vs.ball_surface_z_mm.__defaults__
    out = {}
    try:
        for d in diameters:
            vs.ball_surface_z_mm.__defaults__ = (float(d),)
            row = {}
            for half, sub in (("A", presses[0::2]), ("B", presses[1::2])):
                labels = vs.remeasure_labels(sub, params)
                sc = [vs.score(vs.render_ball_press(lab, params), p, region=lab) for p, lab in zip(sub, labels)]
                row[half] = {"mae_contact_rgb": np.mean([s.mae_contact_rgb for s in sc], 0).round(2).tolist(),
                             "ssim_contact": round(float(np.mean([s.ssim_contact for s in sc])), 4),
                             "radius_px_max": round(max(lab.radius_px for lab in labels), 1)}
            out[str(d)] = row
    finally:
        vs.ball_surface_z_mm.__defaults__ = saved
    return out


def taxim_switches() -> dict:
    rows = {}
    for shadow in (True, False):
        for zero_bin in (True, False):
            r = vs.validate_taxim_reference(with_shadow=shadow, lookup_zero_bin=zero_bin)
            rows[f"shadow={shadow},zero_bin={zero_bin}"] = {k: r[k] for k in ("mae_rgb", "mae_contact_rgb",
                                                                               "ssim_contact")}
    return rows


def profile_figure(path: Path, indices=(0, 5, 13, 20)) -> None:
    """Colour change along the row and column through the remeasured centre, real vs simulated."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params = SimParams.calibration_grid()
    presses = [load_ball_presses("mini")[i] for i in indices]
    labels = vs.remeasure_labels(presses, params)
    bg = cv2.GaussianBlur(load_taxim_calibration("mini").background_rgb.astype(float), (0, 0), 1.0)
    fig, axs = plt.subplots(len(indices), 3, figsize=(15, 3 * len(indices)))
    v, u = np.mgrid[:params.height_px, :params.width_px]
    for k, (i, p, lab) in enumerate(zip(indices, presses, labels)):
        real = cv2.GaussianBlur(p.rgb.astype(float), (0, 0), 1.0) - bg
        sim = vs.render_ball_press(lab, params).astype(float) - bg
        c, a = lab.centre_px, lab.radius_px
        cu, cv_ = int(np.rint(c[0])), int(np.rint(c[1]))
        xs, ys = np.arange(int(c[0] - 3 * a), int(c[0] + 3 * a)), np.arange(int(c[1] - 3 * a), int(c[1] + 3 * a))
        for ch, col in enumerate("rgb"):
            axs[k, 0].plot((xs - c[0]) / a, real[cv_, xs, ch], col + "-")
            axs[k, 0].plot((xs - c[0]) / a, sim[cv_, xs, ch], col + "--")
            axs[k, 1].plot((ys - c[1]) / a, real[ys, cu, ch], col + "-")
            axs[k, 1].plot((ys - c[1]) / a, sim[ys, cu, ch], col + "--")
        rho = np.hypot(u - c[0], v - c[1]) / a
        edges = np.arange(0, 3.01, 0.1)
        for img, style, name in ((real, "k-", "real"), (sim, "k--", "simulator")):
            mag = np.linalg.norm(img, axis=2)
            axs[k, 2].plot(edges[:-1] + 0.05, [mag[(rho >= e) & (rho < e + 0.1)].mean() for e in edges[:-1]],
                           style, label=name)
        axs[k, 2].legend()
        axs[k, 0].set_title(f"press {i}: row through remeasured centre (solid real, dashed sim), x / a")
        axs[k, 1].set_title("column through the centre")
        axs[k, 2].set_title("mean |colour change| against distance / contact radius")
    plt.tight_layout()
    plt.savefig(path, dpi=65)
    plt.close(fig)


def run(out: Path | None = None) -> dict:
    out = Path(out or "out/realism")
    out.mkdir(parents=True, exist_ok=True)
    profile_figure(out / "profiles_remeasured.png")
    figures = {"refit_lookup_held_out": refit_lookup_held_out(), "ball_diameter": ball_diameter_held_out(),
               "taxim_switches": taxim_switches()}
    return figures


if __name__ == "__main__":
    result = run()
    Path("out/realism/realism.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
