"""Benchmark of rotated IoU and NMS: exact (shapely) vs fast (vectorised NumPy) path.

Rows: :func:`rbox_iou` vs :func:`rbox_iou_fast` on ``N x N`` random boxes, and
:func:`rbox_nms` with ``exact=True`` (the whole shapely IoU matrix, then the greedy loop) vs
the default path on detection-like clusters of a few sizes (100 is what the grasp stage
passes to NMS). The fast column is timed once per torch thread count asked for; the exact
column does not depend on it (shapely is single-threaded) and is timed once. Every NMS row
also checks that both paths keep the same boxes in the same order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
class GeometryRow:
    """One operation: the exact timing and the fast one per torch thread count."""

    operation: str
    boxes: str
    exact: Timing
    fast: dict[int, Timing]
    same_kept: bool | None = None  # NMS rows: exact and fast keep the same boxes in the same order

    def to_json(self) -> dict:
        out = {
            "operation": self.operation,
            "boxes": self.boxes,
            "exact_ms": 1e3 * self.exact.median,
            "fast_ms": {str(k): 1e3 * t.median for k, t in self.fast.items()},
            "speedup": {str(k): self.exact.median / t.median for k, t in self.fast.items()},
        }
        if self.same_kept is not None:
            out["same_kept"] = self.same_kept
        return out


@dataclass
class GeometryBenchmark:
    rows: list[GeometryRow]
    max_abs_iou_diff: float
    threads: tuple[int, ...]
    repeats: int
    notes: list[str] = field(default_factory=list)

    @property
    def same_nms(self) -> bool:
        return all(r.same_kept for r in self.rows if r.same_kept is not None)

    def to_json(self) -> dict:
        return {
            "threads": list(self.threads),
            "repeats": self.repeats,
            "rows": [r.to_json() for r in self.rows],
            "max_abs_iou_diff": self.max_abs_iou_diff,
            "same_nms": self.same_nms,
        }

    def table(self) -> str:
        t0 = self.threads[0]
        head = ["operation", "boxes", "exact (shapely) ms"]
        head += [f"fast {k} thr ms" for k in self.threads] + [f"exact / fast ({t0} thr)", "same kept"]
        rows = [head]
        for r in self.rows:
            rows.append(
                [r.operation, r.boxes, f"{1e3 * r.exact.median:.1f}"]
                + [f"{1e3 * r.fast[k].median:.2f}" for k in self.threads]
                + [f"{r.exact.median / r.fast[t0].median:.1f}x", "" if r.same_kept is None else str(r.same_kept)]
            )
        widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
        lines = ["  ".join(c.ljust(w) if k < 2 else c.rjust(w) for k, (c, w) in enumerate(zip(row, widths))) for row in rows]
        lines.insert(1, "-" * len(lines[0]))
        lines.append(
            f"max |exact - fast| IoU = {self.max_abs_iou_diff:.2e}; same NMS result: {self.same_nms}; "
            f"medians of {self.repeats} runs; fast = NumPy kernel (torch threads only touch conversions)"
        )
        lines += self.notes
        return "\n".join(lines)


def _with_threads(n: int, fn):
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        return fn()
    finally:
        torch.set_num_threads(previous)


def run_geometry_benchmark(
    n_iou: int = 1000,
    n_nms: int = 1000,
    repeats: int = 5,
    seed: int = 0,
    nms_sizes: tuple[int, ...] | None = None,
    threads: tuple[int, ...] = (1, 2),
    iou_threshold: float = 0.5,
) -> GeometryBenchmark:
    """Time :func:`rbox_iou` vs :func:`rbox_iou_fast` on ``n_iou x n_iou`` random boxes and
    :func:`rbox_nms` (exact vs fast) on detection-like boxes of each of ``nms_sizes``
    (default: 100 and ``n_nms``), the fast paths under each torch thread count of ``threads``."""
    sizes = nms_sizes if nms_sizes is not None else tuple(sorted({100, n_nms}))
    threads = tuple(threads) or (torch.get_num_threads(),)
    a = random_boxes(n_iou, seed)
    b = random_boxes(n_iou, seed + 100)
    rows = [
        GeometryRow(
            "rbox_iou",
            f"{n_iou}x{n_iou}",
            time_call("iou exact", lambda: rbox_iou(a, b), repeats),
            {k: _with_threads(k, lambda: time_call("iou fast", lambda: rbox_iou_fast(a, b), repeats)) for k in threads},
        )
    ]
    diff = float(np.abs(rbox_iou(a, b) - rbox_iou_fast(a, b)).max()) if n_iou else 0.0
    for n in sizes:
        d = detection_like_boxes(n, seed)
        s = np.random.default_rng(seed).random(n)
        exact = time_call("nms exact", lambda: rbox_nms(d, s, iou_threshold, exact=True), repeats)
        fast = {k: _with_threads(k, lambda: time_call("nms fast", lambda: rbox_nms(d, s, iou_threshold), repeats)) for k in threads}
        same = rbox_nms(d, s, iou_threshold, exact=True).tolist() == rbox_nms(d, s, iou_threshold).tolist()
        rows.append(GeometryRow("rbox_nms", str(n), exact, fast, same))
    notes = [f"NMS: detection-like clusters around 20 objects, IoU threshold {iou_threshold}"]
    return GeometryBenchmark(rows, diff, threads, repeats, notes)
