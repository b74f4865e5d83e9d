"""Mesh contacts: the simulator ray casts a carved part and agrees with the pattern geometry path."""

import cv2
import numpy as np
import pytest
import trimesh
from test_sensor_sim import PRESS_MM, L, _iou, _recess

from tacpat.errors import TacpatError
from tacpat.geometry import pattern_solid
from tacpat.pattern import Pattern
from tacpat.sensor.sim import Contact, SimParams, SimulatedGelSight, render_pattern_press

PARAMS = SimParams()
# The part frame is the pattern frame (tacpat.coordinates: z into the part), and the face lies on the gel.
T_SENSOR_PART = np.eye(4)


@pytest.fixture(scope="module")
def carved_box():
    box = trimesh.creation.box((30.0, 30.0, 10.0))
    box.apply_translation((0.0, 0.0, 5.0))       # face at z = 0, the body behind it (z into the part)
    part = trimesh.boolean.difference([box, pattern_solid(L)], engine="manifold")
    assert part.is_watertight
    return part


def test_mesh_contact_matches_the_pattern_path_as_the_gel_sees_the_face(carved_box):
    sensor = SimulatedGelSight(PARAMS, seed=0)
    sensor.set_contact(Contact(pattern=L, part_mesh=carved_box, T_sensor_part=T_SENSOR_PART,
                               press_depth_mm=PRESS_MM))
    f = sensor.capture()
    assert f.usable and f.true_depth_mm.max() == pytest.approx(PRESS_MM, abs=1e-5)
    # The pattern frame is what the touching sensor sees: the imprint is the pattern, not its mirror.
    as_seen = render_pattern_press(L, params=PARAMS, noise_scale=0.0)
    assert np.abs(as_seen.true_depth_mm - f.true_depth_mm).mean() < 0.001
    assert _iou(_recess(as_seen), _recess(f)) > 0.95
    mirrored = Pattern(L.pattern_id, L.triangles_mm * np.array([1.0, -1.0]), L.depth_mm)
    assert _iou(_recess(render_pattern_press(mirrored, params=PARAMS, noise_scale=0.0)), _recess(f)) < 0.5


def _recess_moments(depth_mm: np.ndarray) -> tuple[float, float, float]:
    """Centroid (u, v px) and principal angle (deg) of the recess, weighted by how far it dips."""
    face = float(np.median(depth_mm[depth_mm > 0]))
    w = np.clip(face - depth_mm, 0.0, None) * (depth_mm > 0.02)
    v, u = np.mgrid[:depth_mm.shape[0], :depth_mm.shape[1]]
    m = w.sum()
    cu, cv = (w * u).sum() / m, (w * v).sum() / m
    mu20, mu02 = (w * (u - cu) ** 2).sum() / m, (w * (v - cv) ** 2).sum() / m
    mu11 = (w * (u - cu) * (v - cv)).sum() / m
    return cu, cv, 0.5 * np.degrees(np.arctan2(2 * mu11, mu20 - mu02))


@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), (0.013, 0.021, 0.0), (0.4, -0.3, 1.7)])
def test_a_mesh_imprint_keeps_its_sub_pixel_position(carved_box, pose):
    """The gel holds each sub-pixel share of a wall's pixel on its own, as the pattern path does:
    held per pixel, the walls snapped to the pixel grid, and 0.013 mm (a fifth of a pixel) moved
    the imprint's principal angle by 3 deg and its centroid by 0.9 px against the pattern path."""
    from tacpat.sensor.sim import T_sensor_part_face_on_gel

    x, y, th = pose
    sensor = SimulatedGelSight(PARAMS, seed=0)
    sensor.set_contact(Contact(pattern=L, x_mm=x, y_mm=y, theta_deg=th, part_mesh=carved_box,
                               T_sensor_part=T_sensor_part_face_on_gel(np.eye(4), x, y, th),
                               press_depth_mm=PRESS_MM))
    mesh = _recess_moments(sensor.capture().true_depth_mm)
    flat = _recess_moments(render_pattern_press(L, x, y, th, params=PARAMS, noise_scale=0.0).true_depth_mm)
    assert abs(mesh[0] - flat[0]) < 0.15 and abs(mesh[1] - flat[1]) < 0.15    # px (8 x 8 sub-pixels)
    assert abs(mesh[2] - flat[2]) < 0.3                                       # deg


def test_mesh_pose_alone_sets_the_indentation_without_press_depth(carved_box):
    T = T_SENSOR_PART.copy()
    T[2, 3] = -0.3                               # the face 0.3 mm into the gel
    sensor = SimulatedGelSight(PARAMS, seed=0)
    sensor.set_contact(Contact(part_mesh=carved_box, T_sensor_part=T))
    f = sensor.capture()
    assert f.true_depth_mm.max() == pytest.approx(0.3, abs=1e-4) and f.truth is None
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
    row = f.true_depth_mm[120]
    u = np.arange(320)
    assert np.allclose(row[(u > edge_u - 100) & (u < edge_u - 2)], PRESS_MM, atol=1e-3)
    beyond = row[u > edge_u + 1]
    mm1 = int(1.0 / PARAMS.mm_per_px)
    assert (np.diff(beyond) <= 1e-6).all() and beyond[0] < 0.9 * PRESS_MM and beyond[mm1] < 0.4 * PRESS_MM
    assert (row[u > edge_u + 5.0 / PARAMS.mm_per_px] == 0).all()


def test_face_on_gel_pose_places_a_carved_part_at_a_pattern_pose():
    # the sample cube carved by the augmentation on its default face: pressed face-on at a pose,
    # the imprint is the pattern at that pose (the library mask), not its mirror image
    from tacpat import sample_parts
    from tacpat.augment.part import CarveSettings, carve, find_placement
    from tacpat.sensor.sim import T_sensor_part_face_on_gel

    cube = sample_parts.cube()
    placement = find_placement(cube, L, CarveSettings())
    part = carve(cube, L, placement).mesh
    pose = (1.2, -0.7, 35.0)
    sensor = SimulatedGelSight(PARAMS, seed=0)
    T = T_sensor_part_face_on_gel(placement.T_part_pattern, *pose)
    sensor.set_contact(Contact(pattern=L, x_mm=pose[0], y_mm=pose[1], theta_deg=pose[2], part_mesh=part,
                               T_sensor_part=T, press_depth_mm=PRESS_MM))
    f = sensor.capture()
    # Compare near the pattern only: the cube's top edge (1 mm above the pattern) is in view, and
    # beyond it nothing touches the gel at all.
    from tacpat.pattern import rasterize_mask

    near = rasterize_mask(L.triangles_mm, PARAMS.mm_per_px, PARAMS.shape_hw, *pose)
    k = round(0.6 / PARAMS.mm_per_px)
    near = cv2.dilate(near.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)).astype(bool)
    rec = _recess(f) & near
    as_seen = render_pattern_press(L, *pose, params=PARAMS, noise_scale=0.0)
    iou = _iou(_recess(as_seen) & near, rec)
    assert iou > 0.8  # the edge 1 mm away lowers the gel near it a little
    mirrored = Pattern(L.pattern_id, L.triangles_mm * np.array([1.0, -1.0]), L.depth_mm)
    mirror_seen = render_pattern_press(mirrored, *pose, params=PARAMS, noise_scale=0.0)
    iou_mirror = _iou(_recess(mirror_seen) & near, rec)
    assert iou_mirror < 0.6 and iou > iou_mirror + 0.25, (iou, iou_mirror)
