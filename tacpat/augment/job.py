"""Augmenting a build job: lease patterns, carve every part in parallel, write the job outputs.

Outputs in the job's output folder (every file written atomically)::

    stl/p<pattern:04d>_<part>.stl   each augmented part (the paper's label: pattern number + part)
    job_catalog.parquet              one row per part, the columns of CATALOG_SCHEMA (below)
    job.3mf                          all augmented parts, laid out in the MJF build volume
    report.json, report.md           parts done, parts failed and why

Job catalog columns (read by the sort-and-pack run):

=====================  ==============  ===========================================================
column                 type            meaning
=====================  ==============  ===========================================================
job                    string          job id from the manifest
part                   string          part instance id (unique in the job)
line                   string          manifest entry id the part comes from
order                  string          order / customer reference
destination            string          shadow box the part must reach
source_stl             string          absolute path of the source STL
source_sha256          string          SHA-256 of the source STL file (null: unreadable)
pattern_id             int64           leased pattern (null: none)
library_version        string          pattern library version the pattern comes from
face                   string          outward side of the carved face: +x -x +y -y +z -z
facet                  int64           index of the planar facet in the source mesh (see part.py)
T_part_pattern         list<float64>   16 floats, row-major 4x4, mm: pattern frame -> part frame
status                 string          "augmented" or "failed"
reason                 string          why the part failed (null when augmented)
output_stl             string          augmented STL, relative to the output folder
output_sha256          string          SHA-256 of the augmented STL
removed_volume_mm3     float64         volume the carve removed (checked: area x depth +- 1%)
expected_volume_mm3    float64         pattern area x depth
augmented_at           string          UTC time of the carve, ISO 8601
=====================  ==============  ===========================================================

Re-running a job into the same folder is idempotent: a part whose row says augmented, whose
source STL is unchanged and whose output STL is intact is not redone, and a part that already
holds a lease keeps its pattern. A part that fails gives its lease back.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import signal
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import trimesh

from tacpat.atomic import atomic_write_bytes
from tacpat.augment.carve_worker import CRASH_REASON, carve_with_deadline, timeout_reason
from tacpat.augment.leases import LeaseStore
from tacpat.augment.manifest import JobManifest, PartInstance
from tacpat.augment.part import (
    BUILD_VOLUME_MM,
    CarveSettings,
    carve,
    find_placement,
    load_part_mesh_cached,
    sha256_file,
    write_stl,
)
from tacpat.errors import TacpatError
from tacpat.geometry import GeometryCache
from tacpat.limits import InputLimits
from tacpat.pattern import Pattern
from tacpat.progress import progress_bar
from tacpat.security import is_inside

CATALOG_NAME = "job_catalog.parquet"
CATALOG_SCHEMA = pa.schema([
    ("job", pa.string()), ("part", pa.string()), ("line", pa.string()), ("order", pa.string()),
    ("destination", pa.string()), ("source_stl", pa.string()), ("source_sha256", pa.string()),
    ("pattern_id", pa.int64()), ("library_version", pa.string()), ("face", pa.string()),
    ("facet", pa.int64()), ("T_part_pattern", pa.list_(pa.float64(), 16)), ("status", pa.string()),
    ("reason", pa.string()), ("output_stl", pa.string()), ("output_sha256", pa.string()),
    ("removed_volume_mm3", pa.float64()), ("expected_volume_mm3", pa.float64()),
    ("augmented_at", pa.string()),
])
_LAYOUT_GAP_MM = 5.0


@dataclass
class JobReport:
    job: str
    out_dir: Path
    rows: list[dict]
    reused: int = 0
    dropped: list = field(default_factory=list)  # (part, pattern) released: no longer in the manifest
    wall_s: float = 0.0
    workers: int = 1
    layout_note: str | None = None
    files: dict = field(default_factory=dict)
    phase_s: dict = field(default_factory=dict)  # prepare (hash + lease), carve, outputs
    threemf_key: str | None = None  # hash of the parts in job.3mf: unchanged -> not rewritten

    @property
    def done(self) -> list[dict]:
        return [r for r in self.rows if r["status"] == "augmented"]

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["status"] == "failed"]

    def summary(self) -> dict:
        return {"job": self.job, "out_dir": str(self.out_dir), "parts": len(self.rows),
                "augmented": len(self.done), "failed": len(self.failed), "reused": self.reused,
                "dropped": [{"part": p, "pattern_id": i} for p, i in self.dropped],
                "workers": self.workers, "wall_s": round(self.wall_s, 3),
                "failures": [{"part": r["part"], "reason": r["reason"]} for r in self.failed],
                "layout_note": self.layout_note, "files": {k: str(v) for k, v in self.files.items()},
                "phase_s": {k: round(v, 3) for k, v in self.phase_s.items()},
                "threemf_key": self.threemf_key}


def augment_job(manifest: JobManifest, out_dir: str | Path, patterns: Sequence[Pattern],
                library_version: str, leases: LeaseStore, settings: CarveSettings | None = None,
                workers: int = 2, show_progress: bool = True, write_3mf: bool = True,
                cache_dir: str | Path | None = None, run_parts=None,
                limits: InputLimits | None = None) -> JobReport:
    """Augment every part of a job (see the module docstring for the outputs).

    Parameters
    ----------
    manifest : JobManifest
        From :func:`tacpat.augment.manifest.load_manifest`.
    out_dir : path
        The job's output folder (created); a folder may hold only one job.
    patterns : sequence of Pattern
        The pattern library; leases are taken from its ids.
    library_version : str
        Recorded with each lease and catalog row.
    leases : LeaseStore
        Where leases live (``augment.lease_db``).
    workers : int
        Parts carved in parallel (processes); 1 runs in this process.
    cache_dir : path, optional
        Geometry cache root (``augment.cache_dir``): pattern solids are reused across parts/jobs.
    run_parts : callable, optional
        ``run_parts(specs, advance)`` yields ``(part, result)`` for every spec, each from
        :func:`carve_part` (in any order, wherever it runs: the flows hand the parts to their task
        runner, threads or a Dask cluster). Default: ``workers`` local processes.
    limits : InputLimits, optional
        Input size limits and ``part_timeout_s`` (``limits:`` in line_config.yaml). With a time
        limit and the default runner every part runs in a worker process, which the kernel stops
        when the part runs past it (SIGALRM): that part fails with the reason, the job goes on.
        A ``run_parts`` runner that calls :func:`carve_part` (the flows' threads and Dask) gets
        the same limit from a worker process per carving thread. None: the default size limits
        and no time limit.
    """
    t0 = time.perf_counter()
    settings = settings or CarveSettings()
    limits = limits or InputLimits(part_timeout_s=None)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if (out_dir / "stl").exists() and not is_inside(out_dir / "stl", out_dir):
        raise TacpatError(f"{out_dir / 'stl'} is a link to {(out_dir / 'stl').resolve()}, outside "
                          f"the output folder; remove it (outputs are written only inside --out)")
    by_id = {int(p.pattern_id): p for p in patterns}
    previous = _read_previous(out_dir, manifest.job)
    job = manifest.job
    rows: dict[str, dict] = {}
    todo: list[tuple[PartInstance, str]] = []
    sha_cache: dict[Path, tuple[str | None, str | None]] = {}
    reused = 0
    for inst in manifest.parts:
        base = _row(job, inst)
        if inst.error:
            rows[inst.part] = {**base, "status": "failed", "reason": inst.error}
            continue
        if inst.stl_path not in sha_cache:
            sha_cache[inst.stl_path] = _hash_source(inst.stl_path)
        sha, reason = sha_cache[inst.stl_path]
        if sha is None:
            rows[inst.part] = {**base, "status": "failed", "reason": reason}
            continue
        base["source_sha256"] = sha
        prev = previous.get(inst.part)
        if prev is not None and _still_valid(prev, sha, out_dir):
            rows[inst.part] = prev
            reused += 1
            continue
        rows[inst.part] = base
        todo.append((inst, sha))

    # One transaction for the whole job: concurrent jobs never share a pattern.
    leased = leases.lease(job, [inst.part for inst, _ in todo], by_id.keys(), library_version)
    tasks = []
    n_leased = len(leases.active())
    for inst, sha in todo:
        pid = leased[inst.part]
        if pid is None:
            rows[inst.part].update(status="failed", reason=(
                f"library exhausted: all {len(by_id)} patterns are leased by parts in flight "
                f"({n_leased} leases); release packed parts (tacpat augment release) or expand "
                f"the library"))
            continue
        if pid not in by_id:
            rows[inst.part].update(status="failed", pattern_id=pid, reason=(
                f"holds a lease on pattern {pid}, which is not in library {library_version}; "
                f"release it (tacpat augment release --job {job} --part {inst.part})"))
            continue
        out_rel = f"stl/p{pid:04d}_{inst.part}.stl"
        rows[inst.part].update(pattern_id=pid, library_version=library_version)
        tasks.append((inst.part, str(inst.stl_path), sha, by_id[pid], inst.choice, settings,
                      str(out_dir / out_rel), out_rel,
                      (str(cache_dir), library_version) if cache_dir is not None else None,
                      limits))

    t_carve = time.perf_counter()
    carved: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # part -> (vertices, faces) for the 3MF
    with progress_bar(f"augment {job}", len(tasks), enabled=show_progress) as advance:
        parts = (run_parts(tasks, advance) if run_parts is not None
                 else _run(tasks, workers, advance, limits.part_timeout_s))
        for part, result in parts:
            mesh = result.pop("_mesh", None)
            if mesh is not None:
                carved[part] = mesh
            rows[part].update(result)
    t_outputs = time.perf_counter()

    failed_leased = [p for p, r in rows.items() if r["status"] == "failed"
                     and r.get("pattern_id") is not None and leased.get(p) == r["pattern_id"]]
    if failed_leased:
        leases.release(job, failed_leased, reason="augmentation failed")
        for p in failed_leased:
            rows[p]["pattern_id"] = None

    # Parts an earlier run carved but the manifest no longer lists will not be printed with this
    # job: their patterns go back to the pool.
    dropped = sorted(set(previous) - set(rows))
    released = leases.release(job, dropped, reason="removed from the job manifest") if dropped else []

    ordered = [rows[inst.part] for inst in manifest.parts]
    report = JobReport(job, out_dir, ordered, reused=reused, workers=workers,
                       dropped=[(lease.part, lease.pattern_id) for lease in released])
    _write_catalog(out_dir / CATALOG_NAME, ordered)
    report.files["catalog"] = out_dir / CATALOG_NAME
    if write_3mf:
        report.threemf_key = _threemf_key(report.done)
        prev = _read_json(out_dir / "report.json")
        if (report.done and prev.get("threemf_key") == report.threemf_key
                and (out_dir / "job.3mf").is_file()):
            report.layout_note = prev.get("layout_note")  # same parts: the 3MF is still right
        else:
            report.layout_note = _write_3mf(out_dir / "job.3mf", out_dir, report.done, carved)
        if report.done:
            report.files["3mf"] = out_dir / "job.3mf"
    report.wall_s = time.perf_counter() - t0
    report.phase_s = {"prepare": t_carve - t0, "carve": t_outputs - t_carve,
                      "outputs": report.wall_s - (t_outputs - t0)}
    _write_report(out_dir, report)
    report.files["report"] = out_dir / "report.md"
    return report


def read_catalog(path: str | Path) -> list[dict]:
    """Rows of a job catalog (see CATALOG_SCHEMA)."""
    path = Path(path)
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise TacpatError(f"{path}: unreadable job catalog ({exc}); re-run the augmentation") from None
    missing = [n for n in CATALOG_SCHEMA.names if n not in table.column_names]
    if missing:
        raise TacpatError(f"{path}: not a job catalog, missing columns {missing}")
    return table.select(CATALOG_SCHEMA.names).to_pylist()


# --- internals ---------------------------------------------------------------------------------


def _row(job: str, inst: PartInstance) -> dict:
    row = {name: None for name in CATALOG_SCHEMA.names}
    row.update(job=job, part=inst.part, line=inst.line, order=inst.order,
               destination=inst.destination,
               source_stl=str(inst.stl_path) if inst.stl_path else None)
    return row


def _augment_one(task) -> tuple[str, dict]:
    """Carve one part (runs in a worker). Never raises: a failure is a row with its reason."""
    part, stl, sha, pattern, choice, settings, out_path, out_rel, cache_key, limits = task
    try:
        cache = _worker_cache(cache_key)
        mesh = load_part_mesh_cached(stl, sha, limits)
        placement = find_placement(mesh, pattern, settings, choice)
        result = carve(mesh, pattern, placement, settings.overshoot_mm, cache)
        out_sha = write_stl(result.mesh, out_path)
    except TacpatError as exc:
        return part, {"status": "failed", "reason": str(exc)}
    except Exception as exc:  # noqa: BLE001 - one bad part must never stop the job
        return part, {"status": "failed", "reason": f"internal error {type(exc).__name__}: {exc}"}
    return part, {
        "status": "augmented", "reason": None, "face": placement.face,
        "facet": int(placement.facet_index),
        "T_part_pattern": [float(x) for x in placement.T_part_pattern.ravel()],
        "output_stl": out_rel, "output_sha256": out_sha,
        # The STL's geometry (float32 coordinates), so the 3MF need not read the STL back.
        "_mesh": (np.asarray(result.mesh.vertices, dtype=np.float32), np.asarray(result.mesh.faces)),
        "removed_volume_mm3": result.removed_volume_mm3,
        "expected_volume_mm3": result.expected_volume_mm3,
        "augmented_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def carve_part(task) -> tuple[str, dict]:
    """The unit of work of the flows' runners (threads, Dask): a spec in, (part, row fields) out.

    Never raises. With a time limit (``limits.part_timeout_s``) the part is carved in a worker
    process that is stopped past the limit (tacpat.augment.carve_worker): a thread cannot be.
    """
    timeout_s = task[-1].part_timeout_s
    if timeout_s is None:
        return _augment_one(task)
    return carve_with_deadline(task, timeout_s)

_CACHES: dict[tuple[str, str], GeometryCache] = {}


def _worker_cache(key: tuple[str, str] | None) -> GeometryCache | None:
    """One geometry cache per process and (root, library version)."""
    if key is None:
        return None
    if key not in _CACHES:
        _CACHES[key] = GeometryCache(Path(key[0]), key[1])
    return _CACHES[key]


def _augment_timed(task) -> tuple[str, dict]:
    """:func:`_augment_one` in a worker process, stopped by the kernel past the part's time limit.

    SIGALRM with its default action ends the process even inside a native boolean, where no
    Python-level timeout could interrupt it; the pool then sees a dead worker (see _run).
    """
    timeout_s = task[-1].part_timeout_s
    if timeout_s is None:
        return _augment_one(task)
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    try:
        return _augment_one(task)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)


def _run(tasks: list, workers: int, advance, timeout_s: float | None = None):
    if timeout_s is None and (workers <= 1 or len(tasks) <= 1):
        for task in tasks:
            yield _augment_one(task)
            advance()
        return
    if not tasks:
        return
    import pymeshlab  # noqa: F401 - imported once here, inherited by forked workers

    workers = max(1, min(workers, len(tasks)))
    # Largest source files first (longest-processing-time-first scheduling), one task at a time:
    # a few big freeform parts must not end up queued behind each other in one worker.
    order = sorted(tasks, key=lambda t: -_file_size(t[1]))
    unfinished = {t[0]: t for t in order}
    try:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for fut in as_completed([pool.submit(_augment_timed, t) for t in order]):
                part, result = fut.result()
                del unfinished[part]
                yield part, result
                advance()
    except BrokenProcessPool:
        # A worker died (a native crash on a pathological mesh, or a part past its time limit).
        # Which part did it is unknown, so each part still open runs alone in a fresh process:
        # only the culprit fails.
        for task in list(unfinished.values()):
            yield _run_isolated(task)
            advance()


def _run_isolated(task) -> tuple[str, dict]:
    t0 = time.monotonic()
    timeout_s = task[-1].part_timeout_s
    try:
        with ProcessPoolExecutor(max_workers=1) as pool:
            return pool.submit(_augment_timed, task).result()
    except BrokenProcessPool:
        if timeout_s is not None and time.monotonic() - t0 >= timeout_s:
            return task[0], {"status": "failed", "reason": timeout_reason(timeout_s)}
        return task[0], {"status": "failed", "reason": CRASH_REASON}


def _file_size(path: str) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return 0


def _hash_source(path: Path) -> tuple[str | None, str | None]:
    try:
        return sha256_file(path), None
    except FileNotFoundError:
        return None, f"{path}: no such STL file; check the path in the job manifest"
    except OSError as exc:
        return None, f"{path}: unreadable STL file ({exc}); check its permissions"


def _still_valid(prev: dict, sha: str, out_dir: Path) -> bool:
    if prev.get("status") != "augmented" or prev.get("source_sha256") != sha:
        return False
    out = prev.get("output_stl")
    # The catalog is a file in the output folder, not trusted: it may name only a regular file
    # in stl/ (no "..", no link out), else the part is carved again.
    if (not out or not (out_dir / out).is_file() or (out_dir / out).is_symlink()
            or not is_inside(out_dir / out, out_dir / "stl")):
        return False
    try:
        return sha256_file(out_dir / out) == prev.get("output_sha256")
    except OSError:
        return False


def _read_previous(out_dir: Path, job: str) -> dict[str, dict]:
    path = out_dir / CATALOG_NAME
    if not path.is_file():
        return {}
    rows = read_catalog(path)
    jobs = {r["job"] for r in rows}
    if jobs and jobs != {job}:
        raise TacpatError(f"{out_dir}: holds job {min(jobs)!r}, not {job!r}; use a new --out "
                          f"folder for each job")
    return {r["part"]: r for r in rows}


def _write_catalog(path: Path, rows: list[dict]) -> None:
    table = pa.Table.from_pylist(rows, schema=CATALOG_SCHEMA)
    buf = io.BytesIO()
    pq.write_table(table, buf)
    atomic_write_bytes(path, buf.getvalue())


def _threemf_key(done: list[dict]) -> str:
    h = hashlib.sha256(f"layout-v1|{_LAYOUT_GAP_MM}".encode())
    for r in sorted(done, key=lambda r: r["part"]):
        h.update(f"{r['part']}|{r['output_stl']}|{r['output_sha256']}\n".encode())
    return h.hexdigest()


def _read_json(path: Path) -> dict:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _write_3mf(path: Path, out_dir: Path, done: list[dict],
               carved: dict[str, tuple[np.ndarray, np.ndarray]]) -> str | None:
    """All augmented parts in one 3MF, shelf-packed into the build volume (no rotation)."""
    scene = trimesh.Scene()
    x = y = z = 0.0
    row_depth = layer_height = 0.0
    beyond = 0
    bx, by, bz = BUILD_VOLUME_MM
    for r in sorted(done, key=lambda r: r["part"]):
        if r["part"] in carved:
            vertices, faces = carved[r["part"]]
            mesh = trimesh.Trimesh(vertices.astype(np.float64), faces, process=False)
        else:  # reused from an earlier run
            mesh = trimesh.load_mesh(out_dir / r["output_stl"], file_type="stl")
        lo, hi = mesh.bounds
        w, d, h = hi - lo
        if x > 0 and x + w > bx:
            x, y, row_depth = 0.0, y + row_depth + _LAYOUT_GAP_MM, 0.0
        if y > 0 and y + d > by:
            x, y, row_depth = 0.0, 0.0, 0.0
            z, layer_height = z + layer_height + _LAYOUT_GAP_MM, 0.0
        if z + h > bz or w > bx or d > by:
            beyond += 1
        T = np.eye(4)
        T[:3, 3] = np.array([x, y, z]) - lo
        name = Path(r["output_stl"]).stem
        scene.add_geometry(mesh, node_name=name, geom_name=name, transform=T)
        x += w + _LAYOUT_GAP_MM
        row_depth, layer_height = max(row_depth, d), max(layer_height, h)
    if not done:
        path.unlink(missing_ok=True)  # a stale 3MF from an earlier run would mislead
        return "no augmented parts: no 3MF written"
    atomic_write_bytes(path, scene.export(file_type="3mf"))
    if beyond:
        return (f"{beyond} parts lie outside one {bx:.0f} x {by:.0f} x {bz:.0f} mm build volume "
                f"in job.3mf: the job needs more than one build (or the build software's nesting)")
    return None


def _write_report(out_dir: Path, report: JobReport) -> None:
    s = report.summary()
    atomic_write_bytes(out_dir / "report.json", json.dumps(s, indent=2).encode())
    lines = [f"# Augmentation report: job {report.job}", "",
             (f"- parts: {s['parts']}, augmented: {s['augmented']} (reused from an earlier run: "
             f"{s['reused']}), failed: {s['failed']}"),
             f"- workers: {s['workers']}, wall time: {s['wall_s']} s"]
    if report.layout_note:
        lines.append(f"- 3MF layout: {report.layout_note}")
    for part, pid in report.dropped:
        lines.append(f"- {part}: no longer in the manifest, its lease on pattern {pid} was released")
    lines += ["", "| part | pattern | face | destination | status | reason |",
              "|---|---|---|---|---|---|"]
    for r in report.rows:
        reason = (r["reason"] or "").replace("|", "/").replace("\n", " ")
        pid = "" if r["pattern_id"] is None else r["pattern_id"]
        lines.append(f"| {r['part']} | {pid} | {r['face'] or ''} | {r['destination'] or ''} | "
                     f"{r['status']} | {reason} |")
    atomic_write_bytes(out_dir / "report.md", ("\n".join(lines) + "\n").encode())

