"""Oracle perception: the simulator's truth in place of a stage, to see where the losses come from.

Both oracles have the pipeline's call signature, so the loop runs them like the pipeline. They
are for measurement only (``bench sim --perception``); the demo and ``--perception models``
never use them (DESIGN.md 8).

* :class:`OracleDetection` (``oracle-detection``): stage 1 replaced by the true top-layer
  objects of the frame (:func:`oracle_detections`); stage 2 and the 3D steps are the pipeline's.
* :class:`OracleGrasps` (``oracle``): also the grasps: the target's grasps that the simulated
  gripper validated in the current state, lifted to 3D by the pipeline
  (:meth:`~stackgrasp.pipeline.GraspPipeline.lift_grasps`, so the depth rule and the
  collision-aware order still apply).

Oracle detections. Every labelled object of the last capture with a visible box that is top
layer, scored by its visible pixels over the largest visible count (1 for the most visible; its
box is the visible mask's), best first, ties by body id. When no object is top layer (e.g. two
objects each covering a corner of the other), the single most visible object is taken, so the
loop does not stop on a pile the truth says is still there. ``OracleGrasps`` then takes as target
the first object in that order that has validated grasps, keeping the cell's order of its
grasps (scores 1 down to 0.5 in that order).

Early stop. With the collision-aware choice off the pipeline keeps the cell's order, so the
executed (best) grasp is the cell's first one: the first successful trial that touched no
other object, when there is one. ``OracleGrasps`` then asks the cell to stop trying at that
first clean success (``validated_grasps(body, max_clean=1)``: the same candidates, tried in the
same order, so the same first grasp) and, should the pipeline drop that grasp (no valid depth),
asks again for the full list. The best grasp is the full run's either way; the result holds
fewer of the lower-ranked ones (``n_grasps`` in the rows). With the collision-aware choice on
(which reorders by the depth image) every candidate is tried.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from stackgrasp.errors import StackgraspError
from stackgrasp.loop.referee import TruthLabelLike
from stackgrasp.pipeline import GraspPipeline, PipelineResult
from stackgrasp.pipeline.pipeline import target_order

__all__ = ["PERCEPTIONS", "OracleDetection", "OracleGrasps", "oracle_detections", "perception_for"]


PERCEPTIONS = ("models", "oracle-detection", "oracle")
"""Perception modes: the learned pipeline, or the truth for stage 1, or for both stages."""


class _Truth(Protocol):
    def frame_truth(self) -> Sequence[TruthLabelLike]: ...


class _ValidatingCell(_Truth, Protocol):
    def validated_grasps(self, body: int, *, max_clean: int | None = None) -> np.ndarray: ...


def _visible(t: Any) -> float:
    v = getattr(t, "visible_pixels", None)
    return float(v) if v is not None else float(t.rbox[2] * t.rbox[3])


def oracle_detections(truth: Sequence[TruthLabelLike], class_names: Sequence[str]) -> tuple[dict[str, np.ndarray], list[int]]:
    """Detections ``{'boxes', 'scores', 'labels'}`` of the true top-layer objects (module docstring) and their bodies.

    Raises:
        StackgraspError: an object category the detector's class names do not hold.
    """
    seen = [t for t in truth if t.rbox is not None]
    top = [t for t in seen if t.top_layer]
    if not top and seen:
        top = [max(seen, key=lambda t: (getattr(t, "visible_ratio", 0.0), -int(t.body)))]
    top.sort(key=lambda t: (-_visible(t), int(t.body)))
    names = list(class_names)
    missing = sorted({t.category for t in top} - set(names))
    if missing:
        raise StackgraspError(f"oracle detection: categories {missing} are not among the detector's classes {names}")
    best = max((_visible(t) for t in top), default=1.0) or 1.0
    det = {
        "boxes": np.array([np.asarray(t.rbox, np.float64) for t in top]).reshape(-1, 5),
        "scores": np.array([_visible(t) / best for t in top], np.float32),
        "labels": np.array([names.index(t.category) for t in top], np.int64),
    }
    return det, [int(t.body) for t in top]


class OracleDetection:
    """The pipeline with stage 1 replaced by :func:`oracle_detections` of ``cell.frame_truth()``."""

    def __init__(self, pipeline: GraspPipeline, cell: _Truth) -> None:
        self.pipeline, self.cell = pipeline, cell

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: Any, T_base_cam: np.ndarray,
                 avoid_boxes: np.ndarray | None = None) -> PipelineResult:
        det, _ = oracle_detections(self.cell.frame_truth(), self.pipeline.class_names)
        return self.pipeline(rgb, depth, intrinsics, T_base_cam, detections=det, avoid_boxes=avoid_boxes)


def _take_first(det: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
    order = [k] + [i for i in range(len(det["scores"])) if i != k]
    return {key: v[order] for key, v in det.items()}


class OracleGrasps:
    """Oracle detections and the target's validated grasps (``cell.validated_grasps``), lifted by the pipeline.

    ``early_stop``: ask the cell to stop at the first clean success (module docstring); ``None``
    (default): when the pipeline's ``collision_aware`` is ``off``.
    """

    def __init__(self, pipeline: GraspPipeline, cell: _ValidatingCell, early_stop: bool | None = None) -> None:
        self.pipeline, self.cell = pipeline, cell
        self.early_stop = (pipeline.config.collision_aware == "off") if early_stop is None else bool(early_stop)
        self._lift_ms = 0.0

    def _grasps(self, body: int, depth: np.ndarray, intrinsics: Any, T_base_cam: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, list]:
        def lift(rects: np.ndarray) -> list:
            if not len(rects):
                return []
            t = time.perf_counter()
            try:
                return self.pipeline.lift_grasps(rects, np.linspace(1.0, 0.5, len(rects)), depth, intrinsics, T_base_cam, box)
            finally:
                self._lift_ms += 1e3 * (time.perf_counter() - t)

        if self.early_stop:
            rects = np.asarray(self.cell.validated_grasps(body, max_clean=1), np.float64).reshape(-1, 5)
            grasps = lift(rects)
            if not len(rects) or (grasps and np.array_equal(grasps[0].rect_px, rects[0])):
                return rects, grasps
        rects = np.asarray(self.cell.validated_grasps(body), np.float64).reshape(-1, 5)
        return rects, lift(rects)

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: Any, T_base_cam: np.ndarray,
                 avoid_boxes: np.ndarray | None = None) -> PipelineResult:
        t0 = time.perf_counter()
        det, bodies = oracle_detections(self.cell.frame_truth(), self.pipeline.class_names)
        times = {"stage1": 0.0, "crop": 0.0, "stage2": 0.0, "depth_3d": 0.0}
        if not bodies:
            return PipelineResult(det, list(self.pipeline.class_names), None, [], {**times, "total": 1e3 * (time.perf_counter() - t0)})
        k, rects, grasps = 0, np.zeros((0, 5)), []
        self._lift_ms = 0.0
        for i in target_order(det["boxes"], avoid_boxes, self.pipeline.config.avoid_iou):
            rects, grasps = self._grasps(bodies[i], depth, intrinsics, T_base_cam, det["boxes"][i])
            if len(rects):
                k = i
                break
        det = _take_first(det, k)
        times["total"] = 1e3 * (time.perf_counter() - t0)
        times["depth_3d"] = self._lift_ms
        times["stage2"] = times["total"] - self._lift_ms  # the trials of the validated grasps
        return PipelineResult(det, list(self.pipeline.class_names), 0, grasps, times, {"candidates": len(rects), "kept": len(grasps)})


def perception_for(mode: str, pipeline: GraspPipeline, cell: _ValidatingCell) -> Any:
    """The loop's perception for a mode of :data:`PERCEPTIONS` (``models``: the pipeline itself)."""
    if mode == "models":
        return pipeline
    if mode == "oracle-detection":
        return OracleDetection(pipeline, cell)
    if mode == "oracle":
        return OracleGrasps(pipeline, cell)
    raise StackgraspError(f"perception: expected one of {', '.join(PERCEPTIONS)}, got {mode!r}")
