"""Small timing helpers shared by the benchmarks."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class Timing:
    """Wall-clock timings of repeated calls, in seconds."""

    name: str
    runs: list[float]

    @property
    def median(self) -> float:
        return statistics.median(self.runs)

    @property
    def best(self) -> float:
        return min(self.runs)


def time_call(name: str, fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> Timing:
    """Call ``fn`` ``warmup`` times untimed, then ``repeats`` times timed with ``perf_counter``."""
    for _ in range(warmup):
        fn()
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return Timing(name, runs)


@dataclass
class Latency:
    """Median per-image times (ms, batch 1) of one model's inference steps."""

    name: str
    input_size: int
    parameters: int
    preprocess_ms: float
    forward_ms: float
    decode_nms_ms: float
    backbone_ms: float

    @property
    def total_ms(self) -> float:
        """preprocess + forward + decode/NMS."""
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
            "total_over_forward": self.total_ms / self.forward_ms,
            "total_over_backbone": self.total_ms / self.backbone_ms,
        }


def latency_table(rows: list[Latency]) -> str:
    """A text table of :class:`Latency` rows with the ratios total / forward and total / backbone."""
    head = ("model", "input", "params", "preprocess", "forward", "decode+NMS", "total ms", "backbone ms",
            "total/forward", "total/backbone")
    body = [
        (r.name, str(r.input_size), f"{r.parameters / 1e6:.1f}M", f"{r.preprocess_ms:.2f}", f"{r.forward_ms:.1f}",
         f"{r.decode_nms_ms:.2f}", f"{r.total_ms:.1f}", f"{r.backbone_ms:.1f}", f"{r.total_ms / r.forward_ms:.2f}",
         f"{r.total_ms / r.backbone_ms:.2f}")
        for r in rows
    ]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(len(head))]
    fmt = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    return "\n".join([fmt(head), "-" * len(fmt(head)), *(fmt(b) for b in body)])
