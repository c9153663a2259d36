"""Eager PyTorch against ONNX Runtime, in the same run: both stages' networks and the whole pipeline.

Two pipelines are loaded from the same checkpoints, one per backend
(:func:`~stackgrasp.pipeline.load_pipeline` ``backend=``). On each frame, ``repeats`` times and
interleaved (torch, then ONNX Runtime, so both see the machine in the same state), three things
are timed per backend: the stage-1 network on the frame's letterboxed input, the stage-2 network
on the frame's target crop, and the whole pipeline call. Figures are medians; a ratio is the
eager time over the ONNX Runtime time (> 1: ONNX Runtime is faster).

Agreement, on the same inputs: the largest absolute difference of the raw network outputs,
and how many decoded top-1 results are the same (stage 1: the best box and class; stage 2: the
best rectangle; pipeline: the target and its first grasp; equal within 1e-3 px). With a Cornell
folder, the stage-2 network is also compared on its real crops.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from os import PathLike
from typing import Any

import numpy as np
import torch

from stackgrasp.errors import StackgraspError
from stackgrasp.models.detection.inference import preprocess as detector_preprocess
from stackgrasp.pipeline import GraspPipeline
from stackgrasp.pipeline.io import Frame

__all__ = ["BackendsBenchmark", "compare_networks", "cornell_inputs", "run_backends_benchmark", "top1_box", "top1_grasp"]

TOP1_ATOL_PX = 1e-3


def top1_box(det: dict[str, Any]) -> np.ndarray | None:
    """``(6,)`` the best detection's box and label, or ``None``."""
    if len(det["scores"]) == 0:
        return None
    return np.r_[np.asarray(det["boxes"][0], dtype=np.float64).reshape(5), float(det["labels"][0])]


def top1_grasp(det: dict[str, Any]) -> np.ndarray | None:
    """``(5,)`` the best grasp rectangle, or ``None``."""
    if len(det["scores"]) == 0:
        return None
    return np.asarray(det["grasps"][0], dtype=np.float64).reshape(5)


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return bool(np.allclose(a, b, atol=TOP1_ATOL_PX))


def _max_diff(a: Any, b: Any) -> float:
    a = a if isinstance(a, (list, tuple)) else [a]
    b = b if isinstance(b, (list, tuple)) else [b]
    return max(float((u.float() - v.float()).abs().max()) for u, v in zip(a, b))


def _ms(fn) -> float:
    t = time.perf_counter()
    fn()
    return 1e3 * (time.perf_counter() - t)


def cornell_inputs(root: str | PathLike[str], model: torch.nn.Module, n: int) -> list[torch.Tensor]:
    """The first ``n`` validation images of a Cornell-layout folder as ``model``'s input ``(C, S, S)``
    (its channels, input size and crop; no augmentation). A folder without depth tiffs is taken as
    Chu et al.'s R,G,D pngs (depth in the blue channel), the layout every ``rgd`` model takes."""
    from pathlib import Path

    from stackgrasp.data.cornell import CornellDataConfig, CornellGraspDataset, load_cornell_splits

    try:
        _, val = load_cornell_splits(CornellDataConfig(root=str(root)))
    except (OSError, ValueError) as err:
        raise StackgraspError(f"--cornell {root}: {err}") from None
    if not val:
        raise StackgraspError(f"--cornell {root}: no Cornell images found")
    c = model.config
    in_blue = c.depth_in_blue or (c.channels == "rgd" and not any(Path(root).rglob("*d.tiff")))
    ds = CornellGraspDataset(val[:n], c.channels, in_blue, c.crop_size, c.input_size)
    return [ds[i][0] for i in range(len(ds))]


@dataclass
class BackendsBenchmark:
    """Median times (ms) per backend and the agreement counts (module docstring)."""

    frames: int
    repeats: int
    threads: int
    ms: dict[str, dict[str, float]]  # backend -> stage1 / stage2 / pipeline
    agreement: dict[str, dict[str, float]]  # what -> inputs, top1_agree, max_abs_diff
    notes: list[str] = field(default_factory=list)

    def ratio(self, what: str) -> float:
        """Eager time over ONNX Runtime time of ``stage1``, ``stage2`` or ``pipeline``."""
        return self.ms["torch"][what] / self.ms["onnxruntime"][what]

    def table(self) -> str:
        head = f"{'':<18} {'torch ms':>9} {'onnxruntime ms':>15} {'torch / ort':>12}"
        lines = [head, "-" * len(head)]
        for what, name in (("stage1", "stage-1 network"), ("stage2", "stage-2 network"), ("pipeline", "whole pipeline")):
            lines.append(f"{name:<18} {self.ms['torch'][what]:>9.2f} {self.ms['onnxruntime'][what]:>15.2f} {self.ratio(what):>12.2f}")
        lines.append("-" * len(head))
        for what, a in self.agreement.items():
            diff = f", max |raw diff| {a['max_abs_diff']:.2e}" if "max_abs_diff" in a else ""
            lines.append(f"{what:<26} top-1 agree {int(a['top1_agree'])}/{int(a['inputs'])}{diff}")
        lines.append(f"threads = {self.threads}; {self.frames} frames, {self.repeats} runs each; batch 1, fp32")
        return "\n".join(lines + self.notes)

    def to_json(self) -> dict[str, Any]:
        return {"frames": self.frames, "repeats": self.repeats, "threads": self.threads, "ms": self.ms,
                "ratios": {w: self.ratio(w) for w in ("stage1", "stage2", "pipeline")},
                "agreement": self.agreement, "notes": list(self.notes)}


