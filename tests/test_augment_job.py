"""Augmenting a build job: manifests, leases, parallel parts, outputs, idempotent re-runs, CLI."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh
from grid_triangles import square_grid_triangles_mm

from tacpat import sample_parts
from tacpat.augment import CATALOG_SCHEMA, LeaseStore, augment_job, load_manifest, read_catalog
from tacpat.augment.job import _augment_one as _real_augment_one
from tacpat.errors import TacpatError
from tacpat.pattern import Pattern

VERSION = "vtest-1"


def grid_patterns(n: int) -> list[Pattern]:
    tris = square_grid_triangles_mm()
    rng = np.random.default_rng(42)
    return [Pattern(pattern_id=100 + k, triangles_mm=tris[rng.choice(18, int(rng.integers(10, 16)),
                                                                     replace=False)])
            for k in range(n)]


def _parts(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    sample_parts.write_sample_parts(folder, ["cube", "stairs", "cylinder"])
    (folder / "junk.stl").write_bytes(b"solid junk\n this is not an stl\n")
    box = trimesh.creation.box((20, 20, 20))
    (folder / "open.stl").write_bytes(trimesh.Trimesh(box.vertices, box.faces[:-2]).export(file_type="stl"))
    (folder / "tiny.stl").write_bytes(sample_parts.cube(4.0).export(file_type="stl"))
    return folder


MANIFEST = """\
job: {job}
parts:
  - {{id: cube, stl: parts/cube.stl, quantity: 2, order: ORD-1, destination: BOX-C}}
  - {{id: stairs, stl: parts/stairs.stl, order: ORD-2, destination: BOX-S}}
  - {{id: cyl, stl: parts/cylinder.stl, order: ORD-2, destination: BOX-Y}}
  - {{id: junk, stl: parts/junk.stl, order: ORD-3, destination: BOX-J}}
  - {{id: open, stl: parts/open.stl, order: ORD-3, destination: BOX-J}}
  - {{id: tiny, stl: parts/tiny.stl, order: ORD-3, destination: BOX-J}}
  - {{id: gone, stl: parts/missing.stl, order: ORD-3, destination: BOX-J}}
  - {{id: stairs, stl: parts/stairs.stl, order: ORD-9, destination: BOX-S}}
  - {{id: nodest, stl: parts/cube.stl, order: ORD-9}}
