"""Pattern library: grid, exact Hu moments, dispersion, annealing, build and expansion (§III-B)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tacpat.config import LibraryConfig
from tacpat.coordinates import pose_points_mm
from tacpat.errors import TacpatError
from tacpat.library import (
    DispersionIndex,
    build_library,
    dispersion,
    dispersion_matrix,
    expand_library,
    hu_moments,
    log_hu,
    staggered_grid,
)
from tacpat.library.anneal import anneal_candidates, largest_component_sizes
from tacpat.library.hu import HU_CLAMP, pattern_raw_moments
from tacpat.pattern import rasterize_mask, triangle_areas_mm2

# The paper's generation method, whatever line_config.yaml's default library is (LibraryConfig's
# own defaults are the paper's parameters: no readability rule, no IoU rule, ids from 0).
PAPER = LibraryConfig()


@pytest.fixture(scope="module")
def small_lib():
    return build_library(80, seed=7, progress=False, config=PAPER)


# ----------------------------------------------------------------------------- grid

def test_default_grid_is_staggered_delaunay_covering_the_5mm_square():
    g = staggered_grid(4, 4, 5.0)
    assert g.n_triangles == 36
    areas = triangle_areas_mm2(g.triangles_mm)
    assert areas.min() > 0
    assert areas.sum() == pytest.approx(25.0)          # covers the square exactly, no overlap
    assert g.points_mm.min() == 0 and g.points_mm.max() == pytest.approx(5.0)
    # odd rows are shifted by half a cell (1.25 mm / 2)
    row1 = g.points_mm[np.isclose(g.points_mm[:, 1], 1.25)][:, 0]
    assert np.any(np.isclose(row1, 0.625))
    # every interior edge is shared by exactly two triangles: 36 triangles, 46 shared edges
    assert len(g.edge_pairs) == 46


def test_grid_size_is_configurable():
    g = staggered_grid(3, 6, 9.0)
    assert triangle_areas_mm2(g.triangles_mm).sum() == pytest.approx(81.0)
    assert g.n_triangles > staggered_grid(2, 2, 9.0).n_triangles


@pytest.mark.parametrize("rows, cols, size", [(1, 4, 5.0), (4, 0, 5.0), (4, 4, 0.0), (4, 4, -1)])
def test_invalid_grid_is_a_clear_error(rows, cols, size):
    with pytest.raises(TacpatError, match="grid|pattern size"):
        staggered_grid(rows, cols, size)


# ----------------------------------------------------------------------------- Hu moments

def _cv2_raw_moments(triangles):
    keys = ["m00", "m10", "m01", "m20", "m11", "m02", "m30", "m21", "m12", "m03"]
    total = np.zeros(10)
    for t in triangles:
        m = cv2.moments(np.asarray(t, dtype=np.float32).reshape(-1, 2))
        total += np.sign(m["m00"]) * np.array([m[k] for k in keys])
    return total


def test_exact_moments_match_opencv_polygon_moments():
    g = staggered_grid()
    tri = g.triangles_mm[[0, 1, 2, 7, 8, 20, 33]]
    assert np.allclose(pattern_raw_moments(tri), _cv2_raw_moments(tri), rtol=1e-5, atol=1e-6)


def test_hu_invariant_to_pose_and_raster_converges_to_exact():
    g = staggered_grid()
    tri = g.triangles_mm[[3, 4, 5, 9, 10, 11, 15, 22, 23, 30]]
    tri = tri - pattern_raw_moments(tri)[1:3] / pattern_raw_moments(tri)[0]
    H = log_hu(hu_moments(tri))
    moved = pose_points_mm(tri, 3.0, -2.0, 37.0) * 1.7
    assert dispersion(H, log_hu(hu_moments(moved))[None])[0] < 1e-9
    # a fine raster agrees to well below alpha; a coarse one does not have to
    mask = rasterize_mask(tri, 10.0 / 1600, (1600, 1600))
    h_raster = cv2.HuMoments(cv2.moments(mask.astype(np.uint8), True)).ravel()
    assert dispersion(H, log_hu(h_raster)[None])[0] < 0.05


def test_mirror_image_flips_h7_and_is_far_in_d():
    g = staggered_grid()
    tri = g.triangles_mm[[0, 1, 2, 6, 7, 13, 14, 25]]
    mirrored = tri * np.array([-1.0, 1.0])
    h, hm = hu_moments(tri), hu_moments(mirrored)
    assert np.allclose(h[:6], hm[:6], rtol=1e-9)
    assert np.sign(h[6]) == -np.sign(hm[6])
    assert dispersion(log_hu(h), log_hu(hm)[None])[0] > 1.0


def test_log_clamp_keeps_zero_moments_finite():
    H = log_hu(np.array([0.2, 0.0, -1e-20, 1e-3, -1e-6, 2e-13, -3e-11]))
    assert np.all(np.isfinite(H))
    assert H[1] == H[2] == H[5] == pytest.approx(-np.log10(HU_CLAMP))
    assert H[6] == pytest.approx(np.log10(3e-11))        # negative h keeps its sign above the clamp


def test_d_is_the_papers_formula_and_asymmetric():
    Hi = np.array([0.5, 2.0, 3.0, -4.0, 6.0, 5.0, -7.0])
    Hj = np.array([0.6, 2.5, 2.0, -4.0, 7.0, 4.0, 7.0])
    expected = np.sum(np.abs(Hi - Hj) / np.abs(Hi))
    assert dispersion(Hi, Hj[None])[0] == pytest.approx(expected)
    assert dispersion_matrix(Hi[None], Hj[None])[0, 0] == pytest.approx(expected)
    assert dispersion(Hj, Hi[None])[0] != pytest.approx(expected)
    assert dispersion(Hi, Hi[None])[0] == 0


# ----------------------------------------------------------------------------- annealing

def test_connectivity_counts_edge_neighbours_only():
    g = staggered_grid()
    a, b = g.edge_pairs[0]
    shares_vertex = set(g.triangles[a]) | set(g.triangles[b])
    # a triangle sharing no edge with a or b (may share a corner): not connected to them
    far = next(t for t in range(g.n_triangles)
               if t not in (a, b) and not np.any((g.edge_pairs == t).any(1)
                                                 & ((g.edge_pairs == a) | (g.edge_pairs == b)).any(1))
               and set(g.triangles[t]) & shares_vertex)
    sel = np.zeros((2, g.n_triangles), dtype=bool)
    sel[0, [a, b, far]] = True
    sel[1, [a, far]] = True
    assert largest_component_sizes(g, sel).tolist() == [2, 1]


def test_annealing_meets_the_target_and_is_reproducible_from_a_seed():
    g = staggered_grid()
    seeds = np.arange(200)
    res = anneal_candidates(g, seeds, 10, 20)
    assert res.converged.all()
    assert np.all((res.n_triangles >= 10) & (res.n_triangles <= 20))
    assert np.all((res.target >= res.n_triangles - 2) & (res.target <= res.n_triangles))
    assert np.array_equal(res.selected.sum(1), res.n_triangles)
    assert np.array_equal(largest_component_sizes(g, res.selected), res.achieved)
    again = anneal_candidates(g, seeds[[17, 3]], 10, 20)
    assert np.array_equal(again.selected, res.selected[[17, 3]])
    # all three targets occur: the annealer does not just maximise connectivity
    assert set((res.n_triangles - res.target).tolist()) == {0, 1, 2}


# ----------------------------------------------------------------------------- build

def test_built_library_keeps_delta_above_alpha_over_all_ordered_pairs(small_lib):
    D = dispersion_matrix(small_lib.hu_log, small_lib.hu_log)
    np.fill_diagonal(D, np.inf)
    assert D.min() > 0.1
    assert len(small_lib) == 80 and small_lib.ids.tolist() == list(range(80))


def test_patterns_are_grid_triangles_in_the_centroid_frame(small_lib):
    g = staggered_grid()
    for p in small_lib.patterns[:20]:
        assert 10 <= p.n_triangles <= 20
        m = pattern_raw_moments(p.triangles_mm)
        assert np.allclose(m[1:3] / m[0], 0, atol=1e-9)      # origin at the area centroid
        idx = p.meta["triangle_index"]
        shift = g.triangles_mm[idx].reshape(-1, 2).mean(0) - p.triangles_mm.reshape(-1, 2).mean(0)
        assert np.allclose(g.triangles_mm[idx] - shift, p.triangles_mm, atol=1e-9)
        assert p.area_mm2 == pytest.approx(triangle_areas_mm2(g.triangles_mm[idx]).sum())
        assert p.depth_mm == 1.0
        assert p.meta["achieved_connectivity"] == p.meta["target_connectivity"]
        # recorded seed reproduces the pattern on its own
        res = anneal_candidates(g, np.array([p.meta["seed"]]), 10, 20)
        assert np.nonzero(res.selected[0])[0].tolist() == idx.tolist()


def test_build_is_reproducible_from_its_seed(small_lib):
    again = build_library(80, seed=7, progress=False, config=PAPER)
    assert again.version == small_lib.version
    assert build_library(80, seed=8, progress=False, config=PAPER).version != small_lib.version


def test_paper_one_directional_check_is_available():
    lib = build_library(60, seed=3, symmetric_check=False, progress=False, config=PAPER)
    H = lib.hu_log
    for i in range(1, len(H)):
        assert dispersion(H[i], H[:i]).min() > 0.1          # d divides by the new pattern


def test_large_alpha_rejects_more_and_max_candidates_stops():
    lib = build_library(1000, seed=1, alpha=1.5, max_candidates=300, progress=False, config=PAPER)
    hist = lib.spec["history"][0]
    assert hist["candidates"] == 300 and hist["accepted"] == len(lib) < 300
    assert hist["rejected_dispersion"] == 300 - len(lib)
    D = dispersion_matrix(lib.hu_log, lib.hu_log)
    np.fill_diagonal(D, np.inf)
    assert D.min() > 1.5                                      # brute-force path (alpha >= 0.5)


@pytest.mark.parametrize("kwargs, match", [
    ({"alpha": 0.0}, "alpha"), ({"alpha": -0.1}, "alpha"),
    ({"n_triangles_min": 12, "n_triangles_max": 11}, "range"),
    ({"n_triangles_min": 0}, "range"), ({"n_triangles_max": 36}, "n_triangles_max"),
    ({"grid_rows": 1}, "grid"), ({"size": 0}, "size"),
])
def test_bad_generation_parameters_are_clear_errors(kwargs, match):
    args = {"size": 5, "seed": 1, "progress": False, "config": PAPER, **kwargs}
    with pytest.raises(TacpatError, match=match):
        build_library(**args)


# ----------------------------------------------------------------------------- expansion

def test_expansion_keeps_existing_patterns_and_checks_against_all(small_lib):
    big = expand_library(small_lib, 40, seed=99, progress=False)
    assert len(big) == 120 and big.ids.tolist() == list(range(120))
    old = big.table.iloc[:80]
    for col in ("pattern_id", "seed", "n_triangles", "created_at", "status"):
        assert old[col].tolist() == small_lib.table[col].tolist()
    for a, b in zip(big.patterns[:80], small_lib.patterns):
        assert np.array_equal(a.triangles_mm, b.triangles_mm)
    D = dispersion_matrix(big.hu_log, big.hu_log)
    np.fill_diagonal(D, np.inf)
    assert D.min() > 0.1
    assert big.version != small_lib.version
    assert [h["op"] for h in big.spec["history"]] == ["build", "expand"]
    # the same expansion seed on a grown library uses a new stream: no wasted duplicates
    bigger = expand_library(big, 10, seed=99, progress=False)
    assert bigger.spec["history"][-1]["rejected_dispersion"] < 5


def test_expansion_with_gaps_continues_after_the_largest_id(small_lib):
    trimmed = type(small_lib)(small_lib.table.iloc[[0, 5, 79]], small_lib.spec)
    grown = expand_library(trimmed, 3, seed=1, progress=False)
    assert grown.ids.tolist() == [0, 5, 79, 80, 81, 82]


# ----------------------------------------------------------------------------- incremental check

def test_kd_tree_check_agrees_with_full_scan(small_lib):
    rng = np.random.default_rng(5)
    H = small_lib.hu_log
    for symmetric in (True, False):
        index = DispersionIndex(H, 0.1, symmetric=symmetric)
        for _ in range(400):
            h = H[rng.integers(len(H))] * (1 + rng.normal(scale=0.03, size=7))
            full = index.min_d_brute(h) > 0.1
            assert index.accepts(h) == full
            if full and rng.random() < 0.3:
                index.add(h)        # also exercises patterns added after the tree was built


# ----------------------------------------------------------------------------- IoU option

def test_min_iou_loss_refuses_near_duplicate_masks():
    from tacpat.library.iou import packed_masks
    plain = build_library(150, seed=4, progress=False, config=PAPER)
    strict = build_library(150, seed=4, min_iou_loss=0.35, progress=False, config=PAPER)
    assert strict.spec["history"][0]["rejected_iou"] > 0
    assert plain.spec["min_iou_loss"] == 0 and strict.spec["min_iou_loss"] == 0.35

    def min_pair_loss(lib):
        M = packed_masks([p.triangles_mm for p in lib.patterns], 5.0)
        area = np.bitwise_count(M).sum(1)
        inter = np.array([[np.bitwise_count(a & b).sum() for b in M] for a in M])
        loss = 1 - inter / (area[:, None] + area[None, :] - inter)
        np.fill_diagonal(loss, np.inf)
        return loss.min()

    assert min_pair_loss(strict) > 0.35 >= min_pair_loss(plain)
    grown = expand_library(strict, 20, seed=2, progress=False)    # expansion keeps the rule
    assert min_pair_loss(grown) > 0.35


def test_min_iou_loss_out_of_range_is_a_clear_error():
    with pytest.raises(TacpatError, match="min_iou_loss"):
        build_library(5, seed=1, min_iou_loss=1.0, progress=False, config=PAPER)
