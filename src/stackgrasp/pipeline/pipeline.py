"""The two-stage grasp pipeline: one RGB-D frame -> the top object and ranked 3D grasps on it.

Steps (the paper's Algorithm 1 up to the robot motion, DESIGN.md 8):

1. **stage 1** -- the top-layer object detector on the RGB image
   (:func:`~stackgrasp.models.detection.inference.predict_objects`), or detections given by the
   caller (oracle perception). Detections are sorted by score; the **target** is the first
   (highest score, as in the paper); no detection -> no target, no grasps. With
   ``target_choice='clear'`` (collision-aware target choice) steps 2-4 run on the detections in
   score order, at most ``target_candidates`` of them, and the target is the first whose best
   grasp is free of collisions at its own depth (:mod:`~stackgrasp.pipeline.collision`; a grasp
   cleared by the raise does not count: a target whose grasps all collide is often covered);
   when none is, the first detection stays the target, with its raised grasp when it has one.
   Only detections scoring at least ``clear_min_score_ratio`` times the first one's are
   candidates besides it (a clear grasp on a less certain object is not
   worth the risk that it is not the top one). Tie-break: score order (the detector's own for equal scores).
   With ``cover_rise_m`` set, detections that the depth image shows covered by another
   detection (:mod:`~stackgrasp.pipeline.occlusion`) are not tried while an uncovered one is
   (``counts['covered']``); when all tested are covered, they are tried in score order. The
   test runs in the order targets are tried on at most ``target_candidates`` detections and
   stops once there are as many uncovered ones as targets may be tried (one for ``score``);
   untested detections count as uncovered. So ``clear`` never moves from an uncovered target
   with colliding grasps to a covered one: a detection on which something lies is not the
   top object, whatever its grasps look like. Its time counts in ``stage1``. Caller-given
   detections (oracle perception) are taken as they are.
   ``avoid_boxes`` (the loop's objects that just failed): detections overlapping one of them
   at rotated IoU > ``avoid_iou`` are tried after all others (still in score order among
   themselves); when every detection overlaps one, the order is the score order.
2. **crop** -- the target's square crop at the grasp model's input size and channels
   (:func:`~stackgrasp.data.crop.crop_object`, the function that also made its training crops).
3. **stage 2** -- the grasp model on the crop as it is (the crop already is the model input:
   no second crop or resize), its rectangles mapped back to image pixels with the crop's
   inverse affine; only those whose centre lies in the target box (``w``, ``h`` times
   ``target_dilation``) are kept, best score first.
4. **depth + 3D** (:meth:`GraspPipeline.lift_grasps`) -- the TCP depth by the depth rule
   (:mod:`~stackgrasp.pipeline.depth`; no valid depth -> dropped), the opening in metres
   (``w`` at that depth plus ``opening_margin_m``; ``too_wide`` when it exceeds the stroke,
   then clamped to it), the pose ``T_cam_grasp`` and ``T_base_grasp = T_base_cam @ T_cam_grasp``
   (:mod:`~stackgrasp.pipeline.frames`), the fingers' landing-zone clearance and the
   collision-aware order (:mod:`~stackgrasp.pipeline.collision`), at most ``max_grasps``.

``too_wide`` grasps are kept in place (flagged): the caller decides whether to try them.
``timings_ms`` holds ``stage1, crop, stage2, depth_3d, total`` (``time.perf_counter``; the
steps summed over the targets tried); ``counts['targets_tried']`` says how many were.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from os import PathLike
from typing import Any

import numpy as np
import torch

from stackgrasp.data.crop import CROP_CHANNELS, ObjectCrop, crop_object
from stackgrasp.data.transforms import transform_grasps
from stackgrasp.errors import StackgraspError
from stackgrasp.models.detection.inference import predict_objects
from stackgrasp.models.detection.yolo import YOLOv3
from stackgrasp.models.grasp.detector import GraspDetector
from stackgrasp.pipeline.collision import (centre_in_stroke, collision_order, palm_clearance, raised_depths, sweep_clearance,
                                             zone_clearance)
from stackgrasp.pipeline.config import PipelineConfig
from stackgrasp.pipeline.depth import grasp_depths, object_top, points_in_rbox
from stackgrasp.pipeline.frames import Pinhole, check_rigid, grasp_poses, metres_per_pixel
from stackgrasp.pipeline.models import load_detector, load_grasp_detector
from stackgrasp.pipeline.occlusion import covered

__all__ = ["Grasp3D", "GraspPipeline", "PipelineResult", "load_pipeline", "target_order"]

STEPS = ("stage1", "crop", "stage2", "depth_3d", "total")


def _json_float(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass
class Grasp3D:
    """One grasp on the target.

    Attributes:
        rect_px: ``(5,)`` float64 ``(cx, cy, w, h, theta)`` in image pixels / degrees.
        score: the grasp model's score (or the caller's, for :meth:`GraspPipeline.lift_grasps`).
        depth_m: the TCP depth ``Z`` along the optical axis (metres).
        depth_rule: the rule or fallback that gave ``Z`` (:mod:`~stackgrasp.pipeline.depth`).
        T_cam_grasp: ``(4, 4)`` the grasp in the camera frame (the paper's ``T_eye_grasp``).
        T_base_grasp: ``(4, 4)`` the grasp in the base frame.
        opening_m: the jaw opening to use (metres, clamped to the stroke).
        too_wide: the rectangle needs more than the stroke.
        clearance_m: the landing zones' clearance above the fingertips (metres; NaN = unknown).
        collision: ``clearance_m < -collision_tolerance_m``.
    """

    rect_px: np.ndarray
    score: float
    depth_m: float
    depth_rule: str
    T_cam_grasp: np.ndarray
    T_base_grasp: np.ndarray
    opening_m: float
    too_wide: bool
    clearance_m: float
    collision: bool

    @property
    def raised(self) -> bool:
        """Cleared by the collision-aware raise (its ``depth_rule`` ends in ``-raised``)."""
        return self.depth_rule.endswith("-raised")

    def to_dict(self) -> dict[str, Any]:
        return {
            "rect_px": [float(v) for v in self.rect_px],
            "score": float(self.score),
            "depth_m": float(self.depth_m),
            "depth_rule": self.depth_rule,
            "T_cam_grasp": self.T_cam_grasp.tolist(),
            "T_base_grasp": self.T_base_grasp.tolist(),
            "opening_m": float(self.opening_m),
            "too_wide": bool(self.too_wide),
            "clearance_m": _json_float(self.clearance_m),
            "collision": bool(self.collision),
        }


@dataclass
class PipelineResult:
    """What one frame gave (see the module docstring).

    Attributes:
        detections: ``{'boxes' (n, 5) px, 'scores' (n,), 'labels' (n,)}`` best first.
        class_names: the detector's class names.
        target: index of the chosen object in ``detections`` (0) or ``None`` (nothing detected).
        grasps: ranked grasps on the target, best first.
        timings_ms: ``stage1, crop, stage2, depth_3d, total``.
        counts: ``candidates`` (stage-2 rectangles), ``off_target`` (centre off the target box),
            ``no_depth`` (no valid depth), ``collisions`` (of the lifted ones), ``rejected``
            (dropped by ``collision_aware='reject'``), ``kept`` (``len(grasps)``).
        crop: the stage-2 crop (``None`` without a target).
        candidates: stage 2's rectangles in image pixels and scores, before the target filter.
    """

    detections: dict[str, np.ndarray]
    class_names: list[str]
    target: int | None
    grasps: list[Grasp3D]
    timings_ms: dict[str, float]
    counts: dict[str, int] = field(default_factory=dict)
    crop: ObjectCrop | None = None
    candidates: dict[str, np.ndarray] | None = None

    @property
    def target_box(self) -> np.ndarray | None:
        """``(5,)`` the target's box in image pixels, or ``None``."""
        return None if self.target is None else np.asarray(self.detections["boxes"][self.target], dtype=np.float64)

    @property
    def best(self) -> Grasp3D | None:
        return self.grasps[0] if self.grasps else None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN -> ``None``)."""
        d = self.detections
        labels = [int(v) for v in d["labels"]]
        names = [self.class_names[i] if 0 <= i < len(self.class_names) else str(i) for i in labels]
        return {
            "detections": {
                "boxes": np.asarray(d["boxes"], dtype=np.float64).tolist(),
                "scores": [float(v) for v in d["scores"]],
                "labels": labels,
                "classes": names,
            },
            "class_names": list(self.class_names),
            "target": self.target,
            "target_box": None if self.target is None else self.target_box.tolist(),
            "target_class": None if self.target is None else names[self.target],
            "grasps": [g.to_dict() for g in self.grasps],
            "timings_ms": {k: float(v) for k, v in self.timings_ms.items()},
            "counts": {k: int(v) for k, v in self.counts.items()},
            "crop_matrix": None if self.crop is None else self.crop.matrix.tolist(),
        }


def _check_detections(det: dict[str, Any]) -> dict[str, np.ndarray]:
    """Caller-given detections as arrays, sorted by score (stable)."""
    try:
        boxes = np.asarray(det["boxes"], dtype=np.float64).reshape(-1, 5)
        scores = np.asarray(det["scores"], dtype=np.float32).reshape(-1)
        labels = np.asarray(det.get("labels", np.zeros(len(scores))), dtype=np.int64).reshape(-1)
    except (KeyError, TypeError, ValueError) as err:
        raise StackgraspError(f"detections: expected 'boxes' (n, 5), 'scores' (n,), 'labels' (n,) ({err})") from None
    if not len(boxes) == len(scores) == len(labels):
        raise StackgraspError(f"detections: {len(boxes)} boxes, {len(scores)} scores and {len(labels)} labels differ in number")
    if not np.all(np.isfinite(boxes)):
        raise StackgraspError("detections: boxes must be finite")
    order = np.argsort(-scores, kind="stable")
    return {"boxes": boxes[order], "scores": scores[order], "labels": labels[order]}


def _check_frame(rgb: np.ndarray, depth: np.ndarray, intr: Pinhole) -> np.ndarray:
    """Validate the frame; returns the depth as float32."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise StackgraspError(f"expected an (H, W, 3) uint8 RGB image, got shape {rgb.shape} dtype {rgb.dtype}")
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape != rgb.shape[:2]:
        raise StackgraspError(f"depth size {depth.shape[::-1] if depth.ndim == 2 else depth.shape} (WxH) differs from "
                              f"the image's {rgb.shape[1]}x{rgb.shape[0]}")
    w, h = getattr(intr, "width", None), getattr(intr, "height", None)
    if (w is not None and w != rgb.shape[1]) or (h is not None and h != rgb.shape[0]):
        raise StackgraspError(f"intrinsics are for a {w}x{h} image, the frame is {rgb.shape[1]}x{rgb.shape[0]}")
    return depth


