"""Robot interfaces, pose maths and the safety gate: no simulator needed.

The gate's property: over random targets, speeds and accelerations, a command reaches the
backend exactly when it is inside every limit, and then unchanged.
"""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stackgrasp.errors import StackgraspError
from stackgrasp.robot import Arm, Camera, CameraFrame, Gripper, LimitedArm, LimitError, MotionLimits, RobotError
from stackgrasp.robot.cell import CellLimits
from stackgrasp.robot.kinematics import URKinematics
from stackgrasp.robot.limits import LIMIT_NAMES
from stackgrasp.robot.motion import as_rigid_pose, interpolate_pose, pose_error, rotation_angle, slerp, trapezoid_profile
from stackgrasp.simulation.camera import d415_intrinsics
from stackgrasp.simulation.meshes import matrix_to_quaternion, quaternion_to_matrix, rpy_to_matrix


def _pose(xyz, rpy=(math.pi, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(rpy)
    T[:3, 3] = xyz
    return T


class RecordingArm(Arm):
    """A fake backend that only records what reaches it."""

    def __init__(self) -> None:
        self.commands: list[tuple[np.ndarray, float, float]] = []

    def pose(self) -> np.ndarray:
        return self.commands[-1][0] if self.commands else np.eye(4)

    def move_to(self, T_base_hand: np.ndarray, speed: float, acceleration: float) -> bool:
        self.commands.append((np.array(T_base_hand), speed, acceleration))
        return True


# -- interfaces ---------------------------------------------------------------------------------


def test_interfaces_are_abstract_and_small():
    for cls in (Arm, Camera, Gripper):
        with pytest.raises(TypeError):
            cls()  # type: ignore[abstract]

    class HalfArm(Arm):
        def pose(self) -> np.ndarray:
            return np.eye(4)

    with pytest.raises(TypeError):
        HalfArm()  # move_to missing
    assert isinstance(RecordingArm(), Arm)
    assert issubclass(RobotError, StackgraspError) and issubclass(RobotError, RuntimeError)
    assert issubclass(LimitError, RobotError)
    back = pickle.loads(pickle.dumps(LimitError("speed", "0.9 m/s > 0.5 m/s")))  # a refusal in a worker process
    assert isinstance(back, LimitError) and back.limit == "speed" and str(back) == "refused move (speed limit): 0.9 m/s > 0.5 m/s"
    frame = CameraFrame(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.float32), d415_intrinsics(4))
    with pytest.raises(AttributeError):
        frame.rgb = None  # type: ignore[misc]  # frozen


# -- pose maths --------------------------------------------------------------------------------


def test_as_rigid_pose_accepts_rotations_and_names_what_is_wrong():
    T = _pose((0.1, 0.2, 0.3), (0.3, -0.2, 1.0))
    assert np.array_equal(as_rigid_pose(T.tolist()), T)
    bad = {
        "shape": np.eye(3),
        "non-finite": np.where(np.eye(4) == 1, np.nan, 0.0),
        "last row": np.vstack([T[:3], [0.0, 0.0, 1.0, 1.0]]),
        "scaled": np.diag([2.0, 2.0, 2.0, 1.0]),
        "mirror": np.diag([1.0, 1.0, -1.0, 1.0]),
        "sheared": np.array([[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
    }
    for why, M in bad.items():
        with pytest.raises(RobotError, match="grasp pose"):
            as_rigid_pose(M, "grasp pose")
    with pytest.raises(RobotError, match="4x4"):
        as_rigid_pose("not a matrix", "grasp pose")


def test_trapezoid_profile_hand_computed_durations():
    dt = 1.0 / 240.0
    # cruise: accelerate 1/3 s over 1/12 m, cruise (0.3 - 1/6) / 0.5 = 4/15 s, decelerate 1/3 s: T = 14/15 s
    s = trapezoid_profile(0.3, 0.5, 1.5, dt)
    assert len(s) == 224 and s[-1] == 0.3
    # triangle: peak speed sqrt(1 * 0.01) = 0.1 m/s after 0.1 s, T = 0.2 s
    s = trapezoid_profile(0.01, 0.5, 1.0, dt)
    assert len(s) == 48 and s[-1] == 0.01
    assert s[23] == pytest.approx(0.005, abs=1e-12)  # half way at half time (t = 24 * T / 48 = 0.1 s)
    assert len(trapezoid_profile(0.0, 0.5, 1.0, dt)) == 0
    with pytest.raises(ValueError):
        trapezoid_profile(0.1, 0.0, 1.0, dt)


@settings(max_examples=200, deadline=None)
@given(
    length=st.floats(1e-5, 2.0),
    speed=st.floats(0.01, 2.0),
    acceleration=st.floats(0.05, 10.0),
    dt=st.sampled_from([1.0 / 240.0, 1.0 / 60.0, 0.01]),
)
def test_trapezoid_profile_respects_speed_and_acceleration(length, speed, acceleration, dt):
    s = trapezoid_profile(length, speed, acceleration, dt)
    path = np.concatenate([[0.0, 0.0], s, [length]])  # at rest before and after
    v = np.diff(path)
    acc = np.diff(v)
    assert s[-1] == length and np.all(v >= 0)
    assert v.max() <= speed * dt * (1 + 1e-9)
    assert np.abs(acc).max() <= acceleration * dt * dt * (1 + 1e-6)
    # never more than one step slower than the continuous profile
    t_acc = min(speed / acceleration, math.sqrt(length / acceleration))
    total = 2 * t_acc + max(0.0, length - acceleration * t_acc**2) / min(speed, acceleration * t_acc)
    assert total / dt - 1e-6 <= len(s) < total / dt + 1 + 1e-6


def test_slerp_turns_at_a_constant_rate_along_the_short_arc():
    q0 = np.array(matrix_to_quaternion(rpy_to_matrix((0.2, -0.4, 0.1))))
    q1 = np.array(matrix_to_quaternion(rpy_to_matrix((1.0, 0.3, 2.0))))
    R0, R1 = quaternion_to_matrix(tuple(q0)), quaternion_to_matrix(tuple(q1))
    total = rotation_angle(R0, R1)
    for u in (0.0, 0.25, 0.5, 0.9, 1.0):
        Ru = quaternion_to_matrix(tuple(slerp(q0, q1, u)))
        assert rotation_angle(R0, Ru) == pytest.approx(u * total, abs=1e-9)
        assert rotation_angle(Ru, R1) == pytest.approx((1 - u) * total, abs=1e-9)
    # -q1 is the same rotation: the same path
    assert np.allclose(quaternion_to_matrix(tuple(slerp(q0, -q1, 0.5))), quaternion_to_matrix(tuple(slerp(q0, q1, 0.5))))
    T0, T1 = _pose((0.0, 0.0, 0.5), (0.2, -0.4, 0.1)), _pose((0.2, -0.1, 0.1), (1.0, 0.3, 2.0))
    Tm = interpolate_pose(T0, T1, 0.5)
    assert np.allclose(Tm[:3, 3], [0.1, -0.05, 0.3]) and rotation_angle(T0[:3, :3], Tm[:3, :3]) == pytest.approx(total / 2)
    assert pose_error(T0, T1)[0] == pytest.approx(math.sqrt(0.04 + 0.01 + 0.16))


# -- the safety gate -----------------------------------------------------------------------------


def test_limits_name_the_violated_limit():
    lim = MotionLimits(workspace_min=(-0.3, -0.3, 0.0), workspace_max=(0.5, 0.3, 0.7), max_speed=1.0, max_acceleration=3.0, max_tilt_deg=45.0)
    ok = _pose((0.1, 0.1, 0.2))
    assert np.array_equal(lim.check(ok, 1.0, 3.0), ok)  # bounds included
    assert lim.contains(_pose((0.5, -0.3, 0.0)))
    cases = {
        "workspace": (_pose((0.51, 0.0, 0.2)), 0.5, 1.0),
        "pose": (np.diag([1.0, 1.0, 2.0, 1.0]), 0.5, 1.0),
        "tilt": (_pose((0.1, 0.1, 0.2), (math.pi - math.radians(46), 0.0, 0.3)), 0.5, 1.0),
        "speed": (ok, 1.01, 1.0),
        "acceleration": (ok, 0.5, 3.5),
    }
    for limit, (T, v, a) in cases.items():
        with pytest.raises(LimitError) as err:
            lim.check(T, v, a)
        assert err.value.limit == limit and limit in str(err.value)
    assert lim.tilt_deg(_pose((0, 0, 0), (math.pi - math.radians(30), 0.0, 1.0))) == pytest.approx(30.0)
    for v, a in ((0.0, 1.0), (-0.1, 1.0), (math.nan, 1.0), (0.5, math.nan), (0.5, 0.0), ("fast", 1.0)):
        with pytest.raises(LimitError):
            lim.check(ok, v, a)
    z_low = _pose((0.0, 0.0, -0.001))
    with pytest.raises(LimitError, match="TCP z"):
        lim.check(z_low, 0.5, 1.0)
    for bad in (
        dict(workspace_min=(0.0, 0.0, 0.0), workspace_max=(0.0, 1.0, 1.0)),
        dict(max_speed=0.0),
        dict(max_tilt_deg=200.0),
        dict(workspace_min=(0.0, 0.0)),
    ):
        with pytest.raises(StackgraspError):
            MotionLimits(**bad)


LIMITS = MotionLimits(workspace_min=(-0.3, -0.3, 0.0), workspace_max=(0.55, 0.3, 0.75), max_speed=1.0, max_acceleration=3.0, max_tilt_deg=60.0)


@settings(max_examples=300, deadline=None)
@given(
    xyz=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-0.5, 1.2)),
    rpy=st.tuples(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi)),
    speed=st.one_of(st.floats(-0.5, 3.0), st.just(math.nan), st.just(1.0)),
    acceleration=st.one_of(st.floats(-1.0, 10.0), st.just(math.inf), st.just(3.0)),
)
def test_nothing_outside_the_limits_reaches_the_backend(xyz, rpy, speed, acceleration):
    backend = RecordingArm()
    arm = LimitedArm(backend, LIMITS)
    T = _pose(xyz, rpy)
    # the limits, computed independently of MotionLimits.check
    inside = all(lo <= v <= hi for v, lo, hi in zip(xyz, LIMITS.workspace_min, LIMITS.workspace_max))
    down = math.degrees(math.acos(np.clip(-T[2, 2], -1, 1))) <= 60.0
    fine = inside and down and 0 < speed <= 1.0 and 0 < acceleration <= 3.0
    try:
        reached = arm.move_to(T, speed, acceleration)
    except LimitError:
        assert not fine
        assert backend.commands == []
    else:
        assert fine and reached
        (sent, v, a), = backend.commands
        assert np.array_equal(sent, T) and (v, a) == (speed, acceleration)
        assert np.array_equal(arm.pose(), T)


# -- the joint-step limit ------------------------------------------------------------------------

UR5 = URKinematics("ur5")
T_FLANGE_TCP = _pose((0.0, 0.0, 0.174), (0.0, 0.0, 0.0))  # the 2F-85's fingertips
Q_HOME = np.array([0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0])  # tool pointing down, in front of the base
WIDE = {"workspace_min": (-1.0, -1.0, -1.0), "workspace_max": (1.0, 1.0, 1.2), "max_tilt_deg": 180.0}


class JointArm(RecordingArm):
    """A recording backend that knows its joints: a move puts them at the closest IK solution."""

    def __init__(self, q: np.ndarray) -> None:
        super().__init__()
        self.q: np.ndarray | None = np.array(q, dtype=np.float64)

    def joint_positions(self) -> np.ndarray | None:
        return None if self.q is None else self.q.copy()

    def pose(self) -> np.ndarray:
        return UR5.forward(self.q) @ T_FLANGE_TCP

    def move_to(self, T_base_hand: np.ndarray, speed: float, acceleration: float) -> bool:
        super().move_to(T_base_hand, speed, acceleration)
        self.q = UR5.closest_solution(T_base_hand @ np.linalg.inv(T_FLANGE_TCP), self.q)
        return True


def _gate(limit: float | None, q=Q_HOME) -> tuple[LimitedArm, JointArm]:
    backend = JointArm(q)
    return LimitedArm(backend, MotionLimits(**WIDE, max_joint_step_deg=limit), UR5, T_FLANGE_TCP), backend


def test_a_wrist_flip_is_refused_below_its_size_and_accepted_above():
    q_flip = Q_HOME.copy()
    q_flip[5] += math.radians(120)  # the same TCP position, the jaws turned 120 deg about the approach axis
    target = UR5.forward(q_flip) @ T_FLANGE_TCP
    arm, backend = _gate(90.0)
    assert np.allclose(arm.pose()[:3, 3], target[:3, 3]) and np.array_equal(arm.joint_positions(), Q_HOME)
    with pytest.raises(LimitError, match=r"needs 120.0 deg on joint 6 \(wrist 3\) \(at most 90 deg") as err:
        arm.move_to(target, 0.2, 0.5)
    assert err.value.limit == "joint_step" and backend.commands == []
    arm, backend = _gate(180.0)
    assert arm.move_to(target, 0.2, 0.5)
    (sent, _, _), = backend.commands
    assert np.array_equal(sent, target) and np.abs(backend.q - q_flip).max() < 1e-9


def test_a_small_move_passes_and_an_unreachable_pose_is_refused():
    arm, backend = _gate(90.0)
    lower = arm.pose()
    lower[2, 3] -= 0.05
    assert arm.move_to(lower, 0.2, 0.5) and np.degrees(np.abs(backend.q - Q_HOME)).max() < 10
    far = arm.pose()
    far[:3, 3] = (0.98, 0.0, 0.3)  # inside the box, beyond the UR5's reach (about 0.85 m from the shoulder)
    n = len(backend.commands)
    with pytest.raises(LimitError, match="unreachable for the ur5") as err:
        arm.move_to(far, 0.2, 0.5)
    assert err.value.limit == "joint_step" and len(backend.commands) == n
    # the earlier checks come first: too fast a move there is refused for its speed
    with pytest.raises(LimitError) as err:
        arm.move_to(far, 5.0, 0.5)
    assert err.value.limit == "speed"


def test_the_joint_step_limit_needs_kinematics_and_joints():
    lim = MotionLimits(**WIDE, max_joint_step_deg=90.0)
    with pytest.raises(StackgraspError, match="no kinematics"):
        LimitedArm(JointArm(Q_HOME), lim)
    with pytest.raises(StackgraspError, match="RecordingArm reports no joint positions"):
        LimitedArm(RecordingArm(), lim, UR5)
    assert RecordingArm().joint_positions() is None  # the Arm default
    LimitedArm(RecordingArm(), MotionLimits(**WIDE))  # the check off: nothing needed
    arm, backend = _gate(90.0)
    backend.q = None  # the joints vanish after construction: refused, not skipped
    with pytest.raises(LimitError, match="no joint positions") as err:
        arm.move_to(UR5.forward(Q_HOME) @ T_FLANGE_TCP, 0.2, 0.5)
    assert err.value.limit == "joint_step" and backend.commands == []
    for bad in (0.0, -5.0, 400.0, math.nan):
        with pytest.raises(StackgraspError, match="max_joint_step_deg"):
            MotionLimits(max_joint_step_deg=bad)
    assert LIMIT_NAMES[-2:] == ("acceleration", "joint_step")
    assert CellLimits(max_joint_step_deg=45.0).motion_limits().max_joint_step_deg == 45.0
