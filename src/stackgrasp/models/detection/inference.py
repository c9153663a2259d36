"""Running a stage-1 detector on source images: letterbox, batching, boxes back in source pixels.

Detections per image are ``{'boxes': (n, 5) float64, 'scores': (n,) float32, 'labels': (n,)
int64}`` NumPy arrays in **source** pixels, sorted by descending score, so ``boxes[0]`` is the
object to grasp first (paper section 4.4). Rotated models give object boxes (``w >= h``,
``theta`` in ``[0, 180)``); axis-aligned models give ``(cx, cy, w, h, 0)``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import cv2
import numpy as np
import torch

from stackgrasp.data.detection import corners_to_boxes, letterbox, transform_corners
from stackgrasp.geometry import rbox_to_corners
from stackgrasp.models.detection.tta import apply_view, check_views, fuse_views
from stackgrasp.models.detection.yolo import YOLOv3

__all__ = ["decoding", "detect_inputs", "draw_detections", "predict_objects", "preprocess", "to_source"]


def preprocess(image: np.ndarray, input_size: int) -> tuple[torch.Tensor, np.ndarray]:
    """``(H, W, 3)`` RGB (uint8, or float in [0, 1]) -> input ``(3, S, S)`` float32 and the
    affine ``(2, 3)`` source -> input pixels."""
    if image.ndim != 3 or image.shape[2] != 3:
        from stackgrasp.errors import StackgraspError

        raise StackgraspError(f"expected an RGB image (H, W, 3), got shape {image.shape}")
    if image.dtype != np.uint8:
        image = np.clip(np.asarray(image, dtype=np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    lb, m = letterbox(image, input_size)
    x = torch.from_numpy(np.ascontiguousarray(lb.transpose(2, 0, 1))).float().div_(255.0)
    return x, m


def to_source(boxes: np.ndarray, matrix: np.ndarray, axis_aligned: bool) -> np.ndarray:
    """Boxes ``(n, 5)`` in input pixels -> source pixels (inverse of ``matrix``, via the corners)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    if len(boxes) == 0:
        return boxes
    inv = np.linalg.inv(np.vstack([matrix, [0.0, 0.0, 1.0]]))[:2]
    return corners_to_boxes(transform_corners(rbox_to_corners(boxes), inv), axis_aligned)


@contextlib.contextmanager
def decoding(model: YOLOv3, conf_threshold: float | None = None, pre_nms_top_k: int | None = None) -> Iterator[YOLOv3]:
    """Temporarily change the model's decoding thresholds (e.g. a low ``conf_threshold`` for AP)."""
    pp = model.postprocess
    old = pp.conf_threshold, pp.pre_nms_top_k
    try:
        if conf_threshold is not None:
            pp.conf_threshold = float(conf_threshold)
        if pre_nms_top_k is not None:
            pp.pre_nms_top_k = int(pre_nms_top_k)
        yield model
    finally:
        pp.conf_threshold, pp.pre_nms_top_k = old


@torch.no_grad()
def detect_inputs(
    model: YOLOv3,
    inputs: Sequence[torch.Tensor],
    batch_size: int = 8,
    device: torch.device | str = "cpu",
    tta: Sequence[str] | None = None,
) -> list[dict[str, np.ndarray]]:
    """Run ``model`` (eval mode, restored after) on preprocessed inputs ``(3, S, S)``; boxes in input pixels.

    ``tta``: views of :data:`~stackgrasp.models.detection.tta.D4_VIEWS` to run and fuse
    (:func:`~stackgrasp.models.detection.tta.fuse_views`); ``None`` runs the input as it is.
    """
    views = check_views(tta) if tta is not None else ("identity",)
    was_training = model.training
    model.eval()
    out: list[dict[str, np.ndarray]] = []
    try:
        for start in range(0, len(inputs), batch_size):
            x = torch.stack(list(inputs[start : start + batch_size])).to(device)
            per_view = [[_numpy(det) for det in model(apply_view(x, v))] for v in views]
            if tta is None:
                out += per_view[0]
                continue
            size, axis_aligned = x.shape[-1], not model.config.rotated
            pp = model.postprocess
            for i in range(x.shape[0]):
                fused = fuse_views([pv[i] for pv in per_view], views, size, axis_aligned, max_detections=pp.max_detections)
                keep = fused["scores"] >= pp.conf_threshold  # a box seen in few views scores below it
                out.append({k: v[keep] for k, v in fused.items()})
    finally:
        model.train(was_training)
    return out


def _numpy(det: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {
        "boxes": det["boxes"].double().cpu().numpy(),
        "scores": det["scores"].float().cpu().numpy(),
        "labels": det["labels"].long().cpu().numpy(),
    }


def predict_objects(
    model: YOLOv3,
    images: Sequence[np.ndarray],
    batch_size: int = 8,
    device: torch.device | str = "cpu",
    conf_threshold: float | None = None,
    tta: Sequence[str] | None = None,
) -> list[dict[str, np.ndarray]]:
    """Detections (module docstring) of ``images`` (``(H, W, 3)`` RGB), in source pixels;
    ``tta``: test-time augmentation views (:func:`detect_inputs`)."""
    size = model.config.input_size
    axis_aligned = not model.config.rotated
    out: list[dict[str, np.ndarray]] = []
    with decoding(model, conf_threshold):
        for start in range(0, len(images), batch_size):
            chunk = [preprocess(im, size) for im in images[start : start + batch_size]]
            dets = detect_inputs(model, [c[0] for c in chunk], batch_size, device, tta)
            for (_, m), d in zip(chunk, dets):
                out.append({**d, "boxes": to_source(d["boxes"], m, axis_aligned)})
    return out


_PALETTE = [
    (230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180),
    (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128),
]


def draw_detections(
    image_rgb: np.ndarray,
    detections: dict[str, np.ndarray],
    class_names: Sequence[str],
    max_boxes: int = 50,
) -> np.ndarray:
    """Draw detections on a copy of an ``(H, W, 3)`` uint8 image: every box thin in its class
    colour with ``class score``; the top object (highest score) thick, yellow, labelled ``TOP``."""
    out = np.ascontiguousarray(image_rgb.copy())
    scale = max(1, round(max(out.shape[:2]) / 416))
    boxes, scores, labels = detections["boxes"], detections["scores"], detections["labels"]
    n = min(len(scores), max_boxes)
    for i in reversed(range(n)):
        pts = np.round(rbox_to_corners(np.asarray(boxes[i], dtype=np.float64))).astype(np.int32)
        top = i == 0
        colour = (255, 230, 0) if top else _PALETTE[int(labels[i]) % len(_PALETTE)]
        cv2.polylines(out, [pts], True, colour, (3 if top else 1) * scale, cv2.LINE_AA)
        name = class_names[int(labels[i])] if 0 <= int(labels[i]) < len(class_names) else str(int(labels[i]))
        text = f"{'TOP ' if top else ''}{name} {float(scores[i]):.2f}"
        org = pts.min(0)
        cv2.putText(out, text, (int(org[0]), max(int(org[1]) - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4 * scale, colour, scale, cv2.LINE_AA)
    return out
