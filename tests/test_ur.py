"""URArm through the real ur_rtde against a fake UR controller in a subprocess (tests/fake_ur.py), by protocol, not mocks."""

from __future__ import annotations

import math
import re
import socket
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rtde_control")
pytest.importorskip("rtde_receive")

from fake_ur import FakeURProcess

from stackgrasp.robot.cell import CellArm, CellConfig, pose_from_vector, pose_to_vector
from stackgrasp.robot.interfaces import RobotError
from stackgrasp.robot.limits import LimitedArm, LimitError, MotionLimits
from stackgrasp.robot.ur import URArm, URArmConfig, require_ur_rtde

# a hang inside ur_rtde's C++ never returns to Python, so only the thread method can end it
pytestmark = pytest.mark.timeout(60, method="thread")

TCP = [0.0, 0.0, 0.174, 0.0, 0.0, 0.0]  # the 2F-85's fingertips
CB3, E_SERIES = "3.15.7.106331", "5.11.1.108318"
FAST = URArmConfig(move_timeout_s=5.0, script_start_timeout_s=3.0)


@pytest.fixture
def fake():
    f = FakeURProcess()
    yield f
    f.close()


@pytest.fixture
def arm(fake):
    a = URArm(fake.host, pose_from_vector(TCP), FAST)
    yield a
    a.close()


def _wait(cond, timeout: float = 2.0) -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < t_end, "condition not met in time"
        time.sleep(0.01)


def _shifted(T: np.ndarray, dp) -> np.ndarray:
    T = T.copy()
    T[:3, 3] += dp
    return T


