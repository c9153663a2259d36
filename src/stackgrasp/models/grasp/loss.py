"""Loss of the grasp detector (paper eq. 9-12).

``L = (1 / N) * CE(positives + hard negatives) + (lambda / N) * smoothL1(offsets of positives)``
with ``N`` the number of positive anchors in the batch, ``lambda = 10``, and hard negatives the
``3 N`` unmatched anchors (per image, ``3 N_i``) with the highest graspable probability.

With the optional quality output (not in the paper) a third term ``(mu / N) * BCE(q, IoU)`` is
added over the same positives and hard negatives: the target is the IoU of the anchor's decoded
grasp (detached) with the best-fitting ground truth whose angle is within the Cornell metric's
30 deg, so that ``q`` predicts how well the grasp would score and can rank the candidates.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from stackgrasp.geometry import angle_diff, rbox_iou_fast
from stackgrasp.metrics.grasp import ANGLE_THRESHOLD
from stackgrasp.models.grasp.box_coder import GraspBoxCoder, valid_grasps


@torch.no_grad()
def quality_targets(grasps: torch.Tensor, gt: torch.Tensor, angle_threshold: float = ANGLE_THRESHOLD) -> torch.Tensor:
    """Per grasp ``(P, 5)`` the largest IoU with a ground truth ``(G, 5)`` whose angle differs by
    less than ``angle_threshold`` degrees (mod 180), in ``[0, 1]``; 0 when none does or ``G = 0``.
    Non-finite or degenerate grasps get 0."""
    out = torch.zeros(grasps.shape[0], dtype=torch.float32, device=grasps.device)
    g = grasps.detach().double().cpu()
    t = gt.detach().double().cpu()
    valid = valid_grasps(g)
    t = t[valid_grasps(t)]
    if not bool(valid.any()) or t.shape[0] == 0:
        return out
    gv = g[valid]
    iou = torch.as_tensor(rbox_iou_fast(gv, t))
    d = angle_diff(gv[:, 4:5], t[None, :, 4], period=180.0)
    best = torch.where(d < angle_threshold, iou, torch.zeros_like(iou)).amax(1)
    out[valid.to(out.device)] = best.float().to(out.device)
    return out


class GraspLoss:
    """Computes ``{'loss', 'loss_cls', 'loss_reg', 'num_pos'}`` from the head's flat outputs.

    Args:
        box_coder: encodes matched ground truths into regression targets.
        neg_ratio: hard negatives per positive (3).
        reg_weight: ``lambda`` (10).
        beta: smooth-L1 transition point (1, eq. 12).
        quality_weight: ``mu``, weight of the quality term (used only when quality logits are given).
    """

    def __init__(
        self,
        box_coder: GraspBoxCoder,
        neg_ratio: int = 3,
        reg_weight: float = 10.0,
        beta: float = 1.0,
        quality_weight: float = 1.0,
    ):
        self.box_coder = box_coder
        self.neg_ratio = neg_ratio
        self.reg_weight = reg_weight
        self.beta = beta
        self.quality_weight = quality_weight

    def __call__(
        self,
        offsets: torch.Tensor,
        logits: torch.Tensor,
        anchors: torch.Tensor,
        matches: list[torch.Tensor],
        targets: list[torch.Tensor],
        quality: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Args:
            offsets: ``(B, K, 5)`` predicted offsets.
            logits: ``(B, K, 2)`` class logits (not graspable, graspable).
            anchors: ``(K, 5)``.
            matches: per image ``(K,)`` ground-truth index or -1 (:class:`GraspMatcher`).
            targets: per image ``(G, 5)`` ground-truth grasps.
            quality: ``(B, K)`` quality logits, or None (no quality term; ``loss_quality`` is 0).
        """
        offsets = offsets.float()
        logits = logits.float()
        cls_terms = []
        reg_terms = []
        quality_terms = []
        num_pos = 0
        for b, (m, gt) in enumerate(zip(matches, targets)):
            pos = m >= 0
            n = int(pos.sum())
            num_pos += n
            if n == 0:
                continue
            with torch.no_grad():
                p_grasp = logits[b].softmax(-1)[:, 1].masked_fill(pos, -1.0)
                k = min(self.neg_ratio * n, int((~pos).sum()))
                neg = torch.topk(p_grasp, k).indices
            pos_idx = torch.nonzero(pos, as_tuple=True)[0]
            idx = torch.cat([pos_idx, neg])
            labels = torch.cat([torch.ones(n, dtype=torch.long, device=m.device), torch.zeros(k, dtype=torch.long, device=m.device)])
            cls_terms.append(F.cross_entropy(logits[b, idx], labels, reduction="sum"))
            t = self.box_coder.encode(gt[m[pos_idx]].float(), anchors[pos_idx].float())
            reg_terms.append(F.smooth_l1_loss(offsets[b, pos_idx], t, beta=self.beta, reduction="sum"))
            if quality is not None:
                decoded = self.box_coder.decode(offsets[b, idx].detach(), anchors[idx].float())
                q_t = quality_targets(decoded, gt)
                quality_terms.append(
                    F.binary_cross_entropy_with_logits(quality[b, idx].float(), q_t, reduction="sum")
                )
        zero = offsets.sum() * 0.0 + logits.sum() * 0.0  # keeps the graph (and DDP) happy without positives
        if quality is not None:
            zero = zero + quality.sum() * 0.0
        denom = max(num_pos, 1)
        loss_cls = (torch.stack(cls_terms).sum() if cls_terms else zero) / denom
        loss_reg = (torch.stack(reg_terms).sum() if reg_terms else zero) / denom
        loss_quality = (torch.stack(quality_terms).sum() if quality_terms else zero) / denom
        return {
            "loss": loss_cls + self.reg_weight * loss_reg + self.quality_weight * loss_quality,
            "loss_cls": loss_cls.detach(),
            "loss_reg": loss_reg.detach(),
            "loss_quality": loss_quality.detach(),
            "num_pos": torch.tensor(float(num_pos)),
        }
