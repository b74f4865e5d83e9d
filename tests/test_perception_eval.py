"""`tacpat evaluate perception`, tiny: frames from the simulator, results, confusion summary, plots."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from tacpat.config import load_line_config
from tacpat.library import PatternLibrary, load_library, save_library
from tacpat.perception.evaluate import make_grasps, outside_fraction, run_campaigns


def test_outside_campaign_places_the_requested_share_outside():
    lib = load_library()
    grasps = make_grasps("outside20", lib, 5, seed=1, shape_hw=(240, 320), mm_per_px=0.0634)
    for g in grasps:
        share = outside_fraction(lib.by_id(g.pattern_id).triangles_mm, (g.x_mm, g.y_mm, g.theta_deg),
                                 (240, 320), 0.0634)
        assert abs(share - 0.20) < 0.02


def test_an_outside_grasp_names_the_edge_of_the_view_its_pattern_runs_off():
    lib = load_library()
    half_w, half_h = 160 * 0.0634, 120 * 0.0634
    grasps = make_grasps("outside20", lib, 40, seed=1, shape_hw=(240, 320), mm_per_px=0.0634)
    assert {g.outside_side for g in grasps} == {"right", "left", "bottom", "top"}
    for g in grasps:
        # the pattern's centre lies nearest the edge named (image axes: +y is down)
        nearest = min((("right", half_w - g.x_mm), ("left", half_w + g.x_mm), ("bottom", half_h - g.y_mm),
                       ("top", half_h + g.y_mm)), key=lambda kv: kv[1])[0]
        assert g.outside_side == nearest
    assert all(g.outside_side == "" for g in make_grasps("default", lib, 5, seed=1, shape_hw=(240, 320),
                                                          mm_per_px=0.0634))


def test_grasps_are_reproducible_and_cover_the_library():
    lib = load_library()
    a = make_grasps("default", lib, 50, seed=3, shape_hw=(240, 320), mm_per_px=0.0634)
    b = make_grasps("default", lib, 50, seed=3, shape_hw=(240, 320), mm_per_px=0.0634)
    assert a == b
    assert len({g.pattern_id for g in a}) == 50  # no pattern repeats before all were used
    assert all(abs(g.x_mm) <= 3 and abs(g.theta_deg) <= 3 for g in a)


def test_tilt_force_grasps_are_the_tilt_campaigns():
    lib = load_library()
    tilt = make_grasps("tilt", lib, 20, seed=3, shape_hw=(240, 320), mm_per_px=0.0634)
    force = make_grasps("tilt_force", lib, 20, seed=3, shape_hw=(240, 320), mm_per_px=0.0634)
    assert [replace(g, campaign="tilt") for g in force] == tilt
    assert all(1.0 <= np.hypot(g.tilt_x_deg, g.tilt_y_deg) <= 2.0 for g in force)


def test_campaigns_change_the_simulator_as_named():
    from tacpat.perception.evaluate import CAMPAIGNS, campaign_params
    from tacpat.sensor.sim import SimParams

    base = SimParams()
    assert campaign_params("blur010", base).blur_sigma_mm == 0.10
    assert campaign_params("fill03", base).recess_fill == 0.3
    assert campaign_params("press02", base).press_depth_mm == 0.2
    assert campaign_params("gelsight", base).sensor_model == "gelsight"
    assert campaign_params("default", base) == base
    assert CAMPAIGNS[:8] == ("paper30", "default", "outside10", "outside20", "outside30", "tilt", "noise2x",
                             "edge")  # seeds follow the position: old campaigns keep their grasps


def _tiny(tmp_path):
    """(library, catalog, config path): 40 patterns of the default library, cache in tmp_path."""
    base = load_library()
    lib = PatternLibrary(base.table.iloc[:40].reset_index(drop=True), base.spec)
    catalog = save_library(lib, tmp_path / "lib.parquet")
    cfg_path = tmp_path / "line_config.yaml"
    cfg_path.write_text(f"library:\n  catalog: {catalog}\nperception:\n  cache_dir: {tmp_path / 'cache'}\n")
    return lib, catalog, cfg_path


def test_tiny_evaluation_writes_results_summary_and_plots(tmp_path):
    lib, catalog, cfg_path = _tiny(tmp_path)
    cfg = load_line_config(cfg_path)
    out = tmp_path / "eval"
    summary = run_campaigns(catalog, cfg, out, ["default", "outside20", "blur010"], grasps=4, hard_grasps=3,
                            seed=0, workers=1, compare_registration=2, progress=False)
    for name, n in (("default", 4), ("outside20", 3), ("blur010", 3)):
        folder = out / name
        df = pd.read_csv(folder / "results.csv")
        assert len(df) == n
        assert (folder / "errors.png").stat().st_size > 0 and (folder / "worst.png").stat().st_size > 0
        s = json.loads((folder / "summary.json").read_text())
        assert s["grasps"] == n
        assert s["identified_correct"] + s["rejected"] + s["identified_wrong"] == n
        assert s["identified_wrong"] == 0
    by_side = summary["campaigns"]["outside20"]["by_outside_side"]
    assert sum(v["grasps"] for v in by_side.values()) == 3
    assert sum(v["identified_correct"] for v in by_side.values()) == summary["campaigns"]["outside20"][
        "identified_correct"]
    assert "by_outside_side" not in summary["campaigns"]["default"]
    d = summary["campaigns"]["default"]
    assert d["identified_correct"] >= 2
    # The diagnosis beside: the same frames with the simulator's exact indentation as depth.
    assert d["exact_depth"]["identified_wrong"] == 0
    assert d["exact_depth"]["identified_correct"] + sum(d["exact_depth"]["rejected_by_reason"].values()) == 4
    assert set(d["rejected_patterns"]) <= {int(p) for p in lib.ids}
    assert d["pose_error"]["xy_mm"]["max"] < 0.2
    assert set(d["registration_comparison"]) == {"filterreg", "icp_point", "icp_generalized", "contour"}
    assert np.isfinite(d["registration_comparison"]["contour"]["xy_mm"]["median"])


def test_a_job_sized_evaluation_identifies_among_the_grasps_own_candidates(tmp_path):
    # What the pack flow does: the job's leased patterns are the candidates, not the whole library.
    from tacpat.perception.evaluate import job_candidates

    lib, catalog, cfg_path = _tiny(tmp_path)
    ids = [int(p) for p in lib.ids]
    a, b = job_candidates(ids, ids[3], 6, seed=11), job_candidates(ids, ids[3], 6, seed=12)
    assert len(a) == len(set(a)) == 6 and ids[3] in a and set(a) <= set(ids)
    assert a == job_candidates(ids, ids[3], 6, seed=11) and a != b   # seeded by the grasp
    summary = run_campaigns(catalog, load_line_config(cfg_path), tmp_path / "eval", ["default"], grasps=3,
                            seed=0, workers=1, progress=False, compare_exact=False, job_size=6)
    assert summary["job_size"] == 6
    df = pd.read_csv(tmp_path / "eval" / "default" / "results.csv")
    assert (df["job_size"] == 6).all() and (df["status"] == "identified").sum() >= 2
    for g in df.itertuples():
        allowed = set(job_candidates(ids, g.pattern_id, 6, g.seed))
        assert {int(g.best_id), int(g.second_id)} <= allowed
    res = subprocess.run([str(Path(sys.executable).parent / "tacpat"), "evaluate", "perception", "--job-size", "41",
                          "--campaigns", "default", "--config", str(cfg_path), "--out", str(tmp_path / "bad")],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 2 and "--job-size 41" in res.stderr and not (tmp_path / "bad").exists()
