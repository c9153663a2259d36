"""Loss of R-YOLOv3 / YOLOv3 (paper eq. 1-5).

``L = L_xywh + L_conf + L_class + L_theta``, summed over all cells and anchors of all
scales and averaged over the images of the batch:

* ``L_xywh = lambda_coord * sum_pos [(sx - x)^2 + (sy - y)^2 + (tw - w)^2 + (th - h)^2]``
  (eq. 2) in YOLOv3's parameterisation: ``sx = sigmoid(tx)`` vs the centre's offset in its
  cell, ``tw`` vs ``log(w / a_w)`` (:class:`~stackgrasp.models.detection.box_coder.YOLOBoxCoder`).
* ``L_conf = sum_pos (C - 1)^2 + lambda_noobj * sum_noobj C^2`` with ``C = sigmoid(conf)``
  (eq. 3). ``noobj`` = neither assigned nor ignored (best IoU with a ground truth above
  ``ignore_threshold``, :func:`~stackgrasp.models.detection.target.ignore_mask`).
  ``conf_loss='bce'`` uses binary cross-entropy instead (what darknet's gradient amounts to).
  **Hard negatives** (beyond the paper): a no-object prediction whose decoded box has IoU above
  ``ignore_threshold`` with one of the image's *occluded* objects (``targets[b]['occluded']``,
  objects that are not targets under top-layer labels) has its no-object term weighted by
  ``occluded_noobj_weight`` (1: the paper's loss). An object a few percent under another looks
  almost like a top-layer one, and a lone no-object term among thousands of easy background
  ones barely moves the detector's score on it.
* ``L_class = lambda_cls * sum_pos sum_c BCE(p_c, 1[c = label])``: independent logistic
  classifiers, YOLOv3 practice. The paper's eq. 4 writes the *square* of the per-class
  log-likelihood (without its minus sign); taken literally its gradient vanishes near the
  optimum and explodes for confident mistakes. We read it as the usual BCE sum (same
  minimiser, well-behaved gradient).
* ``L_theta = lambda_theta * sum_pos (theta_pred - theta_gt)^2`` (eq. 5), ``theta`` as
  ``theta / 180`` in ``[0, 1)`` (``'linear'``) or ``(cos 2 theta, sin 2 theta)`` (``'cos_sin'``).

Paper weights: ``lambda_coord = 5``, ``lambda_noobj = 0.5``, ``lambda_theta = 1``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F

from stackgrasp.errors import StackgraspError
from stackgrasp.models.detection.box_coder import YOLOBoxCoder, YOLOGrid
from stackgrasp.models.detection.target import YOLOTargetAssigner, ignore_mask, prepare_targets

CONF_LOSSES = ("mse", "bce")


class YOLOLoss:
    """Computes ``{'loss', 'loss_xywh', 'loss_conf', 'loss_cls', 'loss_theta', 'num_pos',
    'num_ignored'}`` (each term already weighted; ``loss`` is their sum) from head outputs.

    Args:
        box_coder: output layout and box parameterisation.
        assigner: ground truth -> prediction assignment.
        lambda_coord, lambda_noobj, lambda_theta, lambda_cls: term weights (paper: 5, 0.5, 1; 1).
        ignore_threshold: no no-object penalty above this IoU (paper 0.5; darknet cfg 0.7).
        conf_loss: ``'mse'`` (eq. 3) or ``'bce'``.
        occluded_noobj_weight: weight of the no-object term of predictions on occluded objects
            (module docstring; ``>= 0``, 1 = unweighted).
    """

    def __init__(
        self,
        box_coder: YOLOBoxCoder,
        assigner: YOLOTargetAssigner,
        lambda_coord: float = 5.0,
        lambda_noobj: float = 0.5,
        lambda_theta: float = 1.0,
        lambda_cls: float = 1.0,
        ignore_threshold: float = 0.5,
        conf_loss: str = "mse",
        occluded_noobj_weight: float = 1.0,
    ):
        if conf_loss not in CONF_LOSSES:
            raise StackgraspError(f"conf_loss must be one of {', '.join(CONF_LOSSES)}, got {conf_loss!r}")
        if not occluded_noobj_weight >= 0:
            raise StackgraspError(f"occluded_noobj_weight must be >= 0, got {occluded_noobj_weight}")
        self.occluded_noobj_weight = float(occluded_noobj_weight)
        self.box_coder = box_coder
        self.assigner = assigner
        self.lambda_coord = lambda_coord
        self.lambda_noobj = lambda_noobj
        self.lambda_theta = lambda_theta
        self.lambda_cls = lambda_cls
        self.ignore_threshold = ignore_threshold
        self.conf_loss = conf_loss

    def __call__(
        self, outputs: Sequence[torch.Tensor], targets: Sequence[Mapping[str, torch.Tensor]], grid: YOLOGrid
    ) -> dict[str, torch.Tensor]:
        """Args:
            outputs: per scale ``(B, A_s D, H_s, W_s)`` raw head outputs, coarsest first.
            targets: per image ``{'boxes': (G, 5), 'labels': (G,)}`` in input pixels, optionally
                ``'occluded': (K, 5)`` (the hard negatives; used when ``occluded_noobj_weight != 1``).
            grid: the outputs' :class:`YOLOGrid`.
        """
        pred = self.box_coder.flatten(outputs).float()  # (B, N, D)
        bsz = pred.shape[0]
        if len(targets) != bsz:
            raise StackgraspError(f"YOLOLoss: {bsz} images but {len(targets)} targets")
        layout = self.box_coder.layout
        boxes, labels = prepare_targets(targets, self.box_coder.rotated, layout.num_classes)
        assigned = self.assigner(boxes, labels, grid)
        with torch.no_grad():
            decoded = self.box_coder.decode(pred, grid)
            ignored = ignore_mask(decoded, assigned.gt_boxes, self.ignore_threshold, self.box_coder.rotated)
        pos = torch.zeros(pred.shape[:2], dtype=torch.bool, device=pred.device)
        pos[assigned.batch, assigned.index] = True
        noobj = ~pos & ~ignored
        noobj_w = None  # per-prediction no-object weight, (B, N), or None (all 1)
        if self.occluded_noobj_weight != 1.0:
            occ = _occluded_boxes(targets, self.box_coder.rotated, layout.num_classes, pred.device)
            if any(len(o) for o in occ):
                with torch.no_grad():
                    hard = ignore_mask(decoded, occ, self.ignore_threshold, self.box_coder.rotated)
                noobj_w = torch.where(hard, self.occluded_noobj_weight, 1.0).to(pred.dtype)

        p = pred[assigned.batch, assigned.index]  # (P, D)
        t = self.box_coder.encode_box(assigned.boxes, assigned.index, grid)
        loss_xy = (torch.sigmoid(p[:, 0:2]) - t[:, 0:2]).pow(2).sum()
        loss_wh = (p[:, 2:4] - t[:, 2:4]).pow(2).sum()
        loss_xywh = self.lambda_coord * (loss_xy + loss_wh)

        conf_logit = pred[..., layout.conf]
        if self.conf_loss == "mse":
            c = torch.sigmoid(conf_logit)
            loss_obj = (c[pos] - 1.0).pow(2).sum()
            neg = c[noobj].pow(2)
        else:
            pos_logit, neg_logit = conf_logit[pos], conf_logit[noobj]
            loss_obj = F.binary_cross_entropy_with_logits(pos_logit, torch.ones_like(pos_logit), reduction="sum")
            neg = F.binary_cross_entropy_with_logits(neg_logit, torch.zeros_like(neg_logit), reduction="none")
        loss_noobj = (neg * noobj_w[noobj]).sum() if noobj_w is not None else neg.sum()
        loss_conf = loss_obj + self.lambda_noobj * loss_noobj

        cls_logit = p[:, layout.classes]
        onehot = F.one_hot(assigned.labels, layout.num_classes).to(cls_logit.dtype)
        loss_cls = self.lambda_cls * F.binary_cross_entropy_with_logits(cls_logit, onehot, reduction="sum")

        if self.box_coder.rotated:
            dt = self.box_coder.theta_prediction(p) - self.box_coder.encode_theta(assigned.boxes[:, 4])
            loss_theta = self.lambda_theta * dt.pow(2).sum()
        else:
            loss_theta = pred.new_zeros(())

        terms = {
            "loss_xywh": loss_xywh / bsz,
            "loss_conf": loss_conf / bsz,
            "loss_cls": loss_cls / bsz,
            "loss_theta": loss_theta / bsz,
        }
        return {
            "loss": sum(terms.values()),
            **terms,
            "num_pos": torch.tensor(assigned.num_positives, device=pred.device),
            "num_ignored": (ignored & ~pos).sum(),
        }


def _occluded_boxes(
    targets: Sequence[Mapping[str, torch.Tensor]], rotated: bool, num_classes: int, device: torch.device
) -> list[torch.Tensor]:
    """Per image the normalised ``(K, 5)`` boxes of ``targets[b]['occluded']`` (none when absent)."""
    fake = []
    for t in targets:
        occ = torch.as_tensor(t.get("occluded", torch.zeros((0, 5))), dtype=torch.float32).reshape(-1, 5)
        fake.append({"boxes": occ, "labels": torch.zeros(len(occ), dtype=torch.long)})
    boxes, _ = prepare_targets(fake, rotated, num_classes)
    return [b.to(device) for b in boxes]
