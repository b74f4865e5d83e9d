"""Sample parts for the sample job and the benchmarks, made with trimesh + manifold3d.

The paper's three parts (§IV-C): stairs 46.2 x 20.3 mm, cylinder D30.2 mm, cube 30.2 mm; plus a
freeform guide vane of ~100k faces. All in mm, part frame with +z up, the bottom at z = 0 and
the footprint centred on the z axis.

Heights the paper does not give are assumptions: stairs 3 steps of 10 mm (10/20/30 mm), cylinder
25 mm tall. A pattern needs a planar face, and a round cylinder has none on its side: the sample
cylinder has a 0.6 mm deep gripping flat on its -y side (8.4 mm wide, the diameter across it is
29.6 mm, so it still fits the paper's D31.5 hole). ``cylinder(flat_depth_mm=0)`` is the plain
cylinder, on which the default rule fails with its reason.

The sample job (``catalogs/sample_job``) commits all four STLs, so ``tacpat augment
catalogs/sample_job/job.yaml --out DIR`` works on a fresh checkout and nothing is generated into a
tracked folder. Its vane is the same design with fewer airfoil sections (4,706 faces, 235 kB:
``SAMPLE_JOB_PARTS``); the ~100k-face vane (5 MB) is made on the fly where its size matters (the
augmentation benchmark, ``write_sample_parts``).
"""

from __future__ import annotations

from pathlib import Path

import manifold3d
import numpy as np
import trimesh

from tacpat.atomic import atomic_write_bytes


def cube(size_mm: float = 30.2) -> trimesh.Trimesh:
    """The paper's cube."""
    return trimesh.creation.box((size_mm,) * 3).apply_translation((0.0, 0.0, size_mm / 2))


def stairs(length_mm: float = 46.2, width_mm: float = 20.3,
           step_heights_mm: tuple[float, ...] = (10.0, 20.0, 30.0)) -> trimesh.Trimesh:
    """Stairs: equal-length steps along x rising to +x, the profile extruded across y."""
    n = len(step_heights_mm)
    xs = np.linspace(0.0, length_mm, n + 1)
    profile = [(xs[0], 0.0), (xs[-1], 0.0)]
    for i in range(n - 1, -1, -1):  # walk back over the step tops
        profile += [(xs[i + 1], step_heights_mm[i]), (xs[i], step_heights_mm[i])]
    # x right, "y" up in the profile plane; extruded along z, then turned so the profile is in xz.
    section = manifold3d.CrossSection([np.array(profile)])
    solid = section.extrude(width_mm).rotate((90.0, 0.0, 0.0))
    return _to_trimesh(solid).apply_translation((-length_mm / 2, width_mm / 2, 0.0))


def cylinder(diameter_mm: float = 30.2, height_mm: float = 25.0, flat_depth_mm: float = 0.6,
             segments: int = 256) -> trimesh.Trimesh:
    """Cylinder on its end, with a gripping flat ``flat_depth_mm`` deep on its -y side (0: none)."""
    r = diameter_mm / 2
    section = manifold3d.CrossSection.circle(r, segments)
    if flat_depth_mm > 0:
        keep = manifold3d.CrossSection.square((2 * r + 2, 2 * r + 2)).translate(
            (-r - 1, -r + flat_depth_mm))
        section = section ^ keep
    return _to_trimesh(section.extrude(height_mm))


