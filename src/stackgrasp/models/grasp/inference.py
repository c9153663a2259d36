"""Running a grasp detector on source images: preprocessing, batching, mapping back to source pixels."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from stackgrasp.data.transforms import crop_resize_matrix, transform_grasps, warp
from stackgrasp.models.grasp.detector import GraspDetector


def preprocess(image: np.ndarray, model: GraspDetector) -> tuple[torch.Tensor, np.ndarray]:
    """``(H, W, C)`` float32 in ``[0, 1]`` -> input ``(C, S, S)`` and the affine ``(2, 3)`` source -> input."""
    cfg = model.config
    m = crop_resize_matrix(image.shape[:2], cfg.crop_size, cfg.input_size)
    x = warp(image, m, cfg.input_size)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1), dtype=np.float32)), m


def to_source(grasps: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Grasps ``(N, 5)`` in input pixels -> source pixels (inverse of ``matrix``)."""
    inv = np.linalg.inv(np.vstack([matrix, [0, 0, 1]]))[:2]
    return transform_grasps(grasps, inv)


@torch.no_grad()
def predict_grasps(
    model: GraspDetector, images: Sequence[np.ndarray], batch_size: int = 16, device: torch.device | str = "cpu"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per image ``(grasps (n, 5) in source pixels, scores (n,))``, best first.

    ``images``: ``(H, W, C)`` float32 arrays in ``[0, 1]`` with the model's channels.
    """
    was_training = model.training
    model.eval()
    out: list[tuple[np.ndarray, np.ndarray]] = []
    try:
        for start in range(0, len(images), batch_size):
            chunk = [preprocess(im, model) for im in images[start : start + batch_size]]
            x = torch.stack([c[0] for c in chunk]).to(device)
            for (_, m), det in zip(chunk, model(x)):
                g = det["grasps"].double().cpu().numpy()
                out.append((to_source(g, m), det["scores"].float().cpu().numpy()))
    finally:
        model.train(was_training)
    return out


def _rot90_matrix(size: int, k: int) -> np.ndarray:
    """Affine ``(2, 3)`` of ``np.rot90(image, k)`` on an ``size x size`` image (k quarter turns CCW on screen)."""
    m = np.eye(3)
    step = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, size - 1.0], [0.0, 0.0, 1.0]])  # (x, y) -> (y, S-1-x)
    for _ in range(k % 4):
        m = step @ m
    return m[:2]


def _vote(candidates: list[tuple[np.ndarray, np.ndarray]], angle_threshold: float, iou_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Re-rank pooled grasps by agreement across views: a grasp's vote is the sum, over views,
    of the best score of that view's grasps that agree with it (IoU > thr and angle < thr)."""
    from stackgrasp.geometry import angle_diff, rbox_iou_fast

    grasps = np.concatenate([g for g, _ in candidates])
    scores = np.concatenate([s for _, s in candidates])
    if len(grasps) == 0:
        return grasps.reshape(0, 5), scores
    view = np.concatenate([np.full(len(g), i) for i, (g, _) in enumerate(candidates)])
    agree = (rbox_iou_fast(grasps, grasps) > iou_threshold) & (angle_diff(grasps[:, None, 4], grasps[None, :, 4]) < angle_threshold)
    votes = np.zeros(len(grasps))
    for v in range(len(candidates)):
        in_v = view == v
        if in_v.any():
            votes += np.where(agree[:, in_v], scores[None, in_v], 0.0).max(1)
    order = np.lexsort((-scores, -votes))
    return grasps[order], votes[order] / len(candidates)


@torch.no_grad()
def predict_grasps_tta(
    model: GraspDetector,
    images: Sequence[np.ndarray],
    device: torch.device | str = "cpu",
    top_k: int = 5,
    angle_threshold: float = 15.0,
    iou_threshold: float = 0.5,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Test-time augmentation: the model sees each input turned by 0/90/180/270 degrees (exact
    pixel rotations); the ``top_k`` grasps of every view, mapped back, are re-ranked by
    :func:`_vote`. Scores returned are the mean agreeing score over the 4 views."""
    was_training = model.training
    model.eval()
    out = []
    try:
        for image in images:
            x, m = preprocess(image, model)
            size = x.shape[-1]
            views = torch.stack([torch.rot90(x, k, dims=(1, 2)) for k in range(4)]).to(device)
            cands = []
            for k, det in enumerate(model(views)):
                g = det["grasps"][:top_k].double().cpu().numpy()
                back = np.linalg.inv(np.vstack([_rot90_matrix(size, k), [0, 0, 1]]))[:2]
                cands.append((to_source(transform_grasps(g, back), m), det["scores"][:top_k].float().cpu().numpy()))
            out.append(_vote(cands, angle_threshold, iou_threshold))
    finally:
        model.train(was_training)
    return out
