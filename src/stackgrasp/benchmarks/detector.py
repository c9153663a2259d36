"""Per-image latency of the stage-1 detector: letterbox / forward / decode+NMS, vs the bare backbone."""

from __future__ import annotations

import numpy as np
import torch

from stackgrasp.benchmarks.timing import Latency, time_call
from stackgrasp.models.detection.inference import preprocess
from stackgrasp.models import count_parameters
from stackgrasp.models.detection.yolo import YOLOv3


@torch.no_grad()
def measure_detector_latency(model: YOLOv3, name: str, image: np.ndarray | None = None,
                             source_hw: tuple[int, int] = (480, 640), repeats: int = 20, seed: int = 0) -> Latency:
    """Median per-image times (batch 1, CPU, fp32) of each step.

    ``image``: an ``(H, W, 3)`` uint8 RGB frame to run on (a scene gives a realistic NMS load for
    a trained model); default a random ``source_hw`` frame. Decoding uses the model's own
    ``conf_threshold`` (the deployment setting, not the low AP-scoring one).
    """
    model.eval()
    size = model.config.input_size
    if image is None:
        image = np.random.default_rng(seed).integers(0, 256, (*source_hw, 3), dtype=np.uint8)
    x = preprocess(image, size)[0][None]
    raw = model.raw_forward(x)
    pre = time_call("preprocess", lambda: preprocess(image, size), repeats)
    fwd = time_call("forward", lambda: model.raw_forward(x), repeats)
    grid = model.grid_for(raw)
    dec = time_call("decode+nms", lambda: model.postprocess(model.box_coder.flatten(raw), grid), repeats)
    bb = time_call("backbone", lambda: model.backbone(x), repeats)
    return Latency(name, size, count_parameters(model), 1e3 * pre.median, 1e3 * fwd.median, 1e3 * dec.median,
                   1e3 * bb.median)
