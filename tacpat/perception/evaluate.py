"""Reproducible evaluation of identification and pose on simulated frames (paper §IV, then beyond).

Every frame comes from the GelSight Mini simulator (:func:`tacpat.sensor.sim.render_pattern_press`)
with its default noise, never from the identification code. Each campaign is a list of grasps drawn
from a fixed seed; each grasp is rendered, identified against the whole library (or a candidate
set) and compared with the simulator's ground truth.

Campaigns (``CAMPAIGNS``):

=============  =================================================================================
paper30        the paper's test: 30 random patterns, one grasp each at the nominal pose (0, 0, 0)
default        N grasps over the whole library, offsets uniform in +-3 mm, rotation in +-3 deg
outside10/20/30  as default, but placed so that 10 / 20 / 30 % of the pattern's area is outside
               the sensing area (towards a random image edge)
tilt           as default, with the part tilted 1-2 deg about a random in-plane axis, its deepest
               point in view pressed the configured depth (the simulator's convention)
tilt_force     the tilt campaign's grasps, the face pressed the configured depth at the view's
               centre (a close to the force that presses an untilted face that deep)
noise2x        as default, with twice the simulator's default sensor noise
edge           as default, but rendered from the sample cube carved with the pattern by the
               augmentation (the paper's placement, 1 mm below the top edge): the part's top edge
               and the empty space beyond it are in view, as on a real part
=============  =================================================================================

With ``job_size`` K > 0 each grasp is identified among its pattern and K - 1 others drawn at random
from the library (seeded by the grasp): a build job's leased patterns, which is what the pack flow
passes. The default, 0, is the whole library (the harder test, the issue's figures).

Outputs per campaign in ``out_dir/<campaign>/``: ``results.csv`` (one row per grasp),
``summary.json`` (shares, pose error statistics, confusion summary), ``errors.png`` (error
histograms), ``worst.png`` (the worst frames with their masks). ``out_dir/summary.json`` holds all
campaigns.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from functools import lru_cache
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pandas as pd

from tacpat.atomic import atomic_output, atomic_write_text
from tacpat.config import LineConfig
from tacpat.errors import TacpatError
from tacpat.pattern import rasterize_mask

# New campaigns go at the end: a campaign's grasps are seeded by its position here.
CAMPAIGNS = ("paper30", "default", "outside10", "outside20", "outside30", "tilt", "noise2x", "edge",
             "noise4x", "blur000", "blur003", "blur006", "blur010", "blur015",
             "fill03", "fill05", "fill07", "fill09", "press02", "press10", "drift10", "drift20",
             "edge_stairs", "edge_cylinder", "edge_vane", "gelsight", "tilt_force")
# Campaigns drawing another campaign's grasps (same seeds), rendered under another assumption.
SAME_GRASPS_AS = {"tilt_force": "tilt"}
# Where a campaign's face is pressed the configured depth (render_pattern_press's press_reference).
PRESS_REFERENCE = {"tilt_force": "centre"}
# What a campaign changes in the simulator (SimParams fields), on top of the configured sensor.
# Lighting drift is relative brightness: the taxim Mini background averages 98 levels, so 0.10 and
# 0.20 are ~10 and ~20 levels against the stale background.
SIM_OVERRIDES = {
    "blur000": {"blur_sigma_mm": 0.0}, "blur003": {"blur_sigma_mm": 0.03}, "blur006": {"blur_sigma_mm": 0.06},
    "blur010": {"blur_sigma_mm": 0.10}, "blur015": {"blur_sigma_mm": 0.15},
    "fill03": {"recess_fill": 0.3}, "fill05": {"recess_fill": 0.5}, "fill07": {"recess_fill": 0.7},
    "fill09": {"recess_fill": 0.9}, "press02": {"press_depth_mm": 0.2}, "press10": {"press_depth_mm": 1.0},
    "drift10": {"lighting_drift": 0.10}, "drift20": {"lighting_drift": 0.20},
    "gelsight": {"sensor_model": "gelsight"},
}
NOISE_SCALE = {"noise2x": 2.0, "noise4x": 4.0}
# Campaigns rendered from a carved sample part (the part's edge in view), by part name.
EDGE_PARTS = {"edge": "cube", "edge_stairs": "stairs", "edge_cylinder": "cylinder", "edge_vane": "vane"}
RESOLUTIONS = {"320x240": (320, 240, 0.0634), "640x480": (640, 480, 0.0295)}


@dataclass(frozen=True)
class Grasp:
    """One simulated grasp: which pattern, where, and the nuisances."""

    campaign: str
    index: int
    pattern_id: int
    x_mm: float
    y_mm: float
    theta_deg: float
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0
    noise_scale: float = 1.0
    outside_target: float = 0.0
    outside_side: str = ""   # the view's edge an outside campaign's grasp runs off (OUTSIDE_SIDES)
    seed: int = 0


def outside_fraction(triangles_mm: np.ndarray, pose: tuple[float, float, float], shape_hw: tuple[int, int],
                     mm_per_px: float) -> float:
    """Share of the pattern's area outside a W x H sensing area at ``pose`` (by a padded raster)."""
    h, w = shape_hw
    pad = int(np.ceil(8.0 / mm_per_px))
    big = rasterize_mask(triangles_mm, mm_per_px, (h + 2 * pad, w + 2 * pad), *pose)
    inside = big[pad:pad + h, pad:pad + w].sum()
    total = big.sum()
    return float(1.0 - inside / total) if total else 0.0