def _one_line(err: pytest.ExceptionInfo) -> str:
    msg = str(err.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize("version", [CB3, E_SERIES], ids=["CB3", "e-Series"])
def test_move_to_round_trip_with_the_pose_speed_and_acceleration_sent(version):
    with FakeURProcess("--version", version) as fake, URArm(fake.host, pose_from_vector(TCP), FAST) as arm:
        st = fake.state()
        assert st["model"] == ("ur5" if version == CB3 else "ur5e")
        script = st["scripts"][0]
        assert script["control_script"] and script["started"] and script["version_markers_left"] == 0
        assert st["set_tcp"] == [TCP] and st["tcp_offset"] == TCP
        T0 = arm.pose()
        T = _shifted(T0, [0.05, -0.03, 0.02])
        assert arm.move_to(T, 0.25, 1.2) is True
        np.testing.assert_allclose(arm.pose(), T, atol=1e-6)
        move = fake.state()["moves"][-1]
        assert move["cmd"] == "movel" and move["async"] and move["result"] == "reached"
        assert move["target"] == pose_to_vector(T).tolist()  # the doubles as sent
        assert (move["speed"], move["acceleration"]) == (0.25, 1.2)
        # the fake ran the trapezoid of those numbers in m/s and m/s^2 of the TCP
        expected = math.dist([0, 0, 0], [0.05, 0.03, 0.02]) / 0.25 + 0.25 / 1.2  # L > v^2 / a: cruises at v
        assert move["expected_duration"] == pytest.approx(expected)
        assert move["end_time"] - move["start_time"] == pytest.approx(expected, abs=0.05)
        # the safety gate in front of it refuses without the arm seeing anything
        gate = LimitedArm(arm, MotionLimits((-1, -1, 0.1), (1, 1, 1), max_speed=0.5, max_acceleration=2.0, max_tilt_deg=30))
        with pytest.raises(LimitError, match="speed limit"):
            gate.move_to(T0, 0.8, 1.0)
        assert gate.move_to(T0, 0.5, 2.0) is True
        moves = fake.state()["moves"]
        assert len(moves) == 2 and (moves[-1]["speed"], moves[-1]["acceleration"]) == (0.5, 2.0)


def _rotation(axis, angle: float) -> np.ndarray:
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def test_rotations_near_pi_round_trip(arm, fake):
    """Tool-down poses are rotations of about pi: the rotation vector sent and the one read back must agree as matrices."""
    p = arm.pose()[:3, 3]
    # pure rotations (the fake turns at `speed` rad/s) between tool-down yaws a few degrees apart
    for axis, angle in [((1, -0.7, 0), math.pi), ((math.cos(-0.7), math.sin(-0.7), 0.05), math.pi - 1e-7),
                        ((1, -0.9, -0.04), math.pi - 1e-3), ((1, -1.1, 0), math.pi - 1e-12), ((1, -1, 0), math.pi),
                        ((1, 0, 0), math.pi)]:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _rotation(axis, angle), p
        assert arm.move_to(T, 1.5, 6.0) is True, (axis, angle)
        sent = np.asarray(fake.state()["moves"][-1]["target"])
        assert np.linalg.norm(sent[3:]) <= math.pi + 1e-12
        # cv2.Rodrigues (pose_to_vector) is good to ~sqrt(eps) = 1.5e-8 rad next to pi: nanometres at the fingertips
        np.testing.assert_allclose(pose_from_vector(sent), T, atol=1e-7)
        np.testing.assert_allclose(arm.pose(), T, atol=1e-6)


def test_move_joints_and_the_tcp_offset_the_pose_reports(fake):
    cell = CellConfig(arm=CellArm(host=fake.host, tcp_offset=[0.01, -0.02, 0.2, 0.0, 0.0, math.pi / 2]))
    with URArm.from_cell(cell, FAST) as arm:
        assert fake.state()["set_tcp"] == [cell.arm.tcp_offset]
        q = arm.joint_positions() + np.array([0.2, -0.1, 0.15, 0.1, -0.2, 0.3])
        assert arm.move_joints(q, 1.0, 2.5) is True
        np.testing.assert_allclose(arm.joint_positions(), q, atol=1e-9)
        move = fake.state()["moves"][-1]
        assert move["cmd"] == "movej" and move["target"] == q.tolist() and (move["speed"], move["acceleration"]) == (1.0, 2.5)
        assert move["end_time"] - move["start_time"] == pytest.approx(0.3 / 1.0 + 1.0 / 2.5, abs=0.05)
        T_base_flange = np.asarray(fake.call("fk", q=q.tolist())["flange"])
        np.testing.assert_allclose(arm.pose(), T_base_flange @ cell.T_flange_tcp, atol=1e-9)  # the controller reports the TCP
    with URArm(fake.host, None, FAST) as flange_arm:  # no offset: the hand is the flange
        assert fake.state()["set_tcp"][-1] == [0.0] * 6
        np.testing.assert_allclose(flange_arm.pose(), T_base_flange, atol=1e-9)


def test_protective_stop_raises_leaves_the_arm_still_and_recovers_once_cleared():
    with FakeURProcess("--installation-tcp", "0,0,0.1,0,0,0") as fake:
        with URArm(fake.host, pose_from_vector(TCP), FAST) as arm:
            held = _protective_stop_and_recovery(fake, arm)
        # closed, with the exceptions (and their tracebacks into URArm) still held: the script stopped, both RTDE clients gone
        assert all(e.tb is not None for e in held)
        _wait(lambda: fake.state()["rtde_clients"] == 0)
        assert not fake.state()["program_running"] and fake.state()["events"][-1].endswith("stop script command")


def _protective_stop_and_recovery(fake: FakeURProcess, arm: URArm) -> list:
    T0 = arm.pose()
    T = _shifted(T0, [0.08, 0.0, 0.0])
    fake.call("fault", kind="protective_stop", at=0.5)
    with pytest.raises(RobotError) as err:
        arm.move_to(T, 0.25, 1.2)
    assert _one_line(err).startswith(f"UR {fake.host}: protective stop during moveL to [")
    assert _one_line(err).endswith("the arm is stopped, clear it on the pendant")
    st = fake.state()
    assert st["moves"][-1]["result"] == "protective_stop" and not st["moving"] and not st["program_running"]
    stopped_at = st["q"]
    with pytest.raises(RobotError, match=r"protective stop before moveL to \[.*\] \(nothing sent\)") as err2:
        arm.move_to(T, 0.25, 1.2)
    time.sleep(0.1)
    st = fake.state()
    assert len(st["moves"]) == 1 and st["q"] == stopped_at  # nothing sent, nothing moved
    fake.call("unlock")  # cleared on the pendant
    _wait(lambda: arm.status().safety_mode == 1)
    assert arm.move_to(T, 0.25, 1.2) is True  # the script uploaded again, and the TCP set again
    st = fake.state()
    assert [s["started"] for s in st["scripts"]] == [True, True] and st["set_tcp"] == [TCP, TCP]
    np.testing.assert_allclose(arm.pose(), T, atol=1e-6)
    return [err, err2]


def test_emergency_stop_and_a_robot_not_running_raise(arm, fake):
    q = arm.joint_positions()
    fake.call("fault", kind="emergency_stop", at=0.3)
    with pytest.raises(RobotError) as err:
        arm.move_joints(q + 0.2, 1.0, 2.0)
    assert _one_line(err).startswith(f"UR {fake.host}: emergency stop (ROBOT_EMERGENCY_STOP) during moveJ to [")
    fake.call("set", safety_mode=1, robot_mode=5)  # e-stop released, the arm powered but the brakes on
    _wait(lambda: arm.status().safety_mode == 1)
    n = len(fake.state()["moves"])
    with pytest.raises(RobotError, match=r"robot mode IDLE, not RUNNING, before moveJ to \[.*\] \(nothing sent\); power"):
        arm.move_joints(q, 1.0, 2.0)
    assert len(fake.state()["moves"]) == n
    fake.call("set", robot_mode=7)
    _wait(lambda: arm.status().robot_mode == 7)
    assert arm.move_joints(q, 1.0, 2.0) is True


def test_a_robot_not_running_at_connect_is_refused_before_the_script_is_sent(fake):
    fake.call("set", robot_mode=3)
    t0 = time.monotonic()
    with pytest.raises(RobotError) as err:
        URArm(fake.host, None, FAST)
    assert _one_line(err) == (f"UR {fake.host}: robot mode POWER_OFF, not RUNNING, on connect (nothing sent); "
                              "power the arm on and release the brakes on the pendant")
    assert time.monotonic() - t0 < 3.0 and fake.state()["scripts"] == []


def test_lost_rtde_during_a_move_stops_the_program_through_the_dashboard(arm, fake):
    T = _shifted(arm.pose(), [0.1, 0.0, 0.0])
    fake.call("fault", kind="drop_rtde", at=0.3)
    with pytest.raises(RobotError) as err:
        arm.move_to(T, 0.25, 1.2)
    assert _one_line(err).startswith(f"UR {fake.host}: lost the connection during moveL to [")
    assert _one_line(err).endswith("the dashboard stopped the program, so the arm halts")
    st = fake.state()
    assert "stop" in st["dashboard"] and not st["program_running"] and not st["moving"]
    assert st["moves"][-1]["result"] == "dashboard stop"
    assert np.linalg.norm(np.subtract(st["moves"][-1]["end_pose"][:3], T[:3, 3])) > 0.01  # halted short of the target
    with pytest.raises(RobotError, match="lost the connection"):
        arm.pose()


def test_a_controller_gone_during_a_move_says_to_use_the_emergency_stop(arm, fake):
    fake.call("fault", kind="drop", at=0.3)
    with pytest.raises(RobotError) as err:
        arm.move_to(_shifted(arm.pose(), [0.1, 0.0, 0.0]), 0.25, 1.2)
    msg = _one_line(err)
    assert msg.startswith(f"UR {fake.host}: lost the connection during moveL to [")
    assert "the dashboard cannot stop the program either" in msg and msg.endswith("use the emergency stop")


def test_connection_refused_is_one_line_naming_the_host():
    host = "127.77.0.1"
    with socket.socket() as s:  # nothing listens there (the fakes pick 127.100+.x.y)
        assert s.connect_ex((host, 30004)) != 0
    t0 = time.monotonic()
    with pytest.raises(RobotError) as err:
        URArm(host)
    assert _one_line(err).startswith(f"UR {host}: cannot connect to the RTDE interface (port 30004): ")
    assert time.monotonic() - t0 < 2.0


def test_stopped_short_is_false_a_stopped_script_and_bad_commands_raise(arm, fake):
    T0 = arm.pose()
    T = _shifted(T0, [0.06, 0.0, 0.0])
    fake.call("fault", kind="stop_short", at=0.5)
    assert arm.move_to(T, 0.25, 1.2) is False  # ended short of the target without a fault
    assert fake.state()["moves"][-1]["result"] == "stop_short"
    fake.call("fault", kind="program_stop", at=0.5)
    with pytest.raises(RobotError, match=r"the control script stopped during moveL to \[.*\] \(the target unreachable, .*\); the arm is stopped$"):
        arm.move_to(T0, 0.25, 1.2)
    with pytest.raises(RobotError, match=r"the control script stopped on moveL to \[2\.0000, "):
        arm.move_to(_shifted(T0, [2.0 - T0[0, 3], 0.0, 0.0]), 0.25, 1.2)  # out of reach: no IK solution
    assert fake.state()["moves"][-1]["result"] == "ik_failure"
    n = len(fake.state()["moves"])
    bad = [(T, 0.0, 1.0, "moveL speed 0.0 m/s is not in"), (T, 3.5, 1.0, "moveL speed 3.5"),
           (T, 0.1, float("nan"), "moveL acceleration nan"), (T0 * 2, 0.1, 1.0, "move_to target")]
    for target, v, a, msg in bad:
        with pytest.raises(RobotError, match=re.escape(msg)):
            arm.move_to(target, v, a)
    with pytest.raises(RobotError, match="expected 6 finite joint angles"):
        arm.move_joints(np.zeros(5), 1.0, 1.0)
    with pytest.raises(RobotError, match=re.escape("moveJ speed 4.0 rad/s is not in (0, 3.14]")):
        arm.move_joints(arm.joint_positions(), 4.0, 1.0)
    assert len(fake.state()["moves"]) == n  # none of them reached the controller
    assert arm.move_to(T0, 0.25, 1.2) is True  # and the arm still works (the script uploaded again)


def test_controller_refusals_at_connect_are_one_line_errors():
    with FakeURProcess("--in-use", "input_int_register_0") as fake:  # a fieldbus holds the registers
        with pytest.raises(RobotError) as err:
            URArm(fake.host, None, FAST)
        assert _one_line(err).startswith(f"UR {fake.host}: cannot start the RTDE control interface (uploading its control "
                                         "script): One of the RTDE input registers are already in use!")
    with FakeURProcess("--no-remote-control") as fake, pytest.raises(RobotError, match="enable remote control on the robot"):
        URArm(fake.host, None, FAST)  # an e-Series in local control


def test_missing_ur_rtde_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)
    with pytest.raises(RobotError, match=r'the UR arm needs ur_rtde .*pip install "stackgrasp\[robot\]"'):
        require_ur_rtde()


