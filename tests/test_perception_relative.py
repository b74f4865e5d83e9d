"""Perception from what a real GelSight gives: relative, signed depth and colour (issue 8).

Each test fails on the old segmenter, which thresholded absolute indentation (contact = depth >
0.02 mm, pattern = depth < 0.995 x the press depth).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tacpat.library import load_library
from tacpat.perception.segment import ClassicalSegmenter
from tacpat.sensor.sim import SimParams, render_grid, render_pattern_press, render_surface


@pytest.fixture(scope="module")
def pattern():
    return load_library().patterns[7]


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _campaign_grasp(campaign, index):
    """(config, library, grasp, frame): grasp ``index`` of an evaluation campaign (seed 0).

    A campaign's first grasps do not depend on how many it draws (up to the library's size)."""
    from tacpat.config import load_line_config
    from tacpat.perception.evaluate import make_grasps, render_grasp

    cfg = load_line_config()
    lib = load_library()
    g = make_grasps(campaign, lib, max(25, index + 1), seed=0, shape_hw=(240, 320), mm_per_px=0.0634)[index]
    return cfg, lib, g, render_grasp(g, lib, SimParams.from_config(cfg.sensor))


def _true_raster(lib, g, frame):
    """The grasped pattern's raster at its true pose (for scoring only)."""
    from tacpat.pattern import rasterize_mask

    return rasterize_mask(lib.by_id(g.pattern_id).triangles_mm, frame.mm_per_px, frame.shape_hw,
                          g.x_mm, g.y_mm, g.theta_deg)


def _campaign_segmentation(campaign, index):
    """(segmentation, true pattern raster) of a campaign's grasp, segmented as the line does."""
    from tacpat.perception.pipeline import _segmenter

    cfg, lib, g, f = _campaign_grasp(campaign, index)
    return _segmenter(cfg.perception).segment(f), _true_raster(lib, g, f)


def _campaign_identification(campaign, index):
    """(library, grasp, frame, identification) of a campaign's grasp, identified as the line does."""
    from tacpat.perception.pipeline import identify_frame

    cfg, lib, g, f = _campaign_grasp(campaign, index)
    return lib, g, f, identify_frame(f, lib, config=cfg)


def _assert_read_at_grasp(r, g):
    """The grasped pattern, within 0.05 mm and 0.3 deg of its true pose."""
    assert r.identified and r.pattern_id == g.pattern_id, r.reason
    assert np.hypot(r.x_mm - g.x_mm, r.y_mm - g.y_mm) < 0.05
    assert abs(r.theta_deg - g.theta_deg) < 0.3


def test_frame_depth_is_relative_and_signed_and_the_pattern_is_found(pattern):
    f = render_pattern_press(pattern, 0.4, -0.3, 1.5, seed=3)
    assert f.depth_kind == "reconstructed"
    assert (f.depth_mm < -0.05).any()  # the recess reads below the face around it
    seg = ClassicalSegmenter().segment(f)
    assert seg.reason is None and seg.mask.sum() > 100


def test_mask_does_not_depend_on_the_depth_offset_or_a_slow_drift(pattern):
    # A reconstruction has no absolute zero: adding a constant or a gentle ramp to the height map
    # must not move the pattern (the face and the recess are found relative to each other).
    f = render_pattern_press(pattern, 0.4, -0.3, 1.5, seed=3)
    v, u = np.mgrid[0:f.shape_hw[0], 0:f.shape_hw[1]]
    for offset_mm in (-0.3, 0.4):
        drifted = replace(f, depth_mm=(f.depth_mm + offset_mm + 0.002 * u + 0.001 * v).astype(np.float32))
        a, b = ClassicalSegmenter().segment(f), ClassicalSegmenter().segment(drifted)
        assert b.reason is None
        assert _iou(a.mask, b.mask) > 0.98


