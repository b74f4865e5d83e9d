"""Augmenting one part: STL checks, the paper's face rule, overrides, carving and its checks."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from grid_triangles import square_grid_triangles_mm

from tacpat import sample_parts
from tacpat.augment import CarveSettings, FaceChoice, carve, find_placement, load_part_mesh
from tacpat.augment.part import write_stl
from tacpat.errors import TacpatError
from tacpat.geometry import pattern_region
from tacpat.pattern import Pattern

SETTINGS = CarveSettings()


def pattern_5mm(pid: int = 3) -> Pattern:
    """12 triangles of a 4 x 4 point grid over 5 mm, some meeting only at corners."""
    tris = square_grid_triangles_mm()[np.random.default_rng(pid).choice(18, 12, replace=False)]
    return Pattern(pattern_id=pid, triangles_mm=tris)


def _write(tmp_path, name, mesh) -> str:
    path = tmp_path / f"{name}.stl"
    path.write_bytes(mesh.export(file_type="stl"))
    return str(path)


def _pattern_points_in_part(pattern, T):
    pts = pattern.triangles_mm.reshape(-1, 2)
    return (np.column_stack([pts, np.zeros(len(pts)), np.ones(len(pts))]) @ T.T)[:, :3]


def _solid_at(mesh, point) -> bool:
    """Is there material in a 0.05 mm cube around ``point``?"""
    import manifold3d

    m = manifold3d.Manifold(manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint64)))
    probe = manifold3d.Manifold.cube((0.05, 0.05, 0.05), center=True).translate(tuple(point))
    return (m ^ probe).volume() > 0.5 * 0.05**3


def test_cube_default_face_pose_and_carve(tmp_path):
    p = pattern_5mm()
    mesh = load_part_mesh(_write(tmp_path, "cube", sample_parts.cube()))
    placement = find_placement(mesh, p, SETTINGS)
    T = placement.T_part_pattern
    # Sensor side -y (x and y tie), pattern z = outward normal, y = up, right-handed.
    assert placement.face == "-y"
    # pattern z into the part (+y for the -y face), pattern y down the face, x to the right
    assert np.allclose(T[:3, 2], [0, 1, 0]) and np.allclose(T[:3, 1], [0, 0, -1])
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.linalg.det(T[:3, :3]) > 0
    pts = _pattern_points_in_part(p, T)
    assert np.allclose(pts[:, 1], -15.1)                       # on the face
    assert pts[:, 2].max() == pytest.approx(30.2 - 1.0)        # 1 mm below the top edge
    assert (pts[:, 0].min() + pts[:, 0].max()) / 2 == pytest.approx(0.0, abs=1e-9)  # centred

    result = carve(mesh, p, placement)
    out = tmp_path / "out.stl"
    write_stl(result.mesh, out)
    back = trimesh.load_mesh(out)
    assert back.is_watertight and back.is_winding_consistent
    expected = p.area_mm2 * p.depth_mm
    assert mesh.volume - back.volume == pytest.approx(expected, rel=0.01)
    assert result.removed_volume_mm3 == pytest.approx(expected, rel=0.01)
    # The recess is where T says: a point 0.5 mm deep under a pattern triangle is now outside.
    centre = np.append(p.triangles_mm[0].mean(axis=0), [0.5, 1.0]) @ T.T
    inside = np.append(p.triangles_mm[0].mean(axis=0) + (0.0, 8.0), [0.5, 1.0]) @ T.T  # 8 mm down
    assert not _solid_at(back, centre[:3]) and _solid_at(back, inside[:3])


def test_stairs_pattern_goes_on_the_middle_step_below_its_top():
    p = pattern_5mm()
    mesh = sample_parts.stairs()
    placement = find_placement(mesh, p, SETTINGS)
    pts = _pattern_points_in_part(p, placement.T_part_pattern)
    assert placement.face == "-y"                         # gripper closes across the 20.3 mm width
    assert pts[:, 2].max() == pytest.approx(20.0 - 1.0)   # middle step is 20 mm high
    assert carve(mesh, p, placement).mesh.is_watertight


def test_cylinder_needs_its_flat_and_freeform_vane_uses_its_root_block():
    p = pattern_5mm()
    with pytest.raises(TacpatError, match="no planar face facing -y/\\+y"):
        find_placement(sample_parts.cylinder(flat_depth_mm=0), p, SETTINGS)
    flat = find_placement(sample_parts.cylinder(), p, SETTINGS)
    assert flat.face == "-y"
    vane = sample_parts.vane(n_faces_target=20_000)
    placement = find_placement(vane, p, SETTINGS)
    pts = _pattern_points_in_part(p, placement.T_part_pattern)
    assert np.allclose(pts[:, 1], -8.0) and pts[:, 2].max() == pytest.approx(12.0 - 1.0)
    assert carve(vane, p, placement).mesh.is_watertight


def test_sample_vane_has_about_100k_faces_and_is_a_clean_solid():
    vane = sample_parts.vane()
    assert 95_000 <= len(vane.faces) <= 105_000
    assert vane.is_watertight and vane.volume > 0


def test_override_face_centre_and_rotation():
    p = pattern_5mm()
    mesh = sample_parts.cube()
    choice = FaceChoice(face="+x", center_mm=(15.1, 3.0, 10.0), rotation_deg=90.0)
    placement = find_placement(mesh, p, SETTINGS, choice)
    T = placement.T_part_pattern
    assert placement.face == "+x"
    assert np.allclose(T[:3, 3], [15.1, 3.0, 10.0]) and np.allclose(T[:3, 2], [-1, 0, 0])
    assert np.allclose(T[:3, 0], [0, 0, -1])  # pattern x turned 90 deg onto the face's down
    assert carve(mesh, p, placement).mesh.is_watertight
    with pytest.raises(TacpatError, match="holds pattern"):
        find_placement(mesh, p, SETTINGS, FaceChoice(face="+x", center_mm=(15.1, 14.0, 10.0)))
    with pytest.raises(TacpatError, match="face"):
        FaceChoice(face="left")


def test_pattern_plus_margin_must_fit():
    p = pattern_5mm()
    small = sample_parts.cube(5.5)  # 5 mm pattern + 2 x 0.5 mm margin does not fit
    with pytest.raises(TacpatError, match="no planar face .* holds pattern 3"):
        find_placement(small, p, SETTINGS)
    # Offset from the top edge counts too: a 6.5 mm face fits only with a small enough offset.
    cube = sample_parts.cube(7.0)
    find_placement(cube, p, CarveSettings(offset_from_top_mm=0.5))
    with pytest.raises(TacpatError, match="off the face"):
        find_placement(cube, p, CarveSettings(offset_from_top_mm=1.6))


def test_carve_refuses_a_wall_thinner_than_the_depth():
    p = pattern_5mm()
    plate = trimesh.creation.box((20.0, 0.6, 20.0))  # 0.6 mm wall: a 1 mm cut breaks through
    placement = find_placement(plate, p, SETTINGS)
    with pytest.raises(TacpatError, match="removed .* expected"):
        carve(plate, p, placement)


def test_bad_stls_have_clear_reasons(tmp_path):
    missing = tmp_path / "nope.stl"
    with pytest.raises(TacpatError, match="no such STL"):
        load_part_mesh(missing)
    junk = tmp_path / "junk.stl"
    junk.write_bytes(b"\x00\x01 not an stl at all" * 3)
    with pytest.raises(TacpatError, match="unreadable STL|empty STL"):
        load_part_mesh(junk)
    empty = tmp_path / "empty.stl"
    empty.write_bytes(b"")
    with pytest.raises(TacpatError, match="unreadable STL|empty STL"):
        load_part_mesh(empty)
    header_only = tmp_path / "header.stl"
    header_only.write_bytes(b"\0" * 80 + (0).to_bytes(4, "little"))
    with pytest.raises(TacpatError, match="empty STL|unreadable STL"):
        load_part_mesh(header_only)
    box = trimesh.creation.box((10, 10, 10))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-1])
    with pytest.raises(TacpatError, match="not watertight"):
        load_part_mesh(_write(tmp_path, "open", open_box))
    crossing = trimesh.util.concatenate([box, box.copy().apply_translation((4, 4, 4))])
    assert crossing.is_watertight  # each shell is closed: only the intersection test catches it
    with pytest.raises(TacpatError, match="self-intersecting"):
        load_part_mesh(_write(tmp_path, "crossing", crossing))
    metres = trimesh.creation.box((0.03, 0.03, 0.03))
    with pytest.raises(TacpatError, match="millimetres"):
        load_part_mesh(_write(tmp_path, "metres", metres))
    inside_out = box.copy()
    inside_out.invert()
    fixed = load_part_mesh(_write(tmp_path, "inside_out", inside_out))
    assert fixed.volume == pytest.approx(1000.0)


def test_pattern_region_bridges_corner_contacts():
    p = pattern_5mm()
    region = pattern_region(p)
    assert region.area() == pytest.approx(p.area_mm2, rel=1e-3)


def test_recess_bottom_is_the_pattern_not_its_mirror_image():
    from tacpat.pattern import rasterize_mask

    p = pattern_5mm(11)
    mesh = sample_parts.cube()
    placement = find_placement(mesh, p, SETTINGS)
    carved = carve(mesh, p, placement).mesh
    T = placement.T_part_pattern
    # Recess bottom: faces 1 mm inside the -y face, looking out (-y). Back into the pattern frame.
    centres = carved.triangles_center
    bottom = (np.abs(centres[:, 1] - (-15.1 + p.depth_mm)) < 1e-6) & (carved.face_normals[:, 1] < -0.99)
    tri_part = carved.triangles[bottom]
    tri_pattern = (np.concatenate([tri_part, np.ones(tri_part.shape[:2] + (1,))], axis=2)
                   @ np.linalg.inv(T).T)[..., :2]
    got = rasterize_mask(tri_pattern, 0.02, (400, 400))
    want = rasterize_mask(p.triangles_mm, 0.02, (400, 400))
    mirror = rasterize_mask(p.triangles_mm * (-1.0, 1.0), 0.02, (400, 400))
    iou = (got & want).sum() / (got | want).sum()
    assert iou > 0.97
    assert (got & mirror).sum() / (got | mirror).sum() < iou - 0.1


def test_ensure_sample_parts_writes_only_the_missing_ones(tmp_path):
    from tacpat.sample_parts import ensure_sample_parts, write_sample_parts

    write_sample_parts(tmp_path, ["cube"])
    stamp = (tmp_path / "cube.stl").stat().st_mtime_ns
    paths = ensure_sample_parts(tmp_path, ["cube", "stairs"])
    assert (tmp_path / "cube.stl").stat().st_mtime_ns == stamp
    assert load_part_mesh(paths["stairs"]).extents == pytest.approx([46.2, 20.3, 30.0], abs=1e-4)


def test_every_pattern_lands_on_the_face_below_the_top_edge():
    # The fit check and the carve must agree on where the pattern lies (y runs down the face):
    # across library patterns the whole recess is carved and stays the offset below the top edge.
    from tacpat.library import load_library

    lib = load_library()
    cube = sample_parts.cube()
    for p in lib.patterns[::37]:
        placement = find_placement(cube, p, SETTINGS)
        result = carve(cube, p, placement)  # raises if the removed volume is not area x depth
        assert result.removed_volume_mm3 == pytest.approx(p.area_mm2 * p.depth_mm, rel=0.01)
        pts = _pattern_points_in_part(p, placement.T_part_pattern)
        # within the 0.01 mm corner bridge of the fit region (tacpat.geometry.BRIDGE_MM)
        assert pts[:, 2].max() == pytest.approx(30.2 - SETTINGS.offset_from_top_mm, abs=0.011)
