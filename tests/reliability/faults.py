"""Fault injection by real processes: run a tacpat command, SIGKILL it (and its workers) at a
random moment, then let the caller check what a user would see.

The kill moment of kill ``i`` is drawn from ``numpy.random.default_rng([seed, i])`` within the
measured duration of the last undisturbed run of the same command (re-measured whenever a run
finishes before its kill moment, since the machine's load varies): a quarter of the kills uniform over
the whole run (mostly start-up: importing tacpat takes most of a small run), three quarters in its
final phase (where outputs are written: the last 35 %, or a measured
``tail_s``), so both start-up and the writes are hit. Every moment is recorded; a campaign summary (seed, kills, when) can be written as JSON
for the figures table (``TACPAT_RELIABILITY_REPORT``, set by ``make reliability``).

Two ways to start the command, both real processes doing the real work, killed with their whole
process group (pool workers included):

- cold: the command as a user types it (``tacpat ...`` / ``python -c ...``), killed at a moment
  uniform over its whole measured run, so start-up (interpreter, imports, Prefect client) is hit;
- warm (:class:`WarmStarter`): the same entry point (the CLI's ``main``, the flow function) in a
  process forked from a server that has already imported the line's modules, as a long-lived
  worker of a real line would. It saves the 10-25 s of imports per run on this machine, so the
  kills can land where the work is. A quarter of the kills are cold, three quarters warm.

Cold runs get a bytecode cache (``PYTHONPYCACHEPREFIX``) when the environment forbids writing one
(``PYTHONDONTWRITEBYTECODE``): an installed line has its ``.pyc`` files, and recompiling ~2,800
modules per run (~20 s here) is not what a line's start-up costs.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from contextlib import contextmanager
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
    mode: str = "cold"    # cold: the command started from scratch; warm: forked (WarmStarter)


@dataclass
class Campaign:
    name: str
    seed: int
    reference_s: float             # undisturbed cold run
    tail_s: float | None = None    # length of the final phase that writes outputs (None: 35 %)
    warm_reference_s: float | None = None  # undisturbed warm run (None: every kill is cold)
    warm_tail_s: float | None = None       # the warm run's work phase (None: 35 %)
    outcomes: list[Outcome] = field(default_factory=list)
    checks: dict = field(default_factory=dict)

    @property
    def kills(self) -> int:
        return sum(o.killed for o in self.outcomes)

    def mode(self, i: int) -> str:
        """Kill ``i`` hits a cold start (every fourth, and all without a warm reference) or a warm one."""
        return "cold" if self.warm_reference_s is None or i % 4 == 0 else "warm"

    def observe(self, outcome: Outcome, whole_job: bool = True) -> None:
        """Record a run; a run of a whole job (not a resumed one, which has less to do) that
        finished re-measures the duration of its mode (the machine's load varies)."""
        self.outcomes.append(outcome)
        if whole_job and not outcome.killed and outcome.returncode == 0:
            if outcome.mode == "warm":
                self.warm_reference_s = outcome.duration_s
            else:
                self.reference_s = outcome.duration_s

    def kill_moment(self, i: int) -> float:
        """Seconds after the start at which kill ``i`` lands.

        Without a warm reference: a quarter uniform over the run, three quarters in its final phase.
        With one: cold kills (``i % 4 == 0``) uniform over the cold run; warm kills with
        ``i % 4 == 1`` uniform over the warm run, the rest in its work phase.
        """
        u = float(np.random.default_rng([self.seed, i]).random())
        if self.mode(i) == "cold":
            if i % 4 == 0:
                return u * self.reference_s
            return self.reference_s - _tail(self.reference_s, self.tail_s) * u
        if i % 4 == 1:
            return u * self.warm_reference_s
        return self.warm_reference_s - _tail(self.warm_reference_s, self.warm_tail_s) * u

    def save(self, complete: bool = True) -> None:
        """Write the campaign so far (called after every kill's checks passed, and at the end)."""
        folder = os.environ.get("TACPAT_RELIABILITY_REPORT")
        if not folder:
            return
        Path(folder).mkdir(parents=True, exist_ok=True)
        data = {"name": self.name, "seed": self.seed, "reference_s": round(self.reference_s, 3),
                "complete": complete, "tail_s": self.tail_s,
                "warm_reference_s": self.warm_reference_s, "warm_tail_s": self.warm_tail_s,
                "runs": len(self.outcomes), "kills": self.kills,
                "cold_kills": sum(o.killed and o.mode == "cold" for o in self.outcomes),
                "warm_kills": sum(o.killed and o.mode == "warm" for o in self.outcomes),
                "campaign_s": round(sum(o.duration_s for o in self.outcomes), 1),
                "checks": self.checks,
                "outcomes": [asdict(o) for o in self.outcomes]}
        (Path(folder) / f"{self.name}.json").write_text(json.dumps(data, indent=2))


def _tail(reference_s: float, tail_s: float | None) -> float:
    return 0.35 * reference_s if tail_s is None else min(tail_s, reference_s)


def cold_env(env: dict | None = None) -> dict:
    """The environment of a cold run: ``env`` over ours, with a bytecode cache (see module doc)."""
    out = {**os.environ, **(env or {})}
    if out.pop("PYTHONDONTWRITEBYTECODE", None):
        out.setdefault("PYTHONPYCACHEPREFIX", str(Path(tempfile.gettempdir())
                                                  / f"tacpat-reliability-pycache-{os.getuid()}"))
    return out


def run(cmd: list[str], cwd: Path, timeout_s: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, check=False, capture_output=True, text=True,
                          timeout=timeout_s, env=cold_env())


def timed_run(cmd: list[str], cwd: Path) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    r = run(cmd, cwd)
    return r, time.monotonic() - t0


def run_and_kill(cmd: list[str], cwd: Path, delay_s: float, timeout_s: float = 600,
                 env: dict | None = None) -> Outcome:
    """Start ``cmd`` in its own process group; SIGKILL the whole group after ``delay_s``."""
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, env=cold_env(env))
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


