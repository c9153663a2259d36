"""YOLOv3 anchor priors: the defaults, shape IoU and k-means on a dataset's box sizes.

Anchors are ``(w, h)`` pairs in network-input pixels. A model has ``K`` anchors (9 for
YOLOv3, 6 for yolov3-tiny) split over its output scales by ``masks``: ``masks[s]`` lists the
anchor indices used at output ``s``, outputs ordered coarsest first (stride 32, 16, 8), as in
the cfg's ``[yolo] mask=6,7,8`` / ``3,4,5`` / ``0,1,2``.

For rotated models the box ``w`` is its long side (``w >= h``, DESIGN.md section 2), so an
anchor is used as ``(max(w, h), min(w, h))``: :func:`oriented_anchors`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from stackgrasp.errors import StackgraspError

YOLOV3_ANCHORS: list[list[float]] = [
    [10, 13], [16, 30], [33, 23], [30, 61], [62, 45], [59, 119], [116, 90], [156, 198], [373, 326],
]
"""yolov3.cfg / paper anchors at 416x416 input, smallest first."""
YOLOV3_MASKS: list[list[int]] = [[6, 7, 8], [3, 4, 5], [0, 1, 2]]
"""Anchors per output (strides 32, 16, 8)."""

YOLOV3_TINY_ANCHORS: list[list[float]] = [[10, 14], [23, 27], [37, 58], [81, 82], [135, 169], [344, 319]]
"""yolov3-tiny.cfg anchors at 416x416."""
YOLOV3_TINY_MASKS: list[list[int]] = [[3, 4, 5], [0, 1, 2]]
"""Anchors per output (strides 32, 16)."""


def check_anchors(anchors: Sequence[Sequence[float]], masks: Sequence[Sequence[int]]) -> None:
    """Raises :class:`StackgraspError` unless ``anchors`` is ``(K, 2)`` positive and ``masks``
    partitions ``range(K)``."""
    a = np.asarray(anchors, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or len(a) == 0 or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise StackgraspError(f"anchors must be a non-empty list of positive (w, h) pairs, got {anchors}")
    flat = sorted(int(i) for m in masks for i in m)
    if flat != list(range(len(a))) or any(len(m) == 0 for m in masks):
        raise StackgraspError(
            f"anchor masks {list(map(list, masks))} must use each of the {len(a)} anchor indices exactly once"
        )


def oriented_anchors(anchors: torch.Tensor) -> torch.Tensor:
    """``(K, 2)`` -> ``(K, 2)`` as ``(long, short)``: the rotated model's ``w`` is the long side."""
    return torch.stack([anchors.amax(-1), anchors.amin(-1)], -1)


def shape_iou(wh1: torch.Tensor, wh2: torch.Tensor) -> torch.Tensor:
    """IoU of boxes by size only (both centred at the origin, axis-aligned): ``(N, 2), (K, 2) -> (N, K)``."""
    inter = torch.minimum(wh1[:, None, 0], wh2[None, :, 0]) * torch.minimum(wh1[:, None, 1], wh2[None, :, 1])
    union = wh1[:, None].prod(-1) + wh2[None].prod(-1) - inter
    return inter / union.clamp_min(1e-12)


def scale_anchors(anchors: Sequence[Sequence[float]], from_size: int, to_size: int) -> list[list[float]]:
    """Anchors designed for a ``from_size`` input rescaled to a ``to_size`` input."""
    f = to_size / from_size
    return [[float(w) * f, float(h) * f] for w, h in anchors]


def kmeans_anchors(
    wh: np.ndarray | torch.Tensor | Sequence[Sequence[float]],
    k: int = 9,
    iterations: int = 300,
    seed: int = 0,
) -> list[list[float]]:
    """k-means of box sizes with the YOLOv2 distance ``1 - shape_iou`` (medians as centres).

    Args:
        wh: ``(N, 2)`` ground-truth ``(w, h)`` in network-input pixels (for rotated boxes pass
            ``w >= h``, the long side first).
        k: number of anchors.
        iterations: at most this many assignment/update rounds.
        seed: centres start at ``k`` distinct sizes drawn with this seed (deterministic).

    Returns:
        ``k`` anchors ``[w, h]`` sorted by area, smallest first (the order masks refer to).
    """
    x = torch.as_tensor(np.asarray(wh, dtype=np.float64))
    if x.ndim != 2 or x.shape[1] != 2:
        raise StackgraspError(f"kmeans_anchors: expected (N, 2) box sizes, got shape {tuple(x.shape)}")
    x = x[(x > 0).all(1) & torch.isfinite(x).all(1)]
    uniq = torch.unique(x, dim=0)
    if len(uniq) < k:
        raise StackgraspError(f"kmeans_anchors: need at least {k} distinct positive box sizes, got {len(uniq)}")
    rng = np.random.default_rng(seed)
    centres = uniq[torch.as_tensor(rng.choice(len(uniq), k, replace=False))].clone()
    assign = None
    for _ in range(iterations):
        new = shape_iou(x, centres).argmax(1)
        if assign is not None and torch.equal(new, assign):
            break
        assign = new
        for j in range(k):
            members = x[assign == j]
            if len(members):
                centres[j] = members.median(0).values
    order = centres.prod(1).argsort()
    return [[round(float(w), 2), round(float(h), 2)] for w, h in centres[order]]


def mean_best_iou(wh: np.ndarray | torch.Tensor, anchors: Sequence[Sequence[float]]) -> float:
    """Mean over boxes of the best shape IoU with any anchor (the k-means quality figure)."""
    x = torch.as_tensor(np.asarray(wh, dtype=np.float64))
    a = torch.as_tensor(np.asarray(anchors, dtype=np.float64))
    return float(shape_iou(x, a).amax(1).mean())
