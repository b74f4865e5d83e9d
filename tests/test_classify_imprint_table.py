"""The imprint model as a lookup table (the scorer's hot loop) against the polygons drawn per pose.

Until issue 8's speed work the scorer drew the sure and possible polygons with OpenCV at every pose;
the table must give the same loss (within the raster's own pixel noise) so that thresholds and the
library's separability keep their meaning.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tacpat.config import load_line_config
from tacpat.library import load_library
from tacpat.perception.classify import RankParams, Scorer, build_index, rank_candidates
from tacpat.perception.pipeline import index_params

MM_PER_PX = 0.0634


@pytest.fixture(scope="module")
def index():
    lib = load_library()
    return build_index(lib.patterns[:40], "table-test", MM_PER_PX, index_params(load_line_config().perception))


def _drawn_loss(index, scorer: Scorer, row: int, x_mm: float, y_mm: float, theta_deg: float) -> float:
    """The loss with the polygons drawn by cv2.fillPoly at the pose (the former hot loop)."""
    sure_polys, possible_polys = index.imprint_polygons(row)
    t = np.deg2rad(theta_deg)
    c, s = np.cos(t), np.sin(t)
    half = (scorer.shape[0] - 1) / 2.0

    def draw(polys):
        img = np.zeros(scorer.shape, np.uint8)
        pts = [np.round(((p @ np.array([[c, s], [-s, c]]) + (x_mm - scorer.centre_mm[0], y_mm - scorer.centre_mm[1]))
                         / index.mm_per_px + half) * 256).astype(np.int32) for p in polys]
        if pts:
            cv2.fillPoly(img, pts, 1, lineType=cv2.LINE_8, shift=8)
        return img.view(bool)

    sure, possible = draw(sure_polys) & scorer.win, draw(possible_polys)
    hit = (sure & scorer.crop).sum()
    denom = sure.sum() + (scorer.crop & ~possible).sum() + scorer.n_outside
    return 1.0 - hit / denom


def _imprint(index, row, x_mm, y_mm, theta_deg, rng):
    """An imprint: the pattern's possible area at a pose, with a few pixels flipped along its edge."""
    m = index.imprint_lut(row).place(MM_PER_PX, (240, 320), x_mm, y_mm, theta_deg, bit=2)
    edge = m ^ cv2.erode(m.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    v, u = np.nonzero(edge)
    drop = rng.random(v.size) < 0.3
    m[v[drop], u[drop]] = False
    return m


def test_table_loss_matches_the_polygons_drawn_at_each_pose(index):
    rng = np.random.default_rng(0)
    diffs = []
    for k in range(6):
        row = int(rng.integers(len(index)))
        x, y, th = rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-5, 5)
        mask = _imprint(index, row, x, y, th, rng)
        scorer = Scorer(index, mask, np.ones_like(mask))
        for q in range(12):
            other = row if q < 6 else int(rng.integers(len(index)))
            pose = (x + rng.normal(0, 0.05), y + rng.normal(0, 0.05), th + rng.normal(0, 1.0))
            diffs.append(scorer.loss(other, *pose) - _drawn_loss(index, scorer, other, *pose))
    d = np.abs(diffs)
    # measured on simulator frames: max 0.019, p95 0.008 (docs/perception.md, speed); the raster of
    # a polygon itself moves by as much between neighbouring sub-pixel poses
    assert d.max() < 0.03 and np.percentile(d, 95) < 0.012 and abs(np.mean(diffs)) < 0.004


def test_a_batch_of_poses_scores_like_single_poses(index):
    rng = np.random.default_rng(1)
    mask = _imprint(index, 3, 0.4, -0.3, 2.0, rng)
    scorer = Scorer(index, mask, np.ones_like(mask))
    poses = [(0.4 + dx, -0.3 + dy, 2.0 + dt) for dx, dy, dt in rng.normal(0, 0.05, (7, 3))]
    batch = scorer.pose_losses(3, poses)
    assert batch == pytest.approx([scorer.loss(3, *p) for p in poses], abs=1e-12)
    rows = np.arange(10)
    xs, ys, ts = rng.uniform(-0.5, 0.5, 10), rng.uniform(-0.5, 0.5, 10), rng.uniform(-3, 3, 10)
    # several patterns at once (the ranking's score: the sure polygon's expected pixel count)
    assert scorer.row_losses(rows, xs, ys, ts) == pytest.approx(
        [scorer.losses(int(r), x, y, t, exact=False)[0] for r, x, y, t in zip(rows, xs, ys, ts)], abs=1e-12)
    # ... which is within a few pixels of the count at the pose
    assert np.abs(scorer.row_losses(rows, xs, ys, ts)
                  - [scorer.loss(int(r), x, y, t) for r, x, y, t in zip(rows, xs, ys, ts)]).max() < 0.03
    # the quarter-pixel ranking score stays close to the full one
    assert np.abs(scorer.row_losses(rows, xs, ys, ts, coarse=True) - scorer.row_losses(rows, xs, ys, ts)).max() < 0.05


