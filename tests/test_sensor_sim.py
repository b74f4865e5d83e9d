"""The simulated GelSight Mini: contract, frame convention, physics, optics and nuisances."""

import numpy as np
import pytest

from tacpat.config import load_line_config
from tacpat.coordinates import px_from_mm
from tacpat.errors import TacpatError
from tacpat.frame import load_frame, save_frame
from tacpat.pattern import Pattern, rasterize_mask, triangle_areas_mm2
from tacpat.sensor.base import TactileSensor
from tacpat.sensor.sim import (
    Contact,
    SimParams,
    SimulatedGelSight,
    render_grid,
    render_pattern_press,
    render_surface,
    surface_from_pattern,
)

PRESS_MM = 0.5
PARAMS = SimParams()  # 320 x 240 at 0.0634 mm/px, the line's default


def _centred(tris: np.ndarray, pattern_id: int = 7) -> Pattern:
    a = triangle_areas_mm2(tris)
    c = (tris.mean(axis=1) * a[:, None]).sum(axis=0) / a.sum()
    return Pattern(pattern_id, tris - c, depth_mm=1.0)


def _l_pattern() -> Pattern:
    """An L of 1.25 mm right triangles on a 4 x 4 grid (5 mm): no symmetry, not its own mirror."""
    s = 1.25
    tris = []
    for i, j in [(0, 0), (1, 0), (2, 0), (3, 0), (0, 1), (0, 2)]:
        x, y = i * s, j * s
        tris += [[[x, y], [x + s, y], [x, y + s]], [[x + s, y], [x + s, y + s], [x, y + s]]]
    return _centred(np.array(tris, float))


L = _l_pattern()


def _recess(frame, press_mm=PRESS_MM, drop_mm=0.05):
    """Pixels where the gel is clearly less indented than the pressed face: the engraving (truth)."""
    return frame.true_depth_mm < press_mm - drop_mm


def _iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def _centroid_px(mask):
    v, u = np.nonzero(mask)
    return np.array([u.mean(), v.mean()])


def _frame(x=0.0, y=0.0, theta=0.0, **kw):
    kw.setdefault("noise_scale", 0.0)
    return render_pattern_press(L, x, y, theta, params=PARAMS, seed=0, **kw)


# --- contract --------------------------------------------------------------------------------


def test_frame_has_the_documented_contents_and_round_trips(tmp_path):
    f = render_pattern_press(L, 0.3, -0.2, 12.0, params=PARAMS, seed=1)
    assert f.rgb.shape == (240, 320, 3) and f.rgb.dtype == np.uint8
    assert f.depth_mm.shape == (240, 320) and f.depth_mm.dtype == np.float32
    assert f.background_rgb.shape == f.rgb.shape and f.mm_per_px == pytest.approx(0.0634)
    assert f.truth.pattern_id == 7 and (f.truth.x_mm, f.truth.y_mm, f.truth.theta_deg) == (0.3, -0.2, 12.0)
    assert f.usable and f.sensor_id.startswith("sim:")
    # depth_mm is the reconstruction from colour; the exact indentation travels as truth
    assert f.depth_kind == "reconstructed" and f.true_depth_mm.dtype == np.float32
    assert f.true_depth_mm.max() == pytest.approx(PRESS_MM, abs=1e-6) and f.true_depth_mm.min() >= 0
    g = load_frame(save_frame(f, tmp_path / "f.npz"))
    assert np.array_equal(g.rgb, f.rgb) and np.array_equal(g.depth_mm, f.depth_mm)
    assert g.depth_kind == "reconstructed" and np.array_equal(g.true_depth_mm, f.true_depth_mm)
    assert g.truth == f.truth and np.array_equal(g.background_rgb, f.background_rgb)


def test_params_come_from_line_config_and_bad_values_are_refused():
    p = SimParams.from_config(load_line_config().sensor)
    assert (p.width_px, p.height_px, p.mm_per_px) == (320, 240, 0.0634)
    assert p.press_depth_mm == 0.5 and len(p.noise_std_rgb) == 3
    with pytest.raises(TacpatError, match="press_depth_mm"):
        SimParams(press_depth_mm=-1.0)
    with pytest.raises(TacpatError, match="lookup_reference"):
        SimParams(lookup_reference="nope")
    with pytest.raises(TacpatError, match="lookup_position"):
        SimParams(lookup_position="nope")
    with pytest.raises(TacpatError, match="surface map shape"):
        render_surface(np.zeros((10, 10), np.float32), params=PARAMS)
    with pytest.raises(TacpatError, match="non-finite"):
        render_surface(np.full(render_grid(PARAMS).padded_hw, np.nan, np.float32), params=PARAMS)


