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
