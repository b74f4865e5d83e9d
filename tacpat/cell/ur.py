"""A real UR (UR5e) through ur-rtde: the only place where metres and rotation vectors exist.

Inside tacpat poses are 4x4 in mm; ``moveL`` takes ``[x, y, z, rx, ry, rz]`` in metres and an
axis-angle rotation vector in radians, speeds in m/s and m/s^2. ``rtde_control`` /
``rtde_receive`` are imported only when this backend is configured (``cell.robot: ur_rtde``).

Faults: a protective or emergency stop, or a lost connection, raise :class:`CellStopped` (the
cell cannot go on without an operator); a move that the controller refuses for another reason
raises :class:`DeviceFault`. Targets have been checked by :class:`GuardedRobot` before they get here.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tacpat.cell.robot import CellStopped, DeviceFault


def pose_to_ur(T_base_tool: np.ndarray) -> list[float]:
    """4x4 mm -> [x, y, z (m), rx, ry, rz (rotation vector, rad)]."""
    T = np.asarray(T_base_tool, float)
    rv = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return [float(v) for v in (*(T[:3, 3] / 1000.0), *rv)]


def pose_from_ur(pose: list[float]) -> np.ndarray:
    """[x, y, z (m), rx, ry, rz] -> 4x4 mm."""
    p = np.asarray(pose, float)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[3:6]).as_matrix()
    T[:3, 3] = p[:3] * 1000.0
    return T


class URRobot:
    """:class:`tacpat.cell.robot.RobotBackend` on ur-rtde.

    ``control`` / ``receive`` may be given (tests pass fakes); otherwise they are created from
    ``host`` with ``rtde_control.RTDEControlInterface`` and ``rtde_receive.RTDEReceiveInterface``.
    """

    def __init__(self, host: str, tcp_offset_mm=(0.0, 0.0, 0.0), control=None, receive=None) -> None:
        self.host = host
        try:
            if control is None or receive is None:
                import rtde_control
                import rtde_receive

                control = control or rtde_control.RTDEControlInterface(host)
                receive = receive or rtde_receive.RTDEReceiveInterface(host)
        except RuntimeError as exc:
            raise CellStopped(f"UR at {host}: cannot connect over RTDE ({exc}); check the address "
                              f"(cell.ur_rtde.host), the network and that the robot is in remote control") from None
        self.control, self.receive = control, receive
        self._check_state("connect")
        tcp = [v / 1000.0 for v in tcp_offset_mm] + [0.0, 0.0, 0.0]
        self._call("set TCP", self.control.setTcp, tcp)

    def _check_state(self, what: str) -> None:
        if not (self.control.isConnected() and self.receive.isConnected()):
            raise CellStopped(f"UR at {self.host}: {what}: RTDE connection lost; reconnect and restart the run")
        if self.receive.isEmergencyStopped():
            raise CellStopped(f"UR at {self.host}: {what}: emergency stop; release it and restart the run")
        if self.receive.isProtectiveStopped():
            raise CellStopped(f"UR at {self.host}: {what}: protective stop; clear it on the teach pendant "
                              f"and restart the run")

    def _call(self, what: str, fn, *args):
        try:
            return fn(*args)
        except RuntimeError as exc:  # ur-rtde raises RuntimeError when the connection drops
            raise CellStopped(f"UR at {self.host}: {what}: {exc}; reconnect and restart the run") from None

    def move_to(self, T_base_tool: np.ndarray, speed_mm_s: float, accel_mm_s2: float) -> None:
        self._check_state("before move")
        ok = self._call("moveL", self.control.moveL, pose_to_ur(T_base_tool), speed_mm_s / 1000.0,
                        accel_mm_s2 / 1000.0)
        if not ok:
            self._check_state("moveL")       # a stop during the move -> CellStopped
            raise DeviceFault(f"UR at {self.host}: moveL refused the target (not reachable or a safety limit)")

    def read_pose(self) -> np.ndarray:
        self._check_state("read pose")
        return pose_from_ur(self._call("getActualTCPPose", self.receive.getActualTCPPose))

    def stop(self) -> None:
        try:
            self.control.stopL(2.0)
        except RuntimeError:
            pass  # already disconnected: nothing is moving under our command

    def close(self) -> None:
        for iface in (self.control, self.receive):
            try:
                iface.disconnect()
            except RuntimeError:
                pass
