"""Fault injection by real processes: run a tacpat command, SIGKILL it (and its workers) at a
random moment, then let the caller check what a user would see.

The kill moment of kill ``i`` is drawn from ``numpy.random.default_rng([seed, i])`` within the
measured duration of the last undisturbed run of the same command (re-measured whenever a run
finishes before its kill moment, since the machine's load varies): a quarter of the kills uniform over
the whole run (mostly start-up: importing tacpat takes most of a small run), three quarters in its
final phase (where outputs are written: the last 35 %, or a measured
``tail_s``), so both start-up and the writes are hit. Every moment is recorded; a campaign summary (seed, kills, when) can be written as JSON
for the figures table (``TACPAT_RELIABILITY_REPORT``, set by ``make reliability``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

TACPAT = str(Path(sys.executable).parent / "tacpat")


@dataclass
class Outcome:
    delay_s: float
    killed: bool          # False: the command finished before its kill moment
    returncode: int | None
    duration_s: float = 0.0


@dataclass
class Campaign:
    name: str
    seed: int
    reference_s: float
    tail_s: float | None = None  # length of the final phase that writes outputs (None: 35 %)
    outcomes: list[Outcome] = field(default_factory=list)
    checks: dict = field(default_factory=dict)

    @property
    def kills(self) -> int:
        return sum(o.killed for o in self.outcomes)

    def observe(self, outcome: Outcome) -> None:
        """Record a run; a run that finished re-measures the duration (the machine's load varies)."""
        self.outcomes.append(outcome)
        if not outcome.killed and outcome.returncode == 0:
            self.reference_s = outcome.duration_s

    def kill_moment(self, i: int) -> float:
        u = float(np.random.default_rng([self.seed, i]).random())
        if i % 4 == 0:
            return u * self.reference_s
        tail = 0.35 * self.reference_s if self.tail_s is None else min(self.tail_s, self.reference_s)
        return self.reference_s - tail * u

    def save(self, complete: bool = True) -> None:
        """Write the campaign so far (called after every kill's checks passed, and at the end)."""
        folder = os.environ.get("TACPAT_RELIABILITY_REPORT")
        if not folder:
            return
        Path(folder).mkdir(parents=True, exist_ok=True)
        data = {"name": self.name, "seed": self.seed, "reference_s": round(self.reference_s, 3),
                "complete": complete, "tail_s": self.tail_s,
                "runs": len(self.outcomes), "kills": self.kills, "checks": self.checks,
                "outcomes": [asdict(o) for o in self.outcomes]}
        (Path(folder) / f"{self.name}.json").write_text(json.dumps(data, indent=2))


def run(cmd: list[str], cwd: Path, timeout_s: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, check=False, capture_output=True, text=True,
                          timeout=timeout_s)


def timed_run(cmd: list[str], cwd: Path) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    r = run(cmd, cwd)
    return r, time.monotonic() - t0


def run_and_kill(cmd: list[str], cwd: Path, delay_s: float, timeout_s: float = 600,
                 env: dict | None = None) -> Outcome:
    """Start ``cmd`` in its own process group; SIGKILL the whole group after ``delay_s``."""
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, env={**os.environ, **(env or {})})
    try:
        proc.wait(timeout=delay_s)
        _reap_group(proc.pid)
        return Outcome(delay_s, False, proc.returncode, time.monotonic() - t0)
    except subprocess.TimeoutExpired:
        pass
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=timeout_s)
    _reap_group(proc.pid)
    return Outcome(delay_s, True, proc.returncode, time.monotonic() - t0)


def _reap_group(pgid: int) -> None:
    """Kill anything left in the group (e.g. pool workers orphaned by the kill) and wait."""
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        return
    for _ in range(100):
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
