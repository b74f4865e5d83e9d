"""A carved job for the cell's experiments and tests: chosen parts of the sample job, augmented.

Uses its own lease store in the output folder, so it never holds patterns of the line's store.
Idempotent: a second call with the same folder reuses the carved parts.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from tacpat.atomic import atomic_write_text
from tacpat.errors import TacpatError

SAMPLE_JOB = Path(__file__).resolve().parent.parent.parent / "catalogs" / "sample_job" / "job.yaml"


def prepare_job(out_dir: str | Path, config, library, parts: dict[str, int] | None = None,
                job_id: str = "CELL-EXP", workers: int = 1) -> Path:
    """Augment ``parts`` (sample-job entry id -> quantity) into ``out_dir/job``; returns that folder."""
    from tacpat.augment.job import CATALOG_NAME, augment_job
    from tacpat.augment.leases import LeaseStore
    from tacpat.augment.manifest import load_manifest
    from tacpat.augment.part import CarveSettings
    from tacpat.sample_parts import ensure_sample_parts

    out_dir = Path(out_dir)
    parts = parts or {"stairs": 1, "cylinder": 1, "cube": 1}
    sample = yaml.safe_load(SAMPLE_JOB.read_text())
    entries = {e["id"]: e for e in sample["parts"]}
    unknown = sorted(set(parts) - set(entries))
    if unknown:
        raise TacpatError(f"parts {unknown} are not in the sample job {SAMPLE_JOB} (has {sorted(entries)})")
    ensure_sample_parts(SAMPLE_JOB.parent / "parts", sorted(parts))
    chosen = []
    for name, qty in parts.items():
        e = dict(entries[name], quantity=int(qty))
        e["stl"] = str((SAMPLE_JOB.parent / e["stl"]).resolve())
        chosen.append(e)
    manifest_path = out_dir / "job.yaml"
    atomic_write_text(manifest_path, yaml.safe_dump({"job": job_id, "parts": chosen}, sort_keys=False))
    job_dir = out_dir / "job"
    # The manifest names the sample parts where they are: that folder is an allowed input.
    report = augment_job(load_manifest(manifest_path, input_dirs=[SAMPLE_JOB.parent]), job_dir,
                         library.patterns, library.version,
                         LeaseStore(out_dir / "leases.sqlite"), CarveSettings.from_config(config.augment),
                         workers=workers, show_progress=False, write_3mf=False)
    if report.failed:
        raise TacpatError(f"augmenting {manifest_path} failed for {[r['part'] for r in report.failed]}: "
                          f"{[r['reason'] for r in report.failed]}")
    if not (job_dir / CATALOG_NAME).is_file():
        raise TacpatError(f"{job_dir}: no job catalog written")
    return job_dir
