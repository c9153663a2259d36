"""YOLOv3 target assignment (darknet's ``[yolo]`` layer) and the no-object ignore mask.

Each ground truth goes to exactly one prediction: the best of **all** ``K`` anchors by shape
IoU (``w, h`` only, :func:`~stackgrasp.models.detection.anchors.shape_iou`), at that anchor's
output scale only, in the cell holding the box centre. When two ground truths of an image
land on the same prediction the later one wins (as in darknet). Predictions whose decoded
box has IoU above ``ignore_threshold`` with any ground truth of the image and that are not
assigned get no no-object penalty (:func:`ignore_mask`).

Targets come torchvision-style, one dict per image: ``'boxes'`` ``(G, 5)`` object boxes
``(cx, cy, w, h, theta)`` in input pixels (degrees, CCW on screen) and ``'labels'`` ``(G,)``
class indices. The axis-aligned model also takes ``(G, 4)`` ``(cx, cy, w, h)`` boxes and
uses the axis-aligned hull of rotated ones.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torchvision.ops import box_convert, box_iou

from stackgrasp.errors import StackgraspError
from stackgrasp.geometry import normalize_obox, rbox_iou_fast, rbox_to_corners
from stackgrasp.models.detection.anchors import shape_iou
from stackgrasp.models.detection.box_coder import YOLOGrid


def axis_aligned_hull(boxes: torch.Tensor) -> torch.Tensor:
    """``(G, 5)`` rotated boxes -> ``(G, 5)`` enclosing axis-aligned boxes ``(cx, cy, w, h, 0)``."""
    c = rbox_to_corners(boxes)
    lo, hi = c.amin(-2), c.amax(-2)
    mid, size = (lo + hi) / 2, hi - lo
    return torch.cat([mid, size, torch.zeros_like(size[:, :1])], -1)


def prepare_targets(
    targets: Sequence[Mapping[str, torch.Tensor]], rotated: bool, num_classes: int
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Checked, normalised ground truths per image: ``boxes (G, 5)`` float32, ``labels (G,)`` int64.

    Rotated: :func:`normalize_obox` (``w >= h``, ``theta`` in ``[0, 180)``). Axis-aligned:
    ``(G, 4)`` boxes get ``theta = 0``, ``(G, 5)`` ones their axis-aligned hull. Boxes with
    ``w <= 0`` or ``h <= 0`` are dropped.
    """
    boxes_out, labels_out = [], []
    for i, t in enumerate(targets):
        if "boxes" not in t or "labels" not in t:
            raise StackgraspError(f"target {i}: expected a dict with 'boxes' and 'labels', got keys {sorted(t)}")
        b = torch.as_tensor(t["boxes"], dtype=torch.float32)
        if b.numel() == 0:
            b = b.reshape(0, 5)
        lab = torch.as_tensor(t["labels"], dtype=torch.long).reshape(-1)
        if b.shape[0] != lab.shape[0]:
            raise StackgraspError(f"target {i}: {b.shape[0]} boxes but {lab.shape[0]} labels")
        if b.shape[1] == 4 and not rotated:
            b = torch.cat([b, b.new_zeros((b.shape[0], 1))], 1)
        if b.shape[1] != 5:
            raise StackgraspError(
                f"target {i}: boxes must be (G, 5) (cx, cy, w, h, theta)"
                + ("" if rotated else " or (G, 4) (cx, cy, w, h)")
                + f", got {tuple(b.shape)}"
            )
        if lab.numel() and (int(lab.min()) < 0 or int(lab.max()) >= num_classes):
            raise StackgraspError(f"target {i}: labels must be in [0, {num_classes}), got {lab.tolist()}")
        if not torch.isfinite(b).all():
            raise StackgraspError(f"target {i}: boxes must be finite")
        b = normalize_obox(b) if rotated else (axis_aligned_hull(b) if b.shape[0] else b)
        keep = (b[:, 2] > 0) & (b[:, 3] > 0)
        boxes_out.append(b[keep])
        labels_out.append(lab[keep])
    return boxes_out, labels_out


@dataclass
class AssignedTargets:
    """The positive predictions of a batch, one row per assigned ground truth (``P`` rows).

    ``batch``, ``index`` (flat prediction index, :class:`YOLOGrid`), ``gt`` (index in its
    image's ground truths), ``boxes (P, 5)``, ``labels (P,)``; ``gt_boxes[b]`` are all of image
    ``b``'s normalised ground truths (for the ignore mask).
    """

    batch: torch.Tensor
    index: torch.Tensor
    gt: torch.Tensor
    boxes: torch.Tensor
    labels: torch.Tensor
    gt_boxes: list[torch.Tensor]

    @property
    def num_positives(self) -> int:
        return int(self.batch.shape[0])


