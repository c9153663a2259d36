"""The stage-1 named variants as :mod:`stackgrasp.models.registry` looks them up.

``DETECTION_MODELS`` = :data:`~stackgrasp.models.detection.yolo.YOLO_MODELS`
(``r-yolov3``, ``yolov3``, ``r-yolov3-tiny``, ``yolov3-tiny``).
"""

from __future__ import annotations

from typing import Any

from stackgrasp.models.detection.yolo import YOLO_MODELS, build_yolo_model
from stackgrasp.models.detection.yolo import model_info as _model_info

DETECTION_MODELS: dict[str, dict[str, Any]] = YOLO_MODELS
DEFAULT_CLASSES = 10  # the paper's dataset


def model_info(name: str, classes: int | None = None) -> dict[str, Any]:
    """``{'name', 'parameters', 'input', 'outputs', ...}`` for ``name`` with ``classes`` (default 10),
    built on the meta device (no forward pass)."""
    return _model_info(name, DEFAULT_CLASSES if classes is None else classes)


__all__ = ["DEFAULT_CLASSES", "DETECTION_MODELS", "build_yolo_model", "model_info"]
