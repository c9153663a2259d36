"""Neural networks: the stage-2 grasp detector (G-ResNet) and the stage-1 detector (R-YOLOv3)."""

from __future__ import annotations

from torch import nn

__all__ = ["count_parameters"]


def count_parameters(model: nn.Module) -> int:
    """Learnable parameters (``requires_grad``) of any model of either stage."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
