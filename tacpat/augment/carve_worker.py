"""One part's carve in a worker process with a deadline: ``limits.part_timeout_s`` on any runner.

The flows hand parts to Prefect's thread runner or to a Dask cluster. A thread cannot be stopped
(least of all inside a native boolean), so with a time limit each carving thread drives its own
worker process (:func:`serve`), started on first use and kept for the
next parts, so its imports and geometry caches stay warm. A part's spec goes to the worker through
a pipe; if the result is not back within the limit, the worker is SIGKILLed (the kernel stops it
wherever it is), the part fails with the reason, and the next part gets a fresh worker. A worker
that dies on a part (a native crash) fails that part only, with its own reason.

Workers are started with ``subprocess`` (fork + exec): safe from a threaded process, and allowed
in Dask's daemonic worker processes, where ``multiprocessing`` may not start children. They are
in the caller's process group (a kill of the group takes them too) and exit when the caller's end
of their pipe closes.

Wire format, both ways: 8-byte little-endian length, then a pickle. The worker says ``READY``
once its imports are done; the time limit counts from when the spec is sent.
"""

from __future__ import annotations

import atexit
import importlib
import os
import pickle
import select
import subprocess
import sys
import threading
import time

# The unit of work a worker runs: "module:function", spec in, (part, result fields) out, never
# raises. Tests may point it at their own function (the worker imports it by name).
CARVE_FUNCTION = "tacpat.augment.job:_augment_one"
READY = b"READY\n"
START_TIMEOUT_S = 600.0   # a worker's imports; a loaded 2-core machine takes 10-30 s


class _Deadline(Exception):
    pass


class _Worker:
    def __init__(self, function: str):
        self.function = function
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        serve = f"from tacpat.augment.carve_worker import serve; serve({function!r})"
        self.proc = subprocess.Popen([sys.executable, "-c", serve],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        self.ready = False

    def wait_ready(self) -> None:
        if not self.ready:
            got = _read_exact(self.proc.stdout.fileno(), len(READY),
                              time.monotonic() + START_TIMEOUT_S)
            if got != READY:
                raise EOFError(f"unexpected greeting {got!r}")
            self.ready = True

    def call(self, spec, timeout_s: float):
        _write_message(self.proc.stdin, spec)
        fd = self.proc.stdout.fileno()
        deadline = time.monotonic() + timeout_s
        n = int.from_bytes(_read_exact(fd, 8, deadline), "little")
        return pickle.loads(_read_exact(fd, n, deadline))

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except OSError:
                pass

    def close(self) -> None:
        """Idle worker: closing its pipe ends it."""
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            self.kill()


_IDLE: list[_Worker] = []
_LOCK = threading.Lock()


def carve_with_deadline(spec, timeout_s: float):
    """``CARVE_FUNCTION(spec)`` in a worker process; a failed row past ``timeout_s`` or on a crash."""
    part = spec[0]
    worker = _take(CARVE_FUNCTION)
    try:
        worker.wait_ready()
    except (EOFError, OSError, _Deadline) as exc:
        worker.kill()
        return part, {"status": "failed", "reason": (
            f"could not start a carving worker process ({exc or 'no answer'}); check the "
            f"machine's memory and process limits, then rerun the job")}
    try:
        result = worker.call(spec, timeout_s)
    except _Deadline:
        worker.kill()
        return part, {"status": "failed", "reason": timeout_reason(timeout_s)}
    except (EOFError, OSError, pickle.UnpicklingError):
        worker.kill()
        return part, {"status": "failed", "reason": CRASH_REASON}
    except Exception as exc:  # noqa: BLE001 - e.g. a spec that cannot be sent: this part only
        worker.kill()
        return part, {"status": "failed", "reason": f"internal error {type(exc).__name__}: {exc}"}
    with _LOCK:
        _IDLE.append(worker)
    return result


def timeout_reason(timeout_s: float) -> str:
    return (f"carving this part took longer than its time limit of {timeout_s:g} s "
            f"(limits.part_timeout_s) and was stopped; simplify the mesh or raise the limit")


CRASH_REASON = ("the carving process crashed on this part (native error in the mesh libraries); "
                "repair or re-export the STL")


def close_workers() -> None:
    """End the idle workers (at exit; the next carve starts new ones)."""
    with _LOCK:
        idle = list(_IDLE)
        _IDLE.clear()
    for w in idle:
        w.close()


atexit.register(close_workers)


def _take(function: str) -> _Worker:
    with _LOCK:
        for i, w in enumerate(_IDLE):
            if w.function == function and w.proc.poll() is None:
                return _IDLE.pop(i)
    return _Worker(function)


def _read_exact(fd: int, n: int, deadline: float) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or not select.select([fd], [], [], remaining)[0]:
            raise _Deadline()
        chunk = os.read(fd, n - len(buf))
        if not chunk:
            raise EOFError("the worker process ended")
        buf += chunk
    return bytes(buf)


def _write_message(stream, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(len(data).to_bytes(8, "little") + data)
    stream.flush()


def serve(function: str) -> None:
    """The worker process: answer specs from stdin until it closes."""
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # stray prints of the libraries must not corrupt the answers
    module, name = function.split(":")
    carve = getattr(importlib.import_module(module), name)
    out.write(READY)
    out.flush()
    stdin = sys.stdin.buffer
    while True:
        head = stdin.read(8)
        if len(head) < 8:
            return
        spec = pickle.loads(stdin.read(int.from_bytes(head, "little")))
        _write_message(out, carve(spec))