#: The view's edges an outside campaign runs its patterns off, by :func:`_place_outside`'s direction
#: (image axes: u to the right, v down).
OUTSIDE_SIDES = ("right", "left", "bottom", "top")


def _place_outside(triangles_mm, theta_deg: float, target: float, direction: int, along_mm: float,
                   shape_hw, mm_per_px: float) -> tuple[float, float]:
    """(x_mm, y_mm) that puts ``target`` of the pattern's area outside the view, towards an edge.

    direction: 0 right, 1 left, 2 down, 3 up; the offset along the edge is ``along_mm``.
    """
    h, w = shape_hw
    half = (w * mm_per_px / 2, h * mm_per_px / 2)
    axis = 0 if direction < 2 else 1
    sign = 1.0 if direction in (0, 2) else -1.0

    def pose(d):
        p = [along_mm, along_mm]
        p[axis] = sign * d
        return p[0], p[1], theta_deg

    lo, hi = 0.0, half[axis] + 6.0
    for _ in range(30):  # bisection: the outside share grows with the distance from the centre
        mid = 0.5 * (lo + hi)
        if outside_fraction(triangles_mm, pose(mid), shape_hw, mm_per_px) < target:
            lo = mid
        else:
            hi = mid
    x, y, _ = pose(0.5 * (lo + hi))
    return x, y


def make_grasps(campaign: str, library, n: int, seed: int, shape_hw: tuple[int, int],
                mm_per_px: float) -> list[Grasp]:
    """The grasps of one campaign (deterministic for a seed)."""
    if campaign not in CAMPAIGNS:
        raise TacpatError(f"unknown campaign {campaign!r}; choose from {list(CAMPAIGNS)}")
    drawn_as = SAME_GRASPS_AS.get(campaign, campaign)
    rng = np.random.default_rng([seed, CAMPAIGNS.index(drawn_as)])
    ids = np.asarray(library.ids)
    if campaign == "paper30":
        chosen = rng.choice(ids, size=min(30, len(ids)), replace=False)
        return [Grasp(campaign, i, int(p), 0.0, 0.0, 0.0, seed=int(rng.integers(2**31)))
                for i, p in enumerate(chosen)]
    # Over the whole library: every pattern before any repeats, in a shuffled order.
    order = np.concatenate([rng.permutation(ids) for _ in range(int(np.ceil(n / len(ids))))])[:n]
    grasps = []
    for i, pid in enumerate(order):
        x, y = rng.uniform(-3.0, 3.0, 2)
        theta = rng.uniform(-3.0, 3.0)
        g = {"campaign": campaign, "index": i, "pattern_id": int(pid), "x_mm": float(x), "y_mm": float(y),
                 "theta_deg": float(theta), "seed": int(rng.integers(2**31))}
        if campaign.startswith("outside"):
            frac = int(campaign[len("outside"):]) / 100.0
            direction, along = int(rng.integers(4)), float(rng.uniform(-1.5, 1.5))
            x, y = _place_outside(library.by_id(int(pid)).triangles_mm, theta, frac, direction, along,
                                  shape_hw, mm_per_px)
            g.update(x_mm=float(x), y_mm=float(y), outside_target=frac, outside_side=OUTSIDE_SIDES[direction])
        elif drawn_as == "tilt":
            mag, axis = rng.uniform(1.0, 2.0), rng.uniform(0, 2 * np.pi)
            g.update(tilt_x_deg=float(mag * np.cos(axis)), tilt_y_deg=float(mag * np.sin(axis)))
        elif campaign in NOISE_SCALE:
            g.update(noise_scale=NOISE_SCALE[campaign])
        grasps.append(Grasp(**g))
    return grasps


