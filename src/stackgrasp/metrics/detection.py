"""Rotated-box detection metrics in the PASCAL VOC / DOTA task-1 style.

Matching (per class, over all images, VOC/DOTA rules):

1. Detections are ranked by descending score; the sort is stable, so equal scores keep
   their input order (file order for ``Task1_<class>.txt`` files).
2. Each detection takes the ground truth of its class in its image with the highest exact
   rotated IoU (:func:`stackgrasp.geometry.rbox_iou`; an IoU tie goes to the first ground
   truth in label-file order). This choice ignores whether that ground truth is already taken.
3. If that IoU is strictly greater than ``iou_threshold``: a *difficult* ground truth makes
   the detection *ignored* (neither TP nor FP); an already matched one makes it a FP
   (duplicate); otherwise it is a TP and the ground truth becomes matched. Otherwise FP.
4. ``npos`` (the recall denominator, reported as ``gt``) counts the non-difficult ground truth.

How difficult (in this project: occluded, not top-layer) objects are treated is a mode:

- ``"ignore"`` (default, DOTA/VOC): as above.
- ``"remove"``: difficult objects are deleted from the ground truth before matching, so a
  detection on an occluded object is a false positive (the paper's top-layer evaluation:
  only unoccluded objects are objects).
- ``"keep"``: the difficult flag is disregarded; every object is a normal ground truth
  (full-label evaluation).

AP is computed twice: all-point AP (VOC2010+ / DOTA: area under the precision-recall curve
after making precision monotone non-increasing) and the VOC2007 11-point AP (mean over
recall thresholds 0, 0.1, ..., 1 of the highest precision at recall >= threshold; the
thresholds are exactly ``i / 10``, not ``np.arange(0, 1.1, 0.1)``, whose 0.30000000000000004
would miss a recall of exactly 0.3). Means are taken over the classes with ``npos > 0``.
Precision and recall are also reported at a score threshold: over the detections with
``score >= score_threshold`` (ignored detections excluded), precision = TP / (TP + FP)
(0.0 when there are none) and recall = TP / npos.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from os import PathLike
from typing import Any, Literal, Protocol

import numpy as np

from stackgrasp.data import formats
from stackgrasp.geometry import rbox_iou

DifficultMode = Literal["ignore", "remove", "keep"]
_DIFFICULT_MODES = ("ignore", "remove", "keep")

#: Outcome codes of :func:`match_detections`.
TP, FP, IGNORED = 1, 0, -1


class GroundTruthLike(Protocol):
    """Labels of one image: ``rboxes`` (N, 5) cx cy w h theta_deg, ``classes`` (N,), ``difficult`` (N,) bool.

    :class:`stackgrasp.data.formats.DotaLabels` has this shape, and so has :class:`ImageLabels`.
    """

    rboxes: Any
    classes: Sequence[str]
    difficult: Any


@dataclass(frozen=True)
class ImageLabels:
    """Ground truth of one image for :func:`evaluate_detections`.

    rboxes: (N, 5) cx, cy, w, h (pixels), theta (degrees); classes: N names;
    difficult: (N,) bool (occluded objects in this project). ``difficult=None`` means all False.
    """

    rboxes: np.ndarray
    classes: Sequence[str]
    difficult: np.ndarray | None = None

    def __post_init__(self) -> None:
        rboxes = np.asarray(self.rboxes, dtype=np.float64).reshape(-1, 5)
        difficult = (
            np.zeros(len(rboxes), dtype=bool)
            if self.difficult is None
            else np.asarray(self.difficult, dtype=bool).reshape(-1)
        )
        classes = tuple(str(c) for c in self.classes)
        if not (len(rboxes) == len(classes) == len(difficult)):
            raise ValueError(
                f"ImageLabels: {len(rboxes)} boxes, {len(classes)} classes and "
                f"{len(difficult)} difficult flags must have the same length"
            )
        object.__setattr__(self, "rboxes", rboxes)
        object.__setattr__(self, "classes", classes)
        object.__setattr__(self, "difficult", difficult)


@dataclass(frozen=True)
class ClassDetections:
    """Detections of one class: image_ids (N,), scores (N,), rboxes (N, 5) cx cy w h theta_deg.

    The input order is kept; it breaks score ties (earlier first).
    """

    image_ids: Sequence[str]
    scores: np.ndarray
    rboxes: np.ndarray

    def __post_init__(self) -> None:
        ids = tuple(str(i) for i in self.image_ids)
        scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        rboxes = np.asarray(self.rboxes, dtype=np.float64).reshape(-1, 5)
        if not (len(ids) == len(scores) == len(rboxes)):
            raise ValueError(
                f"ClassDetections: {len(ids)} image ids, {len(scores)} scores and "
                f"{len(rboxes)} boxes must have the same length"
            )
        if not np.all(np.isfinite(scores)):
            bad = int(np.flatnonzero(~np.isfinite(scores))[0])
            raise ValueError(f"ClassDetections: score of detection {bad} is {scores[bad]}, not finite")
        if not np.all(np.isfinite(rboxes)):
            bad = int(np.flatnonzero(~np.isfinite(rboxes).all(axis=1))[0])
            raise ValueError(f"ClassDetections: box of detection {bad} is not finite: {rboxes[bad]}")
        object.__setattr__(self, "image_ids", ids)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "rboxes", rboxes)

    @classmethod
    def from_records(cls, records: Iterable[tuple[str, float, Any]]) -> ClassDetections:
        """Build from ``(image_id, score, rbox (5,))`` tuples, in order."""
        records = list(records)
        return cls(
            [r[0] for r in records],
            np.array([r[1] for r in records], dtype=np.float64),
            np.array([np.asarray(r[2], dtype=np.float64).reshape(5) for r in records]).reshape(-1, 5),
        )

    def __len__(self) -> int:
        return len(self.scores)


# --------------------------------------------------------------------------- AP from curves


def precision_recall(outcomes: np.ndarray, npos: int) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative (precision, recall) down a ranked list.

    outcomes: (K,) TP/FP codes (1/0) in rank order; ignored detections must be dropped first.
    Returns two (K,) float arrays; recall is NaN-free only for ``npos > 0``.
    """
    outcomes = np.asarray(outcomes).reshape(-1)
    tp = np.cumsum(outcomes == TP)
    fp = np.cumsum(outcomes == FP)
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / npos if npos > 0 else np.full(len(outcomes), np.nan)
    return precision.astype(np.float64), recall.astype(np.float64)


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """All-point AP (VOC2010+ / DOTA): area under the monotone precision envelope.

    recall, precision: (K,) cumulative values in rank order (recall non-decreasing).
    An empty list has AP 0.
    """
    recall = np.asarray(recall, dtype=np.float64).reshape(-1)
    precision = np.asarray(precision, dtype=np.float64).reshape(-1)
    if recall.size == 0:
        return 0.0
    mrec = np.concatenate(([0.0], recall, [1.0]))
    mpre = np.concatenate(([0.0], precision, [0.0]))
    # envelope: precision at recall r = best precision at any recall >= r
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def average_precision_voc07(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC2007 11-point AP: mean over t = 0, 0.1, ..., 1 of max precision at recall >= t (0 if none)."""
    recall = np.asarray(recall, dtype=np.float64).reshape(-1)
    precision = np.asarray(precision, dtype=np.float64).reshape(-1)
    total = 0.0
    for i in range(11):
        reached = recall >= i / 10.0
        total += float(precision[reached].max()) if reached.any() else 0.0
    return total / 11.0


# --------------------------------------------------------------------------- matching


def _check_mode(difficult: str) -> None:
    if difficult not in _DIFFICULT_MODES:
        raise ValueError(f"difficult must be one of {_DIFFICULT_MODES}, got {difficult!r}")


def _class_ground_truth(
    ground_truth: Mapping[str, GroundTruthLike], name: str, difficult: DifficultMode
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per image: (rboxes (g,5), difficult (g,)) of class ``name`` after applying the mode."""
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for image_id, labels in ground_truth.items():
        classes = np.asarray(list(labels.classes), dtype=object)
        rboxes = np.asarray(labels.rboxes, dtype=np.float64).reshape(-1, 5)
        flags = np.asarray(labels.difficult, dtype=bool).reshape(-1)
        keep = classes == name if len(classes) else np.zeros(0, dtype=bool)
        boxes, flags = rboxes[keep], flags[keep]
        if difficult == "remove":
            boxes, flags = boxes[~flags], flags[~flags]
        elif difficult == "keep":
            flags = np.zeros_like(flags)
        out[str(image_id)] = (boxes, flags)
    return out


def match_detections(
    detections: ClassDetections,
    ground_truth: Mapping[str, tuple[np.ndarray, np.ndarray]],
    iou_threshold: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy VOC/DOTA matching of one class's detections.

    detections: N detections. ground_truth: image_id -> (rboxes (g, 5), difficult (g,) bool)
    of this class; every detection's image must be a key.
    Returns ``order`` (N,) indices into ``detections`` by descending score (stable) and
    ``outcome`` (N,) int8 in that order: 1 TP, 0 FP, -1 ignored (matched a difficult one).
    """
    n = len(detections)
    best_iou = np.zeros(n, dtype=np.float64)
    best_gt = np.full(n, -1, dtype=np.int64)
    ids = np.asarray(detections.image_ids, dtype=object)
    for image_id in dict.fromkeys(detections.image_ids):
        boxes, _ = ground_truth[image_id]
        if len(boxes) == 0:
            continue
        idx = np.flatnonzero(ids == image_id)
        iou = np.asarray(rbox_iou(detections.rboxes[idx], boxes), dtype=np.float64)
        best_gt[idx] = np.argmax(iou, axis=1)
        best_iou[idx] = iou[np.arange(len(idx)), best_gt[idx]]

    order = np.argsort(-detections.scores, kind="stable")
    outcome = np.full(n, FP, dtype=np.int8)
    taken = {k: np.zeros(len(v[0]), dtype=bool) for k, v in ground_truth.items()}
    for rank, d in enumerate(order):
        if best_gt[d] < 0 or not best_iou[d] > iou_threshold:
            continue
        image_id, j = detections.image_ids[d], best_gt[d]
        if ground_truth[image_id][1][j]:
            outcome[rank] = IGNORED
        elif not taken[image_id][j]:
            taken[image_id][j] = True
            outcome[rank] = TP
    return order, outcome


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class ClassResult:
    """Metrics of one class. ``ap``/``ap_voc07``/``recall`` are None when ``gt == 0``."""

    name: str
    gt: int  # npos: ground truth that counts (non-difficult in 'ignore'/'remove' modes)
    detections: int  # detections on evaluated images, all scores
    ap: float | None
    ap_voc07: float | None
    precision: float  # at the score threshold; 0.0 without detections there
    recall: float | None  # at the score threshold
    tp: int  # at the score threshold
    fp: int  # at the score threshold
    ignored: int  # at the score threshold (matched a difficult object, 'ignore' mode)
    curve_precision: np.ndarray = field(repr=False)  # (K,) over ranked non-ignored detections
    curve_recall: np.ndarray = field(repr=False)  # (K,)
    curve_scores: np.ndarray = field(repr=False)  # (K,)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict: ap, ap_voc07, precision, recall, gt, detections, tp, fp, ignored."""
        return {
            "ap": self.ap,
            "ap_voc07": self.ap_voc07,
            "precision": self.precision,
            "recall": self.recall,
            "gt": self.gt,
            "detections": self.detections,
            "tp": self.tp,
            "fp": self.fp,
            "ignored": self.ignored,
        }


@dataclass(frozen=True)
class DetectionEvaluation:
    """Result of :func:`evaluate_detections`. ``map``/``map_voc07`` are None if no class has ground truth."""

    classes: dict[str, ClassResult]
    iou_threshold: float
    score_threshold: float
    difficult: DifficultMode
    images: int
    unmatched_images: tuple[str, ...] = ()  # detection image ids not in the ground truth (ignored)

    def _mean(self, key: str) -> float | None:
        values = [getattr(c, key) for c in self.classes.values() if c.gt > 0]
        return float(np.mean(values)) if values else None

    @property
    def map(self) -> float | None:
        """Mean all-point AP over classes with ground truth."""
        return self._mean("ap")

    @property
    def map_voc07(self) -> float | None:
        """Mean 11-point AP over classes with ground truth."""
        return self._mean("ap_voc07")

    @property
    def precision(self) -> float:
        """Micro precision at the score threshold, all classes (0.0 without detections)."""
        tp = sum(c.tp for c in self.classes.values())
        fp = sum(c.fp for c in self.classes.values())
        return tp / (tp + fp) if tp + fp else 0.0

    @property
    def recall(self) -> float | None:
        """Micro recall at the score threshold, all classes (None without ground truth)."""
        npos = sum(c.gt for c in self.classes.values())
        return sum(c.tp for c in self.classes.values()) / npos if npos else None

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict: map, map_voc07, precision, recall (micro), thresholds, classes -> name -> {...}."""
        return {
            "map": self.map,
            "map_voc07": self.map_voc07,
            "precision": self.precision,
            "recall": self.recall,
            "iou_threshold": self.iou_threshold,
            "score_threshold": self.score_threshold,
            "difficult": self.difficult,
            "images": self.images,
            "unmatched_images": list(self.unmatched_images),
            "classes": {name: c.to_json() for name, c in self.classes.items()},
        }


def _evaluate_class(
    name: str,
    dets: ClassDetections,
    gt: dict[str, tuple[np.ndarray, np.ndarray]],
    iou_threshold: float,
    score_threshold: float,
) -> ClassResult:
    npos = int(sum(int((~flags).sum()) for _, flags in gt.values()))
    order, outcome = match_detections(dets, gt, iou_threshold)
    scores = dets.scores[order]
    counted = outcome != IGNORED
    precision, recall = precision_recall(outcome[counted], npos)
    above = scores >= score_threshold
    tp = int(np.sum(above & (outcome == TP)))
    fp = int(np.sum(above & (outcome == FP)))
    ignored = int(np.sum(above & (outcome == IGNORED)))
    return ClassResult(
        name=name,
        gt=npos,
        detections=len(dets),
        ap=average_precision(recall, precision) if npos > 0 else None,
        ap_voc07=average_precision_voc07(recall, precision) if npos > 0 else None,
        precision=tp / (tp + fp) if tp + fp else 0.0,
        recall=tp / npos if npos > 0 else None,
        tp=tp,
        fp=fp,
        ignored=ignored,
        curve_precision=precision,
        curve_recall=recall,
        curve_scores=scores[counted],
    )


def evaluate_detections(
    detections: Mapping[str, ClassDetections],
    ground_truth: Mapping[str, GroundTruthLike],
    iou_threshold: float = 0.5,
    score_threshold: float = 0.5,
    difficult: DifficultMode = "ignore",
    classes: Sequence[str] | None = None,
) -> DetectionEvaluation:
    """Per-class AP (all-point and VOC07), precision and recall of rotated detections.

    detections: class name -> :class:`ClassDetections`. ground_truth: image_id -> labels with
    ``rboxes`` (N, 5), ``classes`` (N,), ``difficult`` (N,) (e.g. ``DotaLabels``); its keys are
    the evaluated images (an image without objects is an empty entry). Detections on images
    that are not keys are left out, with a ``UserWarning``, and listed in ``unmatched_images``.
    difficult: ``"ignore"`` | ``"remove"`` | ``"keep"`` (module docstring).
    classes: the classes to report (default: every class with ground truth or detections,
    sorted); a listed class without either gets AP 0 if it has ground truth, else AP None.
    """
    _check_mode(difficult)
    gt_ids = {str(k) for k in ground_truth}
    if classes is None:
        names: set[str] = set(detections)
        for labels in ground_truth.values():
            names.update(str(c) for c in labels.classes)
        classes = sorted(names)
    unmatched: dict[str, None] = {}
    results: dict[str, ClassResult] = {}
    for name in classes:
        dets = detections.get(name, ClassDetections([], np.zeros(0), np.zeros((0, 5))))
        if not isinstance(dets, ClassDetections):
            raise TypeError(f"detections[{name!r}] must be a ClassDetections, got {type(dets).__name__}")
        inside = np.array([i in gt_ids for i in dets.image_ids], dtype=bool)
        if not inside.all():
            unmatched.update(dict.fromkeys(i for i, ok in zip(dets.image_ids, inside) if not ok))
            idx = np.flatnonzero(inside)
            dets = ClassDetections([dets.image_ids[i] for i in idx], dets.scores[idx], dets.rboxes[idx])
        gt = _class_ground_truth(ground_truth, name, difficult)
        results[name] = _evaluate_class(name, dets, gt, iou_threshold, score_threshold)
    if unmatched:
        shown = ", ".join(list(unmatched)[:5]) + (", ..." if len(unmatched) > 5 else "")
        warnings.warn(
            f"detections on {len(unmatched)} image(s) without ground truth were ignored: {shown}",
            UserWarning,
            stacklevel=2,
        )
    return DetectionEvaluation(
        classes=results,
        iou_threshold=float(iou_threshold),
        score_threshold=float(score_threshold),
        difficult=difficult,
        images=len(ground_truth),
        unmatched_images=tuple(unmatched),
    )


# --------------------------------------------------------------------------- directories


def load_task1_detections(pred_dir: str | PathLike[str]) -> dict[str, ClassDetections]:
    """Read the ``Task1_<class>.txt`` files of a directory -> class -> :class:`ClassDetections`
    (file order kept; boxes from the corners as object boxes)."""
    raw = formats.read_dota_task1_dir(pred_dir)  # FormatError (file:line); missing dir too
    return {
        str(name): ClassDetections(list(d.image_ids), np.asarray(d.scores), np.asarray(d.rboxes))
        for name, d in raw.items()
    }


def evaluate_detection_dirs(
    pred_dir: str | PathLike[str],
    gt_dir: str | PathLike[str],
    iou_threshold: float = 0.5,
    score_threshold: float = 0.5,
    difficult: DifficultMode = "ignore",
) -> DetectionEvaluation:
    """:func:`evaluate_detections` on files: ``gt_dir`` holds DOTA label files ``<image_id>.txt``
    (every file is an evaluated image), ``pred_dir`` holds ``Task1_<class>.txt`` files.

    Raises FormatError (file:line) for bad files; a missing directory raises
    ``formats.MissingDataFileError`` (a FormatError and a MissingFileError).
    """
    _check_mode(difficult)
    detections = load_task1_detections(pred_dir)
    ground_truth = formats.read_dota_label_dir(gt_dir)  # FormatError if it holds no label file
    return evaluate_detections(
        detections,
        ground_truth,
        iou_threshold=iou_threshold,
        score_threshold=score_threshold,
        difficult=difficult,
    )
