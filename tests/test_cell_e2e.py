"""The simulated cell end to end: pick, feel, identify, refine, insert; the Y sign; rejects; resume."""

import dataclasses
import json

import numpy as np
import pytest

from tacpat.cell import JobContext, PerceptionContext, open_cell, pack_part
from tacpat.cell.jobs import prepare_job
from tacpat.cell.mounting import T_tool_part_from_imprint, paper_y_ref_mm
from tacpat.cell.pack import nominal_grasp, resolve_symmetry
from tacpat.cell.transforms import inv, rot_z, translation
from tacpat.config import load_line_config
from tacpat.library import load_library
from tacpat.perception.pipeline import identify_frame


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    cfg = load_line_config()
    lib = load_library(cfg.resolve(cfg.library.catalog))
    job_dir = prepare_job(tmp_path_factory.mktemp("cell"), cfg, lib, {"cube": 1})
    return cfg, lib, job_dir, JobContext.from_job_dir(job_dir, lib), PerceptionContext.create(lib, cfg)


def _with_cell(cfg, **cell_updates):
    return cfg.model_copy(update={"cell": cfg.cell.model_copy(update=cell_updates)})


def test_one_part_picked_identified_and_inserted_into_its_box(setup, tmp_path):
    cfg, _lib, job_dir, job, perception = setup
    events = []
    with open_cell(cfg, seed=3, world_dir=tmp_path / "world") as cell:
        assert cell.cell_id == cfg.cell.id
        assert cell.load_job(job_dir) == 1
        (det,) = cell.detect()
        r = pack_part(cell, det, job, perception, events=lambda s, i: events.append(s))
    assert r.status == "inserted" and r.inserted and r.box == "BOX-CUBE", r.reason
    assert r.identified_pattern == r.expected_pattern == job.rows[0]["pattern_id"]
    assert r.part == job.rows[0]["part"]
    assert {"pick", "tactile", "identify", "move", "insert"} <= set(r.durations_ms)
    assert [s for s in events if s != "done"] == ["pick", "tactile", "identify", "move", "insert"]
    for key in ("T_base_part_camera", "T_gripper_part_estimated", "T_gripper_part_true", "T_base_tool_place"):
        assert r.poses[key].shape == (4, 4)
    # the estimate is what the tactile refinement is for: at the pattern, sub-0.1 mm where the
    # camera was off by millimetres; the in-plane angle within a degree
    c = np.asarray(job.rows[0]["T_part_pattern"]).reshape(4, 4)[:, 3]
    T_true, T_est = r.poses["T_gripper_part_true"], r.poses["T_gripper_part_estimated"]
    assert np.abs((T_true @ c - T_est @ c)[:3]).max() < 0.1
    d = T_true[:3, :3] @ T_est[:3, :3].T
    assert np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))) < 1.0
    assert r.frame is not None and r.frame.truth.pattern_id == r.expected_pattern
    # the world on disk says the part is in its box; a resumed cell finds an empty table
    world = json.loads((tmp_path / "world" / "world.json").read_text())
    assert world["parts"][0]["location"] == "BOX-CUBE"
    with open_cell(cfg, seed=4, world_dir=tmp_path / "world") as cell:
        assert cell.load_job(job_dir) == 0
        assert cell.detect() == []


@pytest.mark.parametrize("finger", ["-x", "+x"])
def test_the_sign_of_the_papers_y_end_to_end(setup, finger):
    """Gripper displaced by +2 mm along the paper's Y -> the imprint moves by -2 mm along the
    paper's Y (sensor x = +Y on the -x finger, -Y on the +x finger) -> Y_ref = +2 mm, as in Table II."""
    cfg, lib, job_dir, job, perception = setup
    cfg = _with_cell(cfg, sensor_mount=cfg.cell.sensor_mount.model_copy(update={"finger": finger}))
    mount = cfg.cell.sensor_mount
    with open_cell(cfg, seed=1) as cell:
        cell.load_job(job_dir)
        part = cell.world.parts[0]
        model = job.models[part.model]
        T0 = translation(400.0, -100.0, 0.0) @ rot_z(10.0)
        cell.place_on_table(part.name, T0)
        grip = cell.pick(T0 @ nominal_grasp(model, mount) @ translation(0.0, 2.0, 0.0))
        frame = cell.capture_tactile()
        T_true = cell.T_tool_part_true
    ident = identify_frame(frame, lib, candidates=job.candidates, config=cfg, index=perception.index)
    assert ident.identified and ident.pattern_id == part.pattern_id
    image_sign = 1.0 if finger == "-x" else -1.0
    assert ident.x_mm == pytest.approx(-2.0 * image_sign, abs=0.15)   # what the camera sees
    T_part_pattern = np.asarray(part.T_part_pattern).reshape(4, 4)
    T_nom = inv(nominal_grasp(model, mount))
    T_est = T_tool_part_from_imprint(mount, T_part_pattern, grip.width_mm, ident.x_mm, ident.y_mm, ident.theta_deg)
    assert paper_y_ref_mm(T_nom, T_est, T_part_pattern) == pytest.approx(2.0, abs=0.1)
    assert paper_y_ref_mm(T_nom, T_est, T_part_pattern) == pytest.approx(
        paper_y_ref_mm(T_nom, T_true, T_part_pattern), abs=0.05)