def job_candidates(ids, pattern_id: int, job_size: int, seed: int) -> list[int] | None:
    """The grasped pattern and ``job_size - 1`` others from ``ids`` (seeded); None for the whole library."""
    if job_size <= 0:
        return None
    others = np.setdiff1d(np.asarray(ids, np.int64), [int(pattern_id)])
    drawn = np.random.default_rng([int(seed), int(job_size)]).choice(others, size=job_size - 1, replace=False)
    return sorted([int(pattern_id), *(int(p) for p in drawn)])


# ---------------------------------------------------------------------------- worker processes
_W: dict = {}


def _init_worker(catalog: str, config: LineConfig, resolution: str, compare: int,
                 compare_exact: bool = True, job_size: int = 0) -> None:
    from tacpat.library import load_library
    from tacpat.perception.pipeline import get_index
    from tacpat.sensor.sim import SimParams

    w, h, mpp = RESOLUTIONS[resolution]
    lib = load_library(catalog)
    params = SimParams.from_config(config.sensor.model_copy(update={"width_px": w, "height_px": h,
                                                                     "mm_per_px": mpp}))
    _W.update(lib=lib, config=config, params=params, compare=compare, compare_exact=compare_exact, job_size=job_size,
              index=get_index(lib, params.mm_per_px, config.perception,
                              config.resolve(config.perception.cache_dir), show_progress=False))


def campaign_params(campaign: str, params):
    """The simulator parameters of a campaign: the configured ones with the campaign's changes."""
    from dataclasses import replace

    return replace(params, **SIM_OVERRIDES.get(campaign, {}))


@lru_cache(maxsize=4)
def _sample_part(name: str):
    from tacpat import sample_parts

    return getattr(sample_parts, name)()


def render_grasp(g: Grasp, library, params):
    """The simulator's frame of one grasp (a carved sample part's mesh for the edge campaigns).

    ``params`` are the configured simulator parameters; the campaign's own changes are applied here.
    """
    from tacpat.sensor.sim import (
        Contact,
        SimulatedGelSight,
        T_sensor_part_face_on_gel,
        render_pattern_press,
    )

    params = campaign_params(g.campaign, params)
    pattern = library.by_id(int(g.pattern_id))
    if g.campaign not in EDGE_PARTS:
        return render_pattern_press(pattern, g.x_mm, g.y_mm, g.theta_deg, params=params, seed=int(g.seed),
                                    tilt_x_deg=g.tilt_x_deg, tilt_y_deg=g.tilt_y_deg,
                                    noise_scale=g.noise_scale,
                                    press_reference=PRESS_REFERENCE.get(g.campaign, "deepest"))
    from tacpat.augment.part import CarveSettings, carve, find_placement

    base = _sample_part(EDGE_PARTS[g.campaign])
    placement = find_placement(base, pattern, CarveSettings())
    part = carve(base, pattern, placement).mesh
    sensor = SimulatedGelSight(params, seed=int(g.seed))
    sensor.set_contact(Contact(pattern=pattern, x_mm=g.x_mm, y_mm=g.y_mm, theta_deg=g.theta_deg,
                               part_mesh=part, press_depth_mm=params.press_depth_mm,
                               T_sensor_part=T_sensor_part_face_on_gel(placement.T_part_pattern, g.x_mm,
                                                                       g.y_mm, g.theta_deg)))
    return sensor.capture()


