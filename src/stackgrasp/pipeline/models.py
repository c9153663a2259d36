"""The two models of the pipeline: default files, loading with errors that say which file is wrong.

Defaults are the package's own files (:data:`MODELS_DIR`, also reached as the repository's
``models/``), so they work from any working directory and in a wheel install: ``sim-detector.pt`` (stage 1) and
``sim-grasp.pt`` (stage 2, trained on simulated object crops). :func:`resolve_weights` is the one
place that turns "no path given" into a default file, or a message naming the option to pass.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

import torch

from stackgrasp.errors import MissingFileError, StackgraspError
from stackgrasp.models.detection.yolo import CHECKPOINT_KIND as DETECTOR_KIND
from stackgrasp.models.detection.yolo import YOLOv3, load_yolo_model
from stackgrasp.models.grasp.detector import CHECKPOINT_KIND as GRASP_KIND
from stackgrasp.models.grasp.detector import GraspDetector, load_grasp_model

__all__ = ["DEFAULT_WEIGHTS", "MODELS_DIR", "checkpoint_kind", "default_weights", "load_detector", "load_grasp_detector", "resolve_weights"]

MODELS_DIR = Path(__file__).resolve().parents[1] / "weights"
"""The committed model files, package data of :mod:`stackgrasp.weights` (the repository's ``models/`` points
there), so an installed wheel finds them as an editable checkout does."""

DEFAULT_WEIGHTS = {"detector": "sim-detector.pt", "grasp": "sim-grasp.pt"}
_OPTION = {"detector": "--detector-weights", "grasp": "--grasp-weights"}
_WHAT = {DETECTOR_KIND: "an object-detector (stage 1)", GRASP_KIND: "a grasp-detector (stage 2)"}


def default_weights(stage: str) -> Path:
    """The default checkpoint path of ``stage`` (``'detector'`` or ``'grasp'``); it may not exist."""
    if stage not in DEFAULT_WEIGHTS:
        raise ValueError(f"stage must be 'detector' or 'grasp', got {stage!r}")
    return MODELS_DIR / DEFAULT_WEIGHTS[stage]


def resolve_weights(path: str | PathLike[str] | None, stage: str) -> Path:
    """``path``, or the stage's default when ``None``; a one-line :class:`MissingFileError` when the file is absent."""
    if path is None:
        p = default_weights(stage)
        if not p.is_file():
            hint = " (not trained yet; models/cornell-rgd.pt is a Cornell-trained one)" if stage == "grasp" else ""
            raise MissingFileError(f"no {stage} model given and the default {p} does not exist{hint}: pass {_OPTION[stage]} FILE")
        return p
    p = Path(path)
    if not p.is_file():
        raise MissingFileError(f"{stage} weights not found: {p} ({_OPTION[stage]})")
    return p


def checkpoint_kind(path: Path) -> str | None:
    """The ``kind`` a checkpoint file declares (``None``: unreadable or none)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - unreadable: the loader's own message stands
        return None
    return ckpt.get("kind") if isinstance(ckpt, dict) else None


def _load(path: str | PathLike[str] | None, stage: str, loader, expected: str, map_location):
    p = resolve_weights(path, stage)
    try:
        return loader(p, map_location=map_location)
    except StackgraspError as err:
        kind = checkpoint_kind(p)
        if kind in _WHAT and kind != expected:
            raise StackgraspError(f"{p}: {_WHAT[kind]} checkpoint given as the {stage} model ({_OPTION[stage]})") from None
        raise StackgraspError(f"{stage} model ({_OPTION[stage]}): {err}") from None


def load_detector(path: str | PathLike[str] | None = None, map_location: str | torch.device = "cpu") -> YOLOv3:
    """The stage-1 detector from ``path`` (default :func:`default_weights`), in eval mode."""
    return _load(path, "detector", load_yolo_model, DETECTOR_KIND, map_location)


def load_grasp_detector(path: str | PathLike[str] | None = None, map_location: str | torch.device = "cpu") -> GraspDetector:
    """The stage-2 grasp detector from ``path`` (default :func:`default_weights`), in eval mode."""
    return _load(path, "grasp", load_grasp_model, GRASP_KIND, map_location)
