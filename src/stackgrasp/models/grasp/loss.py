"""Loss of the grasp detector (paper eq. 9-12).

``L = (1 / N) * CE(positives + hard negatives) + (lambda / N) * smoothL1(offsets of positives)``
with ``N`` the number of positive anchors in the batch, ``lambda = 10``, and hard negatives the
``3 N`` unmatched anchors (per image, ``3 N_i``) with the highest graspable probability.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from stackgrasp.models.grasp.box_coder import GraspBoxCoder


class GraspLoss:
    """Computes ``{'loss', 'loss_cls', 'loss_reg', 'num_pos'}`` from the head's flat outputs.

    Args:
        box_coder: encodes matched ground truths into regression targets.
        neg_ratio: hard negatives per positive (3).
        reg_weight: ``lambda`` (10).
        beta: smooth-L1 transition point (1, eq. 12).
    """

    def __init__(self, box_coder: GraspBoxCoder, neg_ratio: int = 3, reg_weight: float = 10.0, beta: float = 1.0):
        self.box_coder = box_coder
        self.neg_ratio = neg_ratio
        self.reg_weight = reg_weight
        self.beta = beta

    def __call__(
        self,
        offsets: torch.Tensor,
        logits: torch.Tensor,
        anchors: torch.Tensor,
        matches: list[torch.Tensor],
        targets: list[torch.Tensor],
    ) -> dict[str, torch.Tensor]:
        """Args:
            offsets: ``(B, K, 5)`` predicted offsets.
            logits: ``(B, K, 2)`` class logits (not graspable, graspable).
            anchors: ``(K, 5)``.
            matches: per image ``(K,)`` ground-truth index or -1 (:class:`GraspMatcher`).
            targets: per image ``(G, 5)`` ground-truth grasps.
        """
        offsets = offsets.float()
        logits = logits.float()
        cls_terms = []
        reg_terms = []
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
        zero = offsets.sum() * 0.0 + logits.sum() * 0.0  # keeps the graph (and DDP) happy without positives
        denom = max(num_pos, 1)
        loss_cls = (torch.stack(cls_terms).sum() if cls_terms else zero) / denom
        loss_reg = (torch.stack(reg_terms).sum() if reg_terms else zero) / denom
        return {
            "loss": loss_cls + self.reg_weight * loss_reg,
            "loss_cls": loss_cls.detach(),
            "loss_reg": loss_reg.detach(),
            "num_pos": torch.tensor(float(num_pos)),
        }