def exact_depth_frame(frame):
    """Diagnosis only: the same frame with the simulator's exact indentation as its depth.

    What perception would see if a sensor measured absolute indentation (none does); the evaluation
    runs it beside the real path so the cost of relative, reconstructed depth shows.
    """
    from dataclasses import replace

    if frame.true_depth_mm is None:
        return None
    return replace(frame, depth_mm=frame.true_depth_mm, depth_kind="exact")


def _run_grasp(g: Grasp) -> dict:
    from tacpat.perception.pipeline import _register, identify_frame
    from tacpat.perception.register import METHODS

    lib, cfg = _W["lib"], _W["config"]
    frame = render_grasp(g, lib, _W["params"])
    candidates = job_candidates(lib.ids, g.pattern_id, _W["job_size"], g.seed)
    r = identify_frame(frame, lib, candidates=candidates, config=cfg, index=_W["index"])
    row = asdict(g)
    row["job_size"] = _W["job_size"] or len(lib.ids)
    row.update(status=r.status, reason=(r.reason or "").split(":")[0], reason_detail=r.reason or "",
               predicted_id=r.pattern_id, best_id=r.best_id, second_id=r.second_id, iou_loss=r.iou_loss,
               margin=r.margin, incomplete=r.incomplete, full_search=r.full_search,
               shortlist_rank=r.shortlist_rank, fitness=r.fitness, rmse_mm=r.rmse_mm,
               outside_actual=outside_fraction(lib.by_id(g.pattern_id).triangles_mm,
                                               (g.x_mm, g.y_mm, g.theta_deg), frame.shape_hw, frame.mm_per_px)
               if g.campaign.startswith("outside") else 0.0)
    for k, v in r.timings_ms.items():
        row[f"ms_{k}"] = v
    exact = exact_depth_frame(frame) if _W.get("compare_exact") else None
    if exact is not None:
        e = identify_frame(exact, lib, candidates=candidates, config=cfg, index=_W["index"])
        row.update(exact_status=e.status, exact_reason=(e.reason or "").split(":")[0], exact_predicted_id=e.pattern_id)
        if e.identified:
            row.update(exact_err_x_mm=e.x_mm - g.x_mm, exact_err_y_mm=e.y_mm - g.y_mm,
                       exact_err_theta_deg=e.theta_deg - g.theta_deg)
    if r.identified:
        row.update(err_x_mm=r.x_mm - g.x_mm, err_y_mm=r.y_mm - g.y_mm, err_theta_deg=r.theta_deg - g.theta_deg)
        if r.iou_pose is not None:
            row.update(iou_err_x_mm=r.iou_pose[0] - g.x_mm, iou_err_y_mm=r.iou_pose[1] - g.y_mm,
                       iou_err_theta_deg=r.iou_pose[2] - g.theta_deg)
        if g.index < _W["compare"] and r.pattern_id == g.pattern_id:
            import time
            for m in METHODS:
                t0 = time.perf_counter()
                reg = _register(frame, r.segmentation, lib.by_id(r.pattern_id), lib.version, r.iou_pose, m,
                                cfg.perception.voxel_mm, cfg.resolve(cfg.perception.cache_dir))
                row[f"{m}_ms"] = 1000 * (time.perf_counter() - t0)
                row[f"{m}_err_xy_mm"] = float(np.hypot(reg.x_mm - g.x_mm, reg.y_mm - g.y_mm))
                row[f"{m}_err_theta_deg"] = reg.theta_deg - g.theta_deg
    return row


