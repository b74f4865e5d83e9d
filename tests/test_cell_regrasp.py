"""The second grasp: a part read too far off the gel's centre is put back and grasped again centred.

A cut imprint (refused "pattern incomplete", or read with a correction beyond the cell's limit)
used to send a good part to the reject bin; with ``cell.regrasp`` the cell puts it back, grasps it
again centred on the imprint's best guess and reads it again (docs/cell.md, "Re-grasp").
"""

import dataclasses

import numpy as np
import pytest
from test_cell_e2e import _with_cell, cell_setup

from tacpat.cell import open_cell, pack_part
from tacpat.cell.mounting import tool_offset_of_image_point_mm
from tacpat.cell.pack import nominal_grasp, regrasp_aim_mm, resolve_symmetry
from tacpat.cell.transforms import translation
from tacpat.config import load_line_config
from tacpat.perception.pipeline import Identification

OFF_MM = 10.0  # the camera's error along the paper's Y: the imprint runs ~10 mm off the gel's centre


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return cell_setup(tmp_path_factory.mktemp("regrasp"), {"cube": 2})


def _off(det, job, cfg, mm=OFF_MM):
    """The detection moved ``mm`` along the planned grasp's y (the paper's Y): a camera that far off."""
    T_part = resolve_symmetry(det.T_base_part, det.yaw_symmetry_deg, cfg.cell.detector.layout_yaw_deg,
                              cfg.cell.grasp_sim.max_yaw_deg)
    y_base = (T_part @ nominal_grasp(job.models[det.model], cfg.cell.sensor_mount))[:3, 1]
    return dataclasses.replace(det, T_base_part=translation(*(mm * y_base)) @ det.T_base_part)


@pytest.mark.parametrize("finger", ["-x", "+x"])
def test_an_image_point_maps_to_the_tool_move_that_centres_it(finger):
    mount = load_line_config().cell.sensor_mount.model_copy(update={"finger": finger})
    along_pads = 1.0 if finger == "-x" else -1.0      # image columns: +Y on the -x finger
    assert tool_offset_of_image_point_mm(mount, 3.0, 0.0) == pytest.approx([0.0, 3.0 * along_pads, 0.0])
    assert tool_offset_of_image_point_mm(mount, 0.0, 2.0) == pytest.approx([0.0, 0.0, 2.0])  # rows: down


def test_a_part_grasped_far_off_centre_is_grasped_again_and_packed(setup):
    cfg, _lib, job_dir, job, perception = setup
    once = _with_cell(cfg, regrasp=cfg.cell.regrasp.model_copy(update={"max_regrasps": 0}))
    outcomes, events = {}, []
    for name, c in (("once", once), ("again", cfg)):
        with open_cell(c, seed=4) as cell:
            cell.load_job(job_dir)
            outcomes[name] = [pack_part(cell, _off(d, job, c), job, perception,
                                        events=lambda s, i, n=name: events.append((n, s)))
                              for d in cell.detect()]
            locations = {p.name: p.location for p in cell.world.parts}
    # one grasp: every part to the reject bin (cut imprint, or a correction beyond the limit)
    assert all(r.status == "rejected" and r.regrasps == 0 for r in outcomes["once"])
    assert all(("incomplete" in r.reason or "implausible correction" in r.reason) for r in outcomes["once"])
    # a second grasp centred on the imprint: each read again, near the centre, and packed
    for r in outcomes["again"]:
        assert r.regrasps == 1 and r.regrasp_reason
        assert r.status == "inserted" and r.identified_pattern == r.expected_pattern, r.reason
        assert abs(r.y_ref_mm) < 1.0           # the second grasp was centred (the first ~10 mm off)
    assert events.count(("again", "regrasp")) == len(outcomes["again"])
    assert ("once", "regrasp") not in events
    assert all(loc.startswith("BOX-") for loc in locations.values())


