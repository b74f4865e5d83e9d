"""The ur-rtde adapter against a fake RTDE interface: units, rotation vectors, stops, lost connection."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tacpat.cell.robot import CellStopped, DeviceFault
from tacpat.cell.transforms import rot_x, rot_z, tool_down
from tacpat.cell.ur import URRobot, pose_from_ur, pose_to_ur


class FakeControl:
    def __init__(self):
        self.calls = []
        self.connected = True
        self.move_ok = True
        self.on_move = None

    def isConnected(self):
        return self.connected

    def setTcp(self, tcp):
        self.calls.append(("setTcp", list(tcp)))
        return True

    def moveL(self, pose, speed, accel):
        self.calls.append(("moveL", list(pose), speed, accel))
        if self.on_move:
            self.on_move()
        return self.move_ok

    def stopL(self, a):
        self.calls.append(("stopL", a))

    def disconnect(self):
        self.calls.append(("disconnect",))


class FakeReceive:
    def __init__(self):
        self.connected = True
        self.protective = False
        self.emergency = False
        self.tcp = [0.4, -0.1, 0.3, np.pi, 0.0, 0.0]

    def isConnected(self):
        return self.connected

    def isProtectiveStopped(self):
        return self.protective

    def isEmergencyStopped(self):
        return self.emergency

    def getActualTCPPose(self):
        return list(self.tcp)

    def disconnect(self):
        pass


def _robot():
    c, r = FakeControl(), FakeReceive()
    return URRobot("ur.test", tcp_offset_mm=(0, 0, 150), control=c, receive=r), c, r


def test_move_sends_metres_and_a_rotation_vector():
    robot, c, _ = _robot()
    assert c.calls[0] == ("setTcp", [0.0, 0.0, 0.15, 0.0, 0.0, 0.0])
    T = tool_down(412.5, -98.0, 250.0, yaw=30.0) @ rot_x(5.0)
    robot.move_to(T, speed_mm_s=250.0, accel_mm_s2=1200.0)
    name, pose, speed, accel = c.calls[-1]
    assert name == "moveL"
    np.testing.assert_allclose(pose[:3], [0.4125, -0.098, 0.25])
    R = Rotation.from_rotvec(pose[3:]).as_matrix()
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
    assert np.linalg.norm(pose[3:]) <= np.pi + 1e-9          # an axis-angle vector, radians
    assert speed == pytest.approx(0.25) and accel == pytest.approx(1.2)


def test_pose_round_trip_and_reading():
    T = tool_down(300, 20, 100, yaw=-45) @ rot_z(10)
    np.testing.assert_allclose(pose_from_ur(pose_to_ur(T)), T, atol=1e-9)
    robot, _, _r = _robot()
    T_read = robot.read_pose()
    np.testing.assert_allclose(T_read[:3, 3], [400.0, -100.0, 300.0])
    np.testing.assert_allclose(T_read[:3, 2], [0, 0, -1], atol=1e-12)   # rx = pi: tool z down


def test_protective_stop_during_a_move_stops_the_cell():
    robot, c, r = _robot()
    c.move_ok = False
    c.on_move = lambda: setattr(r, "protective", True)
    with pytest.raises(CellStopped, match="protective stop"):
        robot.move_to(tool_down(400, 0, 200), 250, 1200)
    # and nothing more is sent while stopped
    n = len(c.calls)
    with pytest.raises(CellStopped):
        robot.move_to(tool_down(400, 0, 210), 250, 1200)
    assert len(c.calls) == n


def test_emergency_stop_and_lost_connection_are_cell_stops():
    robot, c, r = _robot()
    r.emergency = True
    with pytest.raises(CellStopped, match="emergency stop"):
        robot.move_to(tool_down(400, 0, 200), 250, 1200)
    robot, c, r = _robot()
    r.connected = False
    with pytest.raises(CellStopped, match="connection lost"):
        robot.read_pose()
    robot, c, r = _robot()

    def drop():
        raise RuntimeError("RTDE receive: socket closed")
    c.on_move = drop
    with pytest.raises(CellStopped, match="socket closed"):
        robot.move_to(tool_down(400, 0, 200), 250, 1200)


def test_a_refused_move_without_a_stop_is_a_device_fault():
    robot, c, _ = _robot()
    c.move_ok = False
    with pytest.raises(DeviceFault, match="moveL refused"):
        robot.move_to(tool_down(400, 0, 200), 250, 1200)


def test_unreachable_controller_is_a_clear_error(monkeypatch):
    import rtde_control

    def boom(host):
        raise RuntimeError("One of the RTDE input registers are already in use!")
    monkeypatch.setattr(rtde_control, "RTDEControlInterface", boom)
    with pytest.raises(CellStopped, match="cannot connect over RTDE"):
        URRobot("10.255.255.1")