def vane(n_faces_target: int = 100_000, chord_mm: float = 36.0, span_mm: float = 60.0,
         twist_deg: float = 15.0) -> trimesh.Trimesh:
    """A guide vane: a twisted NACA 2412 airfoil on a 40 x 16 x 12 mm root block.

    The airfoil is lofted from ``n_sections`` sections of ``n_loop`` points, chosen so the part has
    about ``n_faces_target`` faces. The pattern goes on the root block's flat -y face.
    """
    root = manifold3d.Manifold.cube((40.0, 16.0, 12.0)).translate((-20.0, -8.0, 0.0))
    n_loop = 200
    n_sections = max(3, round(n_faces_target / (2 * n_loop)) + 1)
    n = n_loop // 2 + 1
    x = 0.5 * (1 - np.cos(np.linspace(0.0, np.pi, n)))
    t, m, p = 0.12, 0.02, 0.4
    yt = 5 * t * (0.2969 * np.sqrt(x) - 0.1260 * x - 0.3516 * x**2 + 0.2843 * x**3 - 0.1036 * x**4)
    yc = np.where(x < p, m / p**2 * (2 * p * x - x**2), m / (1 - p) ** 2 * (1 - 2 * p + 2 * p * x - x**2))
    upper = np.column_stack([x, yc + yt])[::-1]        # trailing edge -> leading edge
    lower = np.column_stack([x, yc - yt])[1:-1]        # leading edge -> trailing edge, open ends
    loop = (np.vstack([upper, lower]) - (0.25, 0.0)) * chord_mm  # about the quarter chord
    z = np.linspace(11.0, 12.0 + span_mm, n_sections)  # starts inside the root block
    angles = np.deg2rad(np.linspace(0.0, twist_deg, n_sections))
    rings = []
    for zi, a in zip(z, angles):
        c, s = np.cos(a), np.sin(a)
        xy = loop @ np.array([[c, s], [-s, c]])
        rings.append(np.column_stack([xy, np.full(len(xy), zi)]))
    vertices = np.vstack(rings)
    k = len(loop)
    i = np.arange(k)
    j = (i + 1) % k
    faces = []
    for r in range(n_sections - 1):
        a0, b0 = r * k + i, r * k + j
        a1, b1 = a0 + k, b0 + k
        faces += [np.column_stack([a0, b0, b1]), np.column_stack([a0, b1, a1])]
    cap = np.asarray(manifold3d.triangulate([loop]), dtype=np.int64)
    faces += [cap[:, ::-1], cap + (n_sections - 1) * k]
    skin = trimesh.Trimesh(vertices, np.vstack(faces), process=True)
    if skin.volume < 0:
        skin.invert()
    blade = manifold3d.Manifold(manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(skin.vertices, dtype=np.float64),
        tri_verts=np.ascontiguousarray(skin.faces, dtype=np.uint64)))
    return _to_trimesh(root + blade)


SAMPLE_PARTS = {"stairs": stairs, "cylinder": cylinder, "cube": cube, "vane": vane}
SAMPLE_JOB_VANE_FACES = 4_000
# The committed STLs of catalogs/sample_job/parts (regenerate with write_sample_job_parts).
SAMPLE_JOB_PARTS = {**SAMPLE_PARTS, "vane": lambda: vane(n_faces_target=SAMPLE_JOB_VANE_FACES)}


def write_sample_parts(folder: str | Path, names: list[str] | None = None) -> dict[str, Path]:
    """Write the sample parts as binary STLs ``<name>.stl`` (atomically). Returns name -> path."""
    folder = Path(folder)
    out = {}
    for name in names or list(SAMPLE_PARTS):
        path = folder / f"{name}.stl"
        atomic_write_bytes(path, SAMPLE_PARTS[name]().export(file_type="stl"))
        out[name] = path
    return out


def write_sample_job_parts(folder: str | Path) -> dict[str, Path]:
    """Write the sample job's STLs (``SAMPLE_JOB_PARTS``, the small vane) atomically."""
    folder = Path(folder)
    out = {}
    for name, make in SAMPLE_JOB_PARTS.items():
        out[name] = atomic_write_bytes(folder / f"{name}.stl", make().export(file_type="stl"))
    return out


def ensure_sample_parts(folder: str | Path, names: list[str] | None = None) -> dict[str, Path]:
    """Write the sample parts that are missing in ``folder`` (e.g. the generated vane.stl).

    Existing files are left alone (the committed STLs stay byte-identical). Returns name -> path.
    """
    folder = Path(folder)
    names = names or list(SAMPLE_PARTS)
    missing = [n for n in names if not (folder / f"{n}.stl").is_file()]
    if missing:
        write_sample_parts(folder, missing)
    return {n: folder / f"{n}.stl" for n in names}


def _to_trimesh(solid: manifold3d.Manifold) -> trimesh.Trimesh:
    mesh = solid.to_mesh64()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties[:, :3], dtype=float),
                           np.asarray(mesh.tri_verts, dtype=np.int64))
