"""Augmenting one part: read and check its STL, find the face, carve the pattern, verify.

Part frame: the STL's own frame, mm, with +z up as the part will sit when the gripper takes it
(the paper orients parts at design time). Faces are *facets*: connected coplanar triangles
(``trimesh.Trimesh.facets``).

Face frame of a facet, looking at it from outside: z = outward normal, y = "up" (part +z projected
onto the face; part +y for faces looking up or down), x = y cross z (to the right); placement works
in this frame. The pattern frame (:mod:`tacpat.coordinates`) is the face frame moved to the pattern
centre and turned 180 deg about x, so that its z points into the part and its y down the face (x
stays to the right), then turned by ``rotation_deg`` about its z: that is how the tactile sensor
touching the face sees it, so library masks match imprints without a mirror.
``T_part_pattern`` maps pattern-frame points (:mod:`tacpat.geometry`) into the part frame.

Default placement (paper §III-B): the centre of the planar side face the tactile finger touches,
horizontally centred, its top ``offset_from_top_mm`` below the face's top edge at that point.
The gripper closes across the narrowest horizontal extent of the part; with ``sensor_side: auto``
the sensor finger sits on the negative side of that axis (-y when x and y tie), and the opposite
face is tried when that one has no room.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path

import manifold3d
import numpy as np
import trimesh

from tacpat.atomic import atomic_write_bytes
from tacpat.errors import TacpatError
from tacpat.geometry import GeometryCache, pattern_region, pattern_solid
from tacpat.limits import DEFAULT_LIMITS, InputLimits, check_file_size
from tacpat.pattern import Pattern

SIDES = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0),
         "-y": (0.0, -1.0, 0.0), "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0)}
# HP MJF 5200 build volume (mm): a part larger than this cannot be printed in one job.
BUILD_VOLUME_MM = (380.0, 284.0, 380.0)
# Below this the STL is most likely in metres or inches-as-metres, not millimetres.
MIN_EXTENT_MM = 2.0
VOLUME_TOLERANCE = 0.01  # removed volume must equal area x depth within 1 %
_FIT_AREA_TOL_MM2 = 1e-6
_CENTER_PLANE_TOL_MM = 1.0  # a requested centre must lie this close to the face's plane


@dataclass(frozen=True)
class FaceChoice:
    """Where to carve: per-part override of the default rule (all fields optional).

    face : one of ``+x -x +y -y +z -z``: the outward direction of the planar face.
    center_mm : (x, y, z) point in the part frame where the pattern centre goes (projected onto
        the chosen face's plane); default: the paper's rule.
    rotation_deg : turn of the pattern about the face normal.
    """

    face: str | None = None
    center_mm: tuple[float, float, float] | None = None
    rotation_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.face is not None and self.face not in SIDES:
            raise TacpatError(f"face {self.face!r} is not one of {list(SIDES)}")


@dataclass(frozen=True)
class CarveSettings:
    """The parts of :class:`tacpat.config.AugmentConfig` that carving needs (picklable)."""

    offset_from_top_mm: float = 1.0
    margin_mm: float = 0.5
    overshoot_mm: float = 0.2
    sensor_side: str = "auto"
    max_face_tilt_deg: float = 10.0

    @classmethod
    def from_config(cls, cfg) -> CarveSettings:
        return cls(cfg.offset_from_top_mm, cfg.margin_mm, cfg.overshoot_mm, cfg.sensor_side,
                   cfg.max_face_tilt_deg)


@dataclass(frozen=True)
class Placement:
    """A chosen face and pose: ``T_part_pattern`` (4x4, mm) and the face's name and facet index."""

    face: str
    facet_index: int
    T_part_pattern: np.ndarray


@dataclass(frozen=True)
class CarveResult:
    """One carved part."""

    mesh: trimesh.Trimesh
    placement: Placement
    removed_volume_mm3: float
    expected_volume_mm3: float


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_part_mesh(path: str | Path, limits: InputLimits = DEFAULT_LIMITS) -> trimesh.Trimesh:
    """Read a part STL (mm) and check it can be carved.

    Size limits (``limits.max_stl_mb``, ``limits.max_triangles``) are checked before parsing.
    Repaired, because nothing is lost: zero-area triangles are dropped, an inside-out mesh is
    turned right side out.

    Raises
    ------
    TacpatError
        Over a limit, truncated, unreadable, empty, NaN/infinite coordinates, not watertight,
        inconsistent winding, self-intersecting, or not plausibly in millimetres; the message
        says what to fix.
    """
    path = Path(path)
    if not path.is_file():
        raise TacpatError(f"{path}: no such STL file; check the path in the job manifest")
    mesh = _read_stl(path, limits)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise TacpatError(f"{path}: empty STL (no triangles); export the part again")
    if len(mesh.faces) > limits.max_triangles:
        raise TacpatError(f"{path}: {len(mesh.faces)} triangles, over the limit of "
                          f"{limits.max_triangles} (limits.max_triangles); simplify the mesh")
    if not np.all(np.isfinite(mesh.vertices)):
        raise TacpatError(f"{path}: STL has NaN or infinite coordinates; export it again")
    # Zero-area triangles (slivers with coincident corners) enclose nothing: drop them.
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces)  # merge the STL's triangle soup
    keep = mesh.nondegenerate_faces()
    if not keep.all():
        mesh.update_faces(keep)
        mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise TacpatError(f"{path}: every triangle has zero area; export the part again")
    if not mesh.is_watertight:
        open_edges = _open_edge_count(mesh)
        raise TacpatError(f"{path}: not watertight ({open_edges} open or non-manifold edges); "
                          f"close the holes / repair the mesh before augmenting")
    if not mesh.is_winding_consistent:
        raise TacpatError(f"{path}: inconsistent triangle winding; repair the mesh normals")
    if mesh.volume < 0:
        mesh.invert()  # inside-out but otherwise fine: nothing is lost by turning it round
    extent = mesh.extents
    if extent.max() < MIN_EXTENT_MM:
        raise TacpatError(f"{path}: part is only {extent.max():.4g} mm across; STL units must be "
                          f"millimetres (was it exported in metres?)")
    if np.any(np.sort(extent) > np.sort(BUILD_VOLUME_MM) + 1e-6):
        raise TacpatError(f"{path}: part is {_fmt3(extent)} mm, larger than the MJF build volume "
                          f"{_fmt3(BUILD_VOLUME_MM)} mm; check the STL units (mm expected)")
    n_bad = _self_intersecting_faces(mesh)
    if n_bad:
        raise TacpatError(f"{path}: self-intersecting ({n_bad} triangles cross others); repair the "
                          f"mesh (e.g. a union of its shells) before augmenting")
    return mesh