class GraspPipeline:
    """Stage 1 + stage 2 + depth/3D (module docstring); call it on a frame.

    Args:
        detector: the stage-1 model (``None``: every call must pass ``detections``).
        grasp_model: the stage-2 model; its ``channels`` and ``input_size`` define the crop.
        config: pipeline settings.
        device: where the models run.
        class_names: class names when there is no detector.

    Raises:
        StackgraspError: a grasp model the pipeline cannot feed (a ``crop_size`` of its own).
    """

    def __init__(self, detector: YOLOv3 | None, grasp_model: GraspDetector, config: PipelineConfig | None = None,
                 device: str | torch.device = "cpu", class_names: Sequence[str] | None = None):
        self.config = (config or PipelineConfig()).validate()
        mc = grasp_model.config
        if mc.channels not in CROP_CHANNELS:
            raise StackgraspError(f"grasp model channels {mc.channels!r}: the pipeline makes {', '.join(CROP_CHANNELS)} crops")
        if mc.crop_size is not None:
            raise StackgraspError(
                f"grasp model has crop_size={mc.crop_size}: the pipeline feeds it whole object crops at input_size "
                f"{mc.input_size} (train it on exported object crops with crop_size null)"
            )
        # rgd models with depth_in_blue (Chu et al.'s R,G,D pngs) take the same R,G,D layout:
        # the depth channel comes from the depth image, normalised per crop.
        self.device = torch.device(device)
        self.backend = "torch"  # load_pipeline(..., backend='onnxruntime') sets it when the networks run in ONNX Runtime
        self.detector = detector.to(self.device).eval() if detector is not None else None
        self.grasp_model = grasp_model.to(self.device).eval()
        if detector is not None:
            self.class_names = list(detector.class_names)
        else:
            self.class_names = list(class_names or [])

    # ---------------------------------------------------------------------- steps

    def detect(self, rgb: np.ndarray) -> dict[str, np.ndarray]:
        """Stage 1 on an ``(H, W, 3)`` uint8 RGB frame: detections best first (source pixels)."""
        if self.detector is None:
            raise StackgraspError("this pipeline has no detector: pass detections=")
        return predict_objects(self.detector, [rgb], device=self.device, conf_threshold=self.config.detector_conf_threshold,
                               tta=self.config.detector_tta)[0]

    def crop(self, rgb: np.ndarray, depth: np.ndarray, box: np.ndarray) -> ObjectCrop:
        """The stage-2 crop of the object ``box`` ``(5,)`` at the grasp model's input size and channels."""
        mc = self.grasp_model.config
        return crop_object(rgb, depth, box, mc.input_size, mc.channels, self.config.crop_margin, self.config.crop_min_side)

    @torch.inference_mode()
    def grasps_in_crop(self, crop: ObjectCrop) -> tuple[np.ndarray, np.ndarray]:
        """Stage 2 on a crop: rectangles ``(n, 5)`` in **image** pixels and scores ``(n,)``, best first."""
        x = torch.from_numpy(np.ascontiguousarray(crop.image.transpose(2, 0, 1)))[None].to(self.device)
        pp = self.grasp_model.postprocess
        kept_top_k = pp.pre_nms_top_k
        if self.config.stage2_pre_nms_top_k:
            pp.pre_nms_top_k = self.config.stage2_pre_nms_top_k
        try:
            (det,) = self.grasp_model(x)
        finally:
            pp.pre_nms_top_k = kept_top_k
        rects = det["grasps"].double().cpu().numpy().reshape(-1, 5)
        scores = det["scores"].float().cpu().numpy().reshape(-1)
        return transform_grasps(rects, crop.inverse), scores

    def lift_grasps(self, rects_px: np.ndarray, scores: np.ndarray, depth: np.ndarray, intrinsics: Pinhole,
                    T_base_cam: np.ndarray, target_box: np.ndarray | None = None) -> list[Grasp3D]:
        """Depth, 3D poses, opening, collision check and order of given rectangles ``(k, 5)`` (image px,
        best first) with ``scores`` ``(k,)`` -- the pipeline's step 4, e.g. for oracle grasps."""
        T = check_rigid(T_base_cam, "T_base_cam", self.config.rigid_tolerance)
        return self._lift(rects_px, scores, np.asarray(depth, dtype=np.float32), intrinsics, T, target_box)[0]

    def _lift(self, rects_px: np.ndarray, scores: np.ndarray, depth: np.ndarray, intr: Pinhole, T_base_cam: np.ndarray,
              target_box: np.ndarray | None) -> tuple[list[Grasp3D], dict[str, int]]:
        cfg = self.config
        r = np.asarray(rects_px, dtype=np.float64).reshape(-1, 5)
        s = np.asarray(scores, dtype=np.float64).reshape(-1)
        if len(s) != len(r):
            raise StackgraspError(f"lift_grasps: {len(r)} rectangles but {len(s)} scores")
        est = grasp_depths(depth, r, cfg.depth_rule, target_box, cfg.depth_window_px, cfg.grasp_depth_m,
                           cfg.surface_clearance_m, cfg.max_bite_m, cfg.min_bite_m, cfg.min_clearance_m)
        ok = np.isfinite(est.z) & (est.z > 0)
        counts = {"no_depth": int((~ok).sum())}
        r, s, z = r[ok], s[ok], est.z[ok]
        rules = [n for n, k in zip(est.rule, ok) if k]
        if cfg.centre_too_wide:
            r, moved = centre_in_stroke(depth, r, z, intr, cfg.stroke_m - cfg.opening_margin_m, cfg.finger_width_m,
                                        cfg.finger_thickness_m, cfg.collision_tolerance_m)
            counts["centred"] = int(moved.sum())
        needed = r[:, 2] * metres_per_pixel(r[:, 4], z, intr) + cfg.opening_margin_m
        opening = np.minimum(needed, cfg.stroke_m)

        def clearance_at(keep: np.ndarray, zk: np.ndarray) -> np.ndarray:
            rk, ok_ = r[keep], opening[keep]
            c = zone_clearance(depth, rk, zk, ok_, intr, cfg.finger_width_m, cfg.finger_thickness_m, cfg.zone_width)
            if cfg.finger_length_m is not None:
                palm = palm_clearance(depth, rk, zk, intr, cfg.finger_length_m, cfg.palm_along_m, cfg.palm_across_m)
                c = np.where(np.isfinite(palm) & ~(c <= palm), palm, c)  # the smaller; NaN says nothing
            if target_box is not None and cfg.sweep_check:
                sweep = sweep_clearance(depth, rk, zk, ok_, intr, target_box, cfg.finger_width_m, cfg.target_dilation)
                c = np.where(np.isfinite(sweep) & ~(c <= sweep), sweep, c)
            return c

        clearance = clearance_at(np.ones(len(r), bool), z)
        raised = np.zeros(len(r), bool)
        if cfg.collision_aware != "off" and cfg.raise_min_bite_m is not None and len(r):
            z_up, up = raised_depths(z, clearance, object_top(depth, r, target_box), cfg.collision_tolerance_m,
                                     cfg.raise_min_bite_m, cfg.raise_min_bite_fraction, cfg.min_clearance_m)
            if up.any():
                c_up = clearance_at(up, z_up[up])
                clear = ~(c_up < -cfg.collision_tolerance_m)  # checked again at the new height (pixel sizes change)
                idx = np.flatnonzero(up)[clear]
                z, clearance = z.copy(), clearance.copy()
                z[idx], clearance[idx] = z_up[idx], c_up[clear]
                raised[idx] = True
                for i in idx:
                    rules[i] = f"{rules[i]}-raised"
                counts["raised"] = len(idx)
        collision = np.isfinite(clearance) & (clearance < -cfg.collision_tolerance_m)
        order = collision_order(collision, cfg.collision_aware, raised)
        counts["collisions"] = int(collision.sum())
        counts["rejected"] = len(r) - len(order)
        if cfg.max_grasps:
            order = order[: cfg.max_grasps]
        T_cam = grasp_poses(r, z, intr)
        T_base = T_base_cam @ T_cam
        grasps = [
            Grasp3D(r[i].copy(), float(s[i]), float(z[i]), rules[i], T_cam[i], T_base[i], float(opening[i]),
                    bool(needed[i] > cfg.stroke_m), float(clearance[i]), bool(collision[i]))
            for i in order
        ]
        return grasps, counts

    # ---------------------------------------------------------------------- the whole

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: Pinhole, T_base_cam: np.ndarray,
                 detections: dict[str, Any] | None = None, avoid_boxes: np.ndarray | None = None) -> PipelineResult:
        """Run the pipeline on one frame.

        Args:
            rgb: ``(H, W, 3)`` uint8 RGB.
            depth: ``(H, W)`` metres along the optical axis, aligned to ``rgb``; 0 / NaN = missing.
            intrinsics: the pinhole intrinsics of ``rgb`` (``fx, fy, cx, cy``; ``width, height`` checked).
            T_base_cam: ``(4, 4)`` the camera in the base frame (``T_base_hand @ T_hand_eye``).
            detections: stage-1 override ``{'boxes', 'scores', 'labels'}`` (oracle perception).
            avoid_boxes: ``(m, 5)`` image boxes of objects to try last (module docstring, step 1).

        Raises:
            StackgraspError: bad shapes, intrinsics for another image size, a non-rigid pose.
        """
        t0 = time.perf_counter()
        depth = _check_frame(rgb, depth, intrinsics)
        T = check_rigid(T_base_cam, "T_base_cam", self.config.rigid_tolerance)
        times = dict.fromkeys(STEPS, 0.0)
        t = time.perf_counter()
        det = self.detect(rgb) if detections is None else _check_detections(detections)
        times["stage1"] = time.perf_counter() - t
        counts = dict.fromkeys(("candidates", "off_target", "no_depth", "collisions", "rejected", "kept", "targets_tried", "covered"), 0)
        result = PipelineResult(det, self.class_names, None, [], times, counts)
        n = len(det["scores"])
        if n == 0:
            return self._finish(result, t0)
        cfg = self.config
        tries = min(n, cfg.target_candidates) if cfg.target_choice == "clear" else 1
        avoided = avoided_detections(det["boxes"], avoid_boxes, cfg.avoid_iou)
        order = _order(avoided, None)
        if cfg.cover_rise_m is not None and detections is None and n > 1:
            t = time.perf_counter()
            cov = covered(depth, det["boxes"], (intrinsics.fx, intrinsics.fy), cfg.cover_rise_m, cfg.cover_min_area_m2,
                          candidates=cfg.target_candidates, order=order, wanted=tries, band_m=cfg.cover_band_m)
            counts["covered"] = int(cov.sum())
            times["stage1"] += time.perf_counter() - t
            order = [k for k in _order(avoided, cov) if not cov[k]] or order  # covered ones only when all are
        first = None
        floor = cfg.clear_min_score_ratio * float(det["scores"][order[0]])
        for k in [k for i, k in enumerate(order[:tries]) if i == 0 or float(det["scores"][k]) >= floor]:
            trial = self._on_target(rgb, depth, intrinsics, T, det, k, times)
            counts["targets_tried"] += 1
            first = first or trial
            if trial[0] and not trial[0][0].collision and not trial[0][0].raised:
                break
        else:
            trial = first
        grasps, crop, candidates, target_counts, k = trial
        result.target, result.grasps, result.crop, result.candidates = k, grasps, crop, candidates
        counts.update(target_counts)
        return self._finish(result, t0)

    def _on_target(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: Pinhole, T: np.ndarray, det: dict[str, np.ndarray],
                   k: int, times: dict[str, float]) -> tuple[list[Grasp3D], ObjectCrop, dict[str, np.ndarray], dict[str, int], int]:
        """Steps 2-4 on detection ``k``: (grasps, crop, candidates, counts, k); adds to ``times``."""
        box = np.asarray(det["boxes"][k], dtype=np.float64)
        t = time.perf_counter()
        crop = self.crop(rgb, depth, box)
        times["crop"] += time.perf_counter() - t
        t = time.perf_counter()
        rects, scores = self.grasps_in_crop(crop)
        on = points_in_rbox(rects[:, :2], box, self.config.target_dilation)
        counts = {"candidates": len(rects), "off_target": int((~on).sum())}
        times["stage2"] += time.perf_counter() - t
        t = time.perf_counter()
        grasps, lift_counts = self._lift(rects[on], scores[on], depth, intrinsics, T, box)
        counts.update(lift_counts)
        times["depth_3d"] += time.perf_counter() - t
        return grasps, crop, {"rects": rects, "scores": scores}, counts, k

    @staticmethod
    def _finish(result: PipelineResult, t0: float) -> PipelineResult:
        result.timings_ms["total"] = time.perf_counter() - t0
        result.timings_ms = {k: 1e3 * v for k, v in result.timings_ms.items()}
        result.counts["kept"] = len(result.grasps)
        return result