def test_pixels_outside_the_window_do_not_count_as_missing(index):
    rng = np.random.default_rng(2)
    mask = _imprint(index, 5, 0.0, 0.0, 0.0, rng)
    window = np.ones_like(mask)
    window[:, :160] = False   # the left half of the view unseen
    mask &= window
    scorer = Scorer(index, mask, window, incomplete=True)
    seen = scorer.loss(5, 0.0, 0.0, 0.0)
    assert seen == pytest.approx(_drawn_loss(index, scorer, 5, 0.0, 0.0, 0.0), abs=0.02)
    blind = Scorer(index, mask, np.ones_like(mask), incomplete=True)
    assert seen < 0.05 < blind.loss(5, 0.0, 0.0, 0.0)   # the missing half counts only if it was visible
    # the ranking's pooled score leaves the unseen part out the same way
    rows, zeros = np.array([5, 6, 7]), np.zeros(3)
    assert scorer.row_losses(rows, zeros, zeros, zeros) == pytest.approx(
        [scorer.losses(int(r), 0.0, 0.0, 0.0, exact=False)[0] for r in rows], abs=1e-12)


def test_the_packed_pool_holds_every_patterns_table_and_survives_the_cache(index, tmp_path):
    """The tables live packed, four 2-bit codes to a byte (100,000 patterns' tables fit in memory)."""
    from tacpat.perception.classify import (
        ImprintLut,
        load_index,
        pack_cells,
        save_index,
        unpack_cells,
    )

    codes = np.random.default_rng(5).integers(0, 4, (7, 9), dtype=np.uint8)  # 63 cells: not whole bytes
    assert np.array_equal(unpack_cells(pack_cells(codes), codes.shape), codes)
    cells = 0
    for row in range(len(index)):
        made = ImprintLut.of(*index.imprint_polygons(row), MM_PER_PX)
        pooled = index.imprint_lut(row)
        assert np.array_equal(pooled.cells, made.cells), row
        assert pooled.origin_mm == pytest.approx(made.origin_mm) and pooled.sure_px == pytest.approx(made.sure_px)
        cells += made.cells.size
    assert index.lut_pool.nbytes <= cells / 4 + len(index)
    again = load_index(save_index(index, tmp_path / "index.npz"), index.version, MM_PER_PX, index.params)
    assert np.array_equal(again.lut_pool, index.lut_pool)
    assert np.array_equal(again.imprint_lut(39).cells, index.imprint_lut(39).cells)


def test_the_table_grows_polygons_like_fillpoly(index):
    """OpenCV's fillPoly sets a pixel whose centre is within half a pixel (L1) of the polygon."""
    from tacpat.perception.classify import ImprintLut

    rng = np.random.default_rng(3)
    for corners in (np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float),
                    np.array([[10, 0], [20, 10], [10, 20], [0, 10]], float)):
        drawn, table = [], []
        for _ in range(20):
            off = rng.uniform(-0.5, 0.5, 2) + 5
            img = np.zeros((40, 40), np.uint8)
            cv2.fillPoly(img, [np.round((corners + off) * 256).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=8)
            drawn.append(img.sum())
            poly_mm = [(corners + off - 19.5) * MM_PER_PX]   # sensor-frame mm of a 40 x 40 image
            lut = ImprintLut.of(poly_mm, poly_mm, MM_PER_PX)
            table.append(lut.place(MM_PER_PX, (40, 40), 0.0, 0.0, 0.0).sum())
        assert np.mean(table) == pytest.approx(np.mean(drawn), rel=0.02)


def test_ranking_still_finds_the_pattern(index):
    rng = np.random.default_rng(4)
    for row in (2, 17, 33):
        mask = _imprint(index, row, rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3), rng)
        ranked = rank_candidates(index, mask, np.ones_like(mask), None, RankParams(shortlist=24))
        assert ranked[0].row == row and ranked[0].refined and ranked[1].loss - ranked[0].loss > 0.05


