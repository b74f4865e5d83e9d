"""The Hand-E adapter against a local socket server speaking the Robotiq URCap protocol."""

import socket
import threading

import pytest

from tacpat.cell.gripper import HandEGripper
from tacpat.cell.robot import CellStopped, DeviceFault
from tacpat.config import HandEConfig


class FakeURCap:
    """ASCII GET/SET server on a local port, with a gripper that moves a few steps per poll.

    ``object_pos``: the position (0..255) at which the fingers meet an object while closing
    (None: nothing between them).
    """

    def __init__(self, object_pos=None, fault_on_move=0):
        self.vars = {"ACT": 0, "GTO": 0, "POS": 0, "PRE": 0, "SPE": 0, "FOR": 0, "STA": 0, "OBJ": 3, "FLT": 0}
        self.position = 0
        self.object_pos = object_pos
        self.fault_on_move = fault_on_move
        self.lines = []
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.port = self.sock.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _step(self):
        if self.vars["STA"] == 1:
            self.vars["STA"] = 3
        if self.vars["GTO"] and self.vars["OBJ"] == 0:
            target = self.vars["PRE"]
            step = 40 if target > self.position else -40
            nxt = self.position + step
            if self.object_pos is not None and step > 0 and nxt >= self.object_pos and target > self.object_pos:
                self.position, self.vars["OBJ"] = self.object_pos, 2
            elif (step > 0 and nxt >= target) or (step < 0 and nxt <= target):
                self.position, self.vars["OBJ"] = target, 3
            else:
                self.position = nxt
            if self.fault_on_move:
                self.vars["FLT"] = self.fault_on_move

    def _serve(self):
        conn, _ = self.sock.accept()
        buf = b""
        with conn:
            while True:
                data = conn.recv(1024)
                if not data:
                    return
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    text = line.decode().strip()
                    self.lines.append(text)
                    if text == "QUIT":
                        return
                    conn.sendall((self._answer(text) + "\n").encode())

    def _answer(self, text):
        words = text.split()
        if words[0] == "GET" and len(words) == 2 and words[1] in self.vars:
            self._step()
            v = self.position if words[1] == "POS" else self.vars[words[1]]
            return f"{words[1]} {v}"
        if words[0] == "SET" and len(words) >= 3 and len(words) % 2 == 1:
            pairs = list(zip(words[1::2], words[2::2], strict=True))
            for k, v in pairs:
                if k not in ("ACT", "GTO", "POS", "SPE", "FOR"):
                    return "?"
                self.vars[k] = int(v)
                if k == "ACT" and int(v) == 1:
                    self.vars["STA"] = 1
                if k == "POS":
                    self.vars["PRE"] = int(v)
                if k == "GTO" and int(v) == 1:
                    self.vars["OBJ"] = 0
            return "ack"
        return "?"


def _gripper(server, **kw):
    cfg = HandEConfig(host="127.0.0.1", port=server.port, timeout_s=2.0, **kw)
    return HandEGripper(cfg, max_opening_mm=50.0, poll_s=0.001)


def test_activate_close_on_an_object_and_open():
    server = FakeURCap(object_pos=102)   # 102/255 closed: 30 mm between the pads
    g = _gripper(server, force=120, speed=200)
    g.activate()
    assert "SET ACT 1" in server.lines and server.vars["STA"] == 3
    grip = g.close()
    assert grip.object_detected
    assert grip.width_mm == pytest.approx(50 * (1 - 102 / 255))
    assert "SET POS 255 SPE 200 FOR 120" in server.lines and "SET GTO 1" in server.lines
    g.open()
    assert server.position == 0
    g.close_connection()


def test_closing_on_nothing_reports_no_object():
    server = FakeURCap(object_pos=None)
    g = _gripper(server)
    g.activate()
    grip = g.close()
    assert not grip.object_detected and grip.width_mm == pytest.approx(0.0)
    g.close_connection()


def test_a_gripper_fault_is_a_device_fault():
    server = FakeURCap(object_pos=None, fault_on_move=7)
    g = _gripper(server)
    g.activate()
    with pytest.raises(DeviceFault, match="fault 7"):
        g.close()
    g.close_connection()


def test_a_dropped_connection_stops_the_cell():
    server = FakeURCap()
    g = _gripper(server)
    g._sock.sendall(b"QUIT\n")          # the server hangs up
    server.thread.join(timeout=2)
    with pytest.raises(CellStopped, match="connection lost"):
        g.activate()


def test_nothing_listening_is_a_clear_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(CellStopped, match="cannot connect"):
        HandEGripper(HandEConfig(host="127.0.0.1", port=port, timeout_s=0.5))