def test_mask_boundary_holds_under_measurement_blur(pattern):
    # Optics and coating blur what the camera sees (the simulator's blur_sigma_mm). The outline is a
    # level relative to the local face and floor, which a symmetric blur leaves in place; a level
    # near the face (the old 0.995 x face depth) grew the mask by the blur's width.
    masks = {}
    for sigma_mm in (0.0, 0.10):
        f = render_pattern_press(pattern, 0.4, -0.3, 1.5, params=SimParams(blur_sigma_mm=sigma_mm), seed=3)
        masks[sigma_mm] = ClassicalSegmenter().segment(f).mask
    growth = masks[0.10].sum() / masks[0.0].sum()
    assert 0.95 < growth < 1.05, growth  # measured +0.6 %
    assert _iou(masks[0.0], masks[0.10]) > 0.93  # measured 0.973


def test_a_flat_face_pressed_evenly_is_no_contact():
    # Relative height and colour cannot see an evenly pressed flat face (no slope anywhere): the
    # honest answer is "no contact", not a pattern.
    params = SimParams()
    grid = render_grid(params)
    flat = np.zeros(grid.padded_hw, np.float32)
    f = render_surface(flat, params=params, seed=0, press_depth_mm=0.5)
    seg = ClassicalSegmenter().segment(f)
    assert seg.reason == "no contact" and not seg.mask.any()


@pytest.mark.parametrize("drift", [0.10, 0.20])
def test_lighting_drift_against_a_stale_background_costs_the_mask_nothing(pattern, drift):
    # LEDs ~10 / ~20 grey levels brighter than the background frame: the same grasp must give the
    # same mask (before the lighting correction: "no pattern in the contact", 0 of 12 segmented).
    a = render_pattern_press(pattern, 0.4, -0.3, 1.5, seed=3)
    b = render_pattern_press(pattern, 0.4, -0.3, 1.5, params=SimParams(lighting_drift=drift), seed=3)
    sa, sb = ClassicalSegmenter().segment(a), ClassicalSegmenter().segment(b)
    assert sb.reason is None and sa.reason is None
    assert _iou(sa.mask, sb.mask) > 0.97
    assert abs(int(sb.contact.sum()) - int(sa.contact.sum())) < 0.05 * sa.contact.sum()


def test_face_follows_a_domed_gel_and_keeps_the_recess_relative_to_it():
    # A flat face pressed on a domed gel (taxim's other GelSight, a ~57 mm sphere) reads as a cap;
    # the recess is a dip relative to the cap around it. The old Gaussian average of the face pixels
    # eroded any sloped face (measured: mean |relief| 0.056 mm on the cap, recess -0.206 of -0.25).
    from tacpat.perception.segment import face_surface

    h, w, mpp = 240, 320, 0.0634
    v, u = np.mgrid[:h, :w]
    r_mm = np.hypot(u - 160, v - 120) * mpp
    recess = (np.abs(u - 135) < 12) & (np.abs(v - 105) < 16)
    depth = (0.5 - r_mm ** 2 / (2 * 57.0) - 0.25 * recess).astype(np.float32)
    face, _, _ = face_surface(depth, mpp)
    rel = depth - face
    cap = (r_mm < 5.0) & (np.hypot(u - 135, v - 105) > 30)
    assert np.abs(rel[cap]).mean() < 0.02          # measured 0.009
    assert np.median(rel[recess]) == pytest.approx(-0.25, abs=0.03)   # measured -0.241


def test_the_colour_change_magnitude_is_numpys_to_the_bit():
    """The colour change's magnitude (less its trend) runs compiled; it must be NumPy's figure."""
    from tacpat.perception.segment import _change_magnitude

    rng = np.random.default_rng(10)
    diff = (rng.normal(size=(60, 80, 3)) * 12).astype(np.float32)
    trend = (rng.normal(size=(60, 80, 3)) * 3).astype(np.float32)
    assert np.array_equal(_change_magnitude(diff, trend, True), np.sqrt(((diff - trend) ** 2).sum(axis=2)))
    assert np.array_equal(_change_magnitude(diff, trend[:1, :1], False), np.sqrt((diff * diff).sum(axis=2)))


