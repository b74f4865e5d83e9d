"""Bad STLs from outside: rejected with a clear reason or repaired when that is safe; never a
crash, never a wrong carve.

"Wrong carve" is checked independently of `carve`'s own verification: the carved mesh must be
watertight, have lost exactly pattern area x depth (1 %), and differ from the source only inside
the pattern's slot (every new vertex lies within the cutter's bounding box at the placement).
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tacpat import sample_parts
from tacpat.augment import CarveSettings, augment_job, carve, find_placement, load_manifest
from tacpat.augment.leases import LeaseStore
from tacpat.augment.part import load_part_mesh
from tacpat.errors import TacpatError
from tacpat.geometry import pattern_solid
from tacpat.limits import InputLimits
from tacpat.pattern import Pattern

CUBE = sample_parts.cube(20.0)
GOOD = CUBE.export(file_type="stl")


def _pattern(pid: int = 100) -> Pattern:
    g = np.linspace(-2.5, 2.5, 4)
    tris = []
    for i in range(3):
        for j in range(3):
            if (i + 2 * j) % 3:
                p00, p10, p01, p11 = (g[i], g[j]), (g[i + 1], g[j]), (g[i], g[j + 1]), (g[i + 1], g[j + 1])
                tris += [[p00, p10, p11], [p00, p11, p01]]
    return Pattern(pattern_id=pid, triangles_mm=np.array(tris))


def _stl(mesh_or_bytes) -> bytes:
    return mesh_or_bytes if isinstance(mesh_or_bytes, bytes) else mesh_or_bytes.export(file_type="stl")


def _bad_cases() -> dict[str, tuple[bytes, str | None]]:
    """name -> (file bytes, expected words in the reason; None = repaired and accepted)."""
    v_nan = CUBE.vertices.copy()
    v_nan[0, 0] = np.nan
    sliver = np.vstack([CUBE.faces, [[0, 0, 1]]])
    inverted = CUBE.copy()
    inverted.invert()
    flipped = CUBE.faces.copy()
    flipped[0] = flipped[0][::-1]
    lie = bytearray(GOOD)
    lie[80:84] = struct.pack("<I", 10**9)
    return {
        "truncated": (GOOD[: len(GOOD) // 2], "truncated"),
        "header only": (GOOD[:60], "truncated"),
        "triangle count lies": (bytes(lie), "truncated"),
        "binary garbage": (np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes(),
                           "unreadable STL"),
        "empty file": (b"", "empty STL"),
        "ascii garbage": (b"solid x\n facet normal 0 0 1\n  outer loop\n   vertex 1 2\n", "STL"),
        "NaN vertex": (_stl(trimesh.Trimesh(v_nan, CUBE.faces, process=False)), "NaN"),
        "open mesh": (_stl(trimesh.Trimesh(CUBE.vertices, CUBE.faces[:-1], process=False)),
                      "not watertight"),
        "one flipped triangle": (_stl(trimesh.Trimesh(CUBE.vertices, flipped, process=False)),
                                 "winding"),
        "metres": (_stl(sample_parts.cube(0.02)), "millimetres"),
        "zero-area triangle": (_stl(trimesh.Trimesh(CUBE.vertices, sliver, process=False)), None),
        "inverted normals": (_stl(inverted), None),
    }


@pytest.mark.parametrize("name", list(_bad_cases()))
def test_bad_stl_is_rejected_with_reason_or_safely_repaired(tmp_path, name):
    data, words = _bad_cases()[name]
    path = tmp_path / "part.stl"
    path.write_bytes(data)
    if words is None:
        mesh = load_part_mesh(path)
        assert mesh.is_watertight and mesh.volume == pytest.approx(8000.0)
        _assert_right_carve(mesh, _pattern())
    else:
        with pytest.raises(TacpatError, match=words) as err:
            load_part_mesh(path)
        assert str(path) in str(err.value)


def test_huge_stl_is_refused_before_parsing(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=10)    # 20,480 triangles
    path = tmp_path / "huge.stl"
    path.write_bytes(sphere.export(file_type="stl"))
    with pytest.raises(TacpatError, match="limits.max_triangles"):
        load_part_mesh(path, InputLimits(max_triangles=10_000))
    with pytest.raises(TacpatError, match="limits.max_stl_mb"):
        load_part_mesh(path, InputLimits(max_stl_mb=0.5))
    # A header claiming 100 million triangles is refused from the header (never allocated).
    claim = tmp_path / "claim.stl"
    claim.write_bytes(b"\0" * 80 + struct.pack("<I", 100_000_000))
    with pytest.raises(TacpatError, match="truncated"):
        load_part_mesh(claim)


def _assert_right_carve(mesh: trimesh.Trimesh, pattern: Pattern) -> None:
    placement = find_placement(mesh, pattern, CarveSettings())
    result = carve(mesh, pattern, placement)
    out = result.mesh
    assert out.is_watertight
    expected = pattern.area_mm2 * pattern.depth_mm
    assert abs((mesh.volume - out.volume) - expected) <= 0.01 * expected
    cutter = pattern_solid(pattern, 0.2).apply_transform(placement.T_part_pattern)
    lo, hi = cutter.bounds - 1e-6, cutter.bounds + 1e-6
    original = {tuple(np.round(v, 6)) for v in mesh.vertices}
    new = np.array([v for v in out.vertices if tuple(np.round(v, 6)) not in original])
    assert len(new), "the carve changed nothing"
    assert np.all((new >= lo[0]) & (new <= hi[1])), "geometry changed outside the pattern's slot"


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=st.lists(st.tuples(st.integers(0, len(GOOD) - 1), st.integers(0, 255)),
                      min_size=1, max_size=6),
       cut=st.one_of(st.none(), st.integers(0, len(GOOD))))
def test_corrupted_stl_bytes_never_crash_nor_carve_wrongly(tmp_path, edits, cut):
    data = bytearray(GOOD)
    for offset, value in edits:
        data[offset] = value
    if cut is not None:
        data = data[:cut]
    path = tmp_path / "fuzz.stl"
    path.write_bytes(bytes(data))
    try:
        mesh = load_part_mesh(path)
    except TacpatError as exc:
        assert str(path) in str(exc)
        return
    try:
        _assert_right_carve(mesh, _pattern())
    except TacpatError:
        pass  # refused with a reason (e.g. no flat face left): fine, nothing written


def test_a_job_with_bad_stls_carves_the_good_parts_and_names_each_failure(tmp_path):
    parts = tmp_path / "parts"
    parts.mkdir()
    lines = []
    for k, (name, (data, words)) in enumerate(_bad_cases().items()):
        (parts / f"b{k}.stl").write_bytes(data)
        lines.append(f"  - {{id: b{k}, stl: parts/b{k}.stl, order: O, destination: BOX}}")
    (parts / "good.stl").write_bytes(GOOD)
    lines.append("  - {id: good, stl: parts/good.stl, order: O, destination: BOX}")
    (tmp_path / "job.yaml").write_text("job: BAD-STLS\nparts:\n" + "\n".join(lines) + "\n")
    store = LeaseStore(tmp_path / "l.sqlite")
    patterns = [_pattern(100 + k) for k in range(30)]
    report = augment_job(load_manifest(tmp_path / "job.yaml"), tmp_path / "out", patterns, "v",
                         store, workers=2, show_progress=False, write_3mf=False)
    rows = {r["part"]: r for r in report.rows}
    for k, (name, (_, words)) in enumerate(_bad_cases().items()):
        row = rows[f"b{k}"]
        if words is None:
            assert row["status"] == "augmented", (name, row["reason"])
        else:
            assert row["status"] == "failed" and words.lower() in row["reason"].lower(), (name, row)
    assert rows["good"]["status"] == "augmented"
    # Failed parts hold no lease; every augmented part holds exactly its own.
    held = {a.part: a.pattern_id for a in store.active("BAD-STLS")}
    assert held == {p: r["pattern_id"] for p, r in rows.items() if r["status"] == "augmented"}
    stls = sorted(p.name for p in (tmp_path / "out" / "stl").glob("*.stl"))
    assert stls == sorted(r["output_stl"].split("/")[-1] for r in rows.values()
                          if r["status"] == "augmented")
