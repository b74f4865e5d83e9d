"""The line end to end on the simulated cell: carve -> grasp the carved mesh -> identify."""

import numpy as np
import pytest

from tacpat import sample_parts
from tacpat.augment.part import CarveSettings, carve, find_placement
from tacpat.config import load_line_config
from tacpat.library import load_library
from tacpat.pattern import rasterize_mask
from tacpat.perception.pipeline import _segmenter, identify_frame
from tacpat.sensor.sim import Contact, SimParams, SimulatedGelSight, T_sensor_part_face_on_gel


@pytest.fixture(scope="module")
def library():
    return load_library()


CUBE_POSES = ((1_000_017, (0.0, 0.0, 0.0)), (1_000_503, (-2.2, 0.4, 2.5)), (1_001_094, (2.4, -0.5, -3.0)),
              (1_000_600, (-1.5, 1.5, -2.0)))


@pytest.fixture(scope="module")
def cube_frames(library):
    # The paper's layout: the pattern 1 mm below the cube's top edge, so the sensor (15 mm tall
    # view) sees the edge and, beyond it, no part at all; depth reconstructed from colour.
    config = load_line_config()
    cube = sample_parts.cube()
    params = SimParams.from_config(config.sensor)  # reconstructed depth, as a real sensor gives
    frames = []
    for pattern_id, pose in CUBE_POSES:
        pattern = library.by_id(pattern_id)
        placement = find_placement(cube, pattern, CarveSettings.from_config(config.augment))
        part = carve(cube, pattern, placement).mesh
        sensor = SimulatedGelSight(params, seed=pattern_id)
        sensor.set_contact(Contact(pattern=pattern, x_mm=pose[0], y_mm=pose[1], theta_deg=pose[2],
                                   part_mesh=part,
                                   T_sensor_part=T_sensor_part_face_on_gel(placement.T_part_pattern, *pose),
                                   press_depth_mm=params.press_depth_mm))
        frames.append((pattern_id, pose, sensor.capture()))
    return frames


def test_the_mask_matches_the_imprint_with_the_parts_edge_in_view(library, cube_frames):
    # The colour change along the part's edge is a sharp step; taking the colour's broad trend
    # out with a Gaussian smeared it over a band and raised the contact's noise scale, which cut
    # v1's 503's and 600's masks to IoU 0.61 / 0.54 (every demo part rejected, 2026-12-18).
    seg = _segmenter(load_line_config().perception)
    for pattern_id, pose, frame in cube_frames:
        truth = rasterize_mask(library.by_id(pattern_id).triangles_mm, frame.mm_per_px, frame.shape_hw, *pose)
        s = seg.segment(frame)
        assert s.reason is None, (pattern_id, s.reason)
        iou = (s.mask & truth).sum() / (s.mask | truth).sum()
        assert iou > 0.8, (pattern_id, iou)   # measured 0.91-0.94 (v2)


def test_carved_cube_with_its_top_edge_in_view_is_identified_or_refused(library, cube_frames):
    config = load_line_config()
    identified = 0
    for pattern_id, pose, frame in cube_frames:
        # Beyond the edge (top rows) the free gel reads below the face: relative, not absolute.
        assert np.median(frame.depth_mm[:3]) < np.median(frame.depth_mm) - 0.1
        result = identify_frame(frame, library, config=config)
        assert result.status == "rejected" or result.pattern_id == pattern_id, result.pattern_id
        if result.identified:
            identified += 1
            # The part's absence is found, not read: beyond the edge is not sensing window (with
            # one colour table for the whole gel a strip of 45 of 320 columns stayed window on
            # 1,001,094; with the position-dependent tables none does).
            assert not result.segmentation.window[:3].any()
            assert abs(result.x_mm - pose[0]) < 0.1 and abs(result.y_mm - pose[1]) < 0.1
            # With the part's edge 1 mm above the pattern the outline is less sharp than in the
            # default campaign (theta p95 0.33 deg): measured up to 0.46 deg (v2's 1,001,094); a
            # registration that locks onto the edge is refused ("registration disagrees").
            assert abs(result.theta_deg - pose[2]) < 1.0
    assert identified >= 3  # 4 of 4 measured on v2 (v1's 17, 503, 1094, 600: 2 of 4)
