"""Grasp-rectangle metrics: the Cornell rectangle criterion and the GPSR.

A predicted grasp is **correct** when, for at least one ground-truth rectangle of the image,
both hold (strict inequalities, as in the paper and the Cornell literature):

- the angle difference, taken modulo 180 degrees (a grasp and its half-turn are the same),
  is ``< angle_threshold`` (30 degrees), and
- the exact rotated IoU (Jaccard index) is ``> iou_threshold`` (0.25).

**GPSR** (grasp prediction success rate) is the share of images whose top-1 prediction is
correct. Top-1 is the highest score; equal scores go to the first in file order. An image
with ground truth but no prediction counts as a failure. An image without valid ground truth
(no rectangle left after dropping NaN rectangles) is left out of the GPSR and counted in
``images_without_gt``.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from stackgrasp.data import formats
from stackgrasp.errors import FormatError
from stackgrasp.geometry import angle_diff, rbox_iou

ANGLE_THRESHOLD = 30.0  # degrees
IOU_THRESHOLD = 0.25


def grasp_correct(
    pred: np.ndarray,
    gt: np.ndarray,
    angle_threshold: float = ANGLE_THRESHOLD,
    iou_threshold: float = IOU_THRESHOLD,
) -> bool | np.ndarray:
    """Cornell rectangle criterion.

    pred: (5,) or (P, 5) grasps cx, cy, w, h (pixels), theta (degrees); gt: (G, 5).
    Returns a bool for a (5,) input, else a (P,) bool array. With ``G == 0`` nothing is correct.
    """
    pred_arr = np.asarray(pred, dtype=np.float64)
    single = pred_arr.ndim == 1
    pred_arr = pred_arr.reshape(-1, 5)
    gt_arr = np.asarray(gt, dtype=np.float64).reshape(-1, 5)
    if len(pred_arr) == 0 or len(gt_arr) == 0:
        result = np.zeros(len(pred_arr), dtype=bool)
    else:
        dtheta = np.asarray(
            angle_diff(pred_arr[:, None, 4], gt_arr[None, :, 4], period=180.0), dtype=np.float64
        )
        iou = np.asarray(rbox_iou(pred_arr, gt_arr), dtype=np.float64)
        result = np.any((dtheta < angle_threshold) & (iou > iou_threshold), axis=1)
    return bool(result[0]) if single else result


def top1_index(scores: np.ndarray) -> int:
    """Index of the best grasp: highest score, ties to the first. scores: (N,), N >= 1, finite."""
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if scores.size == 0:
        raise ValueError("top1_index: no scores")
    return int(np.argmax(scores))  # argmax returns the first of equal maxima


@dataclass(frozen=True)
class GraspImageResult:
    """One image of a GPSR evaluation: top-1 correct or not, counts of predictions and of valid GT."""

    id: str
    correct: bool
    n_pred: int
    n_gt: int

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "correct": self.correct, "n_pred": self.n_pred, "n_gt": self.n_gt}


@dataclass(frozen=True)
class GraspEvaluation:
    """GPSR result. ``per_image`` holds the images counted in the GPSR, sorted by id."""

    per_image: tuple[GraspImageResult, ...]
    images_without_gt: tuple[str, ...]
    angle_threshold: float
    iou_threshold: float
    unmatched_predictions: tuple[str, ...] = ()  # prediction ids with no GT image (ignored)

    @property
    def images(self) -> int:
        """Number of images counted in the GPSR."""
        return len(self.per_image)

    @property
    def correct(self) -> int:
        """Number of counted images whose top-1 grasp is correct."""
        return sum(r.correct for r in self.per_image)

    @property
    def gpsr(self) -> float | None:
        """correct / images in [0, 1]; None when no image has ground truth."""
        return self.correct / self.images if self.images else None

    def to_json(self, per_image: bool = True) -> dict[str, Any]:
        """JSON-ready dict: gpsr, correct, images, images_without_gt (a count), thresholds,
        unmatched_predictions and (optionally) per_image records."""
        out: dict[str, Any] = {
            "gpsr": self.gpsr,
            "correct": self.correct,
            "images": self.images,
            "images_without_gt": len(self.images_without_gt),
            "angle_threshold": self.angle_threshold,
            "iou_threshold": self.iou_threshold,
            "unmatched_predictions": list(self.unmatched_predictions),
        }
        if per_image:
            out["per_image"] = [r.to_json() for r in self.per_image]
        return out


def _as_predictions(value: Any, image_id: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 6))
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise ValueError(f"predictions of {image_id!r}: expected shape (N, 6), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"predictions of {image_id!r}: row {bad} is not finite: {arr[bad]}")
    return arr


def evaluate_grasps(
    predictions: Mapping[str, np.ndarray],
    ground_truth: Mapping[str, np.ndarray],
    angle_threshold: float = ANGLE_THRESHOLD,
    iou_threshold: float = IOU_THRESHOLD,
) -> GraspEvaluation:
    """GPSR of top-1 predictions.

    predictions: image id -> (N, 6) cx, cy, w, h, theta_deg, score (order = file order; it
    breaks score ties). ground_truth: image id -> (G, 5) valid rectangles; its keys are the
    evaluated images. Prediction ids that are not GT keys are ignored with a ``UserWarning``
    and listed in ``unmatched_predictions``.
    """
    results: list[GraspImageResult] = []
    without_gt: list[str] = []
    for image_id in sorted(ground_truth):
        gt = np.asarray(ground_truth[image_id], dtype=np.float64).reshape(-1, 5)
        gt = gt[np.isfinite(gt).all(axis=1)]
        preds = _as_predictions(predictions.get(image_id, np.zeros((0, 6))), image_id)
        if len(gt) == 0:
            without_gt.append(image_id)
            continue
        correct = False
        if len(preds):
            best = preds[top1_index(preds[:, 5]), :5]
            correct = bool(grasp_correct(best, gt, angle_threshold, iou_threshold))
        results.append(GraspImageResult(image_id, correct, len(preds), len(gt)))
    unmatched = tuple(sorted(set(predictions) - set(ground_truth)))
    if unmatched:
        shown = ", ".join(unmatched[:5]) + (", ..." if len(unmatched) > 5 else "")
        warnings.warn(
            f"predictions for {len(unmatched)} image(s) not in the ground truth were ignored: {shown}",
            UserWarning,
            stacklevel=2,
        )
    return GraspEvaluation(
        per_image=tuple(results),
        images_without_gt=tuple(without_gt),
        angle_threshold=float(angle_threshold),
        iou_threshold=float(iou_threshold),
        unmatched_predictions=unmatched,
    )


def _require_dir(path: str | PathLike[str], what: str) -> Path:
    path = Path(path)
    if not path.exists():
        raise formats.MissingDataFileError(path, f"no such directory (expected {what})")
    if not path.is_dir():
        raise FormatError(path, f"is not a directory (expected {what})")
    return path


def load_grasp_predictions(pred_dir: str | PathLike[str]) -> dict[str, np.ndarray]:
    """Read every ``<image_id>.txt`` directly in a directory (lines ``cx cy w h theta score``).

    Returns image id (file stem, e.g. ``pcd0100``) -> (N, 6) in file order; hidden files are
    skipped. A malformed line or a non-finite value raises FormatError naming file and line.
    A folder without any prediction file gives ``{}`` and a ``UserWarning``.
    """
    pred_dir = _require_dir(pred_dir, "a folder of grasp prediction files <image_id>.txt")
    files = sorted(f for f in pred_dir.glob("*.txt") if f.is_file() and not f.name.startswith("."))
    if not files:
        warnings.warn(
            f"{pred_dir}: no prediction files (<image_id>.txt); every image counts as a failure",
            UserWarning,
            stacklevel=2,
        )
    return {
        f.stem: np.asarray(formats.read_grasp_predictions(f), dtype=np.float64).reshape(-1, 6) for f in files
    }


def load_cornell_ground_truth(gt_dir: str | PathLike[str]) -> dict[str, np.ndarray]:
    """Valid positive rectangles per Cornell sample (every ``*cpos.txt`` under ``gt_dir``,
    recursively): id (``pcdNNNN``) -> (G, 5); NaN rectangles are dropped by the reader."""
    samples = formats.find_cornell_samples(gt_dir)  # FormatError: missing folder, no cpos file
    out: dict[str, np.ndarray] = {}
    for sample in samples:
        out[sample.id] = np.asarray(formats.read_cornell_rects(sample.cpos).rects, dtype=np.float64).reshape(-1, 5)
    return out


def evaluate_grasp_dirs(
    pred_dir: str | PathLike[str],
    gt_dir: str | PathLike[str],
    angle_threshold: float = ANGLE_THRESHOLD,
    iou_threshold: float = IOU_THRESHOLD,
) -> GraspEvaluation:
    """:func:`evaluate_grasps` on files: ``gt_dir`` in Cornell layout, ``pred_dir`` with one
    ``pcdNNNN.txt`` per image. A missing prediction file is an image without predictions.

    Raises FormatError (file:line) for bad files; a missing directory raises
    ``formats.MissingDataFileError`` (a FormatError and a MissingFileError).
    """
    ground_truth = load_cornell_ground_truth(gt_dir)
    predictions = load_grasp_predictions(pred_dir)
    return evaluate_grasps(predictions, ground_truth, angle_threshold, iou_threshold)
