"""Decoding YOLO outputs into object boxes: confidence threshold, (rotated) NMS, top object.

A detection's score is ``sigmoid(conf) * sigmoid(class logit)`` of its best class (YOLOv3's
``objectness * P(class | object)``). Boxes come out as object boxes ``(cx, cy, w, h, theta)``
in input pixels with ``w >= h`` and ``theta`` in ``[0, 180)`` degrees, CCW on screen
(:func:`stackgrasp.geometry.normalize_obox`); axis-aligned models give ``theta`` 0 or 90.
"""

from __future__ import annotations

import torch
from torchvision.ops import batched_nms, box_convert

from stackgrasp.geometry import normalize_obox, rbox_nms
from stackgrasp.models.detection.box_coder import YOLOBoxCoder, YOLOGrid


def rotated_batched_nms(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    labels: torch.Tensor,
    iou_threshold: float,
    max_keep: int | None = None,
) -> torch.Tensor:
    """Per-class rotated NMS (:func:`stackgrasp.geometry.rbox_nms` with ``labels``): boxes of
    different classes never suppress each other. Returns kept indices by descending score, at
    most ``max_keep`` (None: all)."""
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    return rbox_nms(boxes, scores, iou_threshold, labels=labels, max_keep=max_keep)


class YOLOPostProcessor:
    """``(B, N, D)`` raw predictions -> per image ``{'boxes': (n, 5), 'scores': (n,), 'labels': (n,)}``
    sorted by descending score; ``boxes[0]`` is the top object (:func:`top_object`).

    Args:
        box_coder: output layout and box parameterisation.
        conf_threshold: minimum score ``objectness * class probability``.
        nms_threshold: IoU above which a lower-scoring box of the same class (or any class
            when ``class_agnostic``) is suppressed; rotated IoU for rotated models.
        pre_nms_top_k: at most this many best-scoring candidates enter NMS.
        max_detections: kept after NMS.
    """

    def __init__(
        self,
        box_coder: YOLOBoxCoder,
        conf_threshold: float = 0.25,
        nms_threshold: float = 0.45,
        pre_nms_top_k: int = 1000,
        max_detections: int = 100,
        class_agnostic: bool = False,
    ):
        self.box_coder = box_coder
        self.conf_threshold = conf_threshold
        self.nms_threshold = nms_threshold
        self.pre_nms_top_k = pre_nms_top_k
        self.max_detections = max_detections
        self.class_agnostic = class_agnostic

    @torch.no_grad()
    def __call__(self, pred: torch.Tensor, grid: YOLOGrid) -> list[dict[str, torch.Tensor]]:
        layout = self.box_coder.layout
        pred = pred.float()
        obj_all = torch.sigmoid(pred[..., layout.conf])
        out = []
        for b in range(pred.shape[0]):
            # score = objectness x class probability <= objectness (also in floating point): only
            # predictions whose objectness reaches the threshold can, so only they are decoded
            cand = torch.nonzero(obj_all[b] >= self.conf_threshold).squeeze(1)
            cls_prob, labels = torch.sigmoid(pred[b, cand][:, layout.classes]).max(-1)
            scores = obj_all[b, cand] * cls_prob
            sel = scores >= self.conf_threshold
            keep, scores, labels = cand[sel], scores[sel], labels[sel]
            if keep.numel() > self.pre_nms_top_k:
                top = scores.topk(self.pre_nms_top_k).indices
                keep, scores, labels = keep[top], scores[top], labels[top]
            boxes = self.box_coder.decode(pred[b, keep], grid.take(keep))
            ok = torch.isfinite(boxes).all(1) & (boxes[:, 2] > 0) & (boxes[:, 3] > 0)
            scores, labels, boxes = scores[ok], labels[ok], boxes[ok]
            nms_labels = torch.zeros_like(labels) if self.class_agnostic else labels
            if self.box_coder.rotated:
                kept = rotated_batched_nms(boxes, scores, nms_labels, self.nms_threshold, self.max_detections)
            else:
                kept = batched_nms(box_convert(boxes[:, :4], "cxcywh", "xyxy"), scores, nms_labels, self.nms_threshold)
            kept = kept[: self.max_detections]
            out.append({"boxes": normalize_obox(boxes[kept]), "scores": scores[kept], "labels": labels[kept]})
        return out


def top_object(detections: dict[str, torch.Tensor]) -> dict[str, torch.Tensor] | None:
    """The highest-confidence detection of one image (``{'box': (5,), 'score', 'label'}``), or
    ``None`` when there is none: the object to grasp first (paper section 4.4)."""
    if detections["scores"].numel() == 0:
        return None
    i = int(detections["scores"].argmax())
    return {"box": detections["boxes"][i], "score": detections["scores"][i], "label": detections["labels"][i]}
