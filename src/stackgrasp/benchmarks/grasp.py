"""Per-image latency of the grasp detector: preprocess / forward / decode+NMS, vs the bare backbone."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from stackgrasp.benchmarks.timing import time_call
from stackgrasp.models.grasp.detector import GraspDetector
from stackgrasp.models.grasp.inference import preprocess


@dataclass
class GraspLatency:
    name: str
    input_size: int
    parameters: int
    preprocess_ms: float
    forward_ms: float
    decode_nms_ms: float
    backbone_ms: float

    @property
    def total_ms(self) -> float:
        return self.preprocess_ms + self.forward_ms + self.decode_nms_ms

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "input_size": self.input_size,
            "parameters": self.parameters,
            "preprocess_ms": self.preprocess_ms,
            "forward_ms": self.forward_ms,
            "decode_nms_ms": self.decode_nms_ms,
            "total_ms": self.total_ms,
            "backbone_forward_ms": self.backbone_ms,
            "total_over_backbone": self.total_ms / self.backbone_ms,
        }


@torch.no_grad()
def measure_grasp_latency(model: GraspDetector, name: str, source_hw: tuple[int, int] | None = None,
                          repeats: int = 20, seed: int = 0) -> GraspLatency:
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
        offsets, logits = model.head.flatten(raw)
        return model.postprocess(offsets, logits, model.anchors_for(raw))

    dec = time_call("decode+nms", decode, repeats)
    xn = (x - model.pixel_mean) / model.pixel_std
    bb = time_call("backbone", lambda: model.backbone(xn), repeats)
    params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return GraspLatency(name, cfg.input_size, params, 1e3 * pre.median, 1e3 * fwd.median, 1e3 * dec.median, 1e3 * bb.median)


def latency_table(rows: list[GraspLatency]) -> str:
    head = ("model", "input", "params", "preprocess", "forward", "decode+NMS", "total ms", "backbone ms", "total/backbone")
    body = [
        (r.name, str(r.input_size), f"{r.parameters / 1e6:.1f}M", f"{r.preprocess_ms:.2f}", f"{r.forward_ms:.1f}",
         f"{r.decode_nms_ms:.2f}", f"{r.total_ms:.1f}", f"{r.backbone_ms:.1f}", f"{r.total_ms / r.backbone_ms:.2f}")
        for r in rows
    ]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(len(head))]
    fmt = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    return "\n".join([fmt(head), "-" * len(fmt(head)), *(fmt(b) for b in body)])