# -------------------------------------------------------------------------------- campaigns
def run_campaigns(library_path: Path, config: LineConfig, out_dir: Path, campaigns=CAMPAIGNS,
                  grasps: int = 10000, hard_grasps: int | None = None, seed: int = 0, workers: int = 2,
                  resolution: str = "320x240", compare_registration: int = 0, progress: bool = True,
                  compare_exact: bool = True, job_size: int = 0) -> dict:
    """Run the campaigns, write their results and plots, return the summary.

    Parameters
    ----------
    grasps : grasps of the ``default`` campaign
    hard_grasps : grasps of each harder campaign (default: ``grasps``)
    compare_exact : also identify each frame with the simulator's exact indentation in place of the
        reconstructed depth (diagnosis: the old figures, printed beside)
    job_size : identify each grasp among its pattern and this many - 1 others (a build job's
        candidates, seeded by the grasp); 0: the whole library
    compare_registration : for the first this many grasps of ``default`` (when identified
        correctly) also run every registration method (FilterReg, Open3D ICPs, contour) from the
        same initial pose and record their errors and times
    """
    from tacpat.library import load_library
    from tacpat.perception.pipeline import get_index
    from tacpat.progress import progress_bar

    if resolution not in RESOLUTIONS:
        raise TacpatError(f"unknown resolution {resolution!r}; choose from {list(RESOLUTIONS)}")
    if grasps < 1 or workers < 1:
        raise TacpatError("--grasps and --workers must be >= 1")
    w, h, mpp = RESOLUTIONS[resolution]
    lib = load_library(library_path)
    if job_size < 0 or job_size == 1 or job_size > len(lib.ids):
        raise TacpatError(f"--job-size {job_size}: give 0 (the whole library) or 2..{len(lib.ids)} candidates "
                          f"(the grasped pattern and that many - 1 others of library {lib.version})")
    # Build (or load) the library index and its separability once, before the workers start.
    get_index(lib, mpp, config.perception, config.resolve(config.perception.cache_dir), show_progress=progress)
    out_dir = Path(out_dir)
    summary = {"library": str(library_path), "library_version": lib.version, "resolution": resolution,
               "seed": seed, "job_size": job_size or len(lib.ids), "campaigns": {}}
    for name in campaigns:
        n = grasps if name == "default" else (hard_grasps or grasps)
        todo = make_grasps(name, lib, n, seed, (h, w), mpp)
        compare = compare_registration if name == "default" else 0
        rows = []
        with progress_bar(f"evaluate {name}", len(todo), progress) as advance:
            if workers == 1:
                _init_worker(str(library_path), config, resolution, compare, compare_exact, job_size)
                for g in todo:
                    rows.append(_run_grasp(g))
                    advance()
            else:
                ctx = get_context("fork" if os.name == "posix" else "spawn")
                with ctx.Pool(workers, _init_worker, (str(library_path), config, resolution, compare,
                                                      compare_exact, job_size)) as pool:
                    for row in pool.imap(_run_grasp, todo, chunksize=8):
                        rows.append(row)
                        advance()
        df = pd.DataFrame(rows)
        folder = out_dir / name
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / "results.csv", df.to_csv(index=False))
        s = summarize(df)
        atomic_write_text(folder / "summary.json", json.dumps(s, indent=2))
        plot_errors(df, folder / "errors.png", name)
        plot_worst(df, lib, config, resolution, folder / "worst.png")
        summary["campaigns"][name] = s
    atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=2))
    return summary


def _stats(v: np.ndarray) -> dict:
    v = np.abs(np.asarray(v, float))
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(v.max())}


