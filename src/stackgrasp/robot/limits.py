"""The safety gate: every pose sent to an arm is checked against configured limits before it leaves the process.

Rule (DESIGN.md section 4, "Robot side"): :class:`LimitedArm` wraps any :class:`Arm` and
forwards a ``move_to`` only when :meth:`MotionLimits.check` accepts it; otherwise it raises
:class:`LimitError` naming the violated limit and the backend never sees the command.
Checks, in this order (the first failure is reported):

1. ``pose``: the target is a finite rigid 4x4 transform (:func:`~stackgrasp.robot.motion.as_rigid_pose`);
2. ``workspace``: the target TCP lies in the axis-aligned box ``[workspace_min, workspace_max]``
   of the base frame, bounds included. Moves are straight lines and the box is convex, so a
   move that starts and ends in the box stays in it;
3. ``tilt``: the tool's approach axis (its z) is within ``max_tilt_deg`` of straight down;
4. ``speed``: ``0 < speed <= max_speed`` (m/s);
5. ``acceleration``: ``0 < acceleration <= max_acceleration`` (m/s^2);
6. ``joint_step`` (only when ``max_joint_step_deg`` is set): the target flange pose
   ``T_base_flange = T_base_tcp @ inv(T_flange_tcp)`` has an inverse-kinematics solution, and
   the one closest to the backend's current joints
   (:meth:`~stackgrasp.robot.kinematics.URKinematics.closest_solution`: the smallest largest
   joint change, each joint free to take any of its turns in +-2 pi) changes no joint by more
   than ``max_joint_step_deg``. A straight-line move stays on its start's branch unless it
   crosses a singularity, so this catches the targets a UR would reach only by a wrist flip,
   an elbow or shoulder change or a whole turn of a joint, and the unreachable ones. A backend
   that reports no joints is refused here, not skipped; :class:`LimitedArm` will not even be
   built with the limit set and no kinematics or no joints.

NaN fails every comparison, so a NaN speed or coordinate is refused, never passed on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stackgrasp.errors import StackgraspError
from stackgrasp.robot.interfaces import Arm, RobotError
from stackgrasp.robot.kinematics import URKinematics
from stackgrasp.robot.motion import as_rigid_pose

__all__ = ["LIMIT_NAMES", "LimitError", "LimitedArm", "MotionLimits"]

LIMIT_NAMES = ("pose", "workspace", "tilt", "speed", "acceleration", "joint_step")
"""The limits :class:`LimitError` can name, in the order they are checked."""

JOINT_NAMES = ("base", "shoulder", "elbow", "wrist 1", "wrist 2", "wrist 3")


class LimitError(RobotError):
    """A command was refused by the safety gate; ``limit`` is one of :data:`LIMIT_NAMES`."""

    def __init__(self, limit: str, message: str) -> None:
        self.limit = limit
        self.reason = message
        super().__init__(f"refused move ({limit} limit): {message}")

    def __reduce__(self):  # its own arguments: a refusal in a worker process unpickles in the parent
        return type(self), (self.limit, self.reason)


@dataclass(frozen=True)
class MotionLimits:
    """Limits of the commands an arm accepts.

    Attributes:
        workspace_min, workspace_max: corners (metres, base frame) of the box the TCP target
            must lie in. The defaults cover the simulated cell: the table's workspace
            (+-0.19 m) with room for the pre-grasp and observation poses, the bin
            centred at x = 0.50 m (TCP within 0.12 m of its centre when the held object
            is centred over it), and nothing below the table top (z = 0).
        max_speed: highest TCP speed (m/s) a move may ask for (UR5: about 1 m/s).
        max_acceleration: highest TCP acceleration (m/s^2).
        max_tilt_deg: largest angle between the tool's approach axis and straight down
            (degrees); 180 disables the check.
        max_joint_step_deg: largest change of any joint one move may need (degrees, in
            ``(0, 360]``); None (the default) turns the check off.
    """

    workspace_min: tuple[float, float, float] = (-0.30, -0.30, 0.0)
    workspace_max: tuple[float, float, float] = (0.64, 0.30, 0.75)
    max_speed: float = 1.0
    max_acceleration: float = 3.0
    max_tilt_deg: float = 60.0
    max_joint_step_deg: float | None = None

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min, dtype=np.float64), np.asarray(self.workspace_max, dtype=np.float64)
        box = f"{self.workspace_min}, {self.workspace_max}"
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise StackgraspError(f"MotionLimits: workspace_min/max must be 3 finite numbers each, got {box}")
        if not np.all(lo < hi):
            raise StackgraspError(f"MotionLimits: workspace_min must be below workspace_max on every axis, got {box}")
        v, a = self.max_speed, self.max_acceleration
        if not (v > 0 and a > 0 and math.isfinite(v) and math.isfinite(a)):
            raise StackgraspError(f"MotionLimits: max_speed and max_acceleration must be positive, got {v}, {a}")
        if not (0.0 <= self.max_tilt_deg <= 180.0):
            raise StackgraspError(f"MotionLimits: max_tilt_deg must be in [0, 180], got {self.max_tilt_deg}")
        step = self.max_joint_step_deg
        if step is not None and not (isinstance(step, (int, float)) and 0.0 < step <= 360.0):
            raise StackgraspError(f"MotionLimits: max_joint_step_deg must be None or degrees in (0, 360], got {step!r}")

    def tilt_deg(self, T_base_hand: np.ndarray) -> float:
        """Angle (degrees) between the tool's approach axis (z) and the base frame's -z."""
        return math.degrees(math.acos(min(1.0, max(-1.0, -float(T_base_hand[2, 2])))))

    def check(self, T_base_hand: np.ndarray, speed: float, acceleration: float) -> np.ndarray:
        """The target as a float64 ``(4, 4)`` when the command is within limits 1-5; else :class:`LimitError`.

        (The joint step needs the arm's joints and kinematics: :meth:`check_joint_step`, which
        :class:`LimitedArm` runs after this.)
        """
        try:
            T = as_rigid_pose(T_base_hand, "move_to target")
        except RobotError as err:
            raise LimitError("pose", str(err)) from None
        p = T[:3, 3]
        for axis, v, lo, hi in zip("xyz", p, self.workspace_min, self.workspace_max):
            if not (lo <= v <= hi):
                raise LimitError("workspace", f"TCP {axis} = {v:.4f} m is outside [{lo:.3f}, {hi:.3f}] m")
        tilt = self.tilt_deg(T)
        if not (tilt <= self.max_tilt_deg):
            raise LimitError("tilt", f"the approach axis is {tilt:.1f} deg from straight down (at most {self.max_tilt_deg:g} deg)")
        speed = _as_float(speed, "speed")
        if not (0.0 < speed <= self.max_speed):
            raise LimitError("speed", f"speed {speed} m/s is not in (0, {self.max_speed:g}] m/s")
        acceleration = _as_float(acceleration, "acceleration")  # after the speed's check: the first failure is named
        if not (0.0 < acceleration <= self.max_acceleration):
            raise LimitError("acceleration", f"acceleration {acceleration} m/s^2 is not in (0, {self.max_acceleration:g}] m/s^2")
        return T

    def check_joint_step(self, T_base_flange: np.ndarray, q_now: np.ndarray | None, kinematics: URKinematics) -> np.ndarray:
        """The joints ``(6,)`` (radians) the target flange pose ``(4, 4)`` is reached with, closest to
        ``q_now`` ``(6,)`` (radians), when no joint moves more than ``max_joint_step_deg``; else
        :class:`LimitError` ``joint_step`` (also for an unreachable pose and for missing or
        non-finite ``q_now``). With the limit off (None) only reachability is checked."""
        if q_now is None:
            raise LimitError("joint_step", "the arm reported no joint positions, so the joint change cannot be checked")
        q = np.asarray(q_now, dtype=np.float64).reshape(-1)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise LimitError("joint_step", f"the arm reported joint positions {q_now!r}, not 6 finite angles")
        best = kinematics.closest_solution(T_base_flange, q)
        if best is None:
            x, y, z = np.asarray(T_base_flange)[:3, 3]
            raise LimitError("joint_step", f"the flange pose at ({x:.3f}, {y:.3f}, {z:.3f}) m is unreachable for the {kinematics.name}"
                                           " (no inverse-kinematics solution)")
        delta = np.degrees(np.abs(best - q))
        j = int(np.argmax(delta))  # tie: the joint nearer the base
        if self.max_joint_step_deg is not None and not (delta[j] <= self.max_joint_step_deg):
            raise LimitError("joint_step", f"the move needs {delta[j]:.1f} deg on joint {j + 1} ({JOINT_NAMES[j]}) "
                                           f"(at most {self.max_joint_step_deg:g} deg per move)")
        return best

    def contains(self, T_base_hand: np.ndarray) -> bool:
        """True when the pose passes the pose, workspace and tilt checks."""
        try:
            self.check(T_base_hand, self.max_speed, self.max_acceleration)
        except LimitError:
            return False
        return True


def _as_float(v: object, name: str) -> float:
    try:
        return float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise LimitError(name, f"{name} must be a number, got {v!r}") from None


class LimitedArm(Arm):
    """An :class:`Arm` whose every ``move_to`` first passes the checks (module docstring); refused commands never reach ``backend``.

    Args:
        backend: the arm the accepted commands go to.
        limits: the limits.
        kinematics: the arm's kinematics (:class:`~stackgrasp.robot.kinematics.URKinematics`);
            required when ``limits.max_joint_step_deg`` is set, unused otherwise.
        T_flange_tcp: ``(4, 4)`` the TCP (the ``hand`` frame) in the flange frame (``cell.yaml``'s
            ``arm.tcp_offset``); None: the identity (the hand frame is the flange).

    Raises:
        StackgraspError: ``max_joint_step_deg`` is set but no kinematics were given, or the
            backend reports no joint positions (the check would have nothing to compare with).
    """

    def __init__(self, backend: Arm, limits: MotionLimits, kinematics: URKinematics | None = None,
                 T_flange_tcp: np.ndarray | None = None) -> None:
        self.backend = backend
        self.limits = limits
        self.kinematics = kinematics
        self.T_tcp_flange = np.eye(4) if T_flange_tcp is None else np.linalg.inv(as_rigid_pose(T_flange_tcp, "T_flange_tcp"))
        if limits.max_joint_step_deg is not None:
            if kinematics is None:
                raise StackgraspError(f"LimitedArm: max_joint_step_deg is {limits.max_joint_step_deg:g} deg but no kinematics "
                                      "were given (pass kinematics=URKinematics('ur5'), or set the limit to None)")
            if backend.joint_positions() is None:
                raise StackgraspError(f"LimitedArm: max_joint_step_deg is {limits.max_joint_step_deg:g} deg but the backend "
                                      f"{type(backend).__name__} reports no joint positions (Arm.joint_positions)")

    def pose(self) -> np.ndarray:
        return self.backend.pose()

    def joint_positions(self) -> np.ndarray | None:
        return self.backend.joint_positions()

    def move_to(self, T_base_hand: np.ndarray, speed: float, acceleration: float) -> bool:
        T = self.limits.check(T_base_hand, speed, acceleration)
        if self.limits.max_joint_step_deg is not None:
            assert self.kinematics is not None  # checked at construction
            self.limits.check_joint_step(T @ self.T_tcp_flange, self.backend.joint_positions(), self.kinematics)
        return self.backend.move_to(T, float(speed), float(acceleration))  # check() accepted both as numbers