def test_the_ball_closing_is_the_two_parabola_passes_to_the_bit():
    """The face's ball closing runs compiled; it must give what its definition gives in NumPy (a
    dilation then an erosion by the paraboloid, each a pass along the rows then the columns, the
    image's border adding nothing), to the bit, on any size and scale."""
    from tacpat.perception.segment import _ball_closing

    def reference(height, cell_mm, radius_mm, reach_mm):
        a = height.astype(np.float32)
        for dilate in (True, False):
            for axis in (0, 1):
                n = a.shape[axis]
                k_axis = min(max(1, round(reach_mm / cell_mm)), n - 1)
                fill = -np.inf if dilate else np.inf
                padded = np.pad(a, [(k_axis, k_axis) if ax == axis else (0, 0) for ax in (0, 1)],
                                constant_values=fill)
                out = a.copy()
                for k in range(1, k_axis + 1):
                    drop = np.float32((k * cell_mm) ** 2 / (2.0 * radius_mm))
                    for shift in (-k, k):
                        part = np.take(padded, np.arange(n) + k_axis + shift, axis=axis)
                        out = np.maximum(out, part - drop) if dilate else np.minimum(out, part + drop)
                a = out
        return a

    rng = np.random.default_rng(7)
    for _ in range(40):
        shape = tuple(int(n) for n in rng.integers(2, 70, 2))
        height = (rng.normal(size=shape) * rng.uniform(0.001, 0.3)).astype(np.float32)
        args = (rng.uniform(0.1, 0.5), rng.uniform(5.0, 200.0), rng.uniform(0.2, 12.0))
        assert np.array_equal(_ball_closing(height, *args), reference(height, *args)), (shape, args)


@pytest.mark.parametrize("pose", [(0.4, -0.3, 1.5), (1.5, 1.0, -2.0)])
def test_second_gelsight_frame_segments_against_the_truth(pattern, pose):
    # taxim's other GelSight: domed gel, its own colours and noise. Before: "no pattern in the
    # contact" (the face model took the dome's flanks for absent part and swallowed the pattern).
    from tacpat.pattern import rasterize_mask

    f = render_pattern_press(pattern, *pose, params=SimParams(sensor_model="gelsight"), seed=3)
    seg = ClassicalSegmenter().segment(f)
    truth = rasterize_mask(pattern.triangles_mm, f.mm_per_px, f.shape_hw, *pose)
    assert seg.reason is None
    assert _iou(seg.mask, truth) > 0.4    # measured 0.51 and 0.47 (the Mini: ~0.87)
    assert seg.window[truth].mean() > 0.95  # the pattern lies in the sensing window


@pytest.mark.parametrize("index", [14, 18])
def test_a_pattern_running_into_the_end_of_a_domed_gels_contact_is_read(index):
    # The second GelSight's grasps 14 and 18 of the evaluation (seed 0): patterns 3.5 mm from the
    # view's centre reach the rim of the dome's contact, where the free gel lies as low as their
    # recess floor. Floor and free gel were one low region larger than a pattern, taken for where
    # the part is absent: "no pattern in the contact". Measured 0.006 / 0.002 mm, 0.07 / 0.003 deg off.
    _, g, _, r = _campaign_identification("gelsight", index)
    _assert_read_at_grasp(r, g)


@pytest.mark.parametrize("index", [25, 32])
def test_a_pattern_whose_far_walls_meet_the_end_of_a_domed_gels_contact_is_read(index):
    # The second GelSight's grasps 25 and 32 (seed 0): the pattern notches the end of the dome's
    # contact. The face's hull stopped at the chord across the notch, and the floor beyond it stayed
    # "absent": 24 % of grasp 25's pattern was in the window. Grasp 32's whole pattern lies in the
    # window but its far walls touch the window's edge, and it was refused as "would lie inside the
    # view, the imprint runs off it". Measured 0.023 / 0.022 mm, 0.06 / 0.03 deg off.
    lib, g, frame, r = _campaign_identification("gelsight", index)
    _assert_read_at_grasp(r, g)
    truth = _true_raster(lib, g, frame)
    assert r.segmentation.window[truth].mean() > 0.9                # measured 0.93 and 1.0 (0.26, 1.0 before)


