"""Pattern geometry: the engraving solid and its STL, the 2D mask, the registration point cloud.

Everything here is in the pattern frame (:mod:`tacpat.coordinates`): x/y in the part face, z into the
part (the direction the tactile sensor looks), origin at the pattern's area centroid. ``z = 0`` is
the part face and the recess bottoms at ``z = +depth_mm``.

The pattern region is the union of the pattern's triangles (``manifold3d.CrossSection``, exact
polygon clipping). Two triangles of a pattern may touch at a single corner; extruded as is, that
corner becomes an edge shared by four faces (not a manifold solid, and no boolean engine accepts
it). The region is therefore *closed* morphologically with a disc of ``BRIDGE_MM`` (0.01 mm): a
corner-to-corner contact becomes a bridge about 0.01 mm wide, far below what MJF prints, and the
area grows by ~1e-5 mm^2 per such corner (the 1% volume check in :mod:`tacpat.augment` is not
affected). Convex corners are unchanged by a closing.

Derived artefacts (solid, point cloud) can be cached per pattern and library version with
:class:`GeometryCache`: entries are content-addressed (pattern triangles, depth, parameters and
``GEOMETRY_VERSION``), so a cached entry is valid exactly when its key matches.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass, field
from pathlib import Path

import manifold3d
import numpy as np
import trimesh

from tacpat.atomic import atomic_write_bytes
from tacpat.errors import TacpatError
from tacpat.pattern import Pattern, rasterize_mask

# Bump when the geometry of derived artefacts changes: old cache entries then stop matching.
GEOMETRY_VERSION = 2  # 2: pattern frame z into the part (recess at z > 0)
# Radius of the morphological closing that turns corner-only contacts into thin bridges.
BRIDGE_MM = 0.01
# Default height of the cutter above the part face, so the boolean never meets a coplanar face.
DEFAULT_OVERSHOOT_MM = 0.2


def pattern_region(pattern: Pattern) -> manifold3d.CrossSection:
    """The pattern's 2D region in the pattern frame (mm), corner contacts bridged.

    Returns
    -------
    manifold3d.CrossSection
        Union of the triangles, closed with a ``BRIDGE_MM`` disc (see the module docstring).
    """
    tris = np.asarray(pattern.triangles_mm, dtype=float)
    if tris.ndim != 3 or tris.shape[1:] != (3, 2) or len(tris) == 0:
        raise TacpatError(f"pattern {pattern.pattern_id}: triangles_mm must be a non-empty (N, 3, 2) "
                          f"array, got shape {tris.shape}")
    if not np.all(np.isfinite(tris)):
        raise TacpatError(f"pattern {pattern.pattern_id}: triangles_mm has NaN or infinite values")
    # CrossSection's Positive fill rule wants counter-clockwise contours.
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ccw = np.where((cross < 0)[:, None, None], tris[:, ::-1], tris)
    region = manifold3d.CrossSection([t for t in ccw[np.abs(cross) > 0]])
    closed = region.offset(BRIDGE_MM, manifold3d.JoinType.Round).offset(
        -BRIDGE_MM, manifold3d.JoinType.Round)
    return closed


def pattern_solid(pattern: Pattern, overshoot_mm: float = DEFAULT_OVERSHOOT_MM,
                  cache: GeometryCache | None = None) -> trimesh.Trimesh:
    """The engraving solid: the pattern region extruded from ``-overshoot_mm`` to ``+depth_mm``.

    Parameters
    ----------
    pattern : Pattern
        Its ``depth_mm`` is the engraving depth.
    overshoot_mm : float
        Height outside the face (z = 0 down to -overshoot_mm), so the cut is clean; 0 gives the
        recess itself.
    cache : GeometryCache, optional
        Reuse a stored solid for the same pattern and parameters.

    Returns
    -------
    trimesh.Trimesh
        Watertight solid in the pattern frame, mm.
    """
    if overshoot_mm < 0:
        raise TacpatError(f"overshoot_mm must be >= 0, got {overshoot_mm}")
    if pattern.depth_mm <= 0:
        raise TacpatError(f"pattern {pattern.pattern_id}: depth_mm must be > 0, got {pattern.depth_mm}")

    def build() -> trimesh.Trimesh:
        height = pattern.depth_mm + overshoot_mm
        solid = pattern_region(pattern).extrude(height).translate((0.0, 0.0, -overshoot_mm))
        mesh = solid.to_mesh64()
        out = trimesh.Trimesh(np.asarray(mesh.vert_properties[:, :3], dtype=float),
                              np.asarray(mesh.tri_verts, dtype=np.int64))
        if not out.is_watertight or out.volume <= 0:
            raise TacpatError(f"pattern {pattern.pattern_id}: its solid is not a closed volume; "
                              f"check that triangles_mm holds non-degenerate triangles")
        return out

    if cache is None:
        return build()
    return cache.mesh(pattern, "solid", {"overshoot_mm": overshoot_mm}, build)


def write_pattern_stl(pattern: Pattern, path: str | Path,
                      overshoot_mm: float = DEFAULT_OVERSHOOT_MM) -> Path:
    """Write the pattern solid as a binary STL (atomically). Returns the path."""
    path = Path(path)
    atomic_write_bytes(path, pattern_solid(pattern, overshoot_mm).export(file_type="stl"))
    return path


def pattern_mask(pattern: Pattern, mm_per_px: float, shape_hw: tuple[int, int],
                 x_mm: float = 0.0, y_mm: float = 0.0, theta_deg: float = 0.0) -> np.ndarray:
    """Boolean mask (H, W) of the pattern at pose (x_mm, y_mm, theta_deg) in the sensor frame.

    Any pixel pitch ``mm_per_px``; pixel conventions are those of :mod:`tacpat.coordinates`.
    """
    if mm_per_px <= 0:
        raise TacpatError(f"mm_per_px must be > 0, got {mm_per_px}")
    return rasterize_mask(pattern.triangles_mm, mm_per_px, shape_hw, x_mm, y_mm, theta_deg)


def pattern_point_cloud_mm(pattern: Pattern, edge_mm: float = 0.1, voxel_mm: float = 0.05,
                           cache: GeometryCache | None = None) -> np.ndarray:
    """Registration point cloud of the pattern surface, as in the paper (§III-B).

    The recess surface (the pattern solid from ``z = 0`` to ``z = +depth_mm``: bottom, walls and
    the opening at the face) is subdivided with trimesh until every edge is at most ``edge_mm``;
    its vertices are voxelised with Open3D (one point per ``voxel_mm`` voxel, the voxel mean).

    Returns
    -------
    (M, 3) float array
        Points in the pattern frame, mm, sorted lexicographically (reproducible order).
    """
    if edge_mm <= 0 or voxel_mm < 0:
        raise TacpatError(f"edge_mm must be > 0 and voxel_mm >= 0, got {edge_mm}, {voxel_mm}")

    def build() -> np.ndarray:
        import open3d as o3d  # heavy import (~1 s): only when a cloud is really computed

        recess = pattern_solid(pattern, overshoot_mm=0.0)
        vertices, _ = trimesh.remesh.subdivide_to_size(recess.vertices, recess.faces,
                                                       max_edge=edge_mm, max_iter=20)
        points = np.asarray(vertices, dtype=float)
        if voxel_mm > 0:
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            points = np.asarray(pcd.voxel_down_sample(voxel_mm).points, dtype=float)
        order = np.lexsort((points[:, 2], points[:, 1], points[:, 0]))
        return points[order]

    if cache is None:
        return build()
    return cache.array(pattern, "cloud", {"edge_mm": edge_mm, "voxel_mm": voxel_mm}, build)


def pattern_key(pattern: Pattern, kind: str, params: dict) -> str:
    """Content hash naming a derived artefact: pattern geometry, parameters, GEOMETRY_VERSION."""
    h = hashlib.sha256()
    h.update(f"{kind}|v{GEOMETRY_VERSION}|depth={pattern.depth_mm!r}|".encode())
    h.update(repr(sorted(params.items())).encode())
    h.update(np.ascontiguousarray(pattern.triangles_mm, dtype=np.float64).tobytes())
    return h.hexdigest()[:20]


@dataclass
class GeometryCache:
    """On-disk cache of derived pattern artefacts, per library version.

    Layout: ``root/<library_version>/p<pattern_id>/<kind>-<key>.(npy|npz)``. An entry is valid
    when its key (see :func:`pattern_key`) matches; a missing or unreadable entry is rebuilt and
    written atomically. ``hits`` and ``misses`` count lookups in this process.
    """

    root: Path
    library_version: str
    hits: int = 0
    misses: int = 0
    _memory: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        if not self.library_version or "/" in self.library_version or self.library_version.startswith("."):
            raise TacpatError(f"library_version {self.library_version!r} cannot name a cache folder")

    def path(self, pattern: Pattern, kind: str, params: dict, suffix: str) -> Path:
        key = pattern_key(pattern, kind, params)
        return self.root / self.library_version / f"p{pattern.pattern_id}" / f"{kind}-{key}{suffix}"

    def array(self, pattern: Pattern, kind: str, params: dict, build) -> np.ndarray:
        path = self.path(pattern, kind, params, ".npy")
        if path in self._memory:
            self.hits += 1
            return self._memory[path].copy()
        try:
            value = np.load(path, allow_pickle=False)
            self.hits += 1
        except (OSError, ValueError):
            self.misses += 1
            value = np.asarray(build())
            buf = io.BytesIO()
            np.save(buf, value, allow_pickle=False)
            atomic_write_bytes(path, buf.getvalue())
        self._memory[path] = value
        return value.copy()

    def mesh(self, pattern: Pattern, kind: str, params: dict, build) -> trimesh.Trimesh:
        # Stored as float64 vertices + faces (.npz), not STL: STL would round to float32.
        path = self.path(pattern, kind, params, ".npz")
        if path in self._memory:
            self.hits += 1
            return self._memory[path].copy()
        try:
            with np.load(path, allow_pickle=False) as d:
                value = trimesh.Trimesh(d["vertices"], d["faces"], process=False)
            self.hits += 1
        except (OSError, ValueError, KeyError):
            self.misses += 1
            value = build()
            buf = io.BytesIO()
            np.savez(buf, vertices=np.asarray(value.vertices, dtype=np.float64),
                     faces=np.asarray(value.faces, dtype=np.int64))
            atomic_write_bytes(path, buf.getvalue())
        self._memory[path] = value
        return value.copy()


