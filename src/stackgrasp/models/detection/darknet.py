"""Darknet backbones of the stage-1 detector: Darknet-53 (yolov3.cfg) and the yolov3-tiny body.

Both map ``(B, 3, H, W)`` images (``H``, ``W`` multiples of 32) to a tuple of feature maps,
finest first: Darknet-53 -> strides ``(8, 16, 32)`` with ``(256, 512, 1024)`` channels (the
outputs of cfg layers 36, 61 and 74); tiny -> strides ``(16, 32)`` with ``(256, 1024)``
channels (cfg layers 8 and 12). A ``width`` multiplier scales every channel count (1.0 = the
original cfg; darknet weight files only fit width 1.0).

Every convolution is a :class:`ConvBNAct` (conv without bias + batch norm + leaky ReLU 0.1),
and :meth:`darknet_convs` lists them in the order of the cfg file, which is the order of a
darknet weight file (:mod:`stackgrasp.models.detection.weights`).
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import nn

from stackgrasp.errors import StackgraspError

DARKNET53_STAGES: tuple[tuple[int, int], ...] = ((64, 1), (128, 2), (256, 8), (512, 8), (1024, 4))
"""Darknet-53 residual stages: (output channels, residual blocks); each opens with a stride-2 3x3 conv."""

TINY_CHANNELS: tuple[int, ...] = (16, 32, 64, 128, 256, 512, 1024)
"""yolov3-tiny body: 3x3 convs, each but the last followed by a 2x2 max-pool (the 6th with stride 1)."""


def scaled(channels: int, width: float) -> int:
    """Channel count ``channels * width`` rounded, at least 4."""
    return max(4, int(round(channels * width)))


class ConvBNAct(nn.Sequential):
    """Darknet ``[convolutional]`` with ``batch_normalize=1``: conv (no bias) + BN + leaky ReLU(0.1).

    ``(B, C_in, H, W) -> (B, C_out, H / stride, W / stride)``; padding ``k // 2`` as in darknet.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1):
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size, stride, kernel_size // 2, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.LeakyReLU(0.1, inplace=True),
        )

    @property
    def conv(self) -> nn.Conv2d:
        return self[0]

    @property
    def bn(self) -> nn.BatchNorm2d:
        return self[1]


class ResidualBlock(nn.Module):
    """Darknet-53 residual unit: 1x1 conv to ``channels // 2``, 3x3 conv back, ``[shortcut] from=-3``."""

    def __init__(self, channels: int, hidden: int | None = None):
        super().__init__()
        hidden = hidden or channels // 2
        self.conv1 = ConvBNAct(channels, hidden, 1)
        self.conv2 = ConvBNAct(hidden, channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(self.conv1(x))


def _convs_in(module: nn.Module, prefix: str) -> Iterator[tuple[str, ConvBNAct]]:
    """The :class:`ConvBNAct` of ``module`` in registration (= forward = cfg) order."""
    for name, m in module.named_modules(prefix=prefix):
        if isinstance(m, ConvBNAct):
            yield name, m


class Darknet53(nn.Module):
    """The 52-conv body of yolov3.cfg (layers 0-74; what ``darknet53.conv.74`` holds).

    ``forward(x)`` -> ``(C3, C4, C5)``: ``(B, 256w, H/8, W/8)``, ``(B, 512w, H/16, W/16)``,
    ``(B, 1024w, H/32, W/32)``.
    """

    strides: tuple[int, ...] = (8, 16, 32)

    def __init__(self, width: float = 1.0, in_channels: int = 3):
        super().__init__()
        c0 = scaled(32, width)
        self.stem = ConvBNAct(in_channels, c0, 3)
        stages = []
        prev = c0
        for channels, blocks in DARKNET53_STAGES:
            c = scaled(channels, width)
            layers: list[nn.Module] = [ConvBNAct(prev, c, 3, stride=2)]
            layers += [ResidualBlock(c, scaled(channels // 2, width)) for _ in range(blocks)]
            stages.append(nn.Sequential(*layers))
            prev = c
        self.stages = nn.ModuleList(stages)
        self.out_channels: tuple[int, ...] = tuple(scaled(c, width) for c, _ in DARKNET53_STAGES[2:])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = self.stem(x)
        feats = []
        for i, stage in enumerate(self.stages):
            x = stage(x)
            if i >= 2:
                feats.append(x)
        return tuple(feats)

    def darknet_convs(self, prefix: str = "") -> list[tuple[str, ConvBNAct]]:
        """The 52 convs in cfg order (stem, then per stage: downsampling conv, 1x1, 3x3, ...)."""
        return list(_convs_in(self, prefix))


class DarknetTiny(nn.Module):
    """The yolov3-tiny body (cfg layers 0-12): seven 3x3 convs with max-pools between them.

    ``forward(x)`` -> ``(C4, C5)``: ``(B, 256w, H/16, W/16)`` (layer 8, before its pool) and
    ``(B, 1024w, H/32, W/32)`` (layer 12). The 6th pool is 2x2 with stride 1; darknet pads it on
    the right/bottom, which for a max equals replicating the border.
    """

    strides: tuple[int, ...] = (16, 32)

    def __init__(self, width: float = 1.0, in_channels: int = 3):
        super().__init__()
        chans = [scaled(c, width) for c in TINY_CHANNELS]
        layers: list[nn.Module] = []
        prev = in_channels
        for i, c in enumerate(chans):
            layers.append(ConvBNAct(prev, c, 3))
            if i < 5:
                layers.append(nn.MaxPool2d(2, 2))
            elif i == 5:
                layers += [nn.ReplicationPad2d((0, 1, 0, 1)), nn.MaxPool2d(2, 1)]
            prev = c
        self.layers = nn.ModuleList(layers)
        self.route_index = 8  # output of this layer (the 5th conv, stride 16) feeds the finer head
        self.out_channels: tuple[int, ...] = (chans[4], chans[6])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        route = None
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i == self.route_index:
                route = x
        return route, x

    def darknet_convs(self, prefix: str = "") -> list[tuple[str, ConvBNAct]]:
        """The 7 convs in cfg order."""
        return list(_convs_in(self, prefix))


BACKBONES = ("darknet53", "darknet-tiny")


def build_darknet(name: str, width: float = 1.0, in_channels: int = 3) -> Darknet53 | DarknetTiny:
    """``'darknet53'`` or ``'darknet-tiny'`` with a channel ``width`` multiplier."""
    if width <= 0:
        raise StackgraspError(f"backbone width multiplier must be > 0, got {width}")
    if name == "darknet53":
        return Darknet53(width, in_channels)
    if name == "darknet-tiny":
        return DarknetTiny(width, in_channels)
    raise StackgraspError(f"unknown detection backbone {name!r}; expected one of {', '.join(BACKBONES)}")
