"""Named model variants of both stages, for ``stackgrasp model info`` and benchmarks."""

from __future__ import annotations

from typing import Any

import torch

from stackgrasp.errors import StackgraspError
from stackgrasp.models import count_parameters
from stackgrasp.models.grasp.detector import GRASP_MODELS, build_grasp_model


def _detection_models() -> dict[str, Any]:
    try:
        from stackgrasp.models.detection import registry as det
    except ImportError:
        return {}
    return det.DETECTION_MODELS


def model_names() -> list[str]:
    return list(GRASP_MODELS) + list(_detection_models())


def model_info(name: str, classes: int | None = None) -> dict[str, Any]:
    """``{'name', 'parameters' (learnable), 'input' (shape), 'outputs' (raw output shapes)}``
    for the variant's default input, from a randomly initialised model."""
    if name in GRASP_MODELS:
        if classes is not None:
            raise StackgraspError(f"{name} is a grasp model: it has no classes (drop --classes)")
        model = build_grasp_model(name).eval()
        cfg = model.config
        shape = [1, cfg.in_channels, cfg.input_size, cfg.input_size]
        with torch.no_grad():
            raw = model.raw_forward(torch.zeros(shape))
        return {"name": name, "parameters": count_parameters(model), "input": shape, "outputs": [list(raw.shape)]}
    det = _detection_models()
    if name in det:
        from stackgrasp.models.detection import registry

        return registry.model_info(name, classes)
    raise StackgraspError(f"unknown model {name!r}; expected one of {', '.join(model_names())}")
