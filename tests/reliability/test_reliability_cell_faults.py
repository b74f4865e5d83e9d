"""Faults in the middle of a part, in the simulated cell (`pack_part`, the per-part step of
sort-and-pack): the part is marked with the reason, and the cell either carries on or stops safely.

Faults are injected where a real device would produce them, behind the same interfaces: the robot
backend (a protective stop or a lost RTDE connection during a move raises CellStopped, as
tacpat/cell/ur.py does), the gripper (a Hand-E fault raises DeviceFault), the tactile sensor (a
dropped frame: the driver marks it unusable; a black frame: all zeros). Checked: per-part faults
never raise and name their cause; a part in the gripper goes to the reject bin (never into a box);
CellStopped propagates (the run must stop) with the world on disk saying where the part is, and a
resumed cell finds an unpacked part back on the table, never in a box.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from tacpat.cell import JobContext, PerceptionContext, open_cell, pack_part
from tacpat.cell.jobs import prepare_job
from tacpat.cell.robot import CellStopped, DeviceFault
from tacpat.config import load_line_config
from tacpat.frame import TactileFrame
from tacpat.library import load_library

# The other cases of a kind run in `make reliability` (they take a simulated pick each).
FULL = pytest.mark.skipif(int(os.environ.get("TACPAT_RELIABILITY_KILLS", "3")) < 50,
                          reason="full fault campaign only (make reliability)")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    cfg = load_line_config()
    # Part poses from the world + error (the camera is not what these faults are about; faster).
    cfg = cfg.model_copy(update={"cell": cfg.cell.model_copy(update={
        "detector": cfg.cell.detector.model_copy(update={"source": "truth"})})})
    # These tests are about faults, not perception: the simulator's exact-depth diagnosis mode, so
    # that they do not hang on perception's rate on reconstructed depth (docs/experiments.md).
    sim = cfg.sensor.sim.model_copy(update={"depth_mode": "exact"})
    cfg = cfg.model_copy(update={"sensor": cfg.sensor.model_copy(update={"sim": sim})})
    lib = load_library(cfg.resolve(cfg.library.catalog))
    job_dir = prepare_job(tmp_path_factory.mktemp("faults"), cfg, lib, {"cube": 1})
    return cfg, lib, job_dir, JobContext.from_job_dir(job_dir, lib), PerceptionContext.create(lib, cfg)


def _location(world_dir) -> str:
    return json.loads((world_dir / "world.json").read_text())["parts"][0]["location"]


def _black(frame: TactileFrame) -> TactileFrame:
    return TactileFrame(rgb=np.zeros_like(frame.rgb), depth_mm=np.zeros_like(frame.depth_mm),
                        mm_per_px=frame.mm_per_px, timestamp_s=frame.timestamp_s,
                        sensor_id=frame.sensor_id, background_rgb=frame.background_rgb)


def _dropped(frame: TactileFrame) -> TactileFrame:
    return TactileFrame(rgb=frame.rgb, depth_mm=frame.depth_mm, mm_per_px=frame.mm_per_px,
                        timestamp_s=frame.timestamp_s, sensor_id=frame.sensor_id,
                        unusable_reason="frame dropped (camera read failed 5 times)")


@pytest.mark.parametrize("kind,words", [("black", "not identified"),
                                        pytest.param("dropped", "frame dropped", marks=FULL)])
def test_bad_tactile_frame_sends_the_part_to_the_reject_bin(setup, tmp_path, kind, words):
    cfg, _lib, job_dir, job, perception = setup
    with open_cell(cfg, seed=11, world_dir=tmp_path / "w") as cell:
        cell.load_job(job_dir)
        (det,) = cell.detect()
        real_capture = cell.capture_tactile
        spoil = _black if kind == "black" else _dropped
        cell.capture_tactile = lambda: spoil(real_capture())
        r = pack_part(cell, det, job, perception)
    assert r.status == "rejected" and words in r.reason and not r.inserted, r
    assert r.box == "REJECT" and r.identified_pattern is None
    assert _location(tmp_path / "w") == "REJECT"


def test_gripper_fault_marks_the_part_and_the_cell_carries_on(setup, tmp_path):
    cfg, _lib, job_dir, job, perception = setup
    with open_cell(cfg, seed=12, world_dir=tmp_path / "w") as cell:
        cell.load_job(job_dir)
        (det,) = cell.detect()
        real_close = cell.gripper.close

        def faulty_close():
            raise DeviceFault("Hand-E: gripper fault (gFLT 0x0A: overcurrent)")
        cell.gripper.close = faulty_close
        r = pack_part(cell, det, job, perception)
        assert r.status == "fault" and "gripper fault" in r.reason and not r.inserted
        # The part was between the pads when the gripper faulted: reject bin, never a box.
        assert _location(tmp_path / "w") in ("table", "REJECT")
        cell.gripper.close = real_close                      # fault cleared: the cell carries on
        left = cell.detect()
        if left:
            r2 = pack_part(cell, left[0], job, perception)
            assert r2.status == "inserted", r2.reason
        else:
            assert _location(tmp_path / "w") == "REJECT"
            cell.robot.move_to(cell.home, what="home")       # and the robot still obeys


@pytest.mark.parametrize("when,message", [
    pytest.param("grasp", "UR at sim: grasp: protective stop; clear it on the teach pendant",
                 marks=FULL),
    ("lift", "UR at sim: lift: RTDE connection lost; reconnect and restart the run"),
    pytest.param("above", "UR at sim: above BOX-CUBE: protective stop", marks=FULL),
])
def test_robot_stop_mid_part_stops_the_run_and_the_part_is_never_lost(setup, tmp_path, when, message):
    cfg, _lib, job_dir, job, perception = setup
    with open_cell(cfg, seed=13, world_dir=tmp_path / "w") as cell:
        cell.load_job(job_dir)
        (det,) = cell.detect()
        backend = cell.robot.backend
        real_move = backend.move_to
        moves: list[str] = []

        def move_to(T, speed, accel):
            moves.append(when)
            # Stop at the first move of the given phase (counted from the cell's own sequence).
            phase = {"grasp": 2, "lift": 3, "above": 4}[when]
            if len(moves) == phase:
                raise CellStopped(message)
            return real_move(T, speed, accel)
        backend.move_to = move_to
        with pytest.raises(CellStopped, match="protective stop|connection lost"):
            pack_part(cell, det, job, perception)
    where = _location(tmp_path / "w")
    assert where in ("table", "gripper"), f"a stopped run left the part in {where}"
    with open_cell(cfg, seed=14, world_dir=tmp_path / "w") as cell:  # operator restarts
        assert [d.truth_name for d in cell.detect()] == [job.rows[0]["part"]]
        (det,) = cell.detect()
        r = pack_part(cell, det, job, perception)
    # The restarted run handles the part exactly once: in its box, or in the reject bin when
    # perception does not read it (pattern 0 is one the current segmenter misses, issue 8).
    assert r.status in ("inserted", "rejected"), r.reason
    assert _location(tmp_path / "w") == (r.box if r.inserted else "REJECT")
