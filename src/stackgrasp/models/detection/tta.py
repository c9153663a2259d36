"""Test-time augmentation for the top-down stage-1 detector.

The camera looks straight down at the table, so the eight symmetries of the square input (the
dihedral group D4: flips, quarter turns, transposes) show physically possible scenes. The
detector runs on each view, the boxes are mapped back to the input frame, and the views are
fused per class: the highest-scoring box not yet used starts a cluster, every unused box of
that class with IoU above ``iou_threshold`` joins it, and from each view only its best member
counts. The fused box is the score-weighted mean of those members (each first written as the
one of ``(w, h, theta)`` / ``(h, w, theta + 90)`` closest in angle to the cluster's first box,
so angles near 0/180 and near-square boxes average correctly); its score is the sum of the
members' scores over the number of views, so an object found in one view of eight scores
an eighth of what it would in all eight.

Pixel centres sit at integer coordinates (as in :mod:`stackgrasp.data.transforms`): a flip of
an ``S``-pixel input maps ``x`` to ``S - 1 - x``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from stackgrasp.data.detection import corners_to_boxes, transform_corners
from stackgrasp.errors import StackgraspError
from stackgrasp.geometry import normalize_obox, rbox_iou_fast, rbox_to_corners

__all__ = ["D4_VIEWS", "apply_view", "check_views", "fuse_views", "view_matrix"]

# identity first; then the views that helped most per added view on the simulated validation split
D4_VIEWS = ("identity", "rot90", "hflip", "vflip", "rot180", "rot270", "transpose", "antitranspose")

# original -> view pixel coordinates as (x', y') = A @ (x, y) + b * (S - 1)
_VIEW_MAPS: dict[str, tuple[tuple[tuple[int, int], tuple[int, int]], tuple[int, int]]] = {
    "identity": (((1, 0), (0, 1)), (0, 0)),
    "hflip": (((-1, 0), (0, 1)), (1, 0)),
    "vflip": (((1, 0), (0, -1)), (0, 1)),
    "rot180": (((-1, 0), (0, -1)), (1, 1)),
    "rot90": (((0, 1), (-1, 0)), (0, 1)),  # torch.rot90(k=1) on (H, W): turned a quarter counter-clockwise on screen
    "rot270": (((0, -1), (1, 0)), (1, 0)),
    "transpose": (((0, 1), (1, 0)), (0, 0)),
    "antitranspose": (((0, -1), (-1, 0)), (1, 1)),
}


def check_views(views: Sequence[str]) -> tuple[str, ...]:
    """``views`` as a tuple, or a clear error for an unknown or repeated name, or none at all."""
    views = tuple(views)
    if not views:
        raise StackgraspError("test-time augmentation needs at least one view")
    bad = [v for v in views if v not in _VIEW_MAPS]
    if bad:
        raise StackgraspError(f"unknown test-time augmentation view(s) {bad}; expected names from {', '.join(D4_VIEWS)}")
    if len(set(views)) != len(views):
        raise StackgraspError(f"test-time augmentation views repeat: {list(views)}")
    return views


def view_matrix(view: str, size: int) -> np.ndarray:
    """The affine ``(2, 3)`` from input pixels to the pixels of ``view`` of a ``size``-pixel square input."""
    (a, b) = _VIEW_MAPS[check_views([view])[0]]
    return np.array([[a[0][0], a[0][1], b[0] * (size - 1)], [a[1][0], a[1][1], b[1] * (size - 1)]], dtype=np.float64)


def apply_view(x: torch.Tensor, view: str) -> torch.Tensor:
    """``view`` of a square input ``(..., C, S, S)``; pixel ``(x, y)`` lands at ``view_matrix(view, S) @ (x, y, 1)``."""
    if x.shape[-1] != x.shape[-2]:
        raise StackgraspError(f"test-time augmentation needs a square input, got {tuple(x.shape[-2:])}")
    h, w = x.ndim - 2, x.ndim - 1
    ops = {
        "identity": lambda t: t,
        "hflip": lambda t: t.flip(w),
        "vflip": lambda t: t.flip(h),
        "rot180": lambda t: t.flip(h, w),
        "rot90": lambda t: t.rot90(1, (h, w)),
        "rot270": lambda t: t.rot90(-1, (h, w)),
        "transpose": lambda t: t.transpose(h, w),
        "antitranspose": lambda t: t.flip(h, w).transpose(h, w),
    }
    return ops[check_views([view])[0]](x)


def _boxes_to_input(boxes: np.ndarray, view: str, size: int, axis_aligned: bool) -> np.ndarray:
    """Boxes ``(n, 5)`` found in ``view`` -> the input frame, as object boxes (``normalize_obox``)."""
    if len(boxes) == 0:
        return np.zeros((0, 5))
    inv = np.linalg.inv(np.vstack([view_matrix(view, size), [0.0, 0.0, 1.0]]))[:2]
    return normalize_obox(corners_to_boxes(transform_corners(rbox_to_corners(boxes), inv), axis_aligned))


def _align(boxes: np.ndarray, theta_ref: float) -> np.ndarray:
    """Each box as the one of ``(w, h, t)`` / ``(h, w, t + 90)`` whose angle is nearest ``theta_ref``,
    with the angle unwrapped to within 45 deg of it."""
    out = boxes.copy()
    d = (boxes[:, 4] - theta_ref + 90.0) % 180.0 - 90.0  # in [-90, 90)
    swap = np.abs(d) > 45.0
    out[swap, 2], out[swap, 3] = boxes[swap, 3], boxes[swap, 2]
    d = np.where(swap, (d + 180.0) % 180.0 - 90.0, d)
    out[:, 4] = theta_ref + d
    return out


def fuse_views(
    detections: Sequence[dict[str, np.ndarray]],
    views: Sequence[str],
    size: int,
    axis_aligned: bool,
    iou_threshold: float = 0.55,
    max_detections: int | None = None,
) -> dict[str, np.ndarray]:
    """Fuse one image's detections from each of ``views`` (boxes in that view's input pixels)
    into one detection dict in the input frame, sorted by fused score (module docstring)."""
    views = check_views(views)
    if len(detections) != len(views):
        raise StackgraspError(f"{len(detections)} detection sets for {len(views)} views")
    boxes = [_boxes_to_input(np.asarray(d["boxes"], np.float64).reshape(-1, 5), v, size, axis_aligned) for d, v in zip(detections, views)]
    b = np.concatenate(boxes)
    s = np.concatenate([np.asarray(d["scores"], np.float64).reshape(-1) for d in detections])
    lab = np.concatenate([np.asarray(d["labels"], np.int64).reshape(-1) for d in detections])
    src = np.concatenate([np.full(len(x), i) for i, x in enumerate(boxes)])
    fb, fs, fl = [], [], []
    for c in np.unique(lab):
        ix = np.where(lab == c)[0]
        ix = ix[np.argsort(-s[ix], kind="stable")]
        cb, cs, cv = b[ix], s[ix], src[ix]
        iou = np.asarray(rbox_iou_fast(torch.from_numpy(cb), torch.from_numpy(cb)), dtype=np.float64)
        free = np.ones(len(ix), bool)
        for k in range(len(ix)):
            if not free[k]:
                continue
            members = np.where(free & (iou[k] > iou_threshold))[0]
            members = np.union1d(members, [k])
            free[members] = False
            best = [members[cv[members] == v][0] for v in np.unique(cv[members])]  # sorted: first = best of its view
            w = cs[best]
            al = _align(cb[best], cb[k, 4])
            fused = (al * w[:, None]).sum(0) / w.sum()
            fb.append(fused)
            fs.append(w.sum() / len(views))
            fl.append(c)
    if not fb:
        return {"boxes": np.zeros((0, 5)), "scores": np.zeros(0, np.float32), "labels": np.zeros(0, np.int64)}
    fb_arr = normalize_obox(np.array(fb))
    if axis_aligned:  # members are all at 0 / 90 deg, so the fused box is too: back to (cx, cy, w, h, 0)
        fb_arr = corners_to_boxes(rbox_to_corners(fb_arr), True)
    order = np.argsort(-np.array(fs), kind="stable")[:max_detections]
    return {
        "boxes": fb_arr[order],
        "scores": np.array(fs, np.float32)[order],
        "labels": np.array(fl, np.int64)[order],
    }
