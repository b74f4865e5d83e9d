"""The cell section of line_config.yaml: validated, errors name the key."""

import pytest

from tacpat.config import load_line_config
from tacpat.errors import TacpatError


def _load(tmp_path, text):
    p = tmp_path / "line.yaml"
    p.write_text(text)
    return load_line_config(p)


def test_project_cell_model_loads():
    c = load_line_config().cell
    assert c.robot == "sim" and c.gripper == "sim" and c.sensor_mount.finger == "-x"
    holes = {b.id: b.hole for b in c.boxes}
    assert holes["BOX-CUBE"].size_mm == (31.6, 31.6) and holes["BOX-CUBE-TIGHT"].size_mm == (30.7, 30.7)
    assert holes["BOX-CYLINDER"].diameter_mm == 31.5 and holes["BOX-STAIRS"].size_mm == (48.5, 22.3)
    assert c.box("BOX-VANE").part == "vane"


@pytest.mark.parametrize("text, key", [
    ("cell:\n  robot: kuka\n", "cell.robot"),
    ("cell:\n  sensor_mount:\n    finger: '+z'\n", "cell.sensor_mount.finger"),
    ("cell:\n  workspace:\n    x_range_mm: [500, 100]\n", "cell.workspace"),
    ("cell:\n  boxes:\n    - {id: B, part: cube, hole: {shape: rect}, position_mm: [0, 0, 0]}\n", "cell.boxes.0.hole"),
    ("cell:\n  boxes:\n    - {id: B, part: cube, hole: {shape: rect, size_mm: [1, 1]}, position_mm: [0, 0, 0], colour: red}\n",
     "cell.boxes.0.colour"),
    ("cell:\n  max_correction_mm: -1\n", "cell.max_correction_mm"),
    ("cell:\n  grasp_sim:\n    squaring_pivot: edge\n", "cell.grasp_sim.squaring_pivot"),
])
def test_bad_cell_keys_are_named(tmp_path, text, key):
    with pytest.raises(TacpatError, match=key.replace(".", r"\.")):
        _load(tmp_path, text)


def test_duplicate_boxes_and_a_real_robot_in_a_simulated_cell_are_refused(tmp_path):
    box = "{id: B, part: cube, hole: {shape: circle, diameter_mm: 31.5}, position_mm: [0, 0, 0]}"
    with pytest.raises(TacpatError, match="duplicate box id"):
        _load(tmp_path, f"cell:\n  boxes:\n    - {box}\n    - {box}\n")
    with pytest.raises(TacpatError, match="need backend: real"):
        _load(tmp_path, "cell:\n  robot: ur_rtde\n")
    assert _load(tmp_path, "cell:\n  backend: real\n  robot: ur_rtde\n  gripper: hand_e\n").cell.robot == "ur_rtde"