def avoided_detections(boxes: np.ndarray, avoid_boxes: np.ndarray | None, avoid_iou: float = 0.5) -> np.ndarray:
    """``(n,)`` bool: the boxes ``(n, 5)`` overlapping a box of ``avoid_boxes`` ``(m, 5)`` at rotated IoU > ``avoid_iou``."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    a = None if avoid_boxes is None else np.asarray(avoid_boxes, dtype=np.float64).reshape(-1, 5)
    if not len(b) or a is None or not len(a):
        return np.zeros(len(b), dtype=bool)
    from stackgrasp.geometry import rbox_iou_fast

    return (np.asarray(rbox_iou_fast(b, a)) > avoid_iou).any(1)


def _order(avoided: np.ndarray, covered: np.ndarray | None) -> list[int]:
    cov = np.zeros(len(avoided), dtype=bool) if covered is None else np.asarray(covered, dtype=bool).reshape(-1)
    if len(cov) != len(avoided):
        raise StackgraspError(f"target_order: {len(avoided)} boxes but {len(cov)} covered flags")
    return sorted(range(len(avoided)), key=lambda i: (bool(avoided[i]), bool(cov[i])))  # stable: score order within a group


def target_order(boxes: np.ndarray, avoid_boxes: np.ndarray | None, avoid_iou: float = 0.5,
                 covered: np.ndarray | None = None) -> list[int]:
    """Indices of ``boxes`` ``(n, 5)`` (best first) in the order targets are tried: those overlapping no box of
    ``avoid_boxes`` ``(m, 5)`` at rotated IoU > ``avoid_iou`` first, then the rest; within each group the
    uncovered ones (``covered`` ``(n,)`` bool, ``None``: none is) before the covered; each keeps its order.
    (The pipeline itself tries covered ones only when every tested detection is covered.)"""
    return _order(avoided_detections(boxes, avoid_boxes, avoid_iou), covered)


def load_pipeline(detector_weights: str | PathLike[str] | None = None, grasp_weights: str | PathLike[str] | None = None,
                  config: PipelineConfig | None = None, device: str | torch.device = "cpu",
                  backend: str | None = "torch") -> GraspPipeline:
    """A pipeline from two checkpoint files (``None``: the defaults of :mod:`~stackgrasp.pipeline.models`).

    ``backend``: ``torch`` (eager PyTorch) or ``onnxruntime`` (both networks in ONNX Runtime, their
    ONNX files found or exported once by :func:`~stackgrasp.models.onnx.onnx_for`; decoding, NMS
    and the rest stay the same code); ``None``: :func:`~stackgrasp.models.onnx.default_backend`.

    Raises:
        MissingFileError: a file (or the default) is missing; StackgraspError: a file of the
        wrong kind (e.g. a grasp checkpoint given as the detector) or unreadable, an unknown
        backend, or ``onnxruntime`` without the ``onnx`` extra.
    """
    from stackgrasp.models.onnx import check_backend, on_backend
    from stackgrasp.pipeline.models import resolve_weights

    cfg = (config or PipelineConfig()).validate()
    backend = check_backend(backend)
    det_path, grasp_path = resolve_weights(detector_weights, "detector"), resolve_weights(grasp_weights, "grasp")
    detector = load_detector(det_path, map_location=device)
    grasp = load_grasp_detector(grasp_path, map_location=device)
    on_backend(detector, det_path, backend)
    on_backend(grasp, grasp_path, backend)
    pipe = GraspPipeline(detector, grasp, cfg, device)
    pipe.backend = backend
    return pipe
