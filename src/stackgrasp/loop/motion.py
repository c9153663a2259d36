"""The poses of one pick, from a grasp pose ``T_base_grasp`` (DESIGN.md section 8).

The hand frame follows the grasp frame's convention (z = approach into the scene, y = closing
direction, origin at the TCP), so a grasp pose is directly an arm target. With ``a`` the
approach axis (the third column of the rotation) and ``t`` the grasp position:

* pre-grasp: the grasp orientation at ``t - pre_grasp_height * a`` (above the grasp, backed
  off along the approach);
* grasp: ``T_base_grasp`` itself (the descent runs along ``a``);
* lift: the grasp orientation at ``t + lift_height * e_z`` (straight up in the base frame,
  whatever the approach);
* carry: from the lift pose straight up to ``carry_height`` (when it is lower), then across at
  that height to above the place pose, in the place pose's orientation (:func:`carry_waypoints`);
* place: the cell's place pose above the bin. With the held object's frame known
  (:func:`object_frame`: the target box's centre on the plane through the TCP across the
  approach, x along its long side, z the grasp's approach), the place pose is where that frame goes (:func:`release_pose`): the
  object's centre over the place point, its long side along the place pose's x, the hand
  holding it as it held it at the grasp. The TCP then ends up off the place point by the
  grasp's offset from the object's centre (at most ``max_offset``: beyond it the object lands
  off-centre by the rest); a long object grasped near one end is released over the middle of
  the bin instead of with one end over a wall.

Twins. A pose and the same pose turned half a turn about its approach axis (:func:`half_turned`)
are the same grasp, or the same release, for a parallel-jaw gripper (its two fingers are alike).
The loop executes whichever of the two turns the tool less (:func:`nearest_twin`): the grasp
relative to the observation pose it starts from, the place pose relative to the lifted tool and
to the observation pose it returns to. A release pose's twin turns the object's frame half a
turn about its own centre (:func:`release_pose`), which releases the object the same way.

Poses are ``(4, 4)`` float64 homogeneous matrices; heights in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stackgrasp.pipeline.frames import Pinhole, check_rigid
from stackgrasp.robot.motion import rotation_angle

__all__ = ["PickPoses", "carry_waypoints", "half_turned", "lift_pose", "nearest_twin", "object_frame", "pick_poses",
           "pre_grasp_pose", "release_pose"]


def pre_grasp_pose(T_base_grasp: np.ndarray, height: float) -> np.ndarray:
    """The grasp pose backed off by ``height`` metres against its approach axis (``t - height * z``)."""
    T = np.array(T_base_grasp, dtype=np.float64)
    T[:3, 3] = T[:3, 3] - height * T[:3, 2]
    return T


def lift_pose(T_base_grasp: np.ndarray, height: float) -> np.ndarray:
    """The grasp pose raised by ``height`` metres along the base frame's +z."""
    T = np.array(T_base_grasp, dtype=np.float64)
    T[2, 3] += height
    return T


@dataclass(frozen=True)
class PickPoses:
    """The arm targets of one pick, in the order they are sent."""

    pre_grasp: np.ndarray
    grasp: np.ndarray
    lift: np.ndarray
    place: np.ndarray


def pick_poses(T_base_grasp: np.ndarray, place_pose: np.ndarray, pre_grasp_height: float, lift_height: float) -> PickPoses:
    """The :class:`PickPoses` of a grasp (module docstring)."""
    T = check_rigid(T_base_grasp, "T_base_grasp")
    return PickPoses(pre_grasp_pose(T, pre_grasp_height), T.copy(), lift_pose(T, lift_height), np.array(place_pose, dtype=np.float64))


def carry_waypoints(lift: np.ndarray, place: np.ndarray, carry_height: float) -> list[np.ndarray]:
    """The transfer's intermediate poses from ``lift`` to ``place`` (module docstring); those already
    at their height are left out, so a lift and place above ``carry_height`` give none."""
    out = []
    up = np.array(lift, dtype=np.float64)
    if up[2, 3] < carry_height:
        up[2, 3] = carry_height
        out.append(up)
    across = np.array(place, dtype=np.float64)
    if across[2, 3] < carry_height:
        across[2, 3] = carry_height
        out.append(across)
    return out


HALF_TURN_Z = np.diag([-1.0, -1.0, 1.0])
"""A half turn about z."""


def half_turned(T: np.ndarray) -> np.ndarray:
    """The same grasp (or place) pose for a parallel-jaw gripper: turned half a turn about its own approach axis (z).

    Origin and approach stay; the closing direction (y) and x flip: ``R @ diag(-1, -1, 1)``.
    """
    P = np.array(T, dtype=np.float64)
    P[:3, :3] = P[:3, :3] @ HALF_TURN_Z
    return P


