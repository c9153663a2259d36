"""Grasp detector timings: per-image latency (preprocess / forward / decode+NMS, vs the bare
backbone) and the time of a training step in fp32 and under bf16 autocast."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from stackgrasp.benchmarks.timing import Latency, time_call
from stackgrasp.models import count_parameters
from stackgrasp.models.grasp.detector import GraspDetector, GraspModelConfig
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


@dataclass
class TrainStepTiming:
    """Median time of one training step (forward + loss + backward + optimiser step)."""

    name: str
    amp: str  # "off" (fp32) or "bf16" autocast
    batch_size: int
    step_ms: float

    @property
    def images_per_second(self) -> float:
        return self.batch_size / (self.step_ms / 1e3)

    def to_json(self) -> dict:
        return {"name": self.name, "amp": self.amp, "batch_size": self.batch_size, "step_ms": self.step_ms,
                "images_per_second": self.images_per_second}


def random_grasp_batch(cfg: GraspModelConfig, batch_size: int, grasps_per_image: int = 5, seed: int = 0) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Images ``(B, C, S, S)`` in ``[0, 1]`` and per image ``(n, 5)`` grasps inside the image (px, deg)."""
    g = torch.Generator().manual_seed(seed)
    s = cfg.input_size
    images = torch.rand(batch_size, cfg.in_channels, s, s, generator=g)
    lo = torch.tensor([0.25 * s, 0.25 * s, 10.0, 5.0, 0.0])
    span = torch.tensor([0.5 * s, 0.5 * s, 40.0, 20.0, 180.0])
    targets = [lo + span * torch.rand(grasps_per_image, 5, generator=g) for _ in range(batch_size)]
    return images, targets


def measure_train_step(model: GraspDetector, name: str, batch_size: int = 16, amp_modes: tuple[str, ...] = ("off", "bf16"),
                       repeats: int = 3, seed: int = 0) -> list[TrainStepTiming]:
    """Time a training step of a copy of ``model`` (AdamW) under each autocast mode, on one random batch."""
    images, targets = random_grasp_batch(model.config, batch_size, seed=seed)
    rows = []
    for mode in amp_modes:
        if mode not in ("off", "bf16"):
            raise ValueError(f"amp mode must be off or bf16, got {mode!r}")
        m = copy.deepcopy(model).train()
        opt = torch.optim.AdamW(m.parameters(), lr=1e-4)

        def step() -> None:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"):
                loss = m(images, targets)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        t = time_call(f"train-{mode}", step, repeats)
        rows.append(TrainStepTiming(name, mode, batch_size, 1e3 * t.median))
    return rows
