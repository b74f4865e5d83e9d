"""The line end to end on the simulated cell: carve -> grasp the carved mesh -> identify."""

import json
from dataclasses import replace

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


@pytest.mark.parametrize("pattern_id, pose", [(17, (0.0, 0.0, 0.0)), (503, (-2.2, 0.4, 2.5)),
                                              (1094, (2.4, -0.5, -3.0))])
def test_carved_cube_with_its_top_edge_in_view_is_identified(library, pattern_id, pose):
    # The paper's layout: the pattern 1 mm below the cube's top edge, so the sensor (15 mm tall
    # view) sees the edge and, beyond it, no part at all.
    config = load_line_config()
    pattern = library.by_id(pattern_id)
    cube = sample_parts.cube()
    placement = find_placement(cube, pattern, CarveSettings.from_config(config.augment))
    part = carve(cube, pattern, placement).mesh
    # exact indentation (diagnosis mode): the segmenter still reads absolute depth (issue 8)
    params = replace(SimParams.from_config(config.sensor), depth_mode="exact")
    sensor = SimulatedGelSight(params, seed=pattern_id)
    sensor.set_contact(Contact(pattern=pattern, x_mm=pose[0], y_mm=pose[1], theta_deg=pose[2],
                               part_mesh=part,
                               T_sensor_part=T_sensor_part_face_on_gel(placement.T_part_pattern, *pose),
                               press_depth_mm=params.press_depth_mm))
    frame = sensor.capture()
    assert (frame.depth_mm[:3] < 0.02).all()  # beyond the edge (top rows) the part is absent
    result = identify_frame(frame, library, config=config)
    assert result.status == "identified", result.reason
    assert result.pattern_id == pattern_id
    assert abs(result.x_mm - pose[0]) < 0.1 and abs(result.y_mm - pose[1]) < 0.1
    assert abs(result.theta_deg - pose[2]) < 0.5


def test_demo_runs_the_sample_job_and_sends_every_part_to_its_box(tmp_path):
    from tacpat.demo import run_demo

    lines = []
    # exact indentation (diagnosis mode): the segmenter still reads absolute depth (issue 8)
    config = load_line_config()
    sim = config.sensor.sim.model_copy(update={"depth_mode": "exact"})
    config = config.model_copy(update={"sensor": config.sensor.model_copy(update={"sim": sim})})
    summary = run_demo(tmp_path, seed=1, echo=lines.append, config=config)
    assert summary["job"]["augmented"] == 5 and summary["job"]["failed"] == 0
    assert summary["wrong"] == 0
    assert summary["identified_correctly"] == len(summary["grasps"]) == 5
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["identified_correctly"] == 5
    assert (tmp_path / "job" / "job_catalog.parquet").is_file()
    errs = [abs(g["x_error_mm"]) for g in summary["grasps"]] + [abs(g["y_error_mm"]) for g in summary["grasps"]]
    assert np.max(errs) < 0.2
    assert any("BOX-CUBE" in line for line in lines)
