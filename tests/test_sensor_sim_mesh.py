"""Mesh contacts: the simulator ray casts a carved part and agrees with the pattern geometry path."""

import numpy as np
import pytest
import trimesh
from test_sensor_sim import PRESS_MM, L, _iou, _recess

from tacpat.errors import TacpatError
from tacpat.geometry import pattern_solid
from tacpat.pattern import Pattern
from tacpat.sensor.sim import Contact, SimParams, SimulatedGelSight, render_pattern_press

PARAMS = SimParams()
# The part's face (part z = 0, z out of the part) turned towards the camera: 180 deg about x.
T_SENSOR_PART = np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def carved_box():
    box = trimesh.creation.box((30.0, 30.0, 10.0))
    box.apply_translation((0.0, 0.0, -5.0))      # face at z = 0, the body below it
    part = trimesh.boolean.difference([box, pattern_solid(L)], engine="manifold")
    assert part.is_watertight
    return part


def test_mesh_contact_matches_the_pattern_path_as_the_gel_sees_the_face(carved_box):
    sensor = SimulatedGelSight(PARAMS, seed=0)
    sensor.set_contact(Contact(pattern=L, part_mesh=carved_box, T_sensor_part=T_SENSOR_PART,
                               press_depth_mm=PRESS_MM))
    f = sensor.capture()
    assert f.usable and f.depth_mm.max() == pytest.approx(PRESS_MM, abs=1e-5)
    # Turning the face towards the camera flips the part's y: the gel sees the pattern mirrored
    # in y against the 2D pose convention of tacpat.frames (see docs/sensor_sim.md).
    mirrored = Pattern(L.pattern_id, L.triangles_mm * np.array([1.0, -1.0]), L.depth_mm)
    as_seen = render_pattern_press(mirrored, params=PARAMS, noise_scale=0.0)
    assert np.abs(as_seen.depth_mm - f.depth_mm).mean() < 0.003  # mesh edges hold per pixel
    assert _iou(_recess(as_seen), _recess(f)) > 0.85
    unmirrored = render_pattern_press(L, params=PARAMS, noise_scale=0.0)
    assert _iou(_recess(unmirrored), _recess(f)) < 0.5


def test_mesh_pose_alone_sets_the_indentation_without_press_depth(carved_box):
    T = T_SENSOR_PART.copy()
    T[2, 3] = -0.3                               # the face 0.3 mm into the gel
    sensor = SimulatedGelSight(PARAMS, seed=0)
    sensor.set_contact(Contact(part_mesh=carved_box, T_sensor_part=T))
    f = sensor.capture()
    assert f.depth_mm.max() == pytest.approx(0.3, abs=1e-4) and f.truth is None
    T[2, 3] = 0.2                                # 0.2 mm short of the gel: nothing touches
    sensor.set_contact(Contact(part_mesh=carved_box, T_sensor_part=T))
    assert not sensor.capture().usable


def test_mesh_contact_needs_a_pose_and_a_mesh(carved_box):
    sensor = SimulatedGelSight(PARAMS, seed=0)
    sensor.set_contact(Contact(part_mesh=carved_box))
    with pytest.raises(TacpatError, match="T_sensor_part"):
        sensor.capture()
    sensor.set_contact(Contact(part_mesh=carved_box, T_sensor_part=np.eye(3)))
    with pytest.raises(TacpatError, match="4x4"):
        sensor.capture()
    sensor.set_contact(Contact(part_mesh="not a mesh", T_sensor_part=np.eye(4)))
    with pytest.raises(TacpatError, match="triangle mesh"):
        sensor.capture()


def test_mesh_edge_of_the_part_in_view(carved_box):
    # the box's edge (part x = +15 mm) 2 mm right of the sensor centre: the face presses the gel up
    # to it, beyond it the gel is only dragged along a little and soon not at all
    T = T_SENSOR_PART.copy()
    T[0, 3] = -13.0
    sensor = SimulatedGelSight(PARAMS, seed=0)
    sensor.set_contact(Contact(part_mesh=carved_box, T_sensor_part=T, press_depth_mm=PRESS_MM))
    f = sensor.capture()
    edge_u = 159.5 + 2.0 / PARAMS.mm_per_px
    row = f.depth_mm[120]
    u = np.arange(320)
    assert np.allclose(row[(u > edge_u - 100) & (u < edge_u - 2)], PRESS_MM, atol=1e-3)
    beyond = row[u > edge_u + 1]
    mm1 = int(1.0 / PARAMS.mm_per_px)
    assert (np.diff(beyond) <= 1e-6).all() and beyond[0] < 0.9 * PRESS_MM and beyond[mm1] < 0.4 * PRESS_MM
    assert (row[u > edge_u + 5.0 / PARAMS.mm_per_px] == 0).all()


def test_face_on_gel_pose_places_a_carved_part_at_a_pattern_pose():
    # a cube carved on its +x face, the pattern frame placed there by a rotation: pressed face-on
    # at a pose, the imprint is the y-mirrored pattern at that pose (a face seen from outside)
    from tacpat.sensor.sim import T_sensor_part_face_on_gel

    box = trimesh.creation.box((40.0, 40.0, 40.0))
    T_part_pattern = np.array([[0.0, 0.0, 1.0, 20.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0],
                               [0.0, 0.0, 0.0, 1.0]])  # pattern x = part y, y = part z, z = part x
    cutter = pattern_solid(L).apply_transform(T_part_pattern)
    part = trimesh.boolean.difference([box, cutter], engine="manifold")
    pose = (1.2, -0.7, 35.0)
    sensor = SimulatedGelSight(PARAMS, seed=0)
    sensor.set_contact(Contact(pattern=L, x_mm=pose[0], y_mm=pose[1], theta_deg=pose[2], part_mesh=part,
                               T_sensor_part=T_sensor_part_face_on_gel(T_part_pattern, *pose),
                               press_depth_mm=PRESS_MM))
    f = sensor.capture()
    mirrored = Pattern(L.pattern_id, L.triangles_mm * np.array([1.0, -1.0]), L.depth_mm)
    as_seen = render_pattern_press(mirrored, *pose, params=PARAMS, noise_scale=0.0)
    assert _iou(_recess(as_seen), _recess(f)) > 0.85
    assert np.abs(as_seen.depth_mm - f.depth_mm).mean() < 0.003
