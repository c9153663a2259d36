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
5. ``acceleration``: ``0 < acceleration <= max_acceleration`` (m/s^2).

NaN fails every comparison, so a NaN speed or coordinate is refused, never passed on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stackgrasp.errors import StackgraspError
from stackgrasp.robot.interfaces import Arm, RobotError
from stackgrasp.robot.motion import as_rigid_pose

__all__ = ["LIMIT_NAMES", "LimitError", "LimitedArm", "MotionLimits"]

LIMIT_NAMES = ("pose", "workspace", "tilt", "speed", "acceleration")
"""The limits :class:`LimitError` can name, in the order they are checked."""


class LimitError(RobotError):
    """A command was refused by the safety gate; ``limit`` is one of :data:`LIMIT_NAMES`."""

    def __init__(self, limit: str, message: str) -> None:
        self.limit = limit
        super().__init__(f"refused move ({limit} limit): {message}")


@dataclass(frozen=True)
class MotionLimits:
    """Limits of the commands an arm accepts.

    Attributes:
        workspace_min, workspace_max: corners (metres, base frame) of the box the TCP target
            must lie in. The defaults cover the simulated cell: the table's workspace
            (+-0.19 m) with room for the pre-grasp and observation poses, the bin at
            x = 0.40 m, and nothing below the table top (z = 0).
        max_speed: highest TCP speed (m/s) a move may ask for (UR5: about 1 m/s).
        max_acceleration: highest TCP acceleration (m/s^2).
        max_tilt_deg: largest angle between the tool's approach axis and straight down
            (degrees); 180 disables the check.
    """

    workspace_min: tuple[float, float, float] = (-0.30, -0.30, 0.0)
    workspace_max: tuple[float, float, float] = (0.56, 0.30, 0.75)
    max_speed: float = 1.0
    max_acceleration: float = 3.0
    max_tilt_deg: float = 60.0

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

    def tilt_deg(self, T_base_hand: np.ndarray) -> float:
        """Angle (degrees) between the tool's approach axis (z) and the base frame's -z."""
        return math.degrees(math.acos(min(1.0, max(-1.0, -float(T_base_hand[2, 2])))))

    def check(self, T_base_hand: np.ndarray, speed: float, acceleration: float) -> np.ndarray:
        """The target as a float64 ``(4, 4)`` when the command is within every limit; else :class:`LimitError`."""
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
        speed, acceleration = _as_float(speed, "speed"), _as_float(acceleration, "acceleration")
        if not (0.0 < speed <= self.max_speed):
            raise LimitError("speed", f"speed {speed} m/s is not in (0, {self.max_speed:g}] m/s")
        if not (0.0 < acceleration <= self.max_acceleration):
            raise LimitError("acceleration", f"acceleration {acceleration} m/s^2 is not in (0, {self.max_acceleration:g}] m/s^2")
        return T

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
    """An :class:`Arm` whose every ``move_to`` first passes :meth:`MotionLimits.check`; refused commands never reach ``backend``."""

    def __init__(self, backend: Arm, limits: MotionLimits) -> None:
        self.backend = backend
        self.limits = limits

    def pose(self) -> np.ndarray:
        return self.backend.pose()

    def move_to(self, T_base_hand: np.ndarray, speed: float, acceleration: float) -> bool:
        T = self.limits.check(T_base_hand, speed, acceleration)
        return self.backend.move_to(T, float(speed), float(acceleration))  # check() accepted both as numbers
