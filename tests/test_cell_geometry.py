"""Grasp physics and insertion geometry of the simulated cell."""

import numpy as np
import pytest

from tacpat import sample_parts
from tacpat.cell.grasp import close_on_part, hull_points
from tacpat.cell.insertion import check_insertion, part_manifold
from tacpat.cell.transforms import rot_x, rot_z, translation
from tacpat.config import BoxConfig, GraspSimConfig, HoleConfig

CUBE = sample_parts.cube()
# the engraved face of the sample cube is its -y side: the pattern frame's z points into the part (+y)
T_PART_PATTERN = np.array([[1, 0, 0, 0], [0, 0, 1, -15.1], [0, -1, 0, 27.0], [0, 0, 0, 1]], float)


def _box(**kw):
    base = {"id": "B", "part": "cube", "hole": HoleConfig(shape="rect", size_mm=(31.6, 31.6)), "depth_mm": 20.0,
                "chamfer_mm": 0.0, "position_mm": (0.0, 0.0, 0.0)}
    return BoxConfig(**{**base, **kw})


def _grasp(dx, dy, yaw, pivot="contact_corner", residual=0.0):
    # tool x (closing axis) along part +y, so the -x finger (sensor) faces the engraved -y face
    T_part = translation(400, 0, 0)
    T_tool = T_part @ translation(dx, dy, 27.0) @ rot_z(90 + yaw) @ rot_x(180)
    cfg = GraspSimConfig(squaring_pivot=pivot, residual_rotation_deg=residual)
    return close_on_part(T_tool, T_part, hull_points(CUBE.vertices), T_PART_PATTERN, "-x", 50.0, cfg,
                         np.random.default_rng(0)), T_tool, T_part


def test_closing_centres_and_squares_the_part_and_keeps_the_offset_along_the_pads():
    res, _, _ = _grasp(1.3, 0.0, 0.0, pivot="centre")
    assert res.ok and res.width_mm == pytest.approx(30.2)
    T = res.T_tool_part
    assert T[0, 3] == pytest.approx(0.0, abs=1e-9)            # centred on the closing axis
    # part +y (into the engraved face) along tool +x: squared
    np.testing.assert_allclose(T[:3, :3] @ [0, 1, 0], [1, 0, 0], atol=1e-9)
    # the grasp was 1.3 mm off along part x = the pads: the part stays 1.3 mm off along tool y
    res2, _, _ = _grasp(0.0, 0.0, 0.0, pivot="centre")
    assert abs(T[1, 3] - res2.T_tool_part[1, 3]) == pytest.approx(1.3, abs=1e-9)


def test_squaring_about_the_first_contact_shifts_the_part_along_the_pads():
    res_c, _, _ = _grasp(0.0, 1.0, 3.0, pivot="centre")
    res_k, _, _ = _grasp(0.0, 1.0, 3.0, pivot="contact_corner")
    np.testing.assert_allclose(res_k.T_tool_part[:3, :3], res_c.T_tool_part[:3, :3], atol=1e-9)
    shift = res_k.T_tool_part[1, 3] - res_c.T_tool_part[1, 3]
    # a 30.2 mm square turned 3 deg about a corner: the centre moves ~ half width x angle
    assert abs(shift) == pytest.approx(15.1 * (1 - np.cos(np.radians(3)) + np.sin(np.radians(3))), rel=0.05)


def test_grasps_that_cannot_work_say_why():
    res, _, _ = _grasp(0.0, 0.0, 30.0)
    assert not res.ok and "cannot square" in res.reason
    res, _, _ = _grasp(0.0, 12.0, 0.0)                    # a pad lands on the cube
    assert not res.ok and "pad lands on the part" in res.reason


def test_a_part_that_fits_and_one_that_does_not():
    m = part_manifold(CUBE)
    assert check_insertion(m, np.eye(4), _box()).inserted
    ok = check_insertion(m, translation(0.69, 0, 0), _box())
    bad = check_insertion(m, translation(0.71, 0, 0), _box())
    assert ok.inserted and ok.margin_mm == pytest.approx(0.01, abs=1e-3)
    assert not bad.inserted and bad.margin_mm == pytest.approx(-0.01, abs=1e-3) and "sticks out" in bad.reason
    tight = _box(hole=HoleConfig(shape="rect", size_mm=(30.7, 30.7)))
    assert check_insertion(m, translation(0.2, 0.2, 0), tight).inserted
    assert not check_insertion(m, translation(0.3, 0, 0), tight).inserted
    # a turned cube needs more room: 2 deg takes 0.53 mm of the 1.4 mm clearance
    assert check_insertion(m, rot_z(2.0), _box()).margin_mm == pytest.approx(15.8 - 15.1 * (np.cos(np.radians(2)) + np.sin(np.radians(2))), abs=2e-3)
    # a tilted cube's lowest 20 mm: tilt alone can make it miss the tight hole
    assert not check_insertion(m, rot_x(1.5), tight).inserted


def test_the_chamfer_captures_a_small_offset_but_not_a_part_too_big():
    m = part_manifold(CUBE)
    plain = _box()
    chamfered = _box(chamfer_mm=0.8)
    T = translation(1.2, 0, 0)                             # 0.5 mm past the plain hole's edge
    assert not check_insertion(m, T, plain).inserted
    guided = check_insertion(m, T, chamfered)
    assert guided.inserted and "chamfer" in guided.reason and guided.shift_mm == pytest.approx(0.8, abs=1e-6)
    assert not check_insertion(m, translation(1.6, 0, 0), chamfered).inserted   # beyond the mouth
    small = _box(hole=HoleConfig(shape="rect", size_mm=(30.0, 30.0)), chamfer_mm=2.0)
    assert not check_insertion(m, np.eye(4), small).inserted                   # never fits


def test_circle_and_polygon_holes():
    cyl = part_manifold(sample_parts.cylinder())          # D30.2 with a 0.6 mm flat
    circle = _box(part="cylinder", hole=HoleConfig(shape="circle", diameter_mm=31.5))
    assert check_insertion(cyl, translation(0.6, 0, 0), circle).inserted
    assert not check_insertion(cyl, translation(0.7, 0, 0), circle).inserted
    square = [(-15.8, -15.8), (15.8, -15.8), (15.8, 15.8), (-15.8, 15.8)]
    poly = _box(hole=HoleConfig(shape="polygon", points_mm=square))
    m = part_manifold(CUBE)
    assert check_insertion(m, translation(0.6, 0, 0), poly).inserted
    assert not check_insertion(m, translation(0.8, 0, 0), poly).inserted


def test_carved_part_is_checked_with_its_real_mesh():
    # the stairs: 46.2 x 20.3 into 48.5 x 22.3; turned 90 deg it does not go in
    stairs = part_manifold(sample_parts.stairs())
    box = _box(part="stairs", hole=HoleConfig(shape="rect", size_mm=(48.5, 22.3)), depth_mm=8.0)
    assert check_insertion(stairs, translation(1.1, 0.9, 0), box).inserted
    assert not check_insertion(stairs, rot_z(90), box).inserted