def _plane_colour_change(params: SimParams, slope: float) -> np.ndarray:
    """|colour change| (H, W) of the gel pressed into a plane rising along +x by ``slope``."""
    from tacpat.sensor.sim import optics_for, shading_rgb

    optics = optics_for(params)
    u = np.arange(params.width_px, dtype=np.float32)[None, :].repeat(params.height_px, 0)
    return np.linalg.norm(shading_rgb(slope * u * np.float32(params.mm_per_px), params.mm_per_px, optics), axis=2)


def test_the_lookup_is_weak_at_the_right_edge_where_taxims_fit_extrapolates_and_even_at_the_presses_spot():
    # Taxim's lookup is a quadratic in pixel position fitted on presses near the gel's centre: over
    # the view's right edge it is extrapolated, and a slope there barely changes the colour.
    taxim = _plane_colour_change(PARAMS, 0.2)
    centre, right = taxim[60:180, 145:175].mean(), taxim[60:180, -30:].mean()
    assert right < 0.5 * centre
    # lookup_position "presses": the table as at the presses, at every pixel.
    even = _plane_colour_change(SimParams(lookup_position="presses"), 0.2)[:, 1:-1]  # no neighbour at the ends
    assert even.std() < 0.02 * even.mean()
    assert abs(even.mean() - centre) < 0.5 * centre  # the presses lie near the view's centre


def test_unknown_sim_config_key_is_an_error(tmp_path):
    cfg = tmp_path / "line_config.yaml"
    cfg.write_text("sensor:\n  sim:\n    press_depth_mm: 0.4\n    pres_depth: 1\n")
    with pytest.raises(TacpatError, match="sensor.sim.pres_depth: unknown key"):
        load_line_config(cfg)


# --- frame convention ------------------------------------------------------------------------


def test_pattern_at_pose_zero_is_centred_with_x_along_columns_and_y_along_rows():
    f = _frame()
    seen = _recess(f)
    truth = rasterize_mask(L.triangles_mm, PARAMS.mm_per_px, PARAMS.shape_hw)
    assert _iou(seen, truth) > 0.6
    # the L's long leg runs along +x from its corner, its short leg along +y: a mirror or a
    # transpose of it would overlap much less
    assert _iou(seen, rasterize_mask(L.triangles_mm[..., ::-1], PARAMS.mm_per_px, PARAMS.shape_hw)) < 0.4
    mirrored_y = L.triangles_mm * np.array([1.0, -1.0])
    assert _iou(seen, rasterize_mask(mirrored_y, PARAMS.mm_per_px, PARAMS.shape_hw)) < 0.4
    # centred: the truth mask fits best unshifted (within a pixel), and the truth's own centroid is
    # the image centre
    shifts = range(-4, 5)
    fits = {(du, dv): _iou(seen, np.roll(truth, (dv, du), axis=(0, 1))) for du in shifts for dv in shifts}
    best = max(fits, key=fits.get)
    assert abs(best[0]) <= 1 and abs(best[1]) <= 1
    assert np.allclose(_centroid_px(truth), [159.5, 119.5], atol=1.0)


def test_a_pose_moves_and_rotates_the_pattern_accordingly():
    base = _centroid_px(_recess(_frame()))
    moved = _centroid_px(_recess(_frame(x=2.0, y=-1.0)))
    assert np.allclose(moved - base, np.array([2.0, -1.0]) / PARAMS.mm_per_px, atol=0.5)
    for theta in (90.0, 35.0, -120.0):
        seen = _recess(_frame(x=-1.0, y=0.5, theta=theta))
        right = rasterize_mask(L.triangles_mm, PARAMS.mm_per_px, PARAMS.shape_hw, -1.0, 0.5, theta)
        wrong = rasterize_mask(L.triangles_mm, PARAMS.mm_per_px, PARAMS.shape_hw, -1.0, 0.5, -theta)
        assert _iou(seen, right) > 0.6 > _iou(seen, wrong) + 0.2
    # the L is 5 mm along its x and 3.75 mm along its y: wide at 0 deg, tall at 90 deg
    def extent_uv(mask):
        v, u = np.nonzero(mask)
        return u.max() - u.min(), v.max() - v.min()
    w0, h0 = extent_uv(_recess(_frame()))
    w90, h90 = extent_uv(_recess(_frame(theta=90.0)))
    assert w0 > h0 + 10 and h90 > w90 + 10


# --- physics ---------------------------------------------------------------------------------


