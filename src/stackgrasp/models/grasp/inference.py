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