@pytest.mark.parametrize("index", [28, 64])
def test_a_pattern_near_the_end_of_a_domed_gels_contact_is_read_on_the_corrected_reconstruction(index):
    # The second GelSight's grasps 28 and 64 (seed 0), patterns 3.5-3.9 mm from the view's centre:
    # refused as "pattern incomplete" at loss 0.146 / 0.166 while the calibration trusted its ball
    # presses up to the contact's edge and read gentle slopes 1.8 x too steep. With the radius
    # reduction (docs/sensor_sim.md) they are read: measured 0.013 / 0.017 mm, 0.17 / 0.19 deg off.
    _, g, _, r = _campaign_identification("gelsight", index)
    _assert_read_at_grasp(r, g)


def test_a_winner_slid_inside_the_view_from_an_imprint_running_off_its_border_is_not_trusted():
    # 10 % outside the view, grasp 16 (seed 0): the imprint runs off the image's border, and the
    # best alignment slid the right pattern inwards until it lay inside the view, 0.39 mm off. The
    # face goes on beyond the border, so a winner lying inside is refused there (but not where the
    # imprint meets only the part's absence, above). The slide came from the reconstruction's halo
    # beside the cut imprint: with it left in the mask the rule must refuse the read.
    from tacpat.perception.pipeline import _segmenter, identify_segmented

    cfg, lib, g, f = _campaign_grasp("outside10", 16)
    with_halo = replace(_segmenter(cfg.perception), min_wall_slope_fraction=0.0).segment(f)
    r = identify_segmented(f, with_halo, lib, config=cfg)
    assert not r.identified and "would lie inside the view" in r.reason
    # With the halo taken out the winner no longer lies inside; what is left of the halo still
    # pulls it inwards: among a job's 100 candidates it is read 0.126 mm and 1.2 deg off (0.20 mm
    # before the calibration's radius reduction; the campaign's xy p95 is 0.044 mm).
    r = identify_segmented(f, _segmenter(cfg.perception).segment(f), lib, config=cfg)
    assert not r.identified or np.hypot(r.x_mm - g.x_mm, r.y_mm - g.y_mm) < 0.25, (r.x_mm, r.y_mm)


def test_a_far_piece_at_the_edge_of_the_window_is_not_a_second_imprint():
    # The cell's grasps of the cylinder: the gel bending at the corner of its flat left a 0.58 mm2
    # piece far from the pattern, and the whole grasp was refused as "two imprints in view".
    from tacpat.perception.segment import _clean

    mpp = 0.0634
    low = np.zeros((240, 320), bool)
    low[100:140, 100:140] = True                    # the pattern
    low[10:22, 250:262] = True                      # 0.58 mm2, 9 mm away
    outside = np.zeros_like(low)
    assert _clean(low, mpp, 0.05, 7.5, outside)[1] == pytest.approx(144 * mpp ** 2)   # a second imprint
    outside[:10, :] = True                          # ... unless it touches where the part is absent
    mask, far_mm2 = _clean(low, mpp, 0.05, 7.5, outside)
    assert far_mm2 == 0.0 and mask[120, 120] and not mask[15, 255]


@pytest.mark.parametrize("pattern_id, theta_deg, direction", [(1000321, 3.0, 2), (1000599, 2.0, 0)])
def test_a_pattern_running_off_the_view_keeps_its_floor_up_to_the_views_edge(pattern_id, theta_deg, direction):
    # The recess's flat floor shows no colour change and no local contrast; inside the view it is a
    # hole of the outline that the floor test fills. Where the pattern runs off the view, that hole
    # ran into the view's outermost pixel ring and was left out: a crease of 130-180 px along the
    # edge (outside20 campaign, seed 0), the true pattern fitting at IoU loss 0.09-0.11.
    from tacpat.pattern import rasterize_mask
    from tacpat.perception.evaluate import _place_outside

    pat = load_library().by_id(pattern_id)
    params = SimParams()
    x, y = _place_outside(pat.triangles_mm, theta_deg, 0.2, direction, 0.3, params.shape_hw, params.mm_per_px)
    f = render_pattern_press(pat, x, y, theta_deg, params=params, seed=5)
    seg = ClassicalSegmenter().segment(f)
    truth = rasterize_mask(pat.triangles_mm, f.mm_per_px, f.shape_hw, x, y, theta_deg) & seg.window
    assert seg.reason is None and seg.incomplete
    missed = (truth & ~seg.mask).sum() / truth.sum()
    assert missed < 0.06, missed  # measured 0.036 and 0.028 (0.117 and 0.119 before)