def test_a_place_outside_the_workspace_goes_to_the_reject_bin(setup, tmp_path):
    cfg, _lib, job_dir, job, perception = setup
    boxes = [b.model_copy(update={"position_mm": (900.0, 150.0, 40.0)}) if b.id == "BOX-CUBE" else b
             for b in cfg.cell.boxes]
    cfg = _with_cell(cfg, boxes=boxes)
    with open_cell(cfg, seed=2, world_dir=tmp_path / "w") as cell:
        cell.load_job(job_dir)
        (det,) = cell.detect()
        r = pack_part(cell, det, job, perception)
        assert r.status == "rejected" and r.box == "REJECT"
        assert "refused" in r.reason and "outside the workspace [150.0, 650.0]" in r.reason
        assert cell.world.parts[0].location == "REJECT"
        assert all(cell.robot.check(T) is None for T in [cell.robot.read_pose()])


def test_an_implausible_correction_is_refused(setup):
    cfg, _lib, job_dir, job, perception = setup
    cfg = _with_cell(cfg, max_correction_mm=0.05)
    with open_cell(cfg, seed=5) as cell:
        cell.load_job(job_dir)
        (det,) = cell.detect()
        r = pack_part(cell, det, job, perception)
    assert r.status == "rejected" and "implausible correction" in r.reason and r.box == "REJECT"


def test_per_part_faults_do_not_raise(setup):
    cfg, _lib, job_dir, job, perception = setup
    with open_cell(cfg, seed=6) as cell:
        cell.load_job(job_dir)
        (det,) = cell.detect()
        far = dataclasses.replace(det, T_base_part=translation(60.0, 0.0, 0.0) @ det.T_base_part)
        r = pack_part(cell, far, job, perception)
        assert r.status == "fault" and "grasp" in r.reason
        assert cell.world.parts[0].location == "table"        # still there, for another try
        unknown = dataclasses.replace(det, model="teapot")
        r = pack_part(cell, unknown, job, perception)
        assert r.status == "fault" and "teapot" in r.reason


def test_a_part_in_the_gripper_when_the_run_died_is_back_on_the_table(setup, tmp_path):
    cfg, _lib, job_dir, job, _perception = setup
    with open_cell(cfg, seed=7, world_dir=tmp_path / "w") as cell:
        cell.load_job(job_dir)
        (det,) = cell.detect()
        T_part = resolve_symmetry(det.T_base_part, det.yaw_symmetry_deg)     # the camera's cube: 90 deg
        cell.pick(T_part @ nominal_grasp(job.models[det.model], cfg.cell.sensor_mount))
        assert json.loads((tmp_path / "w" / "world.json").read_text())["parts"][0]["location"] == "gripper"
        # killed here: no place, no close
    with open_cell(cfg, seed=8, world_dir=tmp_path / "w") as cell:
        assert [d.truth_name for d in cell.detect()] == [job.rows[0]["part"]]


def test_a_sensor_read_error_is_a_fault_and_the_part_goes_to_the_reject_bin(setup):
    from tacpat.errors import TacpatError

    cfg, _lib, job_dir, job, perception = setup
    with open_cell(cfg, seed=9) as cell:
        cell.load_job(job_dir)
        (det,) = cell.detect()

        def broken():
            raise TacpatError("GelSight Mini: 5 failed reads in a row")
        cell.sensor.capture = broken
        r = pack_part(cell, det, job, perception)
        assert r.status == "fault" and "failed reads" in r.reason
        assert cell.world.parts[0].location == "REJECT" and cell.held is None
