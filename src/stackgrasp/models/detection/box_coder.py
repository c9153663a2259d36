"""Output layout of the YOLO heads and the YOLOv3 box parameterisation (plus the angle).

Each output scale ``s`` is a ``(B, A_s * D, H_s, W_s)`` map; channels are grouped per anchor
(darknet's layout), and per anchor the ``D`` channels are

* rotated (R-YOLOv3): ``tx, ty, tw, th, t_theta..., conf, class_1..class_C``
  (``D = 5 + 1 + C`` for the paper's angle, ``5 + 2 + C`` for ``'cos_sin'``);
* axis-aligned (YOLOv3): ``tx, ty, tw, th, conf, class_1..class_C`` (``D = 5 + C``; darknet's).

Box of an anchor ``(a_w, a_h)`` at cell ``(i, j)`` (row, column) of a stride-``s`` grid, in
input pixels: ``cx = (j + sigmoid(tx)) s``, ``cy = (i + sigmoid(ty)) s``, ``w = a_w exp(tw)``,
``h = a_h exp(th)``. Angle (degrees, CCW on screen, DESIGN.md section 2):

* ``'linear'`` (the paper's, default): ``theta = 180 sigmoid(t)``; the loss is the squared
  error of ``sigmoid(t)`` against ``theta_gt / 180`` in ``[0, 1)``. It jumps at 0/180: a
  box at 179 deg and one at 1 deg are 2 deg apart but cost like 178 deg (DESIGN.md section 7).
* ``'cos_sin'``: two raw outputs regress ``(cos 2 theta, sin 2 theta)`` (squared error);
  ``theta = atan2(sin, cos) / 2`` mod 180. Continuous over the 0/180 wrap.

Flat prediction index over all scales (scale-major): ``offset_s + a * H_s W_s + i W_s + j``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from stackgrasp.errors import StackgraspError

THETA_ENCODINGS: dict[str, int] = {"linear": 1, "cos_sin": 2}
"""Angle parameterisations of rotated models -> output channels per anchor."""

_TW_CLAMP = 10.0  # exp(10) ~ 2.2e4: keeps early-training decodes finite


@dataclass(frozen=True)
class OutputLayout:
    """Channel layout of one anchor's ``D`` outputs."""

    num_classes: int
    angle_channels: int = 1  # 0: axis-aligned, 1: 'linear', 2: 'cos_sin'

    @property
    def per_anchor(self) -> int:
        return 5 + self.angle_channels + self.num_classes

    @property
    def theta(self) -> slice:
        return slice(4, 4 + self.angle_channels)

    @property
    def conf(self) -> int:
        return 4 + self.angle_channels

    @property
    def classes(self) -> slice:
        return slice(self.conf + 1, self.per_anchor)


@dataclass
class YOLOGrid:
    """Per-prediction geometry of a set of output maps, flattened scale-major (``N`` predictions).

    ``cell_x``, ``cell_y`` (column, row), ``stride``, ``anchor_wh (N, 2)`` in pixels, ``scale``
    and ``anchor`` (index into all ``K`` anchors) per prediction; ``shapes[s] = (H_s, W_s)``,
    ``offsets[s]`` the flat index of scale ``s``'s first prediction, ``masks[s]`` its anchor
    indices and ``anchors (K, 2)`` all anchors.
    """

    cell_x: torch.Tensor
    cell_y: torch.Tensor
    stride: torch.Tensor
    anchor_wh: torch.Tensor
    anchor: torch.Tensor
    scale: torch.Tensor
    shapes: list[tuple[int, int]]
    strides: list[int]
    offsets: list[int]
    masks: list[list[int]]
    anchors: torch.Tensor

    @property
    def num_predictions(self) -> int:
        return int(self.cell_x.shape[0])

    def take(self, index: torch.Tensor) -> YOLOGrid:
        """The per-prediction fields at flat ``index`` ``(M,)`` (to decode those predictions only); the
        per-scale fields are kept, so :meth:`flat_index` still refers to the full grid."""
        return YOLOGrid(self.cell_x[index], self.cell_y[index], self.stride[index], self.anchor_wh[index],
                        self.anchor[index], self.scale[index], self.shapes, self.strides, self.offsets, self.masks,
                        self.anchors)

    def flat_index(self, scale: int, anchor_in_scale: int, row: int, col: int) -> int:
        h, w = self.shapes[scale]
        return self.offsets[scale] + anchor_in_scale * h * w + row * w + col


def make_grid(
    shapes: Sequence[tuple[int, int]],
    strides: Sequence[int],
    anchors: torch.Tensor,
    masks: Sequence[Sequence[int]],
) -> YOLOGrid:
    """The :class:`YOLOGrid` of output maps of ``shapes`` (coarsest first) with their ``strides``,
    ``anchors (K, 2)`` in pixels and ``masks[s]`` (anchor indices of scale ``s``)."""
    device = anchors.device
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in ("x", "y", "s", "wh", "a", "sc")}
    offsets = []
    n = 0
    for s, ((h, w), stride, mask) in enumerate(zip(shapes, strides, masks)):
        offsets.append(n)
        na = len(mask)
        ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
        parts["x"].append(xs.reshape(1, -1).expand(na, -1).reshape(-1))
        parts["y"].append(ys.reshape(1, -1).expand(na, -1).reshape(-1))
        idx = torch.as_tensor(list(mask), device=device).repeat_interleave(h * w)
        parts["a"].append(idx)
        parts["wh"].append(anchors[idx])
        parts["s"].append(torch.full((na * h * w,), float(stride), device=device))
        parts["sc"].append(torch.full((na * h * w,), s, dtype=torch.long, device=device))
        n += na * h * w
    return YOLOGrid(
        cell_x=torch.cat(parts["x"]).float(),
        cell_y=torch.cat(parts["y"]).float(),
        stride=torch.cat(parts["s"]),
        anchor_wh=torch.cat(parts["wh"]).float(),
        anchor=torch.cat(parts["a"]),
        scale=torch.cat(parts["sc"]),
        shapes=[tuple(map(int, s)) for s in shapes],
        strides=[int(s) for s in strides],
        offsets=offsets,
        masks=[list(map(int, m)) for m in masks],
        anchors=anchors.float(),
    )