# --- warm starts: the real entry point in a process forked from a server with the imports done ---

# What the forked processes run, imported once by the fork server (every process of the campaign
# then starts with them loaded, as a long-lived worker of a line has them).
WARM_PRELOAD = ["numpy", "trimesh", "pymeshlab", "pyarrow.parquet", "sqlalchemy", "tacpat.cli",
                "tacpat.cli.augment", "tacpat.augment", "tacpat.augment.job", "tacpat.library",
                "tasks.settings", "prefect", "flows.sort_and_pack", "tasks.pack", "tacpat.cell",
                "tacpat.logs.pack_run", "tacpat.logs.outcomes", "tacpat.logs.recording"]


class WarmStarter:
    """Start a function in a fresh process forked from a fork server that preloaded WARM_PRELOAD.

    The child makes itself a process-group leader first, so :meth:`run_and_kill` SIGKILLs it with
    everything it started (e.g. the carving pool's workers), exactly as a cold run is killed.
    """

    def __init__(self):
        self._ctx = mp.get_context("forkserver")
        self._ctx.set_forkserver_preload(WARM_PRELOAD)
        from multiprocessing import forkserver

        with _bytecode_cache():  # the server imports once; a .pyc cache speeds that up too
            forkserver.ensure_running()
        # The server imports WARM_PRELOAD before it forks its first child: wait for that here, so
        # that no measured run includes it.
        first = self._ctx.Process(target=int)
        first.start()
        first.join()

    def run_and_kill(self, target: Callable, args: tuple, cwd: Path, delay_s: float,
                     timeout_s: float = 600) -> Outcome:
        """``target(*args)`` in ``cwd``; SIGKILL its process group after ``delay_s``."""
        t0 = time.monotonic()
        proc = self._ctx.Process(target=_warm_child, args=(str(cwd), target, args))
        proc.start()
        proc.join(timeout=delay_s)
        if proc.exitcode is not None:
            _reap_group(proc.pid)
            return Outcome(delay_s, False, proc.exitcode, time.monotonic() - t0, "warm")
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:  # killed before it made its group (nothing started yet)
            proc.kill()
        proc.join(timeout=timeout_s)
        _reap_group(proc.pid)
        return Outcome(delay_s, True, proc.exitcode, time.monotonic() - t0, "warm")


def _warm_child(cwd: str, target: Callable, args: tuple) -> None:
    os.setsid()
    # A forkserver child inherits "forkserver" as its default start method; the command started
    # cold has Linux's "fork", so its carving pool forks its workers from itself (into its process
    # group) rather than starting another fork server.
    mp.set_start_method("fork", force=True)
    os.chdir(cwd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    target(*args)


def cli_main(argv: list[str]) -> None:
    """``tacpat <argv>`` as its console script runs it (exits with the command's status)."""
    from tacpat.cli import main

    sys.argv = ["tacpat", *argv]
    main()


def sort_and_pack_main(job: str, seed: int, config: str, api_url: str,
                       summary_path: str | None = None) -> None:
    """The sort-and-pack flow against the Prefect API at ``api_url``, as ``python -c`` runs it."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.sort_and_pack import sort_and_pack
    from tasks.settings import quick_runs

    with temporary_settings(updates={PREFECT_API_URL: api_url}), quick_runs():
        summary = sort_and_pack(job, seed=seed, config=config)
    if summary_path:
        Path(summary_path).write_text(json.dumps(summary, default=str))


@contextmanager
def _bytecode_cache():
    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(cold_env())
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)