def run_backends_benchmark(eager: GraspPipeline, ort: GraspPipeline, frames: list[Frame], repeats: int = 3,
                           cornell: list[torch.Tensor] | None = None) -> BackendsBenchmark:
    """Time and compare the two pipelines (module docstring); ``cornell``: extra stage-2 inputs ``(C, S, S)``."""
    if eager.detector is None or ort.detector is None:
        raise StackgraspError("bench backends needs pipelines with a detector")
    if repeats < 1:
        raise StackgraspError(f"repeats must be at least 1, got {repeats}")
    pipes = {"torch": eager, "onnxruntime": ort}
    times: dict[str, dict[str, list[float]]] = {b: {"stage1": [], "stage2": [], "pipeline": []} for b in pipes}
    agree = {w: {"inputs": 0, "top1_agree": 0, "max_abs_diff": 0.0} for w in ("stage 1 (frames)", "stage 2 (crops)")}
    agree["pipeline (frames)"] = {"inputs": 0, "top1_agree": 0}
    f0 = frames[0]
    for p in pipes.values():
        p(f0.rgb, f0.depth, f0.intrinsics, f0.T_base_cam)  # warm-up
    with torch.no_grad():
        for f in frames:
            x1 = detector_preprocess(f.rgb, eager.detector.config.input_size)[0][None]
            res = {b: p(f.rgb, f.depth, f.intrinsics, f.T_base_cam) for b, p in pipes.items()}
            a, b = res["torch"], res["onnxruntime"]
            same = a.target == b.target and _same(None if not a.grasps else a.grasps[0].rect_px,
                                                   None if not b.grasps else b.grasps[0].rect_px)
            _count(agree["pipeline (frames)"], same)
            _compare(agree["stage 1 (frames)"], eager.detector, ort.detector, x1, top1_box)
            x2 = None
            if a.crop is not None:
                x2 = torch.from_numpy(np.ascontiguousarray(a.crop.image.transpose(2, 0, 1)))[None]
                _compare(agree["stage 2 (crops)"], eager.grasp_model, ort.grasp_model, x2, top1_grasp)
            for _ in range(repeats):
                for name, p in pipes.items():
                    times[name]["pipeline"].append(_ms(lambda: p(f.rgb, f.depth, f.intrinsics, f.T_base_cam)))
                    times[name]["stage1"].append(_ms(lambda: p.detector.raw_forward(x1)))
                    if x2 is not None:
                        times[name]["stage2"].append(_ms(lambda: p.grasp_model.raw_forward(x2)))
    if cornell:
        agree["stage 2 (Cornell crops)"] = compare_networks(eager.grasp_model, ort.grasp_model, cornell, top1_grasp)
    if not times["torch"]["stage2"]:
        raise StackgraspError(f"no target was detected in any of the {len(frames)} frames: stage 2 was not timed")
    med = {b: {k: statistics.median(v) for k, v in t.items()} for b, t in times.items()}
    return BackendsBenchmark(len(frames), repeats, torch.get_num_threads(), med, agree)


def _count(row: dict[str, float], same: bool) -> None:
    row["inputs"] += 1
    row["top1_agree"] += bool(same)


def _compare(row: dict[str, float], eager: torch.nn.Module, ort: torch.nn.Module, x: torch.Tensor, top1) -> None:
    row["max_abs_diff"] = max(row["max_abs_diff"], _max_diff(eager.raw_forward(x), ort.raw_forward(x)))
    _count(row, _same(top1(_numpy(eager(x)[0])), top1(_numpy(ort(x)[0]))))


@torch.no_grad()
def compare_networks(eager: torch.nn.Module, ort: torch.nn.Module, inputs: list[torch.Tensor], top1) -> dict[str, float]:
    """``inputs``, ``top1_agree`` and ``max_abs_diff`` of a model in PyTorch and the same model on ONNX Runtime
    (:func:`~stackgrasp.models.onnx.use_onnxruntime`) over ``inputs`` ``(C, S, S)``; ``top1`` is
    :func:`top1_box` or :func:`top1_grasp`."""
    row = {"inputs": 0, "top1_agree": 0, "max_abs_diff": 0.0}
    for x in inputs:
        _compare(row, eager, ort, x[None].float(), top1)
    return row


def _numpy(det: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in det.items()}