class YOLOBoxCoder:
    """Flattens head outputs and converts between raw outputs, boxes and regression targets.

    Args:
        num_classes: ``C``.
        rotated: predict an angle (R-YOLOv3) or not (YOLOv3).
        theta_encoding: ``'linear'`` (paper) or ``'cos_sin'``; ignored when not rotated.
    """

    def __init__(self, num_classes: int, rotated: bool = True, theta_encoding: str = "linear"):
        if rotated and theta_encoding not in THETA_ENCODINGS:
            raise StackgraspError(
                f"theta_encoding must be one of {', '.join(THETA_ENCODINGS)}, got {theta_encoding!r}"
            )
        self.rotated = rotated
        self.theta_encoding = theta_encoding if rotated else "none"
        self.layout = OutputLayout(num_classes, THETA_ENCODINGS[theta_encoding] if rotated else 0)

    def flatten(self, outputs: Sequence[torch.Tensor]) -> torch.Tensor:
        """Per-scale ``(B, A_s D, H_s, W_s)`` -> ``(B, N, D)`` in flat prediction order."""
        d = self.layout.per_anchor
        flat = []
        for o in outputs:
            b, c, h, w = o.shape
            if c % d:
                raise StackgraspError(f"head output has {c} channels, not a multiple of {d} per anchor")
            flat.append(o.view(b, c // d, d, h, w).permute(0, 1, 3, 4, 2).reshape(b, -1, d))
        return torch.cat(flat, 1)

    def decode_theta(self, pred: torch.Tensor) -> torch.Tensor:
        """``(..., D)`` raw -> ``(...)`` angle in degrees ``[0, 180)`` (zeros when not rotated)."""
        t = pred[..., self.layout.theta]
        if self.theta_encoding == "linear":
            return (torch.sigmoid(t[..., 0]) * 180.0).remainder(180.0)
        if self.theta_encoding == "cos_sin":
            return torch.rad2deg(torch.atan2(t[..., 1], t[..., 0]) / 2).remainder(180.0)
        return torch.zeros_like(pred[..., 0])

    def decode(self, pred: torch.Tensor, grid: YOLOGrid) -> torch.Tensor:
        """``(B, N, D)`` raw -> ``(B, N, 5)`` boxes ``(cx, cy, w, h, theta)`` in input pixels.

        ``w`` lies along ``theta``; it is not forced to be ``>= h`` here (see
        :func:`stackgrasp.geometry.normalize_obox`). Axis-aligned models give ``theta = 0``.
        """
        pred = pred.float()
        cx = (grid.cell_x + torch.sigmoid(pred[..., 0])) * grid.stride
        cy = (grid.cell_y + torch.sigmoid(pred[..., 1])) * grid.stride
        wh = grid.anchor_wh * torch.exp(pred[..., 2:4].clamp(-_TW_CLAMP, _TW_CLAMP))
        return torch.stack([cx, cy, wh[..., 0], wh[..., 1], self.decode_theta(pred)], -1)

    def encode_theta(self, theta: torch.Tensor) -> torch.Tensor:
        """Ground-truth angles ``(P,)`` in degrees -> targets ``(P, angle_channels)``."""
        if self.theta_encoding == "linear":
            return (theta.remainder(180.0) / 180.0)[:, None]
        if self.theta_encoding == "cos_sin":
            r = torch.deg2rad(theta) * 2
            return torch.stack([torch.cos(r), torch.sin(r)], -1)
        return theta.new_zeros((theta.shape[0], 0))

    def theta_prediction(self, pred: torch.Tensor) -> torch.Tensor:
        """``(P, D)`` raw -> ``(P, angle_channels)`` compared with :meth:`encode_theta` in the loss."""
        t = pred[..., self.layout.theta]
        return torch.sigmoid(t) if self.theta_encoding == "linear" else t

    @staticmethod
    def encode_box(boxes: torch.Tensor, index: torch.Tensor, grid: YOLOGrid) -> torch.Tensor:
        """Ground truths ``(P, >=4)`` assigned to flat predictions ``index (P,)`` -> targets
        ``(P, 4)``: cell offsets ``(x / s - j, y / s - i)`` in ``[0, 1)`` (compared with
        ``sigmoid(tx), sigmoid(ty)``) and ``(log(w / a_w), log(h / a_h))`` (compared with ``tw, th``)."""
        s = grid.stride[index]
        ox = boxes[:, 0] / s - grid.cell_x[index]
        oy = boxes[:, 1] / s - grid.cell_y[index]
        lw = torch.log(boxes[:, 2].clamp_min(1e-6) / grid.anchor_wh[index, 0])
        lh = torch.log(boxes[:, 3].clamp_min(1e-6) / grid.anchor_wh[index, 1])
        return torch.stack([ox, oy, lw, lh], -1)


__all__ = ["OutputLayout", "THETA_ENCODINGS", "YOLOBoxCoder", "YOLOGrid", "make_grid"]