class YOLOTargetAssigner:
    """Assigns ground truths to predictions (see module docstring); the anchors, cells and
    strides come from the outputs' :class:`YOLOGrid`."""

    @staticmethod
    def best_anchor(wh: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """``(G, 2)`` box sizes, ``(K, 2)`` anchors -> ``(G,)`` index of the best anchor by shape IoU
        (ties: the lowest index)."""
        return shape_iou(wh.float(), anchors.to(wh.device).float()).argmax(1)

    def __call__(
        self, boxes: Sequence[torch.Tensor], labels: Sequence[torch.Tensor], grid: YOLOGrid
    ) -> AssignedTargets:
        """``boxes[b] (G_b, 5)`` and ``labels[b] (G_b,)`` already normalised (:func:`prepare_targets`)."""
        device = grid.cell_x.device
        k_total = grid.anchors.shape[0]
        scale_of = torch.empty(k_total, dtype=torch.long)
        pos_of = torch.empty(k_total, dtype=torch.long)
        for s, mask in enumerate(grid.masks):
            for pos, k in enumerate(mask):
                scale_of[k], pos_of[k] = s, pos
        scale_of, pos_of = scale_of.to(device), pos_of.to(device)
        strides = torch.tensor(grid.strides, dtype=torch.float32, device=device)
        heights = torch.tensor([h for h, _ in grid.shapes], dtype=torch.long, device=device)
        widths = torch.tensor([w for _, w in grid.shapes], dtype=torch.long, device=device)
        offsets = torch.tensor(grid.offsets, dtype=torch.long, device=device)
        rows: dict[str, list[torch.Tensor]] = {k: [] for k in ("batch", "index", "gt", "boxes", "labels")}
        for b, (bx, lab) in enumerate(zip(boxes, labels)):
            bx = bx.to(device).float()
            if bx.shape[0] == 0:
                continue
            best = self.best_anchor(bx[:, 2:4], grid.anchors)
            s = scale_of[best]
            h, w = heights[s], widths[s]
            # centres outside the input are clamped to the border cell
            col = torch.minimum(torch.floor(bx[:, 0] / strides[s]).long().clamp_min(0), w - 1)
            row = torch.minimum(torch.floor(bx[:, 1] / strides[s]).long().clamp_min(0), h - 1)
            idx_t = offsets[s] + pos_of[best] * h * w + row * w + col
            # later ground truths win a shared prediction (darknet overwrites)
            last = {v: g for g, v in enumerate(idx_t.tolist())}
            keep = torch.tensor(sorted(last.values()), dtype=torch.long, device=device)
            rows["batch"].append(torch.full((len(keep),), b, dtype=torch.long, device=device))
            rows["index"].append(idx_t[keep])
            rows["gt"].append(keep)
            rows["boxes"].append(bx[keep])
            rows["labels"].append(lab.to(device)[keep])
        if rows["batch"]:
            cat = {k: torch.cat(v) for k, v in rows.items()}
        else:
            z = torch.zeros(0, dtype=torch.long, device=device)
            cat = {"batch": z, "index": z, "gt": z, "boxes": torch.zeros((0, 5), device=device), "labels": z}
        return AssignedTargets(**cat, gt_boxes=[bx.to(device) for bx in boxes])


@torch.no_grad()
def ignore_mask(
    pred_boxes: torch.Tensor, gt_boxes: Sequence[torch.Tensor], threshold: float, rotated: bool
) -> torch.Tensor:
    """``(B, N)`` True where a prediction's best IoU with its image's ground truths exceeds ``threshold``.

    Args:
        pred_boxes: ``(B, N, 5)`` decoded predictions (:meth:`YOLOBoxCoder.decode`).
        gt_boxes: per image ``(G, 5)``.
        threshold: IoU above which the no-object term is skipped (paper 0.5, darknet cfg 0.7);
            ``>= 1`` disables ignoring.
        rotated: exact rotated IoU (:func:`stackgrasp.geometry.rbox_iou_fast`) or axis-aligned IoU.
    """
    out = torch.zeros(pred_boxes.shape[:2], dtype=torch.bool, device=pred_boxes.device)
    if threshold >= 1.0:
        return out
    for b, gt in enumerate(gt_boxes):
        if gt.shape[0] == 0:
            continue
        p = torch.nan_to_num(pred_boxes[b].detach().float(), nan=0.0, posinf=0.0, neginf=0.0)
        p[:, 2:4] = p[:, 2:4].clamp_min(0.0)
        if rotated:
            iou = rbox_iou_fast(p, gt.float())
        else:
            iou = box_iou(box_convert(p[:, :4], "cxcywh", "xyxy"), box_convert(gt[:, :4].float(), "cxcywh", "xyxy"))
        out[b] = iou.amax(1).to(out.device) > threshold
    return out
