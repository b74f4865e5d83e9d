"""Build-job augmentation killed with SIGKILL at random moments (`tacpat augment JOB --out DIR`).

Jobs of six cubes, carved by two worker processes; the whole process group is killed. A quarter of
the kills hit the command started cold, the rest the same CLI entry point started warm
(faults.WarmStarter), where the carve and the writes are. After every
kill, what is visible in the output folder must be whole: every ``*.stl`` is a complete,
watertight binary STL; the job catalog reads, and each augmented row names an STL whose SHA-256
matches; ``job.3mf`` (if any) is a valid 3MF; the job holds leases only for its own parts, and an
augmented row's pattern is the lease its part holds. After ``KILLS_PER_JOB`` kills an undisturbed
rerun must complete the job: every part augmented, each part leased exactly once over the whole
campaign (one ``lease`` event, no release), its catalog pattern = its lease, no lease leaked
(none for parts outside the job), the 3MF holding every part. Then the job's leases are released
(as packing does) and the next job starts.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections import Counter
from pathlib import Path

import trimesh
from faults import TACPAT, Campaign, WarmStarter, cli_main, run, run_and_kill, timed_run

from tacpat import sample_parts
from tacpat.augment import LeaseStore, read_catalog

PARTS_PER_JOB = 6
KILLS_PER_JOB = 3


def _setup(tmp: Path) -> None:
    r = run([TACPAT, "library", "build", "--size", "30", "--seed", "7", "--out",
             str(tmp / "lib.parquet")], tmp)
    assert r.returncode == 0, r.stderr
    sample_parts.write_sample_parts(tmp / "parts", ["cube"])
    (tmp / "cfg.yaml").write_text("library:\n  catalog: lib.parquet\naugment:\n"
                                  "  lease_db: leases.sqlite\n  workers: 2\n  cache_dir: cache\n")


def _job(tmp: Path, n: int) -> tuple[str, list[str], Path]:
    job = f"KILL-{n:03d}"
    (tmp / f"{job}.yaml").write_text(
        f"job: {job}\nparts:\n  - {{id: cube, stl: parts/cube.stl, quantity: {PARTS_PER_JOB}, "
        f"order: O-{n}, destination: BOX-{n}}}\n")
    return job, [f"cube-{k}" for k in range(1, PARTS_PER_JOB + 1)], tmp / f"{job}.yaml"


def _check_visible(out: Path, job: str, parts: list[str], store: LeaseStore) -> int:
    """What a user (or the next stage) can see is whole; returns the augmented row count."""
    for stl in sorted((out / "stl").glob("*.stl")) if (out / "stl").is_dir() else []:
        data = stl.read_bytes()
        assert len(data) >= 84, f"{stl.name}: truncated"
        n = int.from_bytes(data[80:84], "little")
        assert len(data) == 84 + 50 * n, f"{stl.name}: half-written ({len(data)} bytes, {n} faces)"
        mesh = trimesh.load_mesh(stl, file_type="stl")
        assert mesh.is_watertight, f"{stl.name}: not watertight"
    held = {a.part: a.pattern_id for a in store.active(job)}
    assert set(held) <= set(parts), f"leases for unknown parts {set(held) - set(parts)}"
    augmented = 0
    if (out / "job_catalog.parquet").exists():
        for row in read_catalog(out / "job_catalog.parquet"):
            if row["status"] != "augmented":
                continue
            augmented += 1
            f = out / row["output_stl"]
            assert f.is_file(), f"catalog names {row['output_stl']}, which is missing"
            assert hashlib.sha256(f.read_bytes()).hexdigest() == row["output_sha256"]
            assert held.get(row["part"]) == row["pattern_id"], f"{row['part']}: lease mismatch"
    if (out / "job.3mf").exists():
        with zipfile.ZipFile(out / "job.3mf") as z:
            assert z.testzip() is None, "job.3mf: corrupt member"
        trimesh.load(out / "job.3mf", file_type="3mf")
    return augmented


def _check_complete(out: Path, job: str, parts: list[str], store: LeaseStore) -> None:
    rows = {r["part"]: r for r in read_catalog(out / "job_catalog.parquet")}
    assert set(rows) == set(parts)
    assert all(r["status"] == "augmented" for r in rows.values()), [r["reason"] for r in rows.values()]
    held = {a.part: a.pattern_id for a in store.active(job)}
    assert held == {p: rows[p]["pattern_id"] for p in parts}, "no lease leaked or missing"
    log = store.log(job)
    assert Counter(e["part"] for e in log if e["event"] == "lease") == Counter(parts), \
        "every part leased exactly once"
    assert not [e for e in log if e["event"] == "release"], "no lease given back and re-taken"
    scene = trimesh.load(out / "job.3mf", file_type="3mf")
    assert len(scene.geometry) == len(parts)
    assert json.loads((out / "report.json").read_text())["augmented"] == len(parts)


def _work_s(out: Path) -> float:
    """The augmentation's own time (hash, lease, carve, outputs) in the run's report."""
    return json.loads((out / "report.json").read_text())["wall_s"]


def test_augmentation_survives_sigkill(tmp_path, kills, campaign_seed):
    _setup(tmp_path)
    store = LeaseStore(tmp_path / "leases.sqlite")
    job, parts, manifest = _job(tmp_path, 0)
    out = tmp_path / "out" / job
    args = ["augment", str(manifest), "--out", str(out), "--config", "cfg.yaml"]
    r, ref_s = timed_run([TACPAT, *args], tmp_path)          # the reference run (not killed)
    assert r.returncode == 0, r.stderr
    work_s = _work_s(out)
    _check_complete(out, job, parts, store)
    store.release(job, reason="packed")
    warm = WarmStarter()
    job, parts, manifest = _job(tmp_path, 1)                 # the warm reference run
    out = tmp_path / "out" / job
    ref = warm.run_and_kill(cli_main, (["augment", str(manifest), "--out", str(out), "--config",
                                        "cfg.yaml"],), tmp_path, 600)
    assert not ref.killed and ref.returncode == 0, ref
    _check_complete(out, job, parts, store)
    store.release(job, reason="packed")
    camp = Campaign("augment", campaign_seed, ref_s, tail_s=1.5 * work_s + 0.5,
                    warm_reference_s=ref.duration_s, warm_tail_s=1.5 * _work_s(out) + 0.5)
    n_job, i, partial = 2, 0, 0
    while camp.kills < kills:
        job, parts, manifest = _job(tmp_path, n_job)
        out = tmp_path / "out" / job
        args = ["augment", str(manifest), "--out", str(out), "--config", "cfg.yaml"]
        for k in range(KILLS_PER_JOB):
            if camp.mode(i) == "cold":
                o = run_and_kill([TACPAT, *args], tmp_path, camp.kill_moment(i))
            else:
                o = warm.run_and_kill(cli_main, (args,), tmp_path, camp.kill_moment(i))
            camp.observe(o, whole_job=k == 0)
            i += 1
            assert o.killed or o.returncode == 0, f"unkilled run failed (rc {o.returncode})"
            done = _check_visible(out, job, parts, store)
            camp.save(complete=False)
            partial += 0 < done < len(parts)
        r = warm.run_and_kill(cli_main, (args,), tmp_path, 600)  # the rerun completes the job
        assert not r.killed and r.returncode == 0, r
        _check_complete(out, job, parts, store)
        store.release(job, reason="packed")
        n_job += 1
    leftovers = sum(1 for p in (tmp_path / "out").rglob(".*.tmp"))
    camp.checks = {"jobs": n_job, "parts": n_job * PARTS_PER_JOB,
                   "kills_leaving_a_partial_job": partial, "hidden_temp_files_left": leftovers,
                   "half_written_visible": 0, "double_leases": 0, "leaked_leases": 0}
    camp.save()
    print(f"augment: seed {campaign_seed}, {camp.kills} kills over {n_job - 2} jobs "
          f"({partial} left a partly done job), reference cold {ref_s:.1f} s, warm "
          f"{ref.duration_s:.1f} s (work {work_s:.2f} s)")