def summarize(df: pd.DataFrame) -> dict:
    """Shares, pose error statistics and the confusion summary of one campaign's results."""
    n = len(df)
    ident = df["status"] == "identified"
    correct = ident & (df["predicted_id"] == df["pattern_id"])
    wrong = ident & ~correct
    s = {"grasps": n, "identified_correct": int(correct.sum()), "rejected": int((~ident).sum()),
         "identified_wrong": int(wrong.sum()),
         "share_correct": float(correct.mean()), "share_rejected": float((~ident).mean()),
         "share_wrong": float(wrong.mean()),
         "rejected_by_reason": {str(k): int(v) for k, v in df.loc[~ident, "reason"].value_counts().items()},
         "wrong_pairs": [{"true": int(a), "predicted": int(b)} for a, b in
                         df.loc[wrong, ["pattern_id", "predicted_id"]].itertuples(index=False)],
         "best_candidate_wrong_but_rejected": int((~ident & df["best_id"].notna()
                                                   & (df["best_id"] != df["pattern_id"])).sum()),
         "full_search_share": float(df["full_search"].mean()) if "full_search" in df else 0.0}
    ranks = df["shortlist_rank"].dropna()
    ranks = ranks[~df.loc[ranks.index, "full_search"].astype(bool)] if "full_search" in df else ranks
    s["shortlist"] = {"frames": len(ranks), "true_pattern_missing": int((ranks < 0).sum()),
                      "true_rank_max": int(ranks.max()) if len(ranks) else None,
                      "note": "frames decided on the shortlist alone (no full search)"}
    if correct.any():
        c = df[correct]
        s["pose_error"] = {"xy_mm": _stats(np.hypot(c["err_x_mm"], c["err_y_mm"])),
                           "x_mm": _stats(c["err_x_mm"]), "y_mm": _stats(c["err_y_mm"]),
                           "theta_deg": _stats(c["err_theta_deg"])}
        if "iou_err_x_mm" in c:
            s["pose_error_iou_alignment_only"] = {
                "xy_mm": _stats(np.hypot(c["iou_err_x_mm"], c["iou_err_y_mm"])),
                "theta_deg": _stats(c["iou_err_theta_deg"])}
        s["iou_loss_correct"] = _stats(c["iou_loss"])
    from tacpat.perception.register import METHODS
    cmp = {}
    for m in METHODS:
        if f"{m}_err_xy_mm" in df and df[f"{m}_err_xy_mm"].notna().any():
            cmp[m] = {"xy_mm": _stats(df[f"{m}_err_xy_mm"]), "theta_deg": _stats(df[f"{m}_err_theta_deg"]),
                      "ms": _stats(df[f"{m}_ms"])}
    if cmp:
        s["registration_comparison"] = cmp
    for k in ("ms_segment", "ms_classify", "ms_register", "ms_total"):
        if k in df:
            s.setdefault("timings_ms", {})[k[3:]] = _stats(df[k])
    if "outside_side" in df and (df["outside_side"].fillna("") != "").any():
        # Per edge of the view the pattern runs off: the simulated Mini's colour response is not the
        # same at every edge (docs/perception.md, "The edges of the view"), so the shares differ.
        s["by_outside_side"] = {str(side): {"grasps": len(g), "identified_correct": int(correct[g.index].sum()),
                                            "share_correct": float(correct[g.index].mean())}
                                for side, g in df.groupby("outside_side") if side}
    rej = df.loc[~ident]
    s["rejected_patterns"] = {int(p): str(r) for p, r in rej[["pattern_id", "reason"]].itertuples(index=False)}
    if "exact_status" in df:
        e_ident = df["exact_status"] == "identified"
        e_correct = e_ident & (df["exact_predicted_id"] == df["pattern_id"])
        ex = {"identified_correct": int(e_correct.sum()), "identified_wrong": int((e_ident & ~e_correct).sum()),
              "share_correct": float(e_correct.mean()),
              "rejected_by_reason": {str(k): int(v) for k, v in
                                     df.loc[~e_ident, "exact_reason"].value_counts().items()}}
        if e_correct.any():
            c = df[e_correct]
            ex["pose_error"] = {"xy_mm": _stats(np.hypot(c["exact_err_x_mm"], c["exact_err_y_mm"])),
                                "theta_deg": _stats(c["exact_err_theta_deg"])}
        s["exact_depth"] = ex
    return s