def find_placement(mesh: trimesh.Trimesh, pattern: Pattern, settings: CarveSettings,
                   choice: FaceChoice = FaceChoice()) -> Placement:
    """Choose the face and the pose of the pattern on it (see the module docstring).

    Raises
    ------
    TacpatError
        No planar face in the wanted direction holds the pattern plus ``margin_mm``.
    """
    sides = [choice.face] if choice.face else _default_sides(mesh, settings.sensor_side)
    # The pattern as it lies in the face frame (x right, y up): turned by rotation_deg about the
    # pattern's z, then mirrored in y, because the pattern frame's y runs down the face (see
    # _Facet.T_part_pattern).
    footprint = pattern_region(pattern)
    if choice.rotation_deg:
        footprint = footprint.rotate(choice.rotation_deg)
    footprint = footprint.mirror((0.0, 1.0))
    fp_min, fp_max = _bounds(footprint)
    need_w, need_h = fp_max - fp_min + 2 * settings.margin_mm
    cos_tilt = np.cos(np.deg2rad(settings.max_face_tilt_deg))
    facets = _facets(mesh, [np.array(SIDES[s]) for s in sides], cos_tilt, footprint.area())
    attempts: list[str] = []
    for side in sides:
        direction = np.array(SIDES[side])
        facing = [f for f in facets if f.normal @ direction >= cos_tilt]
        if choice.center_mm is not None:
            # The face the requested point lies on (closest plane first).
            c = np.asarray(choice.center_mm, dtype=float)
            facing = [f for f in facing if abs((c - f.origin) @ f.normal) <= _CENTER_PLANE_TOL_MM]
            facing.sort(key=lambda f: (abs((c - f.origin) @ f.normal), -f.area))
        else:
            facing.sort(key=lambda f: -f.area)
        for f in facing:
            region = f.region()
            if choice.center_mm is not None:
                local = np.asarray(choice.center_mm, dtype=float) - f.origin
                u, v = float(local @ f.x_axis), float(local @ f.y_axis)
            else:
                rmin, rmax = _bounds(region)
                if rmax[0] - rmin[0] < need_w or rmax[1] - rmin[1] < need_h:
                    attempts.append(f"{side} facet {f.index}: {rmax[0] - rmin[0]:.1f} x "
                                    f"{rmax[1] - rmin[1]:.1f} mm")
                    continue
                u = 0.5 * (rmin[0] + rmax[0]) - 0.5 * (fp_min[0] + fp_max[0])
                top = _top_at(region, 0.5 * (rmin[0] + rmax[0]))
                v = top - settings.offset_from_top_mm - fp_max[1]
            outside = _area_outside(footprint.translate((u, v)), region, settings.margin_mm)
            if outside <= _FIT_AREA_TOL_MM2:
                return Placement(side, f.index, f.T_part_pattern(u, v, choice.rotation_deg))
            attempts.append(f"{side} facet {f.index}: {outside:.2f} mm^2 of pattern+margin off the face")
    tried = "; ".join(attempts[:4]) if attempts else "none found"
    where = f"at {list(choice.center_mm)} " if choice.center_mm is not None else ""
    raise TacpatError(
        f"no planar face facing {'/'.join(sides)} {where}holds pattern {pattern.pattern_id} "
        f"({need_w - 2 * settings.margin_mm:.1f} x {need_h - 2 * settings.margin_mm:.1f} mm + "
        f"{settings.margin_mm} mm margin, {settings.offset_from_top_mm} mm below the top edge); "
        f"faces tried: {tried}. Give the part a flat side face, or set face/center_mm for it in "
        f"the job manifest")


