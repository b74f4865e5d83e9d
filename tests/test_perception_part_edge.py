"""The part's edge in view: a pattern carved next to a face's edge is read, the free gel beyond is not.

Grasps of the evaluation's edge campaigns (seed 0), whose imprints the colour calibration with one
table for the whole gel lost: the free gel beyond the edge reconstructed above the face, and the
segmenter took the pattern for part of the region where the part is absent.
"""

from __future__ import annotations

import pytest

from tacpat.config import load_line_config
from tacpat.library import load_library
from tacpat.pattern import rasterize_mask
from tacpat.perception.evaluate import make_grasps, render_grasp
from tacpat.perception.pipeline import _segmenter
from tacpat.sensor.sim import SimParams


@pytest.mark.parametrize(("campaign", "index"), [("edge", 5), ("edge", 22), ("edge_cylinder", 0)])
def test_a_pattern_next_to_the_parts_edge_is_segmented_whole_and_the_gel_beyond_is_outside_the_window(
        campaign, index):
    cfg = load_line_config()
    lib = load_library()
    g = make_grasps(campaign, lib, 25, seed=0, shape_hw=(240, 320), mm_per_px=0.0634)[index]
    frame = render_grasp(g, lib, SimParams.from_config(cfg.sensor))
    seg = _segmenter(cfg.perception).segment(frame)
    truth = rasterize_mask(lib.by_id(g.pattern_id).triangles_mm, frame.mm_per_px, frame.shape_hw,
                           g.x_mm, g.y_mm, g.theta_deg)
    assert seg.reason is None
    assert (seg.mask & truth).sum() / (seg.mask | truth).sum() > 0.85
    assert not (truth & ~seg.window).any()       # the whole pattern lies in the sensing window
    assert seg.window.mean() < 0.95              # and the gel beyond the part's edge does not


def test_the_search_aligns_a_thin_pattern_next_to_the_parts_edge_whatever_its_place():
    """Table I's pattern 1,000,002 (one long triangle) carved 0.7 mm from the cube's edge.

    The reconstruction grows its imprint along one edge by a pixel or two, which puts the centroid
    pose up to 3 px off, on a staircase of plateaus of the loss; a search starting at 0.5 px steps
    stalled there (refused in 13 of 100 Table I grasps at the acceptance 0.049 of its separation).
    """
    import dataclasses

    from tacpat.perception.classify import Scorer, build_index, rank_candidates
    from tacpat.perception.pipeline import index_params, rank_params

    cfg = load_line_config()
    lib = load_library()
    index = build_index(lib.patterns[:40], "edge-search-test", 0.0634, index_params(cfg.perception))
    row = index.rows([1_000_002])[0]
    base = make_grasps("edge", lib, 1, seed=0, shape_hw=(240, 320), mm_per_px=0.0634)[0]
    params = SimParams.from_config(cfg.sensor)
    found, at_truth = [], []
    for k in range(16):
        g = dataclasses.replace(base, pattern_id=1_000_002, x_mm=-2.5 + 5 * k / 15, y_mm=-1.0, theta_deg=0.0,
                                seed=100 + k)
        frame = render_grasp(g, lib, params)
        seg = _segmenter(cfg.perception).segment(frame)
        assert seg.reason is None and not seg.incomplete
        scorer = Scorer(index, seg.mask, seg.window)
        ranked = rank_candidates(index, seg.mask, seg.window, None, rank_params(cfg.perception), scorer=scorer)
        assert ranked[0].row == row
        found.append(ranked[0].loss)
        at_truth.append(scorer.loss(row, g.x_mm, g.y_mm, g.theta_deg))
    # the search reaches the true pose's loss or better, and every grasp is within the acceptance
    # (the old search: 0.085 and 0.077 where the truth scored 0.095 and 0.075, 0.029 against 0.000)
    assert max(f - t for f, t in zip(found, at_truth)) < 0.01, (found, at_truth)
    assert max(found) < 0.049, found