@pytest.mark.parametrize("index", [0, 8, 13])
def test_a_weak_press_keeps_the_floor_crease_along_each_arm(index):
    # At a 0.2 mm press the gel sags into each arm of the pattern; along the arm's middle it lies
    # flat (no colour change), an open crease that the colour gate dropped and no hole filling
    # closed: 32-37 % of these patterns were missed (press02 campaign, seed 0; 9 of 25 refused).
    seg, truth = _campaign_segmentation("press02", index)
    assert seg.reason is None
    missed = (truth & ~seg.mask).sum() / truth.sum()
    assert missed < 0.2, missed   # measured 0.118-0.132 (0.32-0.37 before)
    assert _iou(seg.mask, truth) > 0.8


@pytest.mark.parametrize("index", [14, 21])
def test_a_tilted_face_keeps_the_wide_floor_of_its_lightly_pressed_side(index):
    # A face tilted by 1-2 deg presses one side of the pattern less: the walls there show too
    # little colour, and the wide floor they bound is not between confirmed walls. 64 / 40 % of
    # these patterns were missed (tilt campaign, seed 0), both refused; now both are identified.
    seg, truth = _campaign_segmentation("tilt", index)
    assert seg.reason is None
    missed = (truth & ~seg.mask).sum() / truth.sum()
    assert missed < 0.2, missed   # measured 0.125 / 0.105
    assert (seg.mask & ~truth).sum() / truth.sum() < 0.05   # and no face taken: measured 0.03


@pytest.mark.parametrize("campaign, index, most_extra", [("outside30", 85, 0.11),
                                                        ("outside20", 72, 0.08)])
def test_the_halo_beside_an_imprint_the_view_cuts_is_not_taken_as_pattern(campaign, index,
                                                                           most_extra):
    # Where the view cuts an imprint, the reconstruction bends the face down beside the pattern
    # (0.05 mm deep 0.1-0.2 mm out; in full view 0.00) and the outline level took a band of it:
    # 15 / 9 % of the pattern's area beyond its raster, the grasp's pose pulled off (30 % outside,
    # grasp 85: 0.22 mm). That band has little slope; a wall is steep. (Figures of the twelfth
    # session; the calibration's radius reduction roughly halved the halo, and with the rule off
    # these grasps still take 0.144 / 0.088 extra.)
    seg, truth = _campaign_segmentation(campaign, index)
    truth &= seg.window
    assert seg.reason is None and seg.incomplete
    extra = (seg.mask & ~truth).sum() / truth.sum()
    missed = (truth & ~seg.mask).sum() / truth.sum()
    assert extra < most_extra, extra   # measured 0.102 / 0.060 (0.153 / 0.093 without the rule)
    assert missed < 0.05, missed       # measured 0.016 / 0.029 (0.010 / 0.025 without the rule)


@pytest.mark.parametrize("campaign, index", [("edge_stairs", 32), ("edge_stairs", 56), ("edge_cylinder", 2)])
def test_the_sag_beside_the_parts_edge_is_not_taken_as_pattern(campaign, index):
    # Beside the cliff of the part's edge the reconstruction sags the face as it does beside the
    # view's border (carved cube: the exact depth flat at 0.5 mm, the reconstruction 0.05 mm low at
    # the edge, 0.02 mm low 1.2 mm in), and a pattern engraved near that edge took the sag: these
    # three were refused ("pattern incomplete" / "no match"; stairs 32 at loss 0.08006 against the
    # acceptance 0.080, the seventeenth session). The halo rule
    # now applies wherever the sensing window ends, not only at the view's border.
    from tacpat.perception.pipeline import _segmenter, identify_frame, identify_segmented

    cfg, lib, g, f = _campaign_grasp(campaign, index)
    r = identify_frame(f, lib, config=cfg)
    assert r.identified and r.pattern_id == g.pattern_id, r.reason
    assert np.hypot(r.x_mm - g.x_mm, r.y_mm - g.y_mm) < 0.03
    without = replace(_segmenter(cfg.perception), min_wall_slope_fraction=0.0).segment(f)
    assert not identify_segmented(f, without, lib, config=cfg).identified