def test_recess_is_not_filled_it_shows_as_low_indentation_inside_the_contact():
    f = _frame()
    recess = rasterize_mask(L.triangles_mm, PARAMS.mm_per_px, PARAMS.shape_hw)
    v, u = np.mgrid[:240, :320]
    face = np.hypot(u - 159.5, v - 119.5) > 4.0 / PARAMS.mm_per_px  # 4 mm from the centre
    # the face around the pattern presses the gel by the press depth ...
    assert np.allclose(f.true_depth_mm[face], PRESS_MM, atol=1e-3)
    # ... while over the recess the gel bulges in only partly: lower, but not back to 0, and
    # nowhere near the recess bottom (press - 1 mm < 0 would mean filled)
    recess_depth = f.true_depth_mm[recess]
    assert recess_depth.min() > 0.05 and recess_depth.min() < PRESS_MM - 0.1
    assert recess_depth.mean() < PRESS_MM - 0.05


def test_elastic_spread_rounds_the_recess_edges():
    f = _frame()
    row = f.true_depth_mm[120, :]
    # along a row through the pattern the depth changes smoothly: many intermediate values between
    # the recess floor and the face, no single-pixel step
    low, high = row.min(), PRESS_MM
    between = (row > low + 0.1 * (high - low)) & (row < high - 0.1 * (high - low))
    assert between.sum() >= 4
    assert np.abs(np.diff(row)).max() < 0.6 * (high - low)


def test_gel_never_passes_through_the_part():
    grid = render_grid(PARAMS)
    face, cover = surface_from_pattern(L, 0.4, 0.1, 20.0, grid, PARAMS.supersample, 2.0, -1.0)
    f = render_surface(face, params=PARAMS, press_depth_mm=PRESS_MM, noise_scale=0.0,
                       recess_fraction=cover, recess_depth_mm=L.depth_mm)
    face_intrusion = -(grid.crop(face) - (grid.crop(face).min() + PRESS_MM))
    on_face = grid.crop(cover) == 0
    assert (f.true_depth_mm[on_face] >= face_intrusion[on_face] - 1e-5).all()
    assert f.true_depth_mm.max() == pytest.approx(PRESS_MM, abs=1e-5)


def test_tilt_gives_partial_contact():
    f = _frame(tilt_y_deg=3.0)  # face closer to the camera at +x
    left, right = f.true_depth_mm[:, :40], f.true_depth_mm[:, -40:]
    assert (left == 0).all()
    assert right.max() == pytest.approx(PRESS_MM, abs=1e-3)
    f2 = _frame(tilt_x_deg=3.0)  # about x: z grows with y, so the top rows touch
    assert f2.true_depth_mm[:30].max() > 0.3 and (f2.true_depth_mm[-30:] == 0).all()