def plot_errors(df: pd.DataFrame, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ident = (df["status"] == "identified") & (df["predicted_id"] == df["pattern_id"])
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.5))
    for ax, col, unit in zip(axes[:3], ("err_x_mm", "err_y_mm", "err_theta_deg"), ("mm", "mm", "deg")):
        if col in df and ident.any():
            ax.hist(df.loc[ident, col].dropna(), bins=50, color="tab:blue")
        ax.set_title(f"{title}: {col[4:]} error ({unit})")
    axes[3].hist(df["iou_loss"].dropna(), bins=50, color="tab:gray")
    axes[3].set_title("best IoU loss (all frames)")
    fig.tight_layout()
    with atomic_output(path, suffix=".tmp.png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)


def plot_worst(df: pd.DataFrame, library, config: LineConfig, resolution: str, path: Path, k: int = 6) -> None:
    """Re-render the k worst frames (wrong, then rejected, then largest pose error) with their masks."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tacpat.coordinates import pose_points_mm, px_from_mm
    from tacpat.perception.pipeline import identify_frame
    from tacpat.sensor.sim import SimParams

    d = df.copy()
    d["err"] = np.hypot(d.get("err_x_mm", np.nan), d.get("err_y_mm", np.nan))
    d["rank_key"] = np.where((d["status"] == "identified") & (d["predicted_id"] != d["pattern_id"]), 3,
                             np.where(d["status"] != "identified", 2, 1))
    worst = d.sort_values(["rank_key", "err", "iou_loss"], ascending=False).head(k)
    w, h, mpp = RESOLUTIONS[resolution]
    params = SimParams.from_config(config.sensor.model_copy(update={"width_px": w, "height_px": h, "mm_per_px": mpp}))
    fig, axes = plt.subplots(2, max(len(worst), 1), figsize=(3.2 * max(len(worst), 1), 6.4), squeeze=False)
    for col, (_, r) in enumerate(worst.iterrows()):
        pat = library.by_id(int(r["pattern_id"]))
        fields = Grasp.__dataclass_fields__
        frame = render_grasp(Grasp(**{k: r[k] for k in fields}), library, params)
        res = identify_frame(frame, library, config=config)
        axes[0, col].imshow(frame.rgb)
        seg = res.segmentation
        overlay = np.zeros((*frame.shape_hw, 3))
        if seg is not None:
            overlay[..., 0] = seg.mask
            overlay[..., 2] = ~seg.window
        axes[1, col].imshow(frame.depth_mm, cmap="gray")
        axes[1, col].imshow(overlay, alpha=0.35)
        for tri in pat.triangles_mm:
            q = px_from_mm(pose_points_mm(tri, r["x_mm"], r["y_mm"], r["theta_deg"]), frame.shape_hw, mpp)
            q = np.vstack([q, q[:1]])
            axes[1, col].plot(q[:, 0], q[:, 1], "g-", lw=0.6)
        label = (f"true {int(r['pattern_id'])} -> {r['status']} "
                 f"{'' if pd.isna(r['predicted_id']) else int(r['predicted_id'])}\n{str(r['reason'])[:28]} "
                 f"L={r['iou_loss']:.3f}")
        axes[0, col].set_title(label, fontsize=7)
        axes[1, col].set_title(f"mask (red), truth (green), err {r['err']:.3f} mm", fontsize=7)
        for a in axes[:, col]:
            a.axis("off")
    fig.tight_layout()
    with atomic_output(path, suffix=".tmp.png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)


def segmentation_calibration(n_frames: int = 10, seed: int = 0,
                             boundary_fractions=(0.15, 0.25, 0.35, 0.5),
                             blurs_mm=(0.0, 0.06, 0.10)) -> dict:
    """Mean IoU loss of the classical mask against the true raster, by outline level and blur.

    The measurement behind ``perception.boundary_fraction`` (see docs/perception.md): simulator
    frames (reconstructed depth) of random library patterns, offsets +-2 mm, rotation +-2 deg, at
    320x240, rendered with each measurement blur ``blur_sigma_mm``.
    """
    from tacpat.library import load_library
    from tacpat.perception.segment import ClassicalSegmenter
    from tacpat.sensor.sim import SimParams, render_pattern_press

    pats = load_library().patterns
    w, h, mpp = RESOLUTIONS["320x240"]
    out: dict = {}
    for blur in blurs_mm:
        params = SimParams(width_px=w, height_px=h, mm_per_px=mpp, blur_sigma_mm=blur)
        rng = np.random.default_rng(seed)
        frames = []
        for i in range(n_frames):
            p = pats[int(rng.integers(len(pats)))]
            x, y, th = rng.uniform(-2, 2, 3)
            frames.append((render_pattern_press(p, x, y, th, params=params, seed=i), p, (x, y, th)))
        for frac in boundary_fractions:
            seg = ClassicalSegmenter(boundary_fraction=frac)
            losses = []
            for f, p, pose in frames:
                mask = seg.segment(f).mask
                m = rasterize_mask(p.triangles_mm, f.mm_per_px, f.shape_hw, *pose)
                losses.append(1 - (m & mask).sum() / max((m | mask).sum(), 1))
            out.setdefault(str(frac), {})[str(blur)] = float(np.mean(losses))
    return out
