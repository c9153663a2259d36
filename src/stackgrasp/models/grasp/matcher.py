"""Positive-anchor assignment for the grasp detector (paper section 3.4.2).

An anchor is positive for a ground-truth grasp when the grasp's centre lies in the anchor's
feature cell AND their angle difference (modulo 180) is at most ``angle_threshold`` degrees
(``90 / k`` = 15 for k = 6). When several ground truths claim one anchor, the one with the
smallest angle difference wins (then the one nearest the cell centre).

With ``neighbours`` (not in the paper; YOLOv5's assignment) a ground truth also claims the two
adjacent cells nearest its centre, the left or right one and the one above or below, so each
grasp trains up to three cells and a centre near a cell border does not turn the next cell's
anchors into negatives.
"""

from __future__ import annotations

import torch

from stackgrasp.models.grasp.box_coder import valid_grasps


class GraspMatcher:
    """Assigns each anchor the index of its ground truth, or -1.

    Args:
        angle_threshold: maximal angle difference in degrees for a positive.
        neighbours: also match the two adjacent cells nearest the centre.
    """

    def __init__(self, angle_threshold: float = 15.0, neighbours: bool = False):
        self.angle_threshold = angle_threshold
        self.neighbours = neighbours

    def __call__(
        self, gt: torch.Tensor, grid: tuple[int, int], stride: float, cell_angles: torch.Tensor
    ) -> torch.Tensor:
        """Match.

        Args:
            gt: ``(G, 5)`` ground-truth grasps in input pixels.
            grid: feature grid ``(H, W)``.
            stride: cell size in input pixels.
            cell_angles: ``(A,)`` angles (degrees) of the anchors of one cell.

        Returns:
            ``(H * W * A,)`` int64: ground-truth index per anchor, -1 for unmatched. Ground
            truths whose centre lies outside the grid, or that are not finite with positive
            ``w``, ``h``, match nothing.
        """
        h, w = grid
        a = cell_angles.numel()
        out = torch.full((h * w * a,), -1, dtype=torch.long, device=gt.device)
        if gt.numel() == 0:
            return out
        valid = valid_grasps(gt)
        # an invalid ground truth (NaN/inf, zero or negative size) would give infinite targets
        safe = torch.where(valid[:, None], gt, torch.zeros_like(gt))
        col0 = torch.floor(safe[:, 0] / stride).long()
        row0 = torch.floor(safe[:, 1] / stride).long()
        own = (col0 >= 0) & (col0 < w) & (row0 >= 0) & (row0 < h) & valid
        cols, rows, gts = [col0], [row0], [torch.arange(gt.shape[0], device=gt.device)]
        if self.neighbours:
            fx = safe[:, 0] / stride - col0
            fy = safe[:, 1] / stride - row0
            cols += [col0 + torch.where(fx < 0.5, -1, 1), col0]
            rows += [row0, row0 + torch.where(fy < 0.5, -1, 1)]
            gts += [gts[0], gts[0]]
        col, row, g_of = torch.cat(cols), torch.cat(rows), torch.cat(gts)
        # a ground truth whose centre lies outside the grid matches nothing, not even a neighbour
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & own[g_of]
        d = torch.remainder(gt[:, 4:5] - cell_angles[None, :], 180.0)
        d = torch.minimum(d, 180.0 - d)  # (G, A)
        ok = (d[g_of] <= self.angle_threshold + 1e-6) & inside[:, None]
        c_idx, a_idx = torch.nonzero(ok, as_tuple=True)
        if c_idx.numel() == 0:
            return out
        g_idx = g_of[c_idx]
        flat = (row[c_idx] * w + col[c_idx]) * a + a_idx
        # tie-break: smallest angle difference, then smallest distance to the cell centre
        cx = (col[c_idx].to(gt.dtype) + 0.5) * stride
        cy = (row[c_idx].to(gt.dtype) + 0.5) * stride
        dist = torch.hypot(gt[g_idx, 0] - cx, gt[g_idx, 1] - cy) / stride
        cost = d[g_idx, a_idx] + 1e-3 * dist
        order = torch.argsort(cost, stable=True)
        f, gi = flat[order], g_idx[order]
        n = f.numel()
        first = torch.full((h * w * a,), n, dtype=torch.long, device=gt.device)
        first.scatter_reduce_(0, f, torch.arange(n, device=gt.device), reduce="amin")
        hit = first < n
        out[hit] = gi[first[hit]]
        return out
