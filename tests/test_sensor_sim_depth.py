"""The simulated sensor's depth is what a real GelSight gives: reconstructed from its colour."""

import numpy as np
import pytest
from test_sensor_sim import PRESS_MM, L

from tacpat.pattern import rasterize_mask
from tacpat.sensor import sim_calibration
from tacpat.sensor.calibration import ColourCalibration
from tacpat.sensor.sim import SimParams, render_pattern_press
from tacpat.sensor.sim_calibration import calibration_key, sensor_calibration

PARAMS = SimParams()


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("TACPAT_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "cache"))


def _masks(shape_hw=(240, 320), mm_per_px=0.0634):
    recess = rasterize_mask(L.triangles_mm, mm_per_px, shape_hw)
    v, u = np.mgrid[: shape_hw[0], : shape_hw[1]]
    centre = ((shape_hw[1] - 1) / 2, (shape_hw[0] - 1) / 2)
    face = np.hypot(u - centre[0], v - centre[1]) > 4.5 / mm_per_px  # 4.5 mm from the pattern
    return recess, face


def test_default_depth_is_the_reconstruction_relative_and_signed():
    f = render_pattern_press(L, params=PARAMS, seed=2)
    recess, face = _masks()
    assert f.depth_kind == "reconstructed" and f.usable
    assert not np.allclose(f.depth_mm, f.true_depth_mm, atol=0.05)   # not the exact indentation
    # relative: the evenly pressed face reads ~0, not the 0.5 mm it is pressed
    assert f.true_depth_mm[face].mean() == pytest.approx(PRESS_MM, abs=1e-3)
    assert np.abs(f.depth_mm[face]).mean() < 0.01
    # signed: the recess is a dip relative to the face
    assert f.depth_mm[recess].mean() < -0.1 and (f.depth_mm < 0).any()
    # and it follows the truth (relative to the face) closely
    rel_truth = f.true_depth_mm - PRESS_MM
    assert np.corrcoef(f.depth_mm.ravel(), rel_truth.ravel())[0, 1] > 0.95


def test_depth_comes_from_the_real_sensor_code_path():
    f = render_pattern_press(L, 0.7, -0.4, 33.0, params=PARAMS, seed=5)
    cal = sensor_calibration(PARAMS)
    assert isinstance(cal, ColourCalibration) and cal.shape_hw == (240, 320)
    assert np.array_equal(f.depth_mm, cal.depth_mm(f.rgb, f.background_rgb))


def test_exact_mode_is_the_truth_for_diagnosis():
    f = render_pattern_press(L, params=SimParams(depth_mode="exact"), seed=2)
    assert f.depth_kind == "exact" and np.array_equal(f.depth_mm, f.true_depth_mm)
    assert f.depth_mm.max() == pytest.approx(PRESS_MM, abs=1e-6)


def test_calibration_is_cached_by_content(tmp_path, monkeypatch):
    monkeypatch.setenv("TACPAT_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(sim_calibration, "_memory", {})
    a = sensor_calibration(PARAMS)
    assert sensor_calibration(SimParams()) is a                 # same content, same calibration
    files = list((tmp_path / "sensor_calibrations").glob("mini_simulated_320x240_*.npz"))
    assert len(files) == 1
    monkeypatch.setattr(sim_calibration, "_memory", {})         # a new process: read from disk
    b = sensor_calibration(PARAMS)
    assert b is not a and np.array_equal(b.table_gxy, a.table_gxy)
    # what changes the calibration presses changes the key; what happens after calibration does not
    assert calibration_key(SimParams(noise_scale=2.0)) != calibration_key(PARAMS)
    assert calibration_key(SimParams(blur_sigma_mm=0.05)) != calibration_key(PARAMS)
    assert calibration_key(SimParams(lighting_drift=0.1)) == calibration_key(PARAMS)
    assert calibration_key(SimParams(recess_fill=0.5)) == calibration_key(PARAMS)


def test_calibration_from_the_real_presses_also_reconstructs():
    p = SimParams(calibration_source="real")
    f = render_pattern_press(L, params=p, seed=2)
    recess, face = _masks()
    assert f.depth_kind == "reconstructed" and np.abs(f.depth_mm[face]).mean() < 0.02
    assert f.depth_mm[recess].mean() < -0.1
