"""The robot cell: robot, gripper, tactile mounting, shadow boxes (simulated by default).

Public API (the sort-and-pack flow codes against it; see CONTRACTS "Cell -> flows")::

    with open_cell(config, seed=0, world_dir=out / "world") as cell:
        cell.load_job(job_dir)                       # simulator: parts onto the table
        job = JobContext.from_job_dir(job_dir, library)
        perception = PerceptionContext.create(library, config)
        for det in cell.detect():
            result = pack_part(cell, det, job, perception)
"""

from tacpat.cell.cell import Cell, open_cell
from tacpat.cell.pack import JobContext, PartResult, PerceptionContext, pack_part
from tacpat.cell.robot import CellStopped, DeviceFault, WorkspaceViolation

__all__ = ["Cell", "CellStopped", "DeviceFault", "JobContext", "PartResult", "PerceptionContext",
           "WorkspaceViolation", "open_cell", "pack_part"]
