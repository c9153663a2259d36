"""Per-step cost of the two-stage pipeline, against the bare forward passes of its two models.

On each frame the whole pipeline runs ``repeats`` times (after one untimed warm-up run on the
first frame) and its own ``timings_ms`` are collected: stage 1 (letterbox + forward + decode/NMS),
crop, stage 2 (forward + decode/NMS + mapping back + target filter), depth + 3D (depth rule,
poses, collision check), total. In the same run, interleaved, the bare forwards
(``raw_forward``: backbone + head, no pre- or post-processing) of the detector on the frame's
letterboxed input and of the grasp model on that frame's crop are timed. Figures are medians
over all timed runs of frames that have a target; the ratio
``total / (stage-1 forward + stage-2 forward)`` is the pipeline's overhead (goal <= 1.15).

Frames: simulated stacked piles made in-process (:func:`simulated_frames`), or the first
frames of a simulated dataset folder (:func:`dataset_frames`).
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np
import torch

from stackgrasp.errors import MissingFileError, StackgraspError
from stackgrasp.models.detection.inference import preprocess as detector_preprocess
from stackgrasp.pipeline import GraspPipeline
from stackgrasp.pipeline.io import Frame, read_depth_image
from stackgrasp.pipeline.models import MODELS_DIR, resolve_weights

__all__ = ["PipelineBenchmark", "bench_grasp_weights", "dataset_frames", "run_pipeline_benchmark", "simulated_frames"]

STEP_NAMES = ("stage1", "crop", "stage2", "depth_3d", "total")
FALLBACK_GRASP = "cornell-rgd.pt"


def bench_grasp_weights(path: str | PathLike[str] | None) -> tuple[Path, str | None]:
    """The grasp checkpoint to time: ``path``, else the pipeline's default, else ``models/cornell-rgd.pt``
    (same architecture family; the note says so). Returns ``(path, note or None)``."""
    if path is not None:
        return resolve_weights(path, "grasp"), None
    try:
        return resolve_weights(None, "grasp"), None
    except MissingFileError:
        fallback = MODELS_DIR / FALLBACK_GRASP
        if not fallback.is_file():
            raise
        return fallback, f"the default grasp model is missing: timing {fallback.name} instead"


def simulated_frames(n: int, seed: int = 0, objects: tuple[int, int] = (3, 5)) -> list[Frame]:
    """``n`` stacked piles of ``objects[0] .. objects[1]`` objects, simulated in-process (scene ``i`` of ``seed``)."""
    from stackgrasp.simulation import simulate_scene
    from stackgrasp.simulation.camera import CameraIntrinsics

    if n < 1:
        raise StackgraspError(f"need at least 1 frame, got {n}")
    lo, hi = objects
    out = []
    for i in range(n):
        scene = simulate_scene(i, seed=seed, kind="stacked", n_objects=lo + i % (hi - lo + 1))
        cam = scene.record["camera"]
        out.append(Frame(scene.rgb, scene.depth, CameraIntrinsics.from_dict(cam["intrinsics"]), np.array(cam["T_world_cam"])))
    return out


def dataset_frames(root: str | PathLike[str], n: int) -> list[Frame]:
    """The first ``n`` frames (by scene id) of a simulated dataset folder (images/, depth/, scenes/)."""
    from stackgrasp.data.detection import read_rgb
    from stackgrasp.simulation.camera import CameraIntrinsics

    root = Path(root)
    records = sorted((root / "scenes").glob("*.json"))[:n]
    if not records:
        raise MissingFileError(f"{root}: no scenes/*.json records (not a simulated dataset?)")
    out = []
    for path in records:
        rec = json.loads(path.read_text())
        files, cam = rec["files"], rec["camera"]
        out.append(Frame(read_rgb(root / files["image"]), read_depth_image(root / files["depth"]),
                         CameraIntrinsics.from_dict(cam["intrinsics"]), np.array(cam["T_world_cam"])))
    return out


@dataclass
class PipelineBenchmark:
    """Median per-step times (ms) of the pipeline and of its models' bare forwards."""

    frames: int
    frames_with_target: int
    repeats: int
    threads: int
    steps_ms: dict[str, float]
    stage1_forward_ms: float
    stage2_forward_ms: float
    notes: list[str] = field(default_factory=list)

    @property
    def forwards_ms(self) -> float:
        return self.stage1_forward_ms + self.stage2_forward_ms

    @property
    def ratio(self) -> float:
        """Pipeline total / (stage-1 forward + stage-2 forward)."""
        return self.steps_ms["total"] / self.forwards_ms

    def table(self) -> str:
        total = self.steps_ms["total"]
        rows = [(k, self.steps_ms[k], 100.0 * self.steps_ms[k] / total) for k in STEP_NAMES]
        head = f"{'step':<18} {'median ms':>10} {'% of total':>11}"
        lines = [head, "-" * len(head)]
        lines += [f"{name:<18} {ms:>10.2f} {share:>11.1f}" for name, ms, share in rows]
        lines += ["-" * len(head),
                  f"{'stage-1 forward':<18} {self.stage1_forward_ms:>10.2f}",
                  f"{'stage-2 forward':<18} {self.stage2_forward_ms:>10.2f}",
                  f"{'sum of forwards':<18} {self.forwards_ms:>10.2f}",
                  f"total / forwards = {self.ratio:.3f} (goal <= 1.15)",
                  f"torch threads = {self.threads}; {self.frames_with_target} of {self.frames} frames with a target, "
                  f"{self.repeats} runs each; batch 1, fp32"]
        return "\n".join(lines + self.notes)

    def to_json(self) -> dict:
        return {
            "frames": self.frames,
            "frames_with_target": self.frames_with_target,
            "repeats": self.repeats,
            "threads": self.threads,
            "steps_ms": dict(self.steps_ms),
            "stage1_forward_ms": self.stage1_forward_ms,
            "stage2_forward_ms": self.stage2_forward_ms,
            "forwards_ms": self.forwards_ms,
            "total_over_forwards": self.ratio,
            "notes": list(self.notes),
        }


