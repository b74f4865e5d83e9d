"""The gripper behind one small interface: the simulated Hand-E and the real one (URCap socket).

:class:`Gripper`: ``activate()``, ``open()``, ``close() -> Grip``, ``close_connection()``.
The simulated gripper's physics (squaring, centring) is :mod:`tacpat.cell.grasp`, applied by the
simulated world; this class only keeps the state a real Hand-E reports.

Real Hand-E: the Robotiq URCap on the UR controller serves an ASCII socket (default port 63352):
``SET <VAR> <value>`` (answer ``ack``) and ``GET <VAR>`` (answer ``<VAR> <value>``), variables
ACT (activate), GTO (go to), POS (0 open .. 255 closed), SPE, FOR, and read-only STA (0 reset,
1 activating, 3 active), OBJ (0 moving, 1 stopped on an object while opening, 2 stopped on an
object while closing, 3 at the requested position, no object), PRE (echo of the requested
position), FLT (fault code).
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass
from typing import Protocol

from tacpat.cell.robot import CellStopped, DeviceFault


@dataclass(frozen=True)
class Grip:
    object_detected: bool
    width_mm: float          # distance between the pads


class Gripper(Protocol):
    def activate(self) -> None: ...

    def open(self) -> None: ...

    def close(self) -> Grip: ...

    def close_connection(self) -> None: ...


class SimGripper:
    """State of a simulated Hand-E; the world tells it what the pads closed on."""

    def __init__(self, max_opening_mm: float) -> None:
        self.max_opening_mm = float(max_opening_mm)
        self.width_mm = self.max_opening_mm
        self.active = False
        self._closing_width_mm: float | None = None   # set by the world before close()

    def activate(self) -> None:
        self.active = True
        self.width_mm = self.max_opening_mm

    def open(self) -> None:
        self._require_active()
        self.width_mm = self.max_opening_mm

    def will_close_on(self, width_mm: float | None) -> None:
        """The world's physics: the pads will stop at ``width_mm`` (None: nothing between them)."""
        self._closing_width_mm = width_mm

    def close(self) -> Grip:
        self._require_active()
        w, self._closing_width_mm = self._closing_width_mm, None
        self.width_mm = 0.0 if w is None else float(w)
        return Grip(w is not None, self.width_mm)

    def close_connection(self) -> None:
        self.active = False

    def _require_active(self) -> None:
        if not self.active:
            raise DeviceFault("simulated Hand-E: not activated; call activate() first")


class HandEGripper:
    """A real Robotiq Hand-E through the URCap socket (see module doc)."""

    def __init__(self, cfg, max_opening_mm: float = 50.0, poll_s: float = 0.02) -> None:
        self.cfg = cfg
        self.max_opening_mm = float(max_opening_mm)
        self.poll_s = poll_s
        try:
            self._sock = socket.create_connection((cfg.host, cfg.port), timeout=cfg.timeout_s)
        except OSError as exc:
            raise CellStopped(f"Hand-E at {cfg.host}:{cfg.port}: cannot connect ({exc}); check the URCap "
                              f"is installed and running and cell.hand_e.host/port") from None
        self._buf = b""

    # --- protocol ----------------------------------------------------------------------------
    def _send(self, line: str) -> str:
        try:
            self._sock.sendall((line + "\n").encode("ascii"))
            while b"\n" not in self._buf:
                chunk = self._sock.recv(1024)
                if not chunk:
                    raise ConnectionError("socket closed by the controller")
                self._buf += chunk
        except (OSError, ConnectionError) as exc:
            raise CellStopped(f"Hand-E at {self.cfg.host}:{self.cfg.port}: {line!r}: connection lost ({exc})") from None
        reply, self._buf = self._buf.split(b"\n", 1)
        return reply.decode("ascii", "replace").strip()

    def set(self, **values: int) -> None:
        line = "SET " + " ".join(f"{k.upper()} {int(v)}" for k, v in values.items())
        reply = self._send(line)
        if reply != "ack":
            raise DeviceFault(f"Hand-E: {line!r} answered {reply!r}, expected 'ack'")

    def get(self, var: str) -> int:
        reply = self._send(f"GET {var.upper()}")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != var.upper() or not parts[1].lstrip("-").isdigit():
            raise DeviceFault(f"Hand-E: 'GET {var.upper()}' answered {reply!r}")
        return int(parts[1])

    def _wait(self, done, what: str) -> int:
        t_end = time.monotonic() + self.cfg.timeout_s
        while True:
            flt = self.get("FLT")
            if flt:
                raise DeviceFault(f"Hand-E: fault {flt} during {what}; see the Hand-E manual, then reset (ACT 0, ACT 1)")
            v = done()
            if v is not None:
                return v
            if time.monotonic() > t_end:
                raise DeviceFault(f"Hand-E: {what} did not finish in {self.cfg.timeout_s} s")
            time.sleep(self.poll_s)

    def width_from_pos(self, pos: int) -> float:
        lo, hi = self.cfg.open_pos, self.cfg.closed_pos
        frac = (pos - lo) / max(hi - lo, 1)
        return float(max(0.0, min(1.0, 1.0 - frac)) * self.max_opening_mm)

    # --- Gripper interface -------------------------------------------------------------------
    def activate(self) -> None:
        if self.get("STA") == 3:
            return
        self.set(act=1)
        self._wait(lambda: 3 if self.get("STA") == 3 else None, "activation")

    def _goto(self, pos: int) -> int:
        self.set(pos=pos, spe=self.cfg.speed, **{"for": self.cfg.force})
        self.set(gto=1)
        # OBJ still shows the last move until the gripper has taken the new request (PRE echoes it)
        self._wait(lambda: 1 if self.get("PRE") == pos else None, f"request POS {pos}")
        return self._wait(lambda: (o if (o := self.get("OBJ")) != 0 else None), f"move to POS {pos}")

    def open(self) -> None:
        self._goto(self.cfg.open_pos)

    def close(self) -> Grip:
        obj = self._goto(self.cfg.closed_pos)
        return Grip(obj == 2, self.width_from_pos(self.get("POS")))

    def close_connection(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass
