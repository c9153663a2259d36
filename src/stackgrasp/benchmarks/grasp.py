"""Per-image latency of the grasp detector: preprocess / forward / decode+NMS, vs the bare backbone."""

from __future__ import annotations

import numpy as np
import torch

from stackgrasp.benchmarks.timing import Latency, time_call
from stackgrasp.models import count_parameters
from stackgrasp.models.grasp.detector import GraspDetector
from stackgrasp.models.grasp.inference import preprocess


@torch.no_grad()
def measure_grasp_latency(model: GraspDetector, name: str, source_hw: tuple[int, int] | None = None,
                          repeats: int = 20, seed: int = 0) -> Latency:
    """Median per-image times (batch 1) of each step on a random source image."""
    model.eval()
    cfg = model.config
    h, w = source_hw or (cfg.input_size, cfg.input_size)
    image = np.random.default_rng(seed).random((h, w, cfg.in_channels), dtype=np.float32)
    x = preprocess(image, model)[0][None]
    raw = model.raw_forward(x)
    pre = time_call("preprocess", lambda: preprocess(image, model), repeats)
    fwd = time_call("forward", lambda: model.raw_forward(x), repeats)

    def decode():
        offsets, logits, quality = model.head.flatten(raw)
        return model.postprocess(offsets, logits, model.anchors_for(raw), quality)

    dec = time_call("decode+nms", decode, repeats)
    xn = (x - model.pixel_mean) / model.pixel_std
    bb = time_call("backbone", lambda: model.backbone(xn), repeats)
    return Latency(name, cfg.input_size, count_parameters(model), 1e3 * pre.median, 1e3 * fwd.median, 1e3 * dec.median, 1e3 * bb.median)