def _ms(fn) -> float:
    t = time.perf_counter()
    fn()
    return 1e3 * (time.perf_counter() - t)


def run_pipeline_benchmark(pipe: GraspPipeline, frames: list[Frame], repeats: int = 3) -> PipelineBenchmark:
    """Time ``pipe`` and its two bare forwards on ``frames`` (module docstring)."""
    if pipe.detector is None:
        raise StackgraspError("bench pipeline needs a pipeline with a detector")
    if repeats < 1:
        raise StackgraspError(f"repeats must be at least 1, got {repeats}")
    det, grasp = pipe.detector, pipe.grasp_model
    f0 = frames[0]
    pipe(f0.rgb, f0.depth, f0.intrinsics, f0.T_base_cam)  # warm-up: first-call allocations, lazy imports
    steps: dict[str, list[float]] = {k: [] for k in STEP_NAMES}
    fwd1: list[float] = []
    fwd2: list[float] = []
    with_target = 0
    for f in frames:
        x1 = detector_preprocess(f.rgb, det.config.input_size)[0][None].to(pipe.device)
        x2 = None
        for _ in range(repeats):  # pipeline and forwards interleaved: they share the machine's state
            res = pipe(f.rgb, f.depth, f.intrinsics, f.T_base_cam)
            if res.crop is None:
                break
            if x2 is None:
                x2 = torch.from_numpy(np.ascontiguousarray(res.crop.image.transpose(2, 0, 1)))[None].to(pipe.device)
            for k in STEP_NAMES:
                steps[k].append(res.timings_ms[k])
            with torch.no_grad():
                fwd1.append(_ms(lambda: det.raw_forward(x1)))
                fwd2.append(_ms(lambda: grasp.raw_forward(x2)))
        with_target += x2 is not None
    if not with_target:
        raise StackgraspError(f"no target was detected in any of the {len(frames)} frames: nothing to time")
    med = {k: statistics.median(v) for k, v in steps.items()}
    return PipelineBenchmark(len(frames), with_target, repeats, torch.get_num_threads(), med,
                             statistics.median(fwd1), statistics.median(fwd2))
