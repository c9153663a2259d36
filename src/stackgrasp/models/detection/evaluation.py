"""Scoring a trained stage-1 detector on a DOTA-layout folder with the foundation metrics.

Top-layer evaluation (``labels='top'``, the task: find the unoccluded objects): occluded
(``difficult 1``) objects are removed from the ground truth, so a detection on one is a false
positive (:func:`~stackgrasp.metrics.detection.evaluate_detections` with ``difficult='remove'``).
Full-label evaluation (``labels='full'``): every object is ground truth (``difficult='keep'``).
An axis-aligned model (plain YOLOv3) is scored against the axis-aligned hulls of the same
labels. AP at IoU > 0.5 (all-point, and VOC07 11-point); precision and recall at a score
threshold. Boxes are compared in source pixels.

:func:`evaluate_detector` also writes DOTA task-1 files ``Task1_<class>.txt`` into
``pred_dir`` and the evaluated ground truth (the split's label files, as hulls for
axis-aligned models) into ``pred_dir/gt``, so that
``stackgrasp eval detections --pred DIR --gt DIR/gt --difficult remove`` re-scores them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from stackgrasp.data.detection import (
    LABEL_MODES,
    DotaDetectionDataset,
    axis_aligned_corners,
    corners_to_boxes,
    split_file_used,
)
from stackgrasp.data.formats import (
    DotaDetections,
    write_dota_labels,
    write_dota_task1_dir,
)
from stackgrasp.errors import StackgraspError
from stackgrasp.metrics.detection import (
    ClassDetections,
    DetectionEvaluation,
    ImageLabels,
    evaluate_detections,
)
from stackgrasp.models.detection.inference import decoding, detect_inputs, to_source
from stackgrasp.models.detection.yolo import YOLOv3

__all__ = [
    "DIFFICULT_MODE",
    "DetectorEvaluation",
    "evaluate_dataset",
    "evaluate_detector",
    "ground_truth_of",
    "time_detector",
    "write_ground_truth",
    "write_predictions",
]

#: How each label mode treats occluded objects in :func:`evaluate_detections`.
DIFFICULT_MODE = {"top": "remove", "full": "keep"}


@dataclass(frozen=True)
class DetectorEvaluation:
    """The foundation metrics of a detector run plus its speed.

    ``metrics``: the :class:`DetectionEvaluation`; ``ms_per_image``: model time per image
    (forward + decoding + NMS + mapping back at the model's own thresholds, batch
    ``batch_size``, over ``timing_images`` images; no disk reading, no scoring), or ``None``
    when not measured; ``tta``: the test-time augmentation views, ``None`` without.
    """

    metrics: DetectionEvaluation
    ms_per_image: float | None
    batch_size: int
    split: str
    split_file: str | None
    labels: str
    image_ids: tuple[str, ...]
    timing_images: int = 0
    pred_dir: str | None = None
    gt_dir: str | None = None
    tta: tuple[str, ...] | None = None

    @property
    def map(self) -> float | None:
        return self.metrics.map

    @property
    def map_voc07(self) -> float | None:
        return self.metrics.map_voc07

    @property
    def precision(self) -> float:
        return self.metrics.precision

    @property
    def recall(self) -> float | None:
        return self.metrics.recall

    def to_json(self) -> dict[str, Any]:
        """``eval detections``' JSON (``map``, ``map_voc07``, ``precision``, ``recall``, ``classes`` ->
        name -> ``ap``, ``ap_voc07``, ``precision``, ``recall``, ``gt``, ...) plus ``ms_per_image``,
        ``batch_size``, ``split``, ``split_file``, ``labels``, ``pred_dir``, ``gt_dir``, ``tta``."""
        return {
            **self.metrics.to_json(),
            "ms_per_image": self.ms_per_image,
            "batch_size": self.batch_size,
            "timing_images": self.timing_images,
            "split": self.split,
            "split_file": self.split_file,
            "labels": self.labels,
            "pred_dir": self.pred_dir,
            "gt_dir": self.gt_dir,
            "tta": list(self.tta) if self.tta is not None else None,
        }


def ground_truth_of(dataset: DotaDetectionDataset, axis_aligned: bool) -> dict[str, ImageLabels]:
    """Source-pixel ground truth of every image (all objects with their difficult flags;
    axis-aligned hulls when ``axis_aligned``)."""
    return {
        sid: ImageLabels(corners_to_boxes(lab.corners, axis_aligned), list(lab.classes), lab.difficult)
        for sid, lab in zip(dataset.ids, dataset.source_labels)
    }


def _check_classes(model: YOLOv3, dataset: DotaDetectionDataset) -> list[str]:
    names = model.class_names
    if list(dataset.classes) != list(names):
        raise StackgraspError(f"the data's classes {list(dataset.classes)} differ from the model's {names}")
    return names


def _detect(
    model: YOLOv3, dataset: DotaDetectionDataset, batch_size: int, device: torch.device | str, progress: bool,
    tta: Sequence[str] | None = None,
) -> list[dict[str, np.ndarray]]:
    """Detections per image in source pixels."""
    axis_aligned = not model.config.rotated
    n = dataset.num_images
    dets: list[dict[str, np.ndarray]] = []
    bar = tqdm(total=n, desc="detecting", unit="img", disable=not progress, leave=False)
    for start in range(0, n, batch_size):
        idx = list(range(start, min(start + batch_size, n)))
        raw = detect_inputs(model, [dataset.input(i) for i in idx], batch_size, device, tta)
        dets += [{**d, "boxes": to_source(d["boxes"], dataset.matrices[i], axis_aligned)} for i, d in zip(idx, raw)]
        bar.update(len(idx))
    bar.close()
    return dets


def time_detector(
    model: YOLOv3, dataset: DotaDetectionDataset, batch_size: int = 1, device: torch.device | str = "cpu", images: int = 50,
    tta: Sequence[str] | None = None,
) -> float | None:
    """Milliseconds per image of forward + decoding + NMS + mapping back, at the model's own
    decoding thresholds (what a robot waits for), over the first ``images`` images after one
    untimed warm-up batch; ``None`` when ``images`` is 0."""
    n = min(images, dataset.num_images)
    if n <= 0:
        return None
    dev = torch.device(device)
    axis_aligned = not model.config.rotated
    inputs = [dataset.input(i) for i in range(n)]
    detect_inputs(model, inputs[:batch_size], batch_size, dev, tta)  # warm-up
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t0 = time.perf_counter()
    for start in range(0, n, batch_size):
        raw = detect_inputs(model, inputs[start : start + batch_size], batch_size, dev, tta)
        for i, d in enumerate(raw, start):
            to_source(d["boxes"], dataset.matrices[i], axis_aligned)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    return 1e3 * (time.perf_counter() - t0) / n


def _class_detections(ids: Sequence[str], dets: Sequence[dict[str, np.ndarray]], names: Sequence[str]) -> dict[str, ClassDetections]:
    out = {}
    for c, name in enumerate(names):
        recs = [(sid, float(s), b) for sid, d in zip(ids, dets) for b, s, lab in zip(d["boxes"], d["scores"], d["labels"]) if lab == c]
        out[name] = ClassDetections.from_records(recs)
    return out


def evaluate_dataset(
    model: YOLOv3,
    dataset: DotaDetectionDataset,
    labels: str = "top",
    batch_size: int = 8,
    device: torch.device | str = "cpu",
    conf_threshold: float | None = 0.005,
    iou_threshold: float = 0.5,
    score_threshold: float = 0.5,
    progress: bool = False,
    timing_images: int = 0,
    tta: Sequence[str] | None = None,
) -> tuple[DetectorEvaluation, list[dict[str, np.ndarray]]]:
    """Score ``model`` on an un-augmented :class:`DotaDetectionDataset`; returns the evaluation
    and the per-image detections (source pixels).

    ``conf_threshold`` replaces the model's decoding threshold while scoring (a low one gives
    the whole precision-recall curve; ``None`` keeps the model's). ``timing_images > 0`` also
    measures ``ms_per_image`` (:func:`time_detector`, at the model's own thresholds).
    ``tta``: test-time augmentation views (:func:`~stackgrasp.models.detection.inference.detect_inputs`).
    """
    if labels not in LABEL_MODES:
        raise StackgraspError(f"labels must be 'top' or 'full', got {labels!r}")
    if dataset.augment is not None:
        raise StackgraspError("evaluate on an un-augmented dataset (augment=None)")
    if dataset.input_size != model.config.input_size:
        raise StackgraspError(f"dataset input size {dataset.input_size} != model input size {model.config.input_size}")
    names = _check_classes(model, dataset)
    with decoding(model, conf_threshold):
        dets = _detect(model, dataset, batch_size, device, progress, tta)
    ms = time_detector(model, dataset, batch_size, device, timing_images, tta)
    metrics = evaluate_detections(
        _class_detections(dataset.ids, dets, names),
        ground_truth_of(dataset, not model.config.rotated),
        iou_threshold=iou_threshold,
        score_threshold=score_threshold,
        difficult=DIFFICULT_MODE[labels],  # type: ignore[arg-type]
        classes=names,
    )
    try:
        split_file = split_file_used(dataset.root, dataset.split)
    except StackgraspError:
        split_file = None
    ev = DetectorEvaluation(
        metrics=metrics,
        ms_per_image=ms,
        batch_size=batch_size,
        split=dataset.split,
        split_file=split_file,
        labels=labels,
        image_ids=tuple(dataset.ids),
        timing_images=min(timing_images, dataset.num_images) if ms is not None else 0,
        tta=tuple(tta) if tta is not None else None,
    )
    return ev, dets


def write_predictions(
    pred_dir: str | PathLike[str],
    ids: Sequence[str],
    dets: Sequence[dict[str, np.ndarray]],
    class_names: Sequence[str],
) -> Path:
    """DOTA task-1 files ``pred_dir/Task1_<class>.txt`` (one per class, empty ones too)."""
    out = {}
    for c, name in enumerate(class_names):
        rows = [(sid, float(s), b) for sid, d in zip(ids, dets) for b, s, lab in zip(d["boxes"], d["scores"], d["labels"]) if lab == c]
        out[name] = DotaDetections.from_boxes([r[0] for r in rows], np.array([r[1] for r in rows]), np.array([r[2] for r in rows]).reshape(-1, 5))
    write_dota_task1_dir(pred_dir, out, classes=list(class_names))
    return Path(pred_dir)


def write_ground_truth(gt_dir: str | PathLike[str], dataset: DotaDetectionDataset, axis_aligned: bool) -> Path:
    """The evaluated images' labels as DOTA files ``gt_dir/<id>.txt`` (hulls when ``axis_aligned``);
    other ``.txt`` files in ``gt_dir`` are removed so the folder is exactly this split."""
    gt = Path(gt_dir)
    gt.mkdir(parents=True, exist_ok=True)
    wanted = {f"{i}.txt" for i in dataset.ids}
    for old in gt.glob("*.txt"):
        if old.name not in wanted:
            old.unlink()
    for sid, lab in zip(dataset.ids, dataset.source_labels):
        corners = axis_aligned_corners(lab.corners) if axis_aligned else lab.corners
        write_dota_labels(gt / f"{sid}.txt", corners, list(lab.classes), lab.difficult)
    return gt


def evaluate_detector(
    model: YOLOv3,
    data_dir: str | PathLike[str],
    split: str = "test",
    labels: str = "top",
    pred_dir: str | PathLike[str] | None = None,
    batch_size: int = 1,
    device: torch.device | str = "cpu",
    conf_threshold: float | None = 0.005,
    iou_threshold: float = 0.5,
    score_threshold: float = 0.5,
    progress: bool = False,
    timing_images: int = 50,
    tta: Sequence[str] | None = None,
) -> DetectorEvaluation:
    """Run ``model`` on ``split`` of a DOTA-layout folder and score it (module docstring).

    Args:
        model: a stage-1 detector (e.g. :func:`~stackgrasp.models.detection.load_yolo_model`).
        data_dir: folder with ``images/``, ``labelTxt/`` (and ``splits/``).
        split: ``splits/<split>.txt`` (``'test'`` falls back to ``val.txt``: the paper's 80/20
            hold-out) or ``'all'``.
        labels: ``'top'`` (occluded objects are not objects) or ``'full'``.
        pred_dir: where to write ``Task1_<class>.txt`` and ``gt/`` (``None``: write nothing).
        batch_size: images per forward pass (1 = per-image latency, as the paper reports).
        conf_threshold: decoding threshold while scoring (``None``: the model's own).
        timing_images: ``ms_per_image`` is measured on this many images (0: not measured)
            at the model's own decoding thresholds, after the scoring pass.
        tta: test-time augmentation views (e.g. :data:`~stackgrasp.models.detection.tta.D4_VIEWS`);
            ``None``: the images as they are.
    """
    dataset = DotaDetectionDataset(
        data_dir, split, model.config.input_size, classes=model.class_names, labels=labels,
        axis_aligned=not model.config.rotated, augment=None,
    )
    model = model.to(device)
    ev, dets = evaluate_dataset(
        model, dataset, labels, batch_size, device, conf_threshold, iou_threshold, score_threshold, progress,
        timing_images, tta,
    )
    if pred_dir is None:
        return ev
    pred = write_predictions(pred_dir, dataset.ids, dets, model.class_names)
    gt = write_ground_truth(pred / "gt", dataset, not model.config.rotated)
    return DetectorEvaluation(**{**ev.__dict__, "pred_dir": str(pred), "gt_dir": str(gt)})
