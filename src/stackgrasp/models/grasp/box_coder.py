"""Offsets between grasps and oriented anchors (paper eq. 8).

``tx = (x - xa) / wa``, ``ty = (y - ya) / ha``, ``tw = log(w / wa)``, ``th = log(h / ha)``,
``ttheta = (theta - theta_a) / (180 / k)`` with the angle difference taken to the nearest
equivalent angle modulo 180 (a grasp at 178 deg against a 0 deg anchor is -2 deg). The paper
divides by ``180 / k``; FCGN's public port uses ``90 / k`` — we follow the paper.
"""

from __future__ import annotations

import math

import torch


def valid_grasps(grasps: torch.Tensor) -> torch.Tensor:
    """``(N, 5)`` grasps -> ``(N,)`` bool: all finite, with ``w > 0`` and ``h > 0`` (anything else
    gives infinite offsets or a degenerate rectangle)."""
    return torch.isfinite(grasps).all(1) & (grasps[:, 2] > 0) & (grasps[:, 3] > 0)


class GraspBoxCoder:
    """Encodes grasps ``(N, 5)`` against anchors ``(N, 5)`` into offsets ``(N, 5)`` and back.

    Args:
        num_angles: ``k``, the number of anchor angles (angle offsets are in units of ``180 / k`` deg).
        clamp_log_size: upper bound on decoded ``tw``, ``th`` (avoids overflow in ``exp``).
    """

    def __init__(self, num_angles: int = 6, clamp_log_size: float = math.log(1000.0 / 16)):
        self.angle_unit = 180.0 / num_angles
        self.clamp_log_size = clamp_log_size

    def encode(self, grasps: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        dtheta = torch.remainder(grasps[:, 4] - anchors[:, 4] + 90.0, 180.0) - 90.0
        return torch.stack(
            [
                (grasps[:, 0] - anchors[:, 0]) / anchors[:, 2],
                (grasps[:, 1] - anchors[:, 1]) / anchors[:, 3],
                torch.log(grasps[:, 2] / anchors[:, 2]),
                torch.log(grasps[:, 3] / anchors[:, 3]),
                dtheta / self.angle_unit,
            ],
            1,
        )

    def decode(self, offsets: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """Offsets ``(..., 5)`` + anchors ``(..., 5)`` -> grasps ``(..., 5)``, ``theta`` in ``[0, 180)``."""
        tw = offsets[..., 2].clamp(max=self.clamp_log_size)
        th = offsets[..., 3].clamp(max=self.clamp_log_size)
        theta = torch.remainder(anchors[..., 4] + offsets[..., 4] * self.angle_unit, 180.0)
        # remainder of a tiny negative angle rounds to exactly 180: keep [0, 180)
        theta = torch.where(theta >= 180.0, theta - 180.0, theta)
        return torch.stack(
            [
                anchors[..., 0] + offsets[..., 0] * anchors[..., 2],
                anchors[..., 1] + offsets[..., 1] * anchors[..., 3],
                anchors[..., 2] * torch.exp(tw),
                anchors[..., 3] * torch.exp(th),
                theta,
            ],
            -1,
        )
