"""`make demo`: the line as far as it goes today, on the simulated cell.

1. Load the pattern library (``catalogs/patterns.parquet``) and state its size and dispersion.
2. Augment the sample build job (the paper's stairs, cylinder and cube, and a freeform vane): every
   part carved with its own leased pattern, a job catalog, a 3MF and a report.
3. For every augmented part, simulate a grasp: the gripper centres the part on its closing axis, so
   the part lands at an unknown offset along the finger pad (uniform in +-2.5 mm, as in the paper's
   perturbations), a small unknown offset along the approach (+-0.5 mm) and a small rotation
   (+-3 deg). The simulated GelSight Mini renders the carved part mesh pressed into the gel.
4. Perception identifies the pattern among the job's leased patterns, registers it and gives the
   refinement; the demo compares it with the simulator's ground truth and names the shadow box.

The robot cell (3D camera, UR5e motion, insertion) and the Prefect flows come with later issues;
here the grasp pose is drawn at random instead of coming from the cell.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tacpat.config import LineConfig, load_line_config
from tacpat.errors import TacpatError
from tacpat.frame import save_frame

SAMPLE_JOB = Path(__file__).resolve().parent.parent / "catalogs" / "sample_job" / "job.yaml"

# Grasp uncertainty of the simulated cell (see the module docstring).
FINGER_OFFSET_RANGE_MM = 2.5
APPROACH_OFFSET_RANGE_MM = 0.5
ROTATION_RANGE_DEG = 3.0


@dataclass(frozen=True)
class GraspOutcome:
    part: str
    destination: str
    leased_pattern_id: int
    true_x_mm: float
    true_y_mm: float
    true_theta_deg: float
    status: str
    reason: str | None
    identified_pattern_id: int | None
    x_error_mm: float | None
    y_error_mm: float | None
    theta_error_deg: float | None
    total_ms: float
    frame_path: str


def simulate_grasp_frame(part_mesh, T_part_pattern: np.ndarray, pattern, sensor, x_mm: float,
                         y_mm: float, theta_deg: float):
    """A frame of the carved part pressed into the simulated gel with its pattern at a pose."""
    from tacpat.sensor.sim import Contact, T_sensor_part_face_on_gel

    # The face carrying the pattern lies on the gel (the simulator presses it in).
    T_sensor_part = T_sensor_part_face_on_gel(T_part_pattern, x_mm, y_mm, theta_deg)
    sensor.set_contact(Contact(pattern=pattern, x_mm=x_mm, y_mm=y_mm, theta_deg=theta_deg,
                               part_mesh=part_mesh, T_sensor_part=T_sensor_part,
                               press_depth_mm=sensor.params.press_depth_mm))
    try:
        return sensor.capture()
    finally:
        sensor.set_contact(None)


def run_demo(out_dir: str | Path, config: LineConfig | None = None, seed: int = 0,
             workers: int = 2, echo=print) -> dict:
    """Run the demo into ``out_dir`` and return its summary (also written as ``summary.json``)."""
    import trimesh

    from tacpat.augment import job as augment_job_mod
    from tacpat.augment.leases import LeaseStore
    from tacpat.augment.manifest import load_manifest
    from tacpat.augment.part import CarveSettings
    from tacpat.library import load_library
    from tacpat.perception.pipeline import get_index, identify_frame
    from tacpat.sample_parts import ensure_sample_parts
    from tacpat.sensor.sim import SimParams, SimulatedGelSight

    config = config or load_line_config()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)

    library = load_library(config.resolve(config.library.catalog))
    echo(f"[1/4] library {library.version}: {len(library)} patterns")

    ensure_sample_parts(SAMPLE_JOB.parent / "parts")
    manifest = load_manifest(SAMPLE_JOB)
    # The demo keeps its own leases so it never holds patterns of the real line's store.
    leases = LeaseStore(out_dir / "leases.sqlite")
    report = augment_job_mod.augment_job(manifest, out_dir / "job", library.patterns,
                                         library.version, leases,
                                         CarveSettings.from_config(config.augment),
                                         workers=workers)
    s = report.summary()
    echo(f"[2/4] augmented job {s['job']}: {s['augmented']} parts carved, {s['failed']} failed"
         f" -> {out_dir / 'job'}")
    for f in s["failures"]:
        echo(f"      failed {f['part']}: {f['reason']}")
    done = report.done
    if not done:
        raise TacpatError("the sample job produced no augmented part; see the report above")

    params = SimParams.from_config(config.sensor)
    sensor = SimulatedGelSight(params, seed=seed)
    candidates = sorted({int(r["pattern_id"]) for r in done})
    index = get_index(library, params.mm_per_px, config.perception)
    echo(f"[3/4] simulated grasps on the GelSight Mini ({params.width_px}x{params.height_px}, "
         f"{params.mm_per_px} mm/px); identifying among the job's {len(candidates)} patterns")
    outcomes = []
    for row in done:
        mesh = trimesh.load(out_dir / "job" / row["output_stl"], force="mesh")
        T_part_pattern = np.asarray(row["T_part_pattern"], dtype=float).reshape(4, 4)
        pattern = library.by_id(int(row["pattern_id"]))
        x = float(rng.uniform(-FINGER_OFFSET_RANGE_MM, FINGER_OFFSET_RANGE_MM))
        y = float(rng.uniform(-APPROACH_OFFSET_RANGE_MM, APPROACH_OFFSET_RANGE_MM))
        th = float(rng.uniform(-ROTATION_RANGE_DEG, ROTATION_RANGE_DEG))
        frame = simulate_grasp_frame(mesh, T_part_pattern, pattern, sensor, x, y, th)
        frame_path = save_frame(frame, out_dir / "frames" / f"{row['part']}.npz")
        ident = identify_frame(frame, library, candidates=candidates, config=config, index=index)
        ok = ident.status == "identified"
        outcomes.append(GraspOutcome(
            part=row["part"], destination=row["destination"], leased_pattern_id=int(row["pattern_id"]),
            true_x_mm=x, true_y_mm=y, true_theta_deg=th, status=ident.status, reason=ident.reason,
            identified_pattern_id=ident.pattern_id,
            x_error_mm=(ident.x_mm - x) if ok else None, y_error_mm=(ident.y_mm - y) if ok else None,
            theta_error_deg=(ident.theta_deg - th) if ok else None,
            total_ms=float(ident.timings_ms.get("total", float("nan"))), frame_path=str(frame_path)))
    sensor.close()

    echo("[4/4] results (pose errors against the simulator's ground truth)")
    echo(f"  {'part':<12}{'pattern':>8}  {'status':<11}{'->':>3} {'box':<14}{'dx mm':>7}{'dy mm':>7}"
         f"{'dθ deg':>8}{'ms':>7}")
    for o in outcomes:
        right = o.identified_pattern_id == o.leased_pattern_id
        box = o.destination if right else ("REJECT-BIN" if o.status != "identified" else "WRONG!")
        if o.status == "identified":
            errs = f"{o.x_error_mm:>7.3f}{o.y_error_mm:>7.3f}{o.theta_error_deg:>8.3f}"
        else:
            errs = f"  ({o.reason})"
        echo(f"  {o.part:<12}{o.leased_pattern_id:>8}  {o.status:<11}{'->':>3} {box:<14}{errs}"
             f"{o.total_ms:>7.1f}")
    n_right = sum(o.identified_pattern_id == o.leased_pattern_id for o in outcomes)
    n_wrong = sum(o.status == "identified" and o.identified_pattern_id != o.leased_pattern_id
                  for o in outcomes)
    summary = {"library_version": library.version, "library_size": len(library),
               "job": s, "grasps": [o.__dict__ for o in outcomes],
               "identified_correctly": n_right, "wrong": n_wrong,
               "rejected": len(outcomes) - n_right - n_wrong}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    echo(f"  {n_right}/{len(outcomes)} identified correctly, {n_wrong} wrong, "
         f"{summary['rejected']} rejected -> {out_dir / 'summary.json'}")
    return summary
