"""The line end to end on the simulated cell: carve -> grasp the carved mesh -> identify."""

import json

import numpy as np
import pytest

from tacpat import sample_parts
from tacpat.augment.part import CarveSettings, carve, find_placement
from tacpat.config import load_line_config
from tacpat.library import load_library
from tacpat.perception.pipeline import identify_frame
from tacpat.sensor.sim import Contact, SimParams, SimulatedGelSight, T_sensor_part_face_on_gel


@pytest.fixture(scope="module")
def library():
    return load_library()


def test_carved_cube_with_its_top_edge_in_view_is_identified_or_refused(library):
    # The paper's layout: the pattern 1 mm below the cube's top edge, so the sensor (15 mm tall
    # view) sees the edge and, beyond it, no part at all; depth reconstructed from colour.
    config = load_line_config()
    cube = sample_parts.cube()
    params = SimParams.from_config(config.sensor)  # reconstructed depth, as a real sensor gives
    identified = 0
    for pattern_id, pose in ((17, (0.0, 0.0, 0.0)), (503, (-2.2, 0.4, 2.5)), (1094, (2.4, -0.5, -3.0))):
        pattern = library.by_id(pattern_id)
        placement = find_placement(cube, pattern, CarveSettings.from_config(config.augment))
        part = carve(cube, pattern, placement).mesh
        sensor = SimulatedGelSight(params, seed=pattern_id)
        sensor.set_contact(Contact(pattern=pattern, x_mm=pose[0], y_mm=pose[1], theta_deg=pose[2],
                                   part_mesh=part,
                                   T_sensor_part=T_sensor_part_face_on_gel(placement.T_part_pattern, *pose),
                                   press_depth_mm=params.press_depth_mm))
        frame = sensor.capture()
        # Beyond the edge (top rows) the free gel reads below the face: relative, not absolute.
        assert np.median(frame.depth_mm[:3]) < np.median(frame.depth_mm) - 0.1
        result = identify_frame(frame, library, config=config)
        assert result.status == "rejected" or result.pattern_id == pattern_id, result.pattern_id
        if result.identified:
            identified += 1
            assert not result.segmentation.window[:3].any()  # the part's absence is found, not read
            assert abs(result.x_mm - pose[0]) < 0.1 and abs(result.y_mm - pose[1]) < 0.1
            assert abs(result.theta_deg - pose[2]) < 0.5
    assert identified >= 1  # 1 of 3 measured (docs/perception.md, limits: the edge near the border)


def test_demo_runs_the_sample_job_and_never_sends_a_part_to_the_wrong_box(tmp_path):
    # On reconstructed depth (the default, as a real sensor gives) the sample parts' imprints, all
    # with the part's edge in view, are not read yet (docs/perception.md, limits): a part that is
    # not identified goes to the reject bin; none is ever identified as another part, and any
    # identified one lands within 0.2 mm.
    from tacpat.demo import run_demo

    lines = []
    summary = run_demo(tmp_path, seed=1, echo=lines.append)
    assert summary["job"]["augmented"] == 5 and summary["job"]["failed"] == 0
    assert len(summary["grasps"]) == 5
    assert summary["wrong"] == 0  # measured: 0 of 5 identified on this seed, none wrong (limits)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["identified_correctly"] == summary["identified_correctly"]
    assert (tmp_path / "job" / "job_catalog.parquet").is_file()
    errs = [abs(g[k]) for g in summary["grasps"] for k in ("x_error_mm", "y_error_mm")
            if g.get(k) is not None]
    assert not errs or np.max(errs) < 0.2
