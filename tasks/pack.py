"""Tasks of the sort-and-pack run: detect the table, pack one part (and record it), report progress."""

from __future__ import annotations

import contextvars
import threading
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime

from prefect import task
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from prefect.cache_policies import NONE

from tacpat.cell import pack_part


@task(name="detect-table", cache_policy=NONE)
def detect_table(cell) -> list:
    """Every part still on the table, from the 3D camera."""
    return cell.detect()


@task(name="pack-part", cache_policy=NONE, task_run_name="pack {label}")
def pack_one(cell, detection, job, perception, run, label: str):
    """Pick, identify, refine, insert or reject one part; log, record, release its lease.

    One task per part (not per stage): a task run costs a few ms, a part ~a second of robot time.
    """
    started = datetime.now(UTC)
    result = pack_part(cell, detection, job, perception)
    row = run.record(result, label=label, started_at=started)
    return result, row


def _key(*parts: str) -> str:
    return "-".join("".join(c if c.isalnum() else "-" for c in p.lower()) for p in parts)


class LiveProgress:
    """A progress artifact the Prefect UI shows live, updated after every part.

    The update is posted from a background thread (latest value only), so the robot never waits
    for the UI: a loaded server can take hundreds of ms per API call.
    """

    def __init__(self, cell_id: str, job_id: str, total: int):
        self._id = create_progress_artifact(0.0, key=_key("sort-and-pack", cell_id),
                                            description=f"job {job_id} on {cell_id}: 0 done of {total}")
        self._context = contextvars.copy_context()  # the run's Prefect settings and client
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="progress-artifact")
        self._lock = threading.Lock()
        self._pending: tuple[float, str] | None = None

    def update(self, progress) -> None:
        with self._lock:
            idle = self._pending is None
            self._pending = (100.0 * progress.fraction(), progress.line())
        if idle:
            self._pool.submit(self._context.copy().run, self._post)

    def _post(self) -> None:
        with self._lock:
            value, text = self._pending
            self._pending = None
        update_progress_artifact(self._id, value, description=text)

    def close(self) -> None:
        """Wait until the last update is posted."""
        self._pool.shutdown(wait=True)


def final_artifacts(summary: dict) -> None:
    """The run's per-part table and a markdown summary naming the log and the recording."""
    key = _key("sort-and-pack", summary["job"])
    create_table_artifact(summary["parts"] or [{"part": "-", "status": "nothing on the table"}],
                          key=key + "-parts", description=f"run {summary['run_id']}: per-part results")
    md = "\n".join([
        f"# Sort-and-pack {summary['job']} on {summary['cell']}", "",
        (f"- run `{summary['run_id']}`: {summary['done']} parts handled of {summary['total']} to do "
        f"({summary['already_packed']} packed by earlier runs)"),
        f"- inserted {summary['inserted']}, rejected {summary['rejected']}, faults {summary['faults']}",
        f"- still on the table: {summary.get('left_on_table', 0)}",
        f"- outcome log: `{summary['outcome_log']}`", f"- recording (MCAP, Foxglove): `{summary['recording']}`"])
    create_markdown_artifact(md, key=key, description=f"sort-and-pack {summary['job']}")
