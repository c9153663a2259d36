"""Pose maths of the robot layer: rigid-pose checks, pose interpolation and the trapezoidal speed profile.

A Cartesian move (UR's moveL) runs the tool centre point on the straight segment from the
start to the target while its orientation turns along the shortest rotation (slerp); one
path parameter ``u`` in [0, 1] drives both. The parameter follows a trapezoidal profile over
a path *length* ``L = max(distance, angle * rotation_radius)``: constant acceleration up to
the speed, cruise, constant deceleration to rest (a triangle when the speed is never reached).
So the TCP's linear speed and acceleration never exceed the commanded ones and a pure
rotation turns at ``speed / rotation_radius`` rad/s at most.

Sampling rule of :func:`trapezoid_profile`: ``N = ceil(T / dt)`` samples at the uniform times
``k T / N`` (k = 1..N) of the continuous profile of duration ``T``, played one per step of
length ``dt``: the sampled motion is at most one step slower than the continuous one, never
faster, its last sample is exactly ``L``, and its per-step differences obey
``|ds| <= speed dt`` and ``|d2s| <= acceleration dt^2``.

Poses are ``(4, 4)`` float64 homogeneous matrices; metres, seconds, radians inside (degrees
only where a name says so).
"""

from __future__ import annotations

import math

import numpy as np

from stackgrasp.robot.interfaces import RobotError
from stackgrasp.utils.poses import check_rigid
from stackgrasp.simulation.meshes import matrix_to_quaternion, quaternion_to_matrix

__all__ = ["as_rigid_pose", "interpolate_pose", "pose_error", "rotation_angle", "slerp", "trapezoid_profile"]

RIGID_TOLERANCE = 1e-6
"""Largest accepted deviation of ``R^T R`` from the identity (and of ``det R`` from 1)."""


def as_rigid_pose(T: np.ndarray, name: str = "pose") -> np.ndarray:
    """``T`` as a float64 ``(4, 4)`` copy; raises :class:`RobotError` (naming ``name``) unless it is a finite rigid transform.

    Rigid: last row ``[0, 0, 0, 1]``, rotation block orthonormal with determinant +1
    (within :data:`RIGID_TOLERANCE`).
    """
    return check_rigid(T, name, RIGID_TOLERANCE, error=RobotError)


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (radians, in [0, pi]) of the rotation taking ``R_a`` to ``R_b`` (both ``(3, 3)``)."""
    c = (float(np.trace(np.asarray(R_a).T @ np.asarray(R_b))) - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, c)))


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` a fraction ``u`` of the way from ``q0`` to ``q1`` along the shorter arc."""
    a = np.asarray(q0, dtype=np.float64)
    b = np.asarray(q1, dtype=np.float64)
    d = float(a @ b)
    if d < 0.0:  # q and -q are the same rotation: take the short way
        b, d = -b, -d
    if d > 0.9995:  # nearly parallel: normalised lerp is exact to ~1e-7
        q = a + u * (b - a)
    else:
        om = math.acos(d)
        q = (math.sin((1.0 - u) * om) * a + math.sin(u * om) * b) / math.sin(om)
    return q / np.linalg.norm(q)


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, u: float) -> np.ndarray:
    """The pose a fraction ``u`` of a Cartesian move from ``T0`` to ``T1``: lerp of the origin, slerp of the rotation."""
    T = np.eye(4)
    T[:3, 3] = (1.0 - u) * T0[:3, 3] + u * T1[:3, 3]
    q = slerp(np.array(matrix_to_quaternion(T0[:3, :3])), np.array(matrix_to_quaternion(T1[:3, :3])), u)
    T[:3, :3] = quaternion_to_matrix(tuple(q))
    return T


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(distance between origins in metres, rotation angle between them in radians)."""
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), rotation_angle(T_a[:3, :3], T_b[:3, :3])


def trapezoid_profile(length: float, speed: float, acceleration: float, dt: float) -> np.ndarray:
    """Path positions ``(N,)`` (metres, ending exactly at ``length``) of a rest-to-rest trapezoidal move, one per ``dt`` seconds.

    See the module docstring for the sampling rule. ``length`` >= 0; ``speed``,
    ``acceleration`` and ``dt`` > 0. A zero length gives an empty array.
    """
    if not (length >= 0.0 and math.isfinite(length)):
        raise ValueError(f"trapezoid_profile: length must be finite and >= 0, got {length}")
    if not (speed > 0.0 and acceleration > 0.0 and dt > 0.0):
        raise ValueError(f"trapezoid_profile: speed, acceleration and dt must be > 0, got {speed}, {acceleration}, {dt}")
    if length == 0.0:
        return np.zeros(0)
    t_acc = speed / acceleration
    if speed * t_acc >= length:  # triangle: the peak speed sqrt(a L) stays below the limit
        v_peak = math.sqrt(acceleration * length)
        t_acc = v_peak / acceleration
        t_cruise = 0.0
    else:
        v_peak = speed
        t_cruise = (length - speed * t_acc) / speed
    total = 2.0 * t_acc + t_cruise
    n = max(1, math.ceil(total / dt - 1e-9))
    t = np.arange(1, n + 1) * (total / n)
    d_acc = 0.5 * acceleration * t_acc**2
    s = np.where(
        t < t_acc,
        0.5 * acceleration * t**2,
        np.where(t <= t_acc + t_cruise, d_acc + v_peak * (t - t_acc), length - 0.5 * acceleration * np.maximum(total - t, 0.0) ** 2),
    )
    s[-1] = length
    return np.minimum(s, length)
