"""Benchmark of rotated IoU and NMS: exact (shapely) vs fast (vectorised torch) path."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from stackgrasp.benchmarks.timing import Timing, time_call
from stackgrasp.geometry import rbox_iou, rbox_iou_fast, rbox_nms


def random_boxes(n: int, seed: int = 0, image_size: float = 416.0) -> np.ndarray:
    """``(n, 5)`` boxes spread over an ``image_size`` square, sides 5-80 px, any angle."""
    rng = np.random.default_rng(seed)
    return np.c_[
        rng.uniform(0, image_size, (n, 2)), rng.uniform(5, 80, (n, 2)), rng.uniform(0, 180, n)
    ]


def detection_like_boxes(n: int, seed: int = 0) -> np.ndarray:
    """``(n, 5)`` boxes clustered around 20 objects, as a detector's raw output before NMS."""
    rng = np.random.default_rng(seed)
    objects = random_boxes(20, seed + 1)
    pick = rng.integers(0, 20, n)
    jitter = np.c_[rng.normal(0, 3, (n, 2)), rng.normal(0, 4, (n, 2)), rng.normal(0, 8, n)]
    out = objects[pick] + jitter
    out[:, 2:4] = np.abs(out[:, 2:4]) + 1
    return out


@dataclass
class GeometryBenchmark:
    iou_exact: Timing
    iou_fast: Timing
    nms_exact: Timing
    nms_fast: Timing
    max_abs_iou_diff: float
    same_nms: bool
    threads: int
    n_iou: int
    n_nms: int

    def to_json(self) -> dict:
        return {
            "threads": self.threads,
            "iou": {
                "boxes": [self.n_iou, self.n_iou],
                "exact_ms": 1e3 * self.iou_exact.median,
                "fast_ms": 1e3 * self.iou_fast.median,
                "speedup": self.iou_exact.median / self.iou_fast.median,
                "max_abs_diff": self.max_abs_iou_diff,
            },
            "nms": {
                "boxes": self.n_nms,
                "exact_ms": 1e3 * self.nms_exact.median,
                "fast_ms": 1e3 * self.nms_fast.median,
                "speedup": self.nms_exact.median / self.nms_fast.median,
                "same_kept": self.same_nms,
            },
        }

    def table(self) -> str:
        j = self.to_json()
        rows = [
            ("operation", "exact (shapely) ms", "fast (torch) ms", "exact / fast"),
            (
                f"rbox_iou {self.n_iou}x{self.n_iou}",
                f"{j['iou']['exact_ms']:.1f}",
                f"{j['iou']['fast_ms']:.1f}",
                f"{j['iou']['speedup']:.2f}x",
            ),
            (
                f"rbox_nms {self.n_nms}",
                f"{j['nms']['exact_ms']:.1f}",
                f"{j['nms']['fast_ms']:.1f}",
                f"{j['nms']['speedup']:.2f}x",
            ),
        ]
        widths = [max(len(r[i]) for r in rows) for i in range(4)]
        lines = ["  ".join(c.rjust(w) if k else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths))) for r in rows]
        lines.insert(1, "-" * len(lines[0]))
        lines.append(
            f"max |exact - fast| IoU = {self.max_abs_iou_diff:.2e}; same NMS result: {self.same_nms}; "
            f"torch threads = {self.threads} (median of the timed runs)"
        )
        return "\n".join(lines)


def run_geometry_benchmark(n_iou: int = 1000, n_nms: int = 1000, repeats: int = 5, seed: int = 0) -> GeometryBenchmark:
    """Time :func:`rbox_iou` vs :func:`rbox_iou_fast` on ``n_iou x n_iou`` random boxes and
    :func:`rbox_nms` (exact vs fast IoU) on ``n_nms`` detection-like boxes."""
    a = random_boxes(n_iou, seed)
    b = random_boxes(n_iou, seed + 100)
    d = detection_like_boxes(n_nms, seed)
    s = np.random.default_rng(seed).random(n_nms)
    iou_e = time_call("iou exact", lambda: rbox_iou(a, b), repeats)
    iou_f = time_call("iou fast", lambda: rbox_iou_fast(a, b), repeats)
    nms_e = time_call("nms exact", lambda: rbox_nms(d, s, 0.5, exact=True), repeats)
    nms_f = time_call("nms fast", lambda: rbox_nms(d, s, 0.5, exact=False), repeats)
    diff = float(np.abs(rbox_iou(a, b) - rbox_iou_fast(a, b)).max())
    same = rbox_nms(d, s, 0.5, exact=True).tolist() == rbox_nms(d, s, 0.5, exact=False).tolist()
    return GeometryBenchmark(iou_e, iou_f, nms_e, nms_f, diff, same, torch.get_num_threads(), n_iou, n_nms)