def carve(mesh: trimesh.Trimesh, pattern: Pattern, placement: Placement,
          overshoot_mm: float = 0.2, cache: GeometryCache | None = None) -> CarveResult:
    """Subtract the pattern solid at ``placement`` (manifold3d, float64) and verify the result.

    ``cache`` (optional) serves the pattern solid from the per-library-version geometry cache.

    Raises
    ------
    TacpatError
        The result is not watertight, or the removed volume is not pattern area x depth within 1%
        (e.g. the wall is thinner than the depth, or something stands above the face).
    """
    cutter = pattern_solid(pattern, overshoot_mm, cache).apply_transform(placement.T_part_pattern)
    result = _to_manifold(mesh) - _to_manifold(cutter)
    out = result.to_mesh64()
    carved = trimesh.Trimesh(np.asarray(out.vert_properties[:, :3], dtype=float),
                             np.asarray(out.tri_verts, dtype=np.int64))
    if result.status() != manifold3d.Error.NoError or not carved.is_watertight:
        raise TacpatError(f"carving pattern {pattern.pattern_id} gave a mesh that is not "
                          f"watertight ({result.status()}); the part mesh may be defective")
    removed = float(mesh.volume - carved.volume)
    expected = float(pattern.area_mm2 * pattern.depth_mm)
    if abs(removed - expected) > VOLUME_TOLERANCE * expected:
        raise TacpatError(
            f"carving pattern {pattern.pattern_id} on {placement.face} removed {removed:.3f} mm^3, "
            f"expected {expected:.3f} mm^3 (area x depth) within 1%: the wall may be thinner than "
            f"{pattern.depth_mm} mm or something stands above the face; choose another face")
    return CarveResult(carved, placement, removed, expected)


