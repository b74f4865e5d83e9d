"""What a sort-and-pack run keeps of every part: the outcome row, the recording, the lease.

``PackRun`` is the run's bookkeeping, without any orchestrator: the flow (flows/sort_and_pack.py)
opens one per run and calls ``record`` once per part attempt, in this order:

1. the outcome row is written durably (tacpat.logs.outcomes): from here on a resumed run knows
   the part is done;
2. the attempt is recorded in the MCAP (tactile images, poses, decision; chunk flushed + fsync);
3. an inserted part's pattern lease is released (``LeaseStore.release``): the pattern goes back
   to the pool for later jobs. A rejected or faulted part keeps its lease: it still carries its
   pattern and may be fed again.

A crash between 1 and 3 leaves a packed part holding its lease; ``release_packed`` (called when a
run starts) releases the leases of every part the log says is in its box. Releases are audited in
the lease store's own ``lease_log`` table.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from tacpat.logs.outcomes import OutcomeLog, outcome_row, packed_parts
from tacpat.logs.recording import Recording


@dataclass
class Progress:
    """Counts of the run so far (what the operator watches)."""

    total: int                 # parts of the job still to pack when the run started
    already_packed: int = 0    # packed by earlier runs (resume)
    done: int = 0
    inserted: int = 0
    rejected: int = 0
    faults: int = 0
    parts: list[dict] = field(default_factory=list)

    def line(self) -> str:
        return (f"{self.done} done of {self.total} (inserted {self.inserted}, rejected "
                f"{self.rejected}, faults {self.faults})")

    def fraction(self) -> float:
        return min(1.0, self.done / self.total) if self.total else 1.0


class PackRun:
    """The records of one sort-and-pack run (see the module docstring)."""

    def __init__(self, *, run_id: str, job, cell_id: str, outcomes_dir: Path,
                 recordings_dir: Path, leases, config_hash: str, software_version: str,
                 started_at: datetime | None = None, metadata: dict | None = None):
        self.run_id = run_id
        self.job = job                     # tacpat.cell.pack.JobContext
        self.cell_id = cell_id
        self.started_at = started_at or datetime.now(UTC)
        self.outcomes_dir = Path(outcomes_dir)
        self.log = OutcomeLog(outcomes_dir, run_id, job.job_id, self.started_at)
        self.recording_path = Path(recordings_dir) / job.job_id / f"{run_id}.mcap"
        self.recording = Recording(self.recording_path, {
            "run_id": run_id, "job": job.job_id, "cell": cell_id, "config_hash": config_hash,
            "software_version": software_version, "library_version": job.library_version,
            "started_at": self.started_at.isoformat(), **(metadata or {})})
        self.leases = leases
        self.config_hash = config_hash
        self.software_version = software_version
        self.attempt = 0
        self._by_part = {r["part"]: r for r in job.rows}
        self.previously_packed = packed_parts(outcomes_dir, job.job_id)
        todo = [r for r in job.rows if r["part"] not in self.previously_packed]
        self.progress = Progress(total=len(todo), already_packed=len(self.previously_packed))

    def release_packed(self) -> list:
        """Release the leases still held by parts the log says are packed (a crash's leftovers)."""
        parts = sorted(self.previously_packed)
        if not parts:
            return []
        return self.leases.release(self.job.job_id, parts, reason="packed (released on resume)")

    def record(self, result, label: str | None = None, started_at: datetime | None = None) -> dict:
        """Log, record and (if inserted) release one attempt; returns its outcome row."""
        self.attempt += 1
        label = label or result.part or f"unknown-{self.attempt}"
        row_job = self._by_part.get(result.part) or {}
        finished = datetime.now(UTC)
        row = outcome_row(result, run_id=self.run_id, attempt=self.attempt, cell=self.cell_id,
                          job=self.job.job_id, destination=row_job.get("destination"),
                          part_type=row_job.get("line"), library_version=self.job.library_version,
                          config_hash=self.config_hash, software_version=self.software_version,
                          started_at=started_at or finished, finished_at=finished)
        self.log.write(row)
        self.recording.record_part(label, result)
        if result.inserted and result.part:
            self.leases.release(self.job.job_id, [result.part], reason="packed")
        p = self.progress
        p.done += 1
        p.inserted += bool(result.inserted)
        p.rejected += result.status == "rejected"
        p.faults += result.status == "fault"
        p.parts.append({"part": result.part or label, "status": result.status, "box": result.box,
                        "reason": result.reason, "y_ref_mm": result.y_ref_mm,
                        "regrasps": getattr(result, "regrasps", 0)})
        return row

    def close(self) -> dict:
        """Compact the log, finish the recording; the run's summary."""
        compacted = self.log.compact()
        self.recording.close()
        return {"run_id": self.run_id, "job": self.job.job_id, "cell": self.cell_id,
                "total": self.progress.total, "already_packed": self.progress.already_packed,
                "done": self.progress.done, "inserted": self.progress.inserted,
                "rejected": self.progress.rejected, "faults": self.progress.faults,
                "parts": self.progress.parts,
                "outcome_log": str(compacted or self.log.folder),
                "outcomes_dir": str(self.outcomes_dir),
                "recording": str(self.recording_path)}


class CameraTap:
    """A depth camera that hands every capture to ``on_capture`` too (for the recording)."""

    def __init__(self, camera, on_capture):
        self._camera = camera
        self._on_capture = on_capture

    def capture(self):
        image = self._camera.capture()
        self._on_capture(image)
        return image

    def __getattr__(self, name):
        return getattr(self._camera, name)


def tap_cell_camera(cell, on_capture) -> bool:
    """Record the cell's 3D camera captures (False: this cell detects without a camera)."""
    if cell.simulated and cell.cfg.detector.source == "truth":
        return False
    camera = cell._open_camera()  # the cell's own camera, created as detect() would create it
    if not isinstance(camera, CameraTap):
        cell.camera = CameraTap(camera, on_capture)
    return True
