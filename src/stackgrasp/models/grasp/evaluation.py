"""Scoring a trained grasp detector on a Cornell-layout directory with the foundation metric."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from os import PathLike
from pathlib import Path

from tqdm import tqdm

from stackgrasp.data.cornell import load_cornell_input, split_digest
from stackgrasp.data.formats import CornellSample, find_cornell_samples, write_grasp_predictions
from stackgrasp.errors import StackgraspError
from stackgrasp.metrics.grasp import (
    GraspEvaluation,
    evaluate_grasps,
    load_cornell_ground_truth,
    load_grasp_predictions,
)
from stackgrasp.models.grasp.detector import GraspDetector
from stackgrasp.models.grasp.inference import predict_grasps


def write_model_predictions(
    model: GraspDetector,
    samples: Sequence[CornellSample],
    pred_dir: str | PathLike[str],
    batch_size: int = 16,
    progress: bool = True,
) -> Path:
    """Run ``model`` on ``samples`` and write ``<id>.txt`` grasp files (``cx cy w h theta score``,
    source pixels, best first) into ``pred_dir``."""
    pred_dir = Path(pred_dir)
    pred_dir.mkdir(parents=True, exist_ok=True)
    cfg = model.config
    bar = tqdm(total=len(samples), desc="predicting", unit="img", disable=not progress, leave=False)
    for start in range(0, len(samples), batch_size):
        chunk = samples[start : start + batch_size]
        images = [load_cornell_input(s, cfg.channels, cfg.depth_in_blue) for s in chunk]
        for s, (grasps, scores) in zip(chunk, predict_grasps(model, images, batch_size)):
            write_grasp_predictions(pred_dir / f"{s.id}.txt", grasps, scores)
        bar.update(len(chunk))
    bar.close()
    return pred_dir


def evaluate_grasp_model(
    model: GraspDetector,
    data_dir: str | PathLike[str],
    pred_dir: str | PathLike[str],
    ids: Sequence[str] | None = None,
    angle_threshold: float = 30.0,
    iou_threshold: float = 0.25,
    progress: bool = True,
) -> GraspEvaluation:
    """Predict on ``data_dir`` (optionally only ``ids``), write the prediction files into
    ``pred_dir`` and score them against the directory's ``cpos`` files (GPSR)."""
    samples = find_cornell_samples(data_dir)
    if ids is not None:
        wanted = set(ids)
        samples = [s for s in samples if s.id in wanted]
        missing = sorted(wanted - {s.id for s in samples})
        if missing:
            raise StackgraspError(f"{data_dir}: {len(missing)} requested images are not there (first: {missing[:3]})")
    pred_dir = Path(pred_dir)
    if pred_dir.exists():
        for old in pred_dir.glob("pcd*.txt"):
            old.unlink()  # stale predictions of another run must not be scored
    write_model_predictions(model, samples, pred_dir, progress=progress)
    gt = load_cornell_ground_truth(data_dir)
    if ids is not None:
        gt = {k: v for k, v in gt.items() if k in wanted}
    return evaluate_grasps(load_grasp_predictions(pred_dir), gt, angle_threshold, iou_threshold)


def in_sample(split: Mapping | None, ids: Sequence[str]) -> bool:
    """Whether ``ids`` are exactly the images a checkpoint trained on, so that a GPSR on them is
    an in-sample figure, not a test score.

    ``split`` is the checkpoint's ``split`` record (``train_ids_sha``, a
    :func:`~stackgrasp.data.cornell.split_digest` of its training ids); only the whole set can be
    recognised from that fingerprint, not a partial overlap. ``False`` when nothing is recorded.
    """
    sha = (split or {}).get("train_ids_sha")
    return bool(sha) and bool(ids) and sha == split_digest(list(ids))
