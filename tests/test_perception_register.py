"""Contour registration: the pattern's pose from the imprint's outline (issue 8, hard cases).

The imprint's outline lies outside the pattern's wall by an amount that depends on the wall's slope
in the reconstruction (press depth, recess fill, blur, tilt); the registration fits that offset with
the pose, so the pose is not biased by it. Frames come from the simulator (reconstructed depth);
the truth is used only to check.
"""

from __future__ import annotations

import numpy as np
import pytest

from tacpat.coordinates import pose_points_mm, rotation_2d
from tacpat.errors import TacpatError
from tacpat.library import load_library
from tacpat.perception.register import pattern_outline, pattern_outline_mm, register_contour
from tacpat.perception.segment import ClassicalSegmenter, imprint_contour_mm
from tacpat.sensor.sim import SimParams, render_pattern_press


@pytest.fixture(scope="module")
def pattern():
    return load_library().patterns[12]


def _grown(outline, offset_mm, x, y, theta):
    """The outline at a pose, moved out along its normals by ``offset_mm`` (a uniformly grown imprint)."""
    return pose_points_mm(outline.points_mm, x, y, theta) + offset_mm * outline.normals @ rotation_2d(theta).T


def test_outline_normals_point_out_of_the_pattern(pattern):
    from matplotlib.path import Path as MplPath

    outline = pattern_outline(pattern.triangles_mm)
    assert np.allclose(np.linalg.norm(outline.normals, axis=1), 1.0)
    tris = [MplPath(t) for t in pattern.triangles_mm]
    away = outline.corner_distance_mm > 0.05  # at a corner a step along one edge's normal meets the other
    assert away.mean() > 0.8
    pts, nrm = outline.points_mm[away], outline.normals[away]
    outside_hit = np.zeros(len(pts), bool)
    inside_hit = np.zeros(len(pts), bool)
    for t in tris:
        outside_hit |= t.contains_points(pts + 0.02 * nrm)
        inside_hit |= t.contains_points(pts - 0.02 * nrm)
    assert not outside_hit.any() and inside_hit.all()
    assert np.array_equal(pattern_outline_mm(pattern.triangles_mm), outline.points_mm)
    assert outline.corner_distance_mm.min() == pytest.approx(0.0, abs=1e-5)  # corners are sampled


def test_contour_registration_recovers_a_known_pose(pattern):
    outline = pattern_outline(pattern.triangles_mm)
    target = _grown(outline, 0.0, 0.7, -0.4, 2.0)
    reg = register_contour(outline, target, (0.6, -0.3, 1.0))
    assert np.hypot(reg.x_mm - 0.7, reg.y_mm + 0.4) < 1e-3 and abs(reg.theta_deg - 2.0) < 0.01
    assert abs(reg.outline_offset_mm) < 1e-3 and reg.fitness > 0.99


def test_a_grown_imprint_seen_on_one_side_only_is_registered_without_bias(pattern):
    # A recess fill of 0.3 or 0.9 grows the imprint's outline ~0.1 mm beyond the wall; where part of
    # the outline does not show, fitting the pattern's outline to it directly was pulled towards the
    # part that shows (measured 0.13 mm, up to 4 deg on such frames).
    outline = pattern_outline(pattern.triangles_mm)
    x, y, theta = 0.7, -0.4, 2.0
    target = _grown(outline, 0.1, x, y, theta)
    target = target[target[:, 0] < x + 1.0]  # the right-hand part of the outline did not imprint
    init = (x - 0.05, y + 0.05, theta - 2.0)  # the aligned pose is coarse in theta
    reg = register_contour(outline, target, init)
    assert np.hypot(reg.x_mm - x, reg.y_mm - y) < 0.002 and abs(reg.theta_deg - theta) < 0.02
    assert reg.outline_offset_mm == pytest.approx(0.1, abs=0.002)
    # Taken as the pattern's own outline, the same contour moves the pose by tens of micrometres.
    biased = register_contour(outline, target, init, fit_offset=False)
    assert np.hypot(biased.x_mm - x, biased.y_mm - y) > 0.02


@pytest.mark.parametrize("sim", [{"recess_fill": 0.3}, {"recess_fill": 0.9}, {"press_depth_mm": 1.0}, {}],
                         ids=["fill0.3", "fill0.9", "press1.0", "default"])
def test_simulated_frame_registers_within_0_05_mm_and_0_3_deg_of_the_truth(sim):
    lib = load_library()
    x, y, theta = 0.8, -0.6, 1.2
    for k in (3, 20):
        pat = lib.patterns[k]
        frame = render_pattern_press(pat, x, y, theta, params=SimParams(**sim), seed=k)
        seg = ClassicalSegmenter().segment(frame)
        assert seg.reason is None
        contour = imprint_contour_mm(frame, seg)
        # From a start as coarse as the classifier's aligned pose (p95 ~2 deg).
        reg = register_contour(pattern_outline(pat.triangles_mm), contour, (x + 0.04, y - 0.03, theta + 2.0))
        assert np.hypot(reg.x_mm - x, reg.y_mm - y) < 0.05, (k, reg)
        assert abs(reg.theta_deg - theta) < 0.3, (k, reg)
        assert 0.0 < reg.outline_offset_mm < 0.2