def nearest_twin(T: np.ndarray, *references: np.ndarray) -> tuple[np.ndarray, bool]:
    """``T`` or :func:`half_turned` ``T``, whichever has the smaller largest rotation angle to the ``references``
    (``(4, 4)`` poses the tool comes from or goes to next; ties: ``T``); and whether it was turned.

    The arm's move time grows with the rotation as well as the distance, and the two poses hold
    an object the same way, so the loop takes the twin that turns the tool less.
    """
    P = np.array(T, dtype=np.float64)
    return _turns_less(P, half_turned(P), references)


def _turns_less(A: np.ndarray, B: np.ndarray, references: tuple[np.ndarray, ...]) -> tuple[np.ndarray, bool]:
    """``(B, True)`` when ``B``'s largest rotation angle to the ``references`` is smaller than ``A``'s, else ``(A, False)``."""

    def worst(X: np.ndarray) -> float:
        return max((rotation_angle(np.asarray(r, dtype=np.float64)[:3, :3], X[:3, :3]) for r in references), default=0.0)

    return (B, True) if worst(B) < worst(A) - 1e-9 else (A, False)


def object_frame(T_base_grasp: np.ndarray, T_base_cam: np.ndarray, box_px: np.ndarray, intr: Pinhole) -> np.ndarray:
    """``(4, 4)`` base-frame pose of the object a grasp holds, as its image box shows it.

    Origin: where the viewing ray of the box centre ``(cx, cy)`` (pixels) meets the plane through
    the grasp's TCP perpendicular to its approach (so the hand holds the object's frame with no
    offset along the approach, and a release pose keeps the place pose's height); a ray parallel
    to that plane takes the box centre at the grasp's depth instead. z: the grasp's approach axis.
    x: the box's long side (``w`` at angle ``theta`` degrees CCW in the image, or ``h`` at
    ``theta + 90`` when ``h > w``; ties: ``w``), from the centre to the end of that side's half
    length, both on the same plane, made perpendicular to z. y = z x x. When the long side runs along the approach (impossible
    for a camera looking along it), the grasp's own x is used.
    """
    Tg = check_rigid(T_base_grasp, "T_base_grasp")
    Tc = check_rigid(T_base_cam, "T_base_cam")
    cx, cy, w, h, theta = (float(v) for v in np.asarray(box_px, dtype=np.float64).reshape(5))
    z = Tg[:3, 2]
    grasp_depth = float((np.linalg.inv(Tc) @ Tg)[2, 3])

    def on_plane(u: float, v: float) -> np.ndarray:
        ray = Tc[:3, :3] @ np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0])  # base frame, unit camera depth
        along = float(ray @ z)
        if abs(along) > 1e-9 * float(np.linalg.norm(ray)):
            return Tc[:3, 3] + float((Tg[:3, 3] - Tc[:3, 3]) @ z) / along * ray
        return Tc[:3, 3] + grasp_depth * ray

    centre = on_plane(cx, cy)
    t = np.radians(theta if w >= h else theta + 90.0)  # the long side, image angle CCW (y down)
    reach = max(w, h) / 2
    axis = on_plane(cx + reach * np.cos(t), cy - reach * np.sin(t)) - centre  # its half length on that plane
    x = axis - (axis @ z) * z
    if np.linalg.norm(x) < 1e-6:
        x = Tg[:3, 0]
    x = x / np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(z, x), z
    T[:3, 3] = centre
    return T


def release_pose(place_pose: np.ndarray, T_base_grasp: np.ndarray, T_base_object: np.ndarray, max_offset: float,
                 *references: np.ndarray) -> tuple[np.ndarray, bool]:
    """The hand pose ``(4, 4)`` that puts the held object's frame on ``place_pose`` (module docstring), and whether
    the object's frame was turned half a turn (the twin that turns the tool less towards ``references``; ties: not).

    The hand holds the object as at the grasp: ``T = P @ inv(T_base_object) @ T_base_grasp`` with
    ``P`` the place pose or its :func:`half_turned` twin. The TCP's offset from the place point
    (perpendicular to the place pose's z) is cut to ``max_offset`` metres, moving the TCP
    towards the place point.
    """
    P = check_rigid(place_pose, "place_pose")
    X = np.linalg.inv(check_rigid(T_base_object, "T_base_object")) @ check_rigid(T_base_grasp, "T_base_grasp")

    T, turned = _turns_less(P @ X, half_turned(P) @ X, references)
    d = T[:3, 3] - P[:3, 3]
    d_perp = d - (d @ P[:3, 2]) * P[:3, 2]
    n = float(np.linalg.norm(d_perp))
    if n > max_offset:
        T[:3, 3] -= d_perp * (1.0 - max_offset / n)
    return T, turned
