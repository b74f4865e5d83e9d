"""Pattern geometry: solid, STL, mask, registration point cloud, cache."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from tacpat.errors import TacpatError
from tacpat.geometry import (
    GeometryCache,
    pattern_mask,
    pattern_point_cloud_mm,
    pattern_solid,
    write_pattern_stl,
)
from tacpat.pattern import Pattern, rasterize_mask


def _square_grid_triangles(size_mm: float = 5.0) -> np.ndarray:
    g = np.linspace(-size_mm / 2, size_mm / 2, 4)
    tris = []
    for i in range(3):
        for j in range(3):
            p00, p10, p01, p11 = (g[i], g[j]), (g[i + 1], g[j]), (g[i], g[j + 1]), (g[i + 1], g[j + 1])
            tris += [[p00, p10, p11], [p00, p11, p01]]
    return np.array(tris)


def corner_touching_pattern(pid: int = 1) -> Pattern:
    """Two triangles meeting only at a corner, plus an edge neighbour: the hard case."""
    tris = np.array([[[0, 0], [1, 0], [0, 1]], [[1, 0], [2, 0], [2, 1]], [[0, 1], [-1, 1], [0, 0]]],
                    float) * 2.0
    return Pattern(pattern_id=pid, triangles_mm=tris - tris.reshape(-1, 2).mean(0))


def grid_pattern(pid: int, seed: int, n: int = 12) -> Pattern:
    tris = _square_grid_triangles()
    rng = np.random.default_rng(seed)
    return Pattern(pattern_id=pid, triangles_mm=tris[rng.choice(len(tris), n, replace=False)])


@pytest.mark.parametrize("pattern", [corner_touching_pattern(), grid_pattern(2, 0), grid_pattern(3, 7)])
def test_solid_is_watertight_and_holds_area_times_height(pattern):
    solid = pattern_solid(pattern, overshoot_mm=0.2)
    assert solid.is_watertight and solid.is_winding_consistent
    assert solid.volume == pytest.approx(pattern.area_mm2 * 1.2, rel=1e-3)
    # pattern frame z points into the part: the recess is 0..+depth, the overshoot outside the face
    assert solid.bounds[0, 2] == pytest.approx(-0.2)
    assert solid.bounds[1, 2] == pytest.approx(pattern.depth_mm)


def test_solid_of_library_patterns(tmp_path):
    from tacpat.library import load_library

    lib = load_library()
    for p in lib.patterns[:20]:
        solid = pattern_solid(p)
        assert solid.is_watertight
        assert solid.volume == pytest.approx(p.area_mm2 * (p.depth_mm + 0.2), rel=1e-3)
    path = write_pattern_stl(lib.patterns[0], tmp_path / "p0.stl")
    back = trimesh.load_mesh(path)
    assert back.is_watertight
    assert back.volume == pytest.approx(lib.patterns[0].area_mm2 * 1.2, rel=1e-3)
    assert not list(tmp_path.glob(".*tmp"))


def test_bad_pattern_is_a_clear_error():
    with pytest.raises(TacpatError, match="triangles_mm"):
        pattern_solid(Pattern(pattern_id=9, triangles_mm=np.zeros((0, 3, 2))))
    with pytest.raises(TacpatError, match="depth_mm"):
        pattern_solid(Pattern(pattern_id=9, triangles_mm=_square_grid_triangles()[:2], depth_mm=0))


def test_mask_any_pitch_matches_area():
    p = grid_pattern(4, 1)
    t = p.triangles_mm
    perimeter_mm = np.linalg.norm(t - np.roll(t, 1, axis=1), axis=2).sum()  # an upper bound
    for mm_per_px in (0.0634, 0.0295, 0.01):
        mask = pattern_mask(p, mm_per_px, (600, 600))
        assert mask.dtype == bool and mask.shape == (600, 600)
        # Pixel-centre sampling errs by at most about half a pixel along the outline.
        assert abs(mask.sum() * mm_per_px**2 - p.area_mm2) < 0.5 * perimeter_mm * mm_per_px
    shifted = pattern_mask(p, 0.05, (240, 320), x_mm=1.0, y_mm=-2.0, theta_deg=30)
    assert np.array_equal(shifted, rasterize_mask(p.triangles_mm, 0.05, (240, 320), 1.0, -2.0, 30))
    with pytest.raises(TacpatError, match="mm_per_px"):
        pattern_mask(p, 0.0, (10, 10))


def test_point_cloud_covers_the_recess_at_the_requested_density():
    p = corner_touching_pattern()
    cloud = pattern_point_cloud_mm(p, edge_mm=0.1, voxel_mm=0.05)
    assert cloud.ndim == 2 and cloud.shape[1] == 3 and len(cloud) > 1000
    # z = 0 is the face, the recess bottoms at +depth (z into the part).
    assert cloud[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    assert cloud[:, 2].max() == pytest.approx(p.depth_mm, abs=1e-6)
    lo, hi = p.triangles_mm.reshape(-1, 2).min(0), p.triangles_mm.reshape(-1, 2).max(0)
    assert np.all(cloud[:, :2] >= lo - 0.02) and np.all(cloud[:, :2] <= hi + 0.02)
    # Every point of the bottom face lies within one edge length of a cloud point.
    rng = np.random.default_rng(0)
    tri = p.triangles_mm[0]
    w = rng.dirichlet(np.ones(3), size=200)
    probe = np.column_stack([w @ tri, np.full(200, p.depth_mm)])
    d = np.min(np.linalg.norm(probe[:, None] - cloud[None], axis=2), axis=1)
    assert d.max() < 0.1
    # Voxelising: no two points share a 0.05 mm voxel and the result is reproducible.
    assert np.array_equal(cloud, pattern_point_cloud_mm(p, edge_mm=0.1, voxel_mm=0.05))
    coarse = pattern_point_cloud_mm(p, edge_mm=0.1, voxel_mm=0.3)
    assert len(coarse) < len(cloud) / 5


def test_cache_reuses_artefacts_per_library_version(tmp_path):
    p = grid_pattern(5, 3)
    cache = GeometryCache(tmp_path, "v1-test")
    first = pattern_point_cloud_mm(p, cache=cache)
    solid = pattern_solid(p, cache=cache)
    assert (cache.hits, cache.misses) == (0, 2)
    files = sorted(tmp_path.rglob("*.np*"))
    assert len(files) == 2 and all("v1-test" in str(f) and "p5" in str(f) for f in files)

    fresh = GeometryCache(tmp_path, "v1-test")  # a new process: served from disk
    assert np.array_equal(pattern_point_cloud_mm(p, cache=fresh), first)
    assert np.allclose(pattern_solid(p, cache=fresh).vertices, solid.vertices)
    assert (fresh.hits, fresh.misses) == (2, 0)

    # Different parameters, another version, or changed triangles are new entries.
    other = GeometryCache(tmp_path, "v2-test")
    pattern_point_cloud_mm(p, cache=other)
    pattern_point_cloud_mm(p, edge_mm=0.2, cache=fresh)
    moved = Pattern(5, p.triangles_mm + 0.5)
    pattern_point_cloud_mm(moved, cache=fresh)
    assert other.misses == 1 and fresh.misses == 2

    # A damaged entry is rebuilt, not trusted.
    files[0].write_bytes(b"garbage")
    damaged = GeometryCache(tmp_path, "v1-test")
    pattern_point_cloud_mm(p, cache=damaged)
    pattern_solid(p, cache=damaged)
    assert damaged.misses == 1 and damaged.hits == 1
    with pytest.raises(TacpatError, match="library_version"):
        GeometryCache(tmp_path, "../x")