def test_an_index_built_by_several_processes_is_the_one_built_by_one(index, monkeypatch):
    """Large libraries are indexed by one process per core (100,000 patterns: ~25 min on one)."""
    from tacpat.perception import classify

    monkeypatch.setattr(classify, "_BUILD_CHUNK", 7)
    done = []
    two = build_index(load_library().patterns[:40], "table-test", MM_PER_PX, index.params, workers=2,
                      progress=lambda d, n: done.append((d, n)))
    assert done == [(7, 40), (14, 40), (21, 40), (28, 40), (35, 40), (40, 40)]
    for name in ("pattern_ids", "area_px", "centroid_mm", "descriptors", "harmonics", "lut_pool", "lut_offset"):
        assert np.array_equal(getattr(two, name), getattr(index, name)), name


def test_the_compiled_count_reads_the_cells_the_numpy_indices_give(index):
    """The scorer counts codes with a compiled loop (no (poses x pixels) arrays); it must read the
    very cells of the NumPy formula, to the bit, so that every loss and decision stays the same:
    the same coefficients, the same float32 arithmetic in the same order, the same clip and
    truncation."""
    from tacpat.perception.classify import _cell_indices, _code_counts

    rng = np.random.default_rng(6)
    # points over and far beyond a pattern (clipped to the table's empty border), and exactly on
    # the pixel grid the scorer uses
    grid = (np.arange(-60, 61) * np.float32(MM_PER_PX)).astype(np.float32)
    uv = np.stack(np.meshgrid(grid, grid)).reshape(2, -1)
    uv = np.ascontiguousarray(np.concatenate([uv, rng.uniform(-9, 9, (2, 500)).astype(np.float32)], axis=1))

    def placed(n):
        x, y, t = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-8, 8, n)
        return x, y, t, np.cos(np.deg2rad(t)), np.sin(np.deg2rad(t))

    for row in (0, 11, 39):
        lut = index.imprint_lut(row)
        x, y, t, c, s = placed(9)
        codes = lut.cells.ravel()[_cell_indices(uv, lut.step_mm, lut.geometry, x, y, t)]
        sure, possible = _code_counts(uv[0], uv[1], lut.step_mm, c, s, x, y, np.array([lut.geometry], float),
                                      lut.cells.ravel(), np.zeros(9, np.int64), False)
        assert np.array_equal(sure, (codes & 1).sum(axis=1)) and np.array_equal(possible, (codes >> 1).sum(axis=1))
    index.pool_luts()
    rows = rng.integers(0, len(index), 25)
    x, y, t, c, s = placed(25)
    sure, possible = _code_counts(uv[0], uv[1], index._lut_step_mm, c, s, x, y, index.lut_geometry_rows(rows),
                                  index.lut_pool, index.lut_offset[rows].astype(np.int64), True)
    for k, r in enumerate(rows):
        lut = index.imprint_lut(int(r))
        codes = lut.cells.ravel()[_cell_indices(uv, lut.step_mm, lut.geometry, x[k:k + 1], y[k:k + 1], t[k:k + 1])[0]]
        assert sure[k] == (codes & 1).sum() and possible[k] == (codes >> 1).sum(), k


def test_the_rotation_correlation_is_einsums_to_the_bit():
    """The rotation estimate's (C, K) x (K, G) complex product runs compiled; its real part must be
    what einsum gives, to the bit, so that every estimated rotation stays the same."""
    from tacpat.perception.classify import _real_product, _rotation_basis

    rng = np.random.default_rng(8)
    _, basis = _rotation_basis(10.0, 16)
    for n_c in (1, 7, 200):
        cross = (rng.normal(size=(n_c, 16)) + 1j * rng.normal(size=(n_c, 16))) * rng.uniform(0.01, 100)
        assert np.array_equal(_real_product(cross, basis), np.einsum("ck,kg->cg", cross, basis).real)
