"""Prediction head of the grasp detector: 3x3 conv + ReLU + 1x1 conv -> ``7 * A`` channels
(``8 * A`` with the optional localisation-quality logit)."""

from __future__ import annotations

import math

import torch
from torch import nn

#: Per-anchor channel layout of the head output: 5 offsets, then 2 class logits.
OFFSETS = slice(0, 5)
#: Class logits: index 0 = not graspable, 1 = graspable.
LOGITS = slice(5, 7)
#: Optional localisation-quality logit (predicted IoU of the decoded grasp with the best-fitting label).
QUALITY = 7


class GraspHead(nn.Module):
    """Maps features ``(B, C, H, W)`` to ``(B, D * A, H, W)``: per anchor ``(tx, ty, tw, th, ttheta,
    logit_not_graspable, logit_graspable)`` (``D = 7``, the paper's head), then with ``quality``
    one more logit, the predicted IoU of the decoded grasp (``D = 8``); anchor-major (channel
    ``D * a + j``).

    Args:
        in_channels: feature channels ``C``.
        num_anchors: anchors per cell ``A``.
        mid_channels: width of the 3x3 conv.
        prior: initial graspable probability (bias init of the class logits).
        quality: add the localisation-quality logit.
    """

    def __init__(
        self, in_channels: int, num_anchors: int, mid_channels: int = 512, prior: float = 0.01, quality: bool = False
    ):
        super().__init__()
        self.num_anchors = num_anchors
        self.per_anchor = 8 if quality else 7
        self.conv = nn.Conv2d(in_channels, mid_channels, 3, padding=1)
        self.act = nn.ReLU(inplace=True)
        self.out = nn.Conv2d(mid_channels, self.per_anchor * num_anchors, 1)
        nn.init.kaiming_normal_(self.conv.weight, nonlinearity="relu")
        nn.init.zeros_(self.conv.bias)
        nn.init.normal_(self.out.weight, std=0.01)
        with torch.no_grad():
            b = self.out.bias.view(num_anchors, self.per_anchor)
            b.zero_()
            b[:, 6] = math.log(prior / (1 - prior))

    @property
    def has_quality(self) -> bool:
        return self.per_anchor == 8

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.out(self.act(self.conv(features)))

    def flatten(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``(B, D*A, H, W)`` -> offsets ``(B, H*W*A, 5)``, logits ``(B, H*W*A, 2)`` and the quality
        logits ``(B, H*W*A)`` (None without the quality output), in anchor order."""
        b, _, h, w = raw.shape
        d = self.per_anchor
        x = raw.view(b, self.num_anchors, d, h, w).permute(0, 3, 4, 1, 2).reshape(b, h * w * self.num_anchors, d)
        return x[..., OFFSETS], x[..., LOGITS], (x[..., QUALITY] if self.has_quality else None)