class _TornReceive:
    """An RTDE receive interface whose first packet is half stored: the emergency stop's flag is
    set, its safety mode is still NORMAL (each getter of ur_rtde reads the field stored last)."""

    def __init__(self, torn_reads: int):
        self.reads = 0
        self.torn_reads = torn_reads

    def isConnected(self):
        return True

    def getRobotMode(self):
        self.reads += 1
        return 3  # POWER_OFF

    def getSafetyMode(self):
        return 1 if self.reads <= self.torn_reads else 7  # NORMAL, then ROBOT_EMERGENCY_STOP

    def isProtectiveStopped(self):
        return False

    def isEmergencyStopped(self):
        return True

    def getRuntimeState(self):
        return 1


def test_status_reads_until_two_reads_agree():
    import threading

    arm = object.__new__(URArm)  # no controller: only the state read is under test
    arm.host, arm._lock, arm._ctrl = "10.0.0.2", threading.RLock(), None
    arm._recv = _TornReceive(torn_reads=1)
    st = arm.status()
    assert st.safety_mode == 7 and st.emergency_stop and arm._recv.reads == 3  # torn, new, new again: agreed
    assert st.safety_mode_name == "ROBOT_EMERGENCY_STOP"
    arm._recv = _TornReceive(torn_reads=0)
    assert arm.status().safety_mode == 7 and arm._recv.reads == 2  # a steady state costs two reads
