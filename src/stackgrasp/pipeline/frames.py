"""From a pixel rectangle and a depth Z to a 6-DoF grasp pose (DESIGN.md 2 and 8).

Rule. A grasp rectangle ``(cx, cy, w, h, theta)`` (pixels, degrees CCW on screen, theta =
closing direction) with the TCP depth ``Z`` (metres along the optical axis) becomes
``T_cam_grasp`` (= the paper's ``T_eye_grasp``), a 4x4 in the camera's optical frame
(x right, y down, z forward):

* origin: the rectangle centre back-projected at ``Z``:
  ``((cx - ppx) Z / fx, (cy - ppy) Z / fy, Z)``; the TCP sits between the fingertips there;
* z axis: the camera's optical axis ``(0, 0, 1)``: the approach of a top-down grasp is the
  viewing direction (not the ray through the pixel), so the fingers descend parallel to it;
* y axis: the closing direction. The image direction ``(cos t, -sin t)`` at depth ``Z`` is the
  3-D direction ``(cos t / fx, -sin t / fy, 0)`` (normalised), i.e. ``(cos t, -sin t, 0)`` when
  ``fx == fy``. A grasp and its 180-degree turn are the same grasp; theta in [0, 180) fixes one;
* x axis: ``y x z`` (right-handed, ``det R = +1``).

``T_base_grasp = T_base_cam @ T_cam_grasp`` with ``T_base_cam = T_base_hand @ T_hand_eye``.

Lengths. A length of ``L`` pixels along image direction ``theta`` at depth ``Z`` is
``L * Z * sqrt((cos t / fx)^2 + (sin t / fy)^2)`` metres (:func:`metres_per_pixel`): ``fx``
scales the x component and ``fy`` the y component, so the opening of a rectangle is exact for
any direction and reduces to the usual ``w * Z / fx`` when ``fx == fy``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from stackgrasp.utils.poses import check_rigid

__all__ = ["Pinhole", "check_rigid", "closing_direction_cam", "grasp_poses", "metres_per_pixel"]


class Pinhole(Protocol):
    """What the frames need of the intrinsics (e.g. :class:`~stackgrasp.simulation.camera.CameraIntrinsics`)."""

    fx: float
    fy: float
    cx: float
    cy: float


def metres_per_pixel(theta_deg: np.ndarray, z: np.ndarray, intr: Pinhole) -> np.ndarray:
    """Metres per image pixel along image direction ``theta`` (degrees CCW) at depth ``z`` (metres)."""
    t = np.radians(np.asarray(theta_deg, dtype=np.float64))
    return np.asarray(z, dtype=np.float64) * np.hypot(np.cos(t) / intr.fx, np.sin(t) / intr.fy)


def closing_direction_cam(theta_deg: np.ndarray, intr: Pinhole) -> np.ndarray:
    """Unit closing directions ``(..., 3)`` in the camera frame of image angles ``theta`` (degrees CCW)."""
    t = np.radians(np.asarray(theta_deg, dtype=np.float64))
    v = np.stack([np.cos(t) / intr.fx, -np.sin(t) / intr.fy, np.zeros_like(t)], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def grasp_poses(rects: np.ndarray, z: np.ndarray, intr: Pinhole) -> np.ndarray:
    """``T_cam_grasp`` ``(k, 4, 4)`` of rectangles ``(k, 5)`` at TCP depths ``z`` ``(k,)`` metres (module rule)."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    if len(z) != len(r):
        raise ValueError(f"grasp_poses: {len(r)} rectangles but {len(z)} depths")
    k = len(r)
    T = np.zeros((k, 4, 4))
    T[:, 3, 3] = 1.0
    T[:, 0, 3] = (r[:, 0] - intr.cx) / intr.fx * z
    T[:, 1, 3] = (r[:, 1] - intr.cy) / intr.fy * z
    T[:, 2, 3] = z
    zax = np.broadcast_to([0.0, 0.0, 1.0], (k, 3))
    yax = closing_direction_cam(r[:, 4], intr)
    T[:, :3, 0] = np.cross(yax, zax)
    T[:, :3, 1] = yax
    T[:, :3, 2] = zax
    return T