"""


@pytest.fixture
def job_dir(tmp_path):
    _parts(tmp_path / "parts")
    (tmp_path / "job.yaml").write_text(MANIFEST.format(job="J-1"))
    return tmp_path


def test_job_augments_good_parts_and_reports_each_bad_one(job_dir):
    store = LeaseStore(job_dir / "leases.sqlite")
    manifest = load_manifest(job_dir / "job.yaml")
    out = job_dir / "out"
    report = augment_job(manifest, out, grid_patterns(20), VERSION, store, workers=2,
                         show_progress=False)
    by_part = {r["part"]: r for r in report.rows}
    assert sorted(r["part"] for r in report.done) == ["cube-1", "cube-2", "cyl", "stairs"]
    reasons = {r["part"]: r["reason"] for r in report.failed}
    assert "unreadable STL" in reasons["junk"] or "empty STL" in reasons["junk"]
    assert "not watertight" in reasons["open"]
    assert "no planar face" in reasons["tiny"]
    assert "no such STL" in reasons["gone"]
    assert "duplicate part id 'stairs'" in reasons["stairs@8"]
    assert "destination" in reasons["nodest"]

    # Every augmented part: its own pattern, a watertight STL named with pattern and part.
    done = report.done
    assert len({r["pattern_id"] for r in done}) == len(done)
    for r in done:
        path = out / r["output_stl"]
        assert path.name == f"p{r['pattern_id']:04d}_{r['part']}.stl"
        assert trimesh.load_mesh(path).is_watertight
        assert r["removed_volume_mm3"] == pytest.approx(r["expected_volume_mm3"], rel=0.01)
        assert len(r["T_part_pattern"]) == 16 and r["face"] == "-y"
    # Failed parts hold no lease; augmented parts do.
    held = {lease.part: lease.pattern_id for lease in store.active("J-1")}
    assert held == {r["part"]: r["pattern_id"] for r in done}
    assert all(r["pattern_id"] is None for r in report.failed)

    # Catalog: documented schema, one row per part, readable by plain pyarrow.
    table = pq.read_table(out / "job_catalog.parquet")
    assert table.schema.equals(CATALOG_SCHEMA)
    assert table.num_rows == len(manifest.parts)
    row = by_part["cube-1"]
    T = np.array(row["T_part_pattern"]).reshape(4, 4)
    # pattern z points into the part: the -y face is carved towards +y
    assert np.allclose(T[:3, 2], [0, 1, 0]) and row["destination"] == "BOX-C"
    assert row["source_sha256"] and row["library_version"] == VERSION
    # 3MF with every augmented part, and the report.
    scene = trimesh.load(out / "job.3mf")
    assert len(scene.geometry) == len(done)
    summary = json.loads((out / "report.json").read_text())
    assert summary["augmented"] == 4 and summary["failed"] == len(report.failed)
    assert "not watertight" in (out / "report.md").read_text()
    assert not list(out.rglob(".*.tmp"))


def test_rerun_is_idempotent_and_a_failed_part_is_retried(job_dir):
    store = LeaseStore(job_dir / "leases.sqlite")
    manifest = load_manifest(job_dir / "job.yaml")
    out = job_dir / "out"
    first = augment_job(manifest, out, grid_patterns(20), VERSION, store, workers=1,
                        show_progress=False, cache_dir=job_dir / "cache")
    # Pattern solids went to the geometry cache, one per carved pattern, under the version.
    assert len(list((job_dir / "cache" / VERSION).rglob("solid-*.npz"))) == len(first.done)
    stamps = {p: p.stat().st_mtime_ns for p in (out / "stl").iterdir()}
    stamps[out / "job.3mf"] = (out / "job.3mf").stat().st_mtime_ns
    leases_before = store.active()

    # Fix the part that had no room: the re-run carves only it, with one new lease.
    (job_dir / "parts" / "tiny.stl").write_bytes(sample_parts.cube(20.0).export(file_type="stl"))
    second = augment_job(load_manifest(job_dir / "job.yaml"), out, grid_patterns(20), VERSION,
                         store, workers=2, show_progress=False)
    assert second.reused == len(first.done)
    assert {p: p.stat().st_mtime_ns for p in stamps if p.suffix == ".stl"} == {
        p: t for p, t in stamps.items() if p.suffix == ".stl"}
    assert len(trimesh.load(out / "job.3mf").geometry) == len(first.done) + 1  # rewritten: new part
    assert {r["part"] for r in second.done} == {r["part"] for r in first.done} | {"tiny"}
    after = store.active()
    assert [lease for lease in after if lease.part != "tiny"] == leases_before
    assert len(after) == len(leases_before) + 1
    again = augment_job(load_manifest(job_dir / "job.yaml"), out, grid_patterns(20), VERSION,
                        store, workers=2, show_progress=False)
    assert again.reused == len(second.done) and store.active() == after
    third_stamp = (out / "job.3mf").stat().st_mtime_ns
    augment_job(load_manifest(job_dir / "job.yaml"), out, grid_patterns(20), VERSION, store,
                workers=1, show_progress=False)
    assert (out / "job.3mf").stat().st_mtime_ns == third_stamp  # nothing changed: not rewritten
    # A part dropped from the manifest gives its pattern back.
    (job_dir / "job.yaml").write_text(MANIFEST.format(job="J-1").replace("quantity: 2", "quantity: 1"))
    fewer = augment_job(load_manifest(job_dir / "job.yaml"), out, grid_patterns(20), VERSION,
                        store, workers=1, show_progress=False)
    cube_patterns = {r["part"]: r["pattern_id"] for r in again.rows if r["part"].startswith("cube")}
    assert {r["part"] for r in fewer.done} == {"cube", "stairs", "cyl", "tiny"}
    assert sorted(fewer.dropped) == sorted(cube_patterns.items())
    assert {lease.part for lease in store.active()} == {"cube", "stairs", "cyl", "tiny"}
    with pytest.raises(TacpatError, match="holds job 'J-1'"):
        (job_dir / "other.yaml").write_text(MANIFEST.format(job="J-2"))
        augment_job(load_manifest(job_dir / "other.yaml"), out, grid_patterns(20), VERSION, store)


def test_library_exhausted_fails_only_the_parts_without_a_pattern(tmp_path):
    folder = _parts(tmp_path / "parts")
    (tmp_path / "a.yaml").write_text(f"job: A\nparts:\n  - {{id: c, stl: {folder}/cube.stl, "
                                     f"quantity: 3, order: o, destination: d}}\n")
    store = LeaseStore(tmp_path / "l.sqlite")
    patterns = grid_patterns(2)
    report = augment_job(load_manifest(tmp_path / "a.yaml"), tmp_path / "out", patterns, VERSION,
                         store, workers=1, show_progress=False, write_3mf=False)
    assert [r["status"] for r in report.rows] == ["augmented", "augmented", "failed"]
    assert "library exhausted" in report.rows[2]["reason"]
    # Packing (releasing) a part returns its pattern to the pool; the next job reuses it.
    released = store.release("A", ["c-1"], reason="packed")
    assert [r.pattern_id for r in released] == [report.rows[0]["pattern_id"]]
    (tmp_path / "b.yaml").write_text(f"job: B\nparts:\n  - {{id: c, stl: {folder}/cube.stl, "
                                     f"order: o, destination: d}}\n")
    b = augment_job(load_manifest(tmp_path / "b.yaml"), tmp_path / "outb", patterns, VERSION,
                    store, workers=1, show_progress=False, write_3mf=False)
    assert b.rows[0]["pattern_id"] == report.rows[0]["pattern_id"]
    with pytest.raises(TacpatError, match="refusing"):
        store.release()


def _run_job(args):
    job_file, out, db, barrier = args
    barrier.wait()
    report = augment_job(load_manifest(job_file), out, grid_patterns(60), VERSION, LeaseStore(db),
                         workers=1, show_progress=False, write_3mf=False)
    return [r["pattern_id"] for r in report.done]


def _lease_many(args):
    db, job, barrier = args
    store = LeaseStore(db)
    barrier.wait()
    got = []
    for k in range(40):
        got += [v for v in store.lease(job, [f"p{k}"], range(1000)).values() if v is not None]
    return got


def test_two_jobs_at_the_same_time_never_share_a_pattern(tmp_path):
    folder = _parts(tmp_path / "parts")
    db = tmp_path / "leases.sqlite"
    LeaseStore(db)
    ctx = mp.get_context("fork")
    with ctx.Manager() as manager:
        barrier = manager.Barrier(2)
        with ctx.Pool(2) as pool:
            a, b = pool.map(_lease_many, [(db, "JA", barrier), (db, "JB", barrier)])
        assert len(a) == len(b) == 40 and not set(a) & set(b)

        jobs = []
        for name in ("X", "Y"):
            path = tmp_path / f"{name}.yaml"
            path.write_text(f"job: {name}\nparts:\n  - {{id: c, stl: {folder}/cube.stl, "
                            f"quantity: 20, order: o, destination: d}}\n")
            jobs.append((path, tmp_path / f"out{name}", db, barrier))
        barrier = manager.Barrier(2)
        jobs = [j[:3] + (barrier,) for j in jobs]
        with ctx.Pool(2) as pool:
            x, y = pool.map(_run_job, jobs)
    assert len(x) == len(y) == 20 and not set(x) & set(y)


def test_csv_manifest_and_entry_validation(tmp_path):
    folder = _parts(tmp_path / "parts")
    (tmp_path / "job.csv").write_text(
        "job,id,stl,quantity,order,destination,face,center_x_mm,center_y_mm,center_z_mm\n"
        f"C1,a,{folder}/cube.stl,2,O1,B1,,,,\n"
        "C1,b,parts/cube.stl,1,O1,B2,+x,15.1,0,20\n"
        "C1,c,parts/cube.stl,zero,O1,B2,,,,\n"
        "C1,d,parts/cube.stl,1,O1,B2,up,,,\n")
    m = load_manifest(tmp_path / "job.csv")
    assert m.job == "C1"
    assert [p.part for p in m.parts] == ["a-1", "a-2", "b", "c", "d"]
    assert m.parts[2].choice.face == "+x" and m.parts[2].choice.center_mm == (15.1, 0.0, 20.0)
    assert m.parts[2].stl_path == (folder / "cube.stl").resolve()
    assert "quantity" in m.parts[3].error and "face" in m.parts[4].error
    for bad, match in [("job: 'has space'\nparts: []\n", "job id"),
                       ("job: J\nparts: []\n", "no parts"),
                       ("job: J\nextra: 1\nparts: [{id: a}]\n", "unknown top-level"),
                       ("[unclosed\n", "not valid YAML")]:
        (tmp_path / "bad.yaml").write_text(bad)
        with pytest.raises(TacpatError, match=match):
            load_manifest(tmp_path / "bad.yaml")
    with pytest.raises(TacpatError, match="no such job manifest"):
        load_manifest(tmp_path / "nope.yaml")


def test_cli_augments_the_job_and_releases(job_dir):
    cfg = job_dir / "line_config.yaml"
    catalog = Path(__file__).resolve().parent.parent / "catalogs" / "patterns.parquet"
    cfg.write_text(f"library:\n  catalog: {catalog}\naugment:\n  lease_db: leases.sqlite\n  workers: 1\n")
    tacpat = [str(Path(sys.executable).parent / "tacpat")]
    run = subprocess.run(tacpat + ["augment", str(job_dir / "job.yaml"), "--out", str(job_dir / "out"),
                                   "--config", str(cfg), "--json", "--no-3mf"],
                         check=False, capture_output=True, text=True, timeout=300)
    assert run.returncode == 1, run.stderr  # some parts of this job fail on purpose
    summary = json.loads(run.stdout)
    assert summary["augmented"] == 4 and summary["failed"] == 6
    assert read_catalog(job_dir / "out" / "job_catalog.parquet")[0]["part"] == "cube-1"
    rel = subprocess.run(tacpat + ["augment", "release", "--job", "J-1", "--part", "cube-1",
                                   "--config", str(cfg), "--json"], check=False, capture_output=True, text=True)
    assert rel.returncode == 0 and [r["part"] for r in json.loads(rel.stdout)] == ["cube-1"]
    bad = subprocess.run(tacpat + ["augment", str(job_dir / "missing.yaml"), "--out", "x",
                                   "--config", str(cfg)], check=False, capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and "no such job manifest" in bad.stderr


def test_parallel_and_serial_runs_give_the_same_parts(tmp_path):
    folder = _parts(tmp_path / "parts")
    (tmp_path / "j.yaml").write_text(
        f"job: P\nparts:\n  - {{id: c, stl: {folder}/cube.stl, quantity: 4, order: o, destination: d}}\n"
        f"  - {{id: s, stl: {folder}/stairs.stl, quantity: 2, order: o, destination: d}}\n")
    results = []
    for workers in (1, 2):
        report = augment_job(load_manifest(tmp_path / "j.yaml"), tmp_path / f"out{workers}",
                             grid_patterns(10), VERSION, LeaseStore(tmp_path / f"l{workers}.sqlite"),
                             workers=workers, show_progress=False, write_3mf=False)
        results.append([(r["part"], r["pattern_id"], r["output_sha256"], r["T_part_pattern"])
                        for r in report.rows])
    assert results[0] == results[1] and len(results[0]) == 6


def _crash_on_boom(task):
    if task[0] == "boom":
        os._exit(3)  # what a native segfault in a mesh library looks like to the pool
    return _real_augment_one(task)


def test_a_crashing_worker_fails_only_its_part(tmp_path, monkeypatch):
    import tacpat.augment.job as job_module

    # The pool pickles the task function by name; forked workers see the patched module.
    monkeypatch.setattr(job_module, "_augment_one", _crash_on_boom)
    folder = _parts(tmp_path / "parts")
    (tmp_path / "j.yaml").write_text(
        f"job: K\nparts:\n  - {{id: c, stl: {folder}/cube.stl, quantity: 3, order: o, destination: d}}\n"
        f"  - {{id: boom, stl: {folder}/stairs.stl, order: o, destination: d}}\n")
    store = LeaseStore(tmp_path / "l.sqlite")
    report = augment_job(load_manifest(tmp_path / "j.yaml"), tmp_path / "out", grid_patterns(10),
                         VERSION, store, workers=2, show_progress=False, write_3mf=False)
    status = {r["part"]: r["status"] for r in report.rows}
    assert status == {"c-1": "augmented", "c-2": "augmented", "c-3": "augmented", "boom": "failed"}
    assert "crashed" in report.failed[0]["reason"]
    assert {lease.part for lease in store.active()} == {"c-1", "c-2", "c-3"}
