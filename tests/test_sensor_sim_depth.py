"""The simulated sensor's depth is what a real GelSight gives: reconstructed from its colour."""

from dataclasses import replace

import numpy as np
import pytest
from test_sensor_sim import PRESS_MM, L

from tacpat.pattern import rasterize_mask
from tacpat.sensor import sim_calibration
from tacpat.sensor.calibration import ColourCalibration
from tacpat.sensor.sim import SimParams, noise_model, render_pattern_press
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


def _numpy_gradients(cal: ColourCalibration, rgb, background_rgb):
    """The lookup as NumPy arrays, step by step (the formula the compiled lookup must give)."""
    from tacpat.sensor.calibration import colour_difference

    diff = colour_difference(rgb, background_rgb, cal.blur_sigma_px, flat_field=cal.flat_field)
    tx, ty, cell_max, strides = cal._flat_tables
    q = diff - cal.diff_lo
    q *= np.float32(1.0 / cal.bin_size)
    np.clip(q, 0.0, cell_max, out=q)
    qi = q.astype(np.int32)
    cell = qi[..., 0] * strides[0] + qi[..., 1] * strides[1] + qi[..., 2]
    cell[np.einsum("hwc,hwc->hw", diff, diff) < np.float32((3.0 * cal.noise_diff) ** 2)] = cal.table_gxy[..., 0].size
    if cal.anchor_tables is None:
        return np.take(tx, cell), np.take(ty, cell)
    gx, gy = np.zeros(cell.shape, np.float32), np.zeros(cell.shape, np.float32)
    for offset, weight in cal._anchor_blend:
        gx += np.take(tx, cell + offset) * weight
        gy += np.take(ty, cell + offset) * weight
    return gx, gy


@pytest.mark.parametrize("one_table", [False, True])
def test_the_compiled_lookup_gives_the_numpy_formulas_gradients_to_the_bit(one_table):
    """Colour -> gradient runs as one compiled pass over the pixels; it must read the same cells and
    blend the same tables as the NumPy formula, to the bit (flat field, still pixels, anchors)."""
    cal = sensor_calibration(PARAMS)
    assert cal.anchor_tables is not None and cal.flat_field
    if one_table:
        cal = replace(cal, anchor_tables=None, flat_field=False)
    for seed, pose in ((1, (0.3, -0.2, 2.0)), (4, (2.5, 1.5, -30.0))):
        f = render_pattern_press(L, *pose, params=PARAMS, seed=seed)
        gx, gy = cal.gradients(f.rgb, f.background_rgb)
        ref_x, ref_y = _numpy_gradients(cal, f.rgb, f.background_rgb)
        assert np.array_equal(gx, ref_x) and np.array_equal(gy, ref_y)
        assert (gx != 0).mean() > 0.01   # the pattern shows (measured 0.038): not all still pixels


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


# --- the knobs perception's evaluation sets ------------------------------------------------


def test_blur_softens_what_the_camera_sees_not_the_truth():
    sharp = render_pattern_press(L, params=PARAMS, seed=1, noise_scale=0.0)
    soft = render_pattern_press(L, params=SimParams(blur_sigma_mm=0.15), seed=1, noise_scale=0.0)
    assert np.array_equal(sharp.true_depth_mm, soft.true_depth_mm)   # the gel itself is the same
    assert not np.array_equal(sharp.rgb, soft.rgb)
    # the colour change spreads wider and its peak drops ...
    d_sharp = np.abs(sharp.rgb.astype(int) - sharp.background_rgb).sum(axis=2)
    d_soft = np.abs(soft.rgb.astype(int) - soft.background_rgb).sum(axis=2)
    assert d_soft.max() < 0.8 * d_sharp.max() and (d_soft > 10).sum() > (d_sharp > 10).sum()
    # ... and the reconstruction follows (little: the gel over a recess is already rounded over
    # a few tenths of a mm by its elasticity, see docs/sensor_sim.md)
    assert np.abs(soft.depth_mm - sharp.depth_mm).max() > 0.01


