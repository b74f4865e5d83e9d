"""Part results shaped like tacpat.cell.pack.PartResult (CONTRACTS.md), for the log tests."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import numpy as np

from tacpat.logs.outcomes import outcome_row


@dataclass(frozen=True)
class FakeResult:
    part: str | None
    status: str
    box: str = "BOX-CUBE"
    detected_model: str = "cube"
    expected_pattern: int | None = 7
    identified_pattern: int | None = 7
    reason: str | None = None
    iou_loss: float | None = 0.02
    margin: float | None = 0.3
    x_mm: float | None = 0.4
    y_mm: float | None = -1.2
    theta_deg: float | None = 0.5
    y_ref_mm: float | None = 1.2
    fitness: float | None = 0.95
    inserted: bool = True
    insertion_reason: str | None = None
    durations_ms: dict = field(default_factory=lambda: {"detect": 5.0, "pick": 100.0,
                                                        "tactile": 20.0, "identify": 10.0,
                                                        "move": 80.0, "insert": 50.0})
    frame: object = None
    poses: dict = field(default_factory=lambda: {"T_base_part_camera": np.eye(4),
                                                 "T_gripper_part_estimated": np.eye(4)})
    refinement_mm_deg: tuple = (0.1, -1.2, 0.5)
    regrasps: int = 0
    regrasp_reason: str | None = None


T0 = datetime(2026, 12, 15, 10, 0, tzinfo=UTC)


def row(result, run_id="run1", attempt=1, job="JOB-1", started=T0, part_type="cube"):
    return outcome_row(result, run_id=run_id, attempt=attempt, cell="cell-1", job=job,
                       destination="BOX-CUBE", part_type=part_type, library_version="lib-v1",
                       config_hash="abc", software_version="0.1.0", started_at=started,
                       finished_at=started + timedelta(seconds=attempt))