def test_contour_registration_needs_the_outline_with_normals(pattern):
    with pytest.raises(TacpatError, match="pattern_outline"):
        register_contour(pattern_outline_mm(pattern.triangles_mm), np.zeros((10, 2)), (0.0, 0.0, 0.0))


def test_the_nearest_grid_answers_as_cKDTree_does():
    """The contour ICP's nearest neighbours come from a compiled grid; distances and neighbours must
    be cKDTree's (strict bound on the squared distance), on contours with repeated points too."""
    from scipy.spatial import cKDTree

    from tacpat.perception.register import NearestGrid

    rng = np.random.default_rng(9)
    for trial in range(60):
        n = int(rng.integers(1, 600))
        if trial % 2:
            t = np.sort(rng.uniform(0, 2 * np.pi, n))
            target = np.c_[2 * np.cos(t), 1.5 * np.sin(t)]
            target[::7] = target[0]
        else:
            target = rng.uniform(-3, 3, (n, 2))
        query = np.r_[rng.uniform(-4, 4, (400, 2)), target[:50] + rng.normal(0, 0.05, (min(n, 50), 2))]
        for bound in (0.05, 0.1, 0.3, 1.7):
            d0, j0 = cKDTree(target).query(query, distance_upper_bound=bound)
            d1, j1 = NearestGrid(target, 0.3).query(query, bound)
            assert np.array_equal(d0, d1)
            found = np.isfinite(d0)
            assert np.array_equal(j1[~found], j0[~found])   # n where there is none
            assert np.array_equal(target[j0[found]], target[j1[found]])   # the same point (repeats aside)


def _numpy_contour_steps(outline, contour, init_pose, visible=None, max_iterations=40, max_distance_mm=0.3,
                         final_distance_mm=0.1, corner_trim_mm=0.15, fit_offset=True):
    """register_contour's steps as NumPy calls (how they ran before they were compiled): (x, y, theta, offset)."""
    from scipy.spatial import cKDTree

    use = outline.corner_distance_mm > corner_trim_mm
    if use.sum() < 6:
        use = np.ones(len(outline.points_mm), bool)
    src, src_n = outline.points_mm[use], outline.normals[use]
    tgt = np.asarray(contour, float)
    tree = cKDTree(tgt)
    x, y, theta = (float(v) for v in init_pose)
    offset = 0.0
    for it in range(max_iterations):
        rot = rotation_2d(theta)
        posed, n = src @ rot.T + (x, y), src_n @ rot.T
        keep = np.ones(len(src), bool) if visible is None else visible(posed)
        reach = max_distance_mm if it < 5 else final_distance_mm
        d, j = tree.query(posed + offset * n, distance_upper_bound=reach)
        ok = keep & np.isfinite(d)
        if ok.sum() < 6:
            break
        p, q, nk = posed[ok], tgt[j[ok]], n[ok]
        rel = p - (x, y)
        cols = [nk[:, 0], nk[:, 1], nk[:, 1] * rel[:, 0] - nk[:, 0] * rel[:, 1]]
        if fit_offset:
            cols.append(np.ones(len(p)))
        a = np.column_stack(cols)
        b = -(np.einsum("ij,ij->i", nk, p - q) + offset)
        sol = np.linalg.solve(a.T @ a + 1e-12 * np.eye(a.shape[1]), a.T @ b)
        dx, dy, dth = float(sol[0]), float(sol[1]), float(sol[2])
        if fit_offset:
            offset += float(sol[3])
        x, y, theta = x + dx, y + dy, theta + float(np.degrees(dth))
        if it >= 5 and abs(dth) < 1e-5 and np.hypot(dx, dy) < 1e-4:
            break
    return x, y, theta, offset


@pytest.mark.parametrize("outside", [False, True], ids=["in view", "cut by the view's edge"])
def test_the_compiled_contour_steps_give_the_numpy_steps_pose(outside):
    """The ICP's steps run compiled; as NumPy calls (the transcription above) they give the same
    pose and offset, to rounding (the compiled sums run in another order), in view and with part
    of the pattern outside the sensing window."""
    from tacpat.perception.register import SensingWindow

    lib = load_library()
    for k in range(6):
        pat = lib.patterns[k * 7]
        x, y, theta = (9.6, -0.3, 1.5) if outside else (0.5 * k - 1.0, 0.3, 2.0 - 0.5 * k)
        frame = render_pattern_press(pat, x, y, theta, params=SimParams(), seed=k)
        seg = ClassicalSegmenter().segment(frame)
        assert seg.reason is None and seg.incomplete == outside
        contour = imprint_contour_mm(frame, seg)
        outline = pattern_outline(pat.triangles_mm)
        window = SensingWindow(seg.window, frame.mm_per_px) if outside else None
        for init in ((x + 0.04, y - 0.03, theta + 2.0), (x - 0.05, y + 0.02, theta - 1.0)):
            reg = register_contour(outline, contour, init, visible=window)
            ref = _numpy_contour_steps(outline, contour, init, visible=window)
            got = (reg.x_mm, reg.y_mm, reg.theta_deg, reg.outline_offset_mm)
            assert np.allclose(got, ref, rtol=0, atol=1e-9), (k, init, got, ref)


def test_register_contour_wants_a_sensing_window_not_a_callable(pattern):
    outline = pattern_outline(pattern.triangles_mm)
    with pytest.raises(TacpatError, match="SensingWindow"):
        register_contour(outline, _grown(outline, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                         visible=lambda xy: xy[:, 0] > 0)