def test_a_second_grasp_aims_at_the_cut_imprint_only():
    from tacpat.perception.segment import Segmentation

    frame = dataclasses.make_dataclass("F", ["shape_hw", "mm_per_px"])((240, 320), 0.05)
    mask = np.zeros((240, 320), bool)
    mask[100:140, 300:320] = True               # an imprint running off the right edge
    seg = Segmentation(mask=mask, window=np.ones_like(mask), reason=None, incomplete=True)

    def refused(**kw):
        return Identification("rejected", "pattern incomplete: ...", None, 0.2, 0.0, **kw)
    # at the best candidate's aligned pose when there is one, else at the visible imprint's centroid
    assert regrasp_aim_mm(refused(incomplete=True, iou_pose=(8.1, -0.4, 3.0)), frame) == (8.1, -0.4)
    x_mm, y_mm = regrasp_aim_mm(refused(incomplete=True, segmentation=seg), frame)
    assert x_mm == pytest.approx((309.5 - 159.5) * 0.05) and y_mm == pytest.approx((119.5 - 119.5) * 0.05)
    # an imprint inside the view, or a read that identified the part: a second grasp cannot help
    assert regrasp_aim_mm(refused(incomplete=False, iou_pose=(1.0, 0.0, 0.0)), frame) is None
    assert regrasp_aim_mm(Identification("identified", None, 7, 0.01, 0.3, 1.0, 0.0, 0.0,
                                         incomplete=True), frame) is None


def test_a_part_put_back_stands_on_the_table_where_the_tool_left_it(setup):
    cfg, _lib, job_dir, job, _perception = setup
    with open_cell(cfg, seed=5) as cell:
        cell.load_job(job_dir)
        part = cell.world.parts[0]
        model = job.models[part.model]
        T_grasp = part.pose @ nominal_grasp(model, cfg.cell.sensor_mount) @ translation(0.0, 3.0, 0.0)
        cell.pick(T_grasp)
        T_held = cell.robot.read_pose() @ cell.T_tool_part_true
        cell.put_back(T_grasp)
        assert cell.held is None and part.location == "table"
        T = part.pose
        assert T[:2, 3] == pytest.approx(T_held[:2, 3], abs=0.1)               # where the tool left it
        assert T[2, 3] == pytest.approx(cfg.cell.table.height_mm - cell.geometry(part.stl).z_min_mm)
        assert abs(T[2, 2]) == pytest.approx(1.0)                              # upright again, flat
        assert cell.robot.check(cell.robot.read_pose()) is None
        cell.pick(T_grasp)                                                     # and it can be grasped again
        assert cell.held == part.name


def test_a_regrasp_too_far_is_not_tried(setup):
    cfg, _lib, job_dir, job, perception = setup
    cfg = _with_cell(cfg, regrasp=cfg.cell.regrasp.model_copy(update={"max_shift_mm": 2.0}))
    with open_cell(cfg, seed=4) as cell:
        cell.load_job(job_dir)
        results = [pack_part(cell, _off(d, job, cfg), job, perception) for d in cell.detect()]
    for r in results:
        assert r.status == "rejected" and r.regrasps == 0
        assert "no re-grasp: it would shift" in r.reason and "cell.regrasp.max_shift_mm 2.0" in r.reason


def test_two_grasps_that_read_different_patterns_send_the_part_to_the_reject_bin(setup, monkeypatch):
    """The first read's pattern, far off centre, and the second's must agree: else neither is trusted."""
    from tacpat.perception import pipeline

    cfg, _lib, job_dir, job, perception = setup
    first, other = job.candidates[0], job.candidates[1]
    reads = iter([Identification("identified", None, first, 0.01, 0.3, 7.5, 0.0, 0.0),
                  Identification("identified", None, other, 0.01, 0.3, 0.0, 0.0, 0.0)])
    monkeypatch.setattr(pipeline, "identify_frame", lambda *a, **k: next(reads))
    with open_cell(cfg, seed=6) as cell:
        cell.load_job(job_dir)
        det = next(d for d in cell.detect() if d.model == "cube")
        r = pack_part(cell, det, job, perception)
        assert r.status == "rejected" and r.regrasps == 1 and "implausible correction" in r.regrasp_reason
        assert r.reason == f"the grasps read different patterns {sorted([first, other])}"
        assert cell.world.part(det.truth_name).location == "REJECT"
    assert np.isfinite(r.y_ref_mm)