def write_stl(mesh: trimesh.Trimesh, path: str | Path) -> str:
    """Write a binary STL atomically; returns its sha256."""
    data = mesh.export(file_type="stl")
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


# --- internals ---------------------------------------------------------------------------------


@dataclass
class _Facet:
    index: int
    faces: np.ndarray
    normal: np.ndarray
    area: float
    mesh: trimesh.Trimesh
    origin: np.ndarray
    x_axis: np.ndarray
    y_axis: np.ndarray

    def region(self) -> manifold3d.CrossSection:
        """The facet as a 2D region in its face frame (mm)."""
        tri = self.mesh.vertices[self.mesh.faces[self.faces]] - self.origin
        uv = np.stack([tri @ self.x_axis, tri @ self.y_axis], axis=-1)
        a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
        cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        uv = np.where((cross < 0)[:, None, None], uv[:, ::-1], uv)
        return manifold3d.CrossSection([t for t in uv[np.abs(cross) > 1e-12]])

    def T_part_pattern(self, u: float, v: float, rotation_deg: float) -> np.ndarray:
        down, inward = -self.y_axis, -self.normal  # x_axis x down == inward: right-handed
        t = np.deg2rad(rotation_deg)
        x = np.cos(t) * self.x_axis + np.sin(t) * down
        y = -np.sin(t) * self.x_axis + np.cos(t) * down
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = x, y, inward
        T[:3, 3] = self.origin + u * self.x_axis + v * self.y_axis
        return T


def _facets(mesh: trimesh.Trimesh, directions: list[np.ndarray], cos_tilt: float,
            min_area_mm2: float) -> list[_Facet]:
    """Planar facets facing one of ``directions`` (within the tilt) with at least the area.

    Computed with whole-array numpy: a tessellated freeform part has tens of thousands of
    two-triangle facets, and only the few large flat ones matter.
    """
    groups = list(mesh.facets)
    face_normals, face_areas = mesh.face_normals, mesh.area_faces
    in_facet = np.zeros(len(mesh.faces), bool)
    for g in groups:
        in_facet[g] = True
    # Single triangles are planar faces too (e.g. one big triangle); keep those that could matter.
    groups += [np.array([i]) for i in np.nonzero(~in_facet & (face_areas >= min_area_mm2))[0]]
    if not groups:
        return []
    members = np.concatenate(groups)
    owner = np.repeat(np.arange(len(groups)), [len(g) for g in groups])
    areas = np.bincount(owner, weights=face_areas[members], minlength=len(groups))
    normals = np.zeros((len(groups), 3))
    np.add.at(normals, owner, face_normals[members] * face_areas[members][:, None])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    facing = np.zeros(len(groups), bool)
    for d in directions:
        facing |= normals @ d >= cos_tilt
    keep = np.nonzero(facing & (areas >= min_area_mm2))[0]
    vertices, faces = mesh.vertices, mesh.faces
    out = []
    for i in keep:
        n = normals[i]
        up = np.array([0.0, 0.0, 1.0]) - n[2] * n
        if np.linalg.norm(up) < 1e-6:  # the face looks up or down: "up" is part +y
            up = np.array([0.0, 1.0, 0.0]) - n[1] * n
        y_axis = up / np.linalg.norm(up)
        x_axis = np.cross(y_axis, n)
        g = groups[i]
        out.append(_Facet(int(i), g, n, float(areas[i]), mesh, vertices[faces[g[0], 0]], x_axis, y_axis))
    return out


def _default_sides(mesh: trimesh.Trimesh, sensor_side: str) -> list[str]:
    if sensor_side != "auto":
        opposite = ("-" if sensor_side[0] == "+" else "+") + sensor_side[1]
        return [sensor_side, opposite]
    ex, ey = mesh.extents[:2]
    axis = "x" if ex < ey - 1e-6 else "y"
    return [f"-{axis}", f"+{axis}"]