def test_a_tilted_face_closed_to_a_flat_faces_force_is_pressed_that_deep_at_the_views_centre():
    from tacpat.sensor.sim import render_pattern_press

    kw = {"params": PARAMS, "seed": 0, "tilt_x_deg": 0.8, "tilt_y_deg": 1.2, "press_depth_mm": PRESS_MM}
    h, w = PARAMS.shape_hw
    centre = (slice(h // 2 - 2, h // 2 + 3), slice(w // 2 - 2, w // 2 + 3))
    # the pattern away from the centre, so the centre is plain face
    deepest = render_pattern_press(L, 6.0, 4.0, 0.0, **kw)
    force = render_pattern_press(L, 6.0, 4.0, 0.0, press_reference="centre", **kw)
    assert deepest.true_depth_mm.max() == pytest.approx(PRESS_MM, abs=1e-3)
    assert deepest.true_depth_mm[centre].mean() < PRESS_MM - 0.2       # the leading corner took the press
    assert force.true_depth_mm[centre].mean() == pytest.approx(PRESS_MM, abs=0.01)
    assert (force.true_depth_mm > 0).mean() > (deepest.true_depth_mm > 0).mean()
    flat = {"params": PARAMS, "seed": 0, "press_depth_mm": PRESS_MM}
    assert np.array_equal(render_pattern_press(L, **flat).rgb, render_pattern_press(L, press_reference="centre", **flat).rgb)
    with pytest.raises(TacpatError, match="press_reference"):
        render_pattern_press(L, press_reference="middle", **flat)


def test_pattern_partly_outside_the_view_still_renders():
    f = _frame(x=9.5, y=0.0)
    truth = rasterize_mask(L.triangles_mm, PARAMS.mm_per_px, PARAMS.shape_hw, 9.5, 0.0, 0.0)
    assert 0 < truth.sum() < rasterize_mask(L.triangles_mm, PARAMS.mm_per_px, PARAMS.shape_hw).sum()
    assert _iou(_recess(f), truth) > 0.5 and f.usable and f.truth.x_mm == 9.5
    outside = _frame(x=30.0)
    # the face still presses the gel evenly (truth) ...
    assert not _recess(outside).any() and outside.true_depth_mm.min() == pytest.approx(PRESS_MM)
    # ... but an evenly pressed flat face looks like the background, so the sensor, like a real
    # GelSight, sees no contact (the real driver's check, tacpat/sensor/gelsight_mini.py)
    assert not outside.usable and "no contact" in outside.unusable_reason
    assert (outside.depth_mm == 0).all()


# --- optics ----------------------------------------------------------------------------------


def test_flat_face_is_invisible_in_colour_except_at_the_pattern_outline():
    f = _frame()
    diff = np.abs(f.rgb.astype(int) - f.background_rgb).sum(axis=2)
    truth = rasterize_mask(L.triangles_mm, PARAMS.mm_per_px, PARAMS.shape_hw)
    far = np.ones_like(truth)
    u0, v0 = px_from_mm(np.zeros(2), PARAMS.shape_hw, PARAMS.mm_per_px).round().astype(int)
    far[v0 - 70:v0 + 70, u0 - 70:u0 + 70] = False
    assert diff[far].max() <= 2          # evenly pressed flat face: background (rounding only)
    assert diff[truth].max() > 40        # the outline shows strongly
    # the outline, not the interior: colour change concentrates where the depth changes
    gy, gx = np.gradient(f.true_depth_mm)
    slope = np.hypot(gx, gy)
    steep = slope > np.percentile(slope[truth], 75)
    gentle = truth & (slope < np.percentile(slope[truth], 25))
    assert diff[steep].mean() > 3 * diff[gentle].mean()


def test_lookup_reference_taxim_adds_its_zero_slope_colour_everywhere():
    flat = render_pattern_press(L, params=PARAMS, noise_scale=0.0)
    taxim = render_pattern_press(L, params=SimParams(lookup_reference="taxim"), noise_scale=0.0)
    assert np.abs(flat.rgb[:20, :20].astype(int) - flat.background_rgb[:20, :20]).max() <= 1
    assert np.abs(taxim.rgb[:20, :20].astype(int) - taxim.background_rgb[:20, :20]).mean() > 3


def test_fast_path_matches_the_plain_implementation():
    grid = render_grid(PARAMS)
    face, cover = surface_from_pattern(L, 1.0, 0.5, 30.0, grid, PARAMS.supersample, 1.0, 0.5)
    kw = {"params": PARAMS, "press_depth_mm": PRESS_MM, "noise_scale": 0.0, "recess_fraction": cover,
          "recess_depth_mm": L.depth_mm}
    fast = render_surface(face, **kw)
    plain = render_surface(face, reference_impl=True, **kw)
    assert np.abs(fast.true_depth_mm - plain.true_depth_mm).max() < 0.005 * PRESS_MM
    d = np.abs(fast.rgb.astype(int) - plain.rgb)
    assert d.mean() < 0.05 and np.percentile(d, 99.9) <= 2


# --- nuisances -------------------------------------------------------------------------------


def _per_pixel_noise_std(params):
    from tacpat.sensor.sim import noise_model

    # a noisy frame minus a clean one, both rounded to grey levels, adds 2 x 1/12 (uniform rounding)
    return np.sqrt(np.square(noise_model(params).per_pixel_std_rgb) + 1 / 6)


def test_noise_is_seeded_and_has_the_configured_level():
    a = render_pattern_press(L, params=PARAMS, seed=3)
    b = render_pattern_press(L, params=PARAMS, seed=3)
    c = render_pattern_press(L, params=PARAMS, seed=4)
    assert np.array_equal(a.rgb, b.rgb) and not np.array_equal(a.rgb, c.rgb)
    clean = render_pattern_press(L, params=PARAMS, noise_scale=0.0)
    noise = (a.rgb.astype(float) - clean.rgb)[:60, :60].reshape(-1, 3)
    assert np.allclose(noise.std(axis=0), _per_pixel_noise_std(PARAMS), rtol=0.15)
    loud = render_pattern_press(L, params=PARAMS, seed=3, noise_scale=4.0)
    assert (loud.rgb.astype(float) - clean.rgb)[:60, :60].std() > 3 * noise.std()


def test_lighting_drift_changes_the_frame_not_its_background():
    f = _frame(lighting_drift=0.08)
    g = _frame()
    assert np.array_equal(f.background_rgb, g.background_rgb)
    ratio = f.rgb[:40, :40].astype(float).mean() / g.rgb[:40, :40].astype(float).mean()
    assert ratio == pytest.approx(1.08, abs=0.01)


def test_marker_dots_darken_frame_and_background_on_their_grid():
    p = SimParams(marker_pitch_mm=1.0, marker_radius_mm=0.15)
    f = render_pattern_press(L, 5.0, 3.0, params=p, noise_scale=0.0)
    plain = render_pattern_press(L, 5.0, 3.0, params=PARAMS, noise_scale=0.0)
    dark = f.background_rgb.astype(int).sum(axis=2) < 0.8 * plain.background_rgb.astype(int).sum(axis=2)
    import cv2
    n, _ = cv2.connectedComponents(dark.astype(np.uint8))
    expected = (320 * 0.0634 // 1.0 + 1) * (240 * 0.0634 // 1.0 + 1)
    assert abs((n - 1) - expected) <= 0.15 * expected
    assert (f.rgb.astype(int).sum(axis=2)[dark] < plain.rgb.astype(int).sum(axis=2)[dark]).all()


# --- the sensor ------------------------------------------------------------------------------


def test_simulated_sensor_implements_the_interface():
    sensor = SimulatedGelSight(PARAMS, seed=0)
    assert isinstance(sensor, TactileSensor)
    empty = sensor.capture()
    assert not empty.usable and "no contact" in empty.unusable_reason and (empty.depth_mm == 0).all()
    sensor.set_contact(Contact(L, x_mm=0.5, y_mm=-0.5, theta_deg=45.0, press_depth_mm=0.4))
    f = sensor.capture()
    assert f.usable and f.truth.theta_deg == 45.0 and f.true_depth_mm.max() == pytest.approx(0.4, abs=1e-6)
    assert f.timestamp_s > empty.timestamp_s
    g = sensor.capture()
    assert not np.array_equal(f.rgb, g.rgb)  # fresh noise per frame
    with pytest.raises(TacpatError, match="pattern or a part_mesh"):
        sensor.set_contact(Contact())
    sensor.close()
    with pytest.raises(TacpatError, match="closed"):
        sensor.capture()


def test_sub_pixel_poses_move_the_imprint_without_snapping_to_pixels():
    # the imprint's deficit-weighted centroid follows the pose to 0.2 px (13 um), also for
    # shifts below one pixel (0.0634 mm)
    def centroid(f):
        w = np.clip(PRESS_MM - f.true_depth_mm, 0, None)
        v, u = np.mgrid[:240, :320]
        return np.array([(w * u).sum(), (w * v).sum()]) / w.sum()

    base = centroid(_frame())
    for dx, dy in [(0.02, 0.0), (0.0, 0.03), (0.5, -0.25), (1.7, 0.9)]:
        moved = centroid(_frame(x=dx, y=dy)) - base
        assert np.allclose(moved, np.array([dx, dy]) / PARAMS.mm_per_px, atol=0.2), (dx, dy, moved)


def test_pressing_deeper_than_the_engraving_reaches_its_bottom():
    # 1.3 mm into the gel with a 1 mm recess: the recess bottom itself presses 0.3 mm
    f = _frame(press_depth_mm=1.3)
    recess = rasterize_mask(L.triangles_mm, PARAMS.mm_per_px, PARAMS.shape_hw)
    assert f.true_depth_mm[recess].min() >= 0.3 - 1e-4
    assert f.true_depth_mm.max() == pytest.approx(1.3, abs=1e-5)


def test_simulated_frame_converts_to_a_point_cloud_of_the_pressed_gel():
    # diagnosis mode: depth_mm is the exact indentation, so the cloud is the pressed gel itself
    f = render_pattern_press(L, 1.0, 0.0, 0.0, params=SimParams(depth_mode="exact"), seed=0,
                             noise_scale=0.0)
    assert f.depth_kind == "exact" and np.array_equal(f.depth_mm, f.true_depth_mm)
    pts = f.point_cloud_mm(min_depth_mm=0.01)
    assert pts.shape[1] == 3 and len(pts) > 0.9 * 240 * 320
    assert np.isclose(pts[:, 2].min(), -PRESS_MM, atol=1e-5)  # z = -indentation, towards the camera
    low = pts[pts[:, 2] > -PRESS_MM + 0.05]                   # the engraving shows as low indentation
    assert np.allclose(low[:, :2].mean(axis=0), [1.0, 0.0], atol=0.15)