def test_recess_fill_sets_how_far_the_gel_enters_the_recess():
    recess, _ = _masks()
    import cv2
    core = cv2.erode(recess.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # off the edges
    frames = {fill: render_pattern_press(L, params=SimParams(recess_fill=fill), seed=1, noise_scale=0.0)
              for fill in (0.3, 0.9)}
    for fill, f in frames.items():
        # over the recess the gel is indented (1 - fill) x the press depth
        assert np.median(f.true_depth_mm[core]) == pytest.approx((1 - fill) * PRESS_MM, abs=0.02)
    own = render_pattern_press(L, params=PARAMS, seed=1, noise_scale=0.0)
    assert not np.allclose(own.true_depth_mm[core], frames[0.3].true_depth_mm[core], atol=0.02)
    # the reconstruction sees a deeper dip when the gel enters further (far less than the truth's
    # 0.3 mm more: the recess walls are steeper than any slope the ball calibration reached, so
    # their gradient saturates, as on a real GelSight)
    assert frames[0.9].depth_mm[core].mean() < frames[0.3].depth_mm[core].mean() - 0.02


def test_noise_scale_multiplies_the_measured_colour_noise():
    clean = render_pattern_press(L, params=PARAMS, noise_scale=0.0)
    for k in (1.0, 3.0):
        f = render_pattern_press(L, params=SimParams(noise_scale=k), seed=4)
        noise = (f.rgb.astype(float) - clean.rgb)[:60, :60].reshape(-1, 3)
        # the model's per-pixel variance, and 2 x 1/12 for rounding the noisy and the clean frame
        expected = np.sqrt(np.square(k * noise_model(PARAMS).per_pixel_std_rgb) + 1 / 6)
        assert np.allclose(noise.std(axis=0), expected, rtol=0.15)


def test_lighting_drift_acts_against_a_stale_background():
    f = render_pattern_press(L, params=SimParams(lighting_drift=0.08), seed=1, noise_scale=0.0)
    g = render_pattern_press(L, params=PARAMS, seed=1, noise_scale=0.0)
    # the background (and the calibration) were taken before the LEDs drifted
    assert np.array_equal(f.background_rgb, g.background_rgb)
    assert calibration_key(SimParams(lighting_drift=0.08)) == calibration_key(PARAMS)
    ratio = f.rgb[:40, :40].astype(float).mean() / f.background_rgb[:40, :40].astype(float).mean()
    assert ratio == pytest.approx(1.08, abs=0.01)


@pytest.mark.parametrize("drift", [0.10, 0.20])
def test_lighting_drift_costs_the_reconstruction_nothing(drift):
    # ~10 / ~20 grey levels brighter than the stale background at every pixel: seen as a colour
    # change, that is a slope everywhere and integrates into mm of phantom depth (measured: +-2.6 mm
    # at 0.10). The sensor's colour difference removes the lighting change first.
    from tacpat.sensor.calibration import colour_difference
    from tacpat.sensor.reconstruct import depth_mm_from_gradients

    f = render_pattern_press(L, 0.7, -0.4, 12.0, params=SimParams(lighting_drift=drift), seed=4)
    g = render_pattern_press(L, 0.7, -0.4, 12.0, params=PARAMS, seed=4)
    raw = np.linalg.norm(colour_difference(f.rgb, f.background_rgb, 1.0, correct_lighting=False), axis=2)
    assert np.median(raw) > 70 * drift           # the drift is a colour change everywhere ...
    assert f.usable
    diff = np.abs(f.depth_mm - g.depth_mm)
    assert diff.mean() < 0.003 and diff.max() < 0.05   # ... which the reconstruction no longer sees
    recess, face = _masks()
    dip_mm = f.depth_mm[recess].mean() - f.depth_mm[face].mean()
    true_dip_mm = f.true_depth_mm[recess].mean() - f.true_depth_mm[face].mean()
    assert true_dip_mm < -0.05 and dip_mm == pytest.approx(true_dip_mm, rel=0.25)
    # without the correction, the same calibration reads mm of phantom relief
    cal = sensor_calibration(PARAMS)
    gx, gy = cal.gradients(f.rgb, f.background_rgb)
    assert np.abs(depth_mm_from_gradients(gx, gy, cal.mm_per_px) - f.depth_mm).max() < 1e-4
    uncorrected = colour_difference(f.rgb, f.background_rgb, cal.blur_sigma_px, correct_lighting=False)
    assert np.abs(uncorrected - colour_difference(f.rgb, f.background_rgb, cal.blur_sigma_px)).mean() > 5


def test_drift_on_the_other_gelsight_costs_nothing_either():
    p = SimParams(sensor_model="gelsight")
    f = render_pattern_press(L, 0.5, 0.5, 40.0, params=replace(p, lighting_drift=0.15), seed=5)
    g = render_pattern_press(L, 0.5, 0.5, 40.0, params=p, seed=5)
    diff = np.abs(f.depth_mm - g.depth_mm)
    # measured 0.006 mean, 0.035 at the 99th percentile; the largest differences (~0.6 mm) sit
    # at the few pixels the brighter frame clips at 255 (0.4 % of them), which nothing can correct
    assert diff.mean() < 0.01 and np.percentile(diff, 99) < 0.06


# --- the other GelSight --------------------------------------------------------------------


def test_second_sensor_renders_with_its_own_calibration_and_reconstructs():
    p = SimParams(sensor_model="gelsight")
    mini = render_pattern_press(L, params=PARAMS, seed=1)
    f = render_pattern_press(L, params=p, seed=1)
    assert f.sensor_id == "sim:gelsight" and f.usable and f.depth_kind == "reconstructed"
    # its own background, lookup table and noise, not the Mini's
    assert np.abs(f.background_rgb.astype(int) - mini.background_rgb).mean() > 10
    assert noise_model(p) != noise_model(PARAMS)
    cal = sensor_calibration(p)
    assert calibration_key(p)["sensor_model"] == "gelsight" and cal is not sensor_calibration(PARAMS)
    assert np.array_equal(f.depth_mm, cal.depth_mm(f.rgb, f.background_rgb))
    # its gel is domed: a flat face pressed 0.5 mm touches a disk around the dome's top only
    assert f.true_depth_mm[120, 160] > 0.4 and f.true_depth_mm[0, 0] == 0
    # the reconstruction shows the pattern as a dip relative to the face around it
    recess, _ = _masks()
    v, u = np.mgrid[:240, :320]
    ring = ~recess & (np.hypot(u - 159.5, v - 119.5) < 3.5 / 0.0634)
    assert f.depth_mm[recess].mean() < f.depth_mm[ring].mean() - 0.1
    rel_truth = f.true_depth_mm - np.median(f.true_depth_mm[ring])
    near = np.hypot(u - 159.5, v - 119.5) < 4.0 / 0.0634
    assert np.corrcoef(f.depth_mm[near], rel_truth[near])[0, 1] > 0.7