def _bounds(cs: manifold3d.CrossSection) -> tuple[np.ndarray, np.ndarray]:
    b = np.asarray(cs.bounds(), dtype=float).ravel()
    return b[:2], b[2:]


def _top_at(region: manifold3d.CrossSection, u: float) -> float:
    """Height of the region's upper edge on the vertical line at ``u`` (its highest point)."""
    rmin, rmax = _bounds(region)
    strip = manifold3d.CrossSection.square((2e-3, rmax[1] - rmin[1] + 2.0)).translate(
        (u - 1e-3, rmin[1] - 1.0))
    hit = region ^ strip
    return float(_bounds(hit)[1][1]) if not hit.is_empty() else float(rmax[1])


def _area_outside(footprint: manifold3d.CrossSection, region: manifold3d.CrossSection,
                  margin_mm: float) -> float:
    need = footprint.offset(margin_mm, manifold3d.JoinType.Round) if margin_mm > 0 else footprint
    return float((need - region).area())


def _to_manifold(mesh: trimesh.Trimesh) -> manifold3d.Manifold:
    m = manifold3d.Manifold(manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint64)))
    if m.status() != manifold3d.Error.NoError:
        raise TacpatError(f"mesh is not a manifold solid ({m.status()}); repair it before augmenting")
    return m


def _read_stl(path: Path, limits: InputLimits) -> trimesh.Trimesh:
    """Parse an STL as a triangle soup, refusing oversized and truncated files before parsing."""
    size = check_file_size(path, limits.max_stl_mb, "the STL", "max_stl_mb")
    if size == 0:
        raise TacpatError(f"{path}: empty STL (0 bytes); export the part again")
    with open(path, "rb") as fh:
        head = fh.read(84)
    n_binary = int.from_bytes(head[80:84], "little") if len(head) == 84 else -1
    is_binary = n_binary >= 0 and size == 84 + 50 * n_binary
    if is_binary and n_binary > limits.max_triangles:
        raise TacpatError(f"{path}: {n_binary} triangles, over the limit of "
                          f"{limits.max_triangles} (limits.max_triangles); simplify the mesh")
    if not is_binary and not head.lstrip().lower().startswith(b"solid"):
        detail = (f"{size} bytes, shorter than the 84-byte binary STL header" if n_binary < 0 else
                  f"its header says {n_binary} triangles ({84 + 50 * n_binary} bytes), the file "
                  f"has {size} bytes")
        raise TacpatError(f"{path}: unreadable STL: truncated or not an STL ({detail}); export it "
                          f"again as binary or ASCII STL")
    try:
        mesh = trimesh.load_mesh(path, file_type="stl", process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types for a bad file
        raise TacpatError(f"{path}: unreadable STL ({type(exc).__name__}: {exc}); export it "
                          f"again as binary or ASCII STL") from None
    if not isinstance(mesh, trimesh.Trimesh):
        raise TacpatError(f"{path}: empty STL (no triangles); export the part again")
    return mesh


def _open_edge_count(mesh: trimesh.Trimesh) -> int:
    edges = mesh.edges_sorted
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int(np.sum(counts != 2))


def _self_intersecting_faces(mesh: trimesh.Trimesh) -> int:
    import pymeshlab  # grid-accelerated test: ~0.15 s for 80k faces

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(mesh.vertices, dtype=np.float64),
                               np.asarray(mesh.faces, dtype=np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    return int(ms.current_mesh().selected_face_number())


def _fmt3(v) -> str:
    return " x ".join(f"{x:.1f}" for x in v)


@functools.lru_cache(maxsize=4)
def load_part_mesh_cached(path: str, sha256: str,
                          limits: InputLimits = DEFAULT_LIMITS) -> trimesh.Trimesh:
    """:func:`load_part_mesh` memoised per process by content hash (quantity > 1 of one STL)."""
    return load_part_mesh(path, limits)
