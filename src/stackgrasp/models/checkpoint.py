"""Checkpoint files shared by both stages: weights (optionally fp16) + config, read back with checks."""

from __future__ import annotations

from os import PathLike
from pathlib import Path
from typing import Any

import torch
from torch import nn

from stackgrasp.errors import MissingFileError, StackgraspError
from stackgrasp.utils.io import torch_save_atomic


def storage_state_dict(model: nn.Module, half: bool = False, keep_fp32: tuple[str, ...] = ()) -> dict[str, torch.Tensor]:
    """A copy of ``model``'s state; floating tensors in fp16 when ``half``, except keys
    starting with one of ``keep_fp32`` (geometry such as anchors, which fp16 would round)."""
    return {
        k: (v.half() if half and v.is_floating_point() and not k.startswith(keep_fp32) else v).clone()
        for k, v in model.state_dict().items()
    }


def read_checkpoint(path: str | PathLike[str], kind: str, what: str, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint dict of ``kind`` (e.g. ``stackgrasp.grasp_detector``); clear errors
    for a missing file, an unreadable one, or one of another kind (``what`` names it)."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"weights file not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means "not a checkpoint"
        first = (str(err).strip().splitlines() or [""])[0]
        first = first if len(first) <= 100 else first[:97] + "..."
        raise StackgraspError(f"{path}: not a readable checkpoint ({type(err).__name__}: {first})") from err
    found = ckpt.get("kind") if isinstance(ckpt, dict) else None
    if found != kind:
        raise StackgraspError(f"{path}: not a stackgrasp {what} checkpoint (kind={found!r})")
    return ckpt


#: Checkpoint key of the per-output-channel scales of int8-stored weights (``export --int8``).
INT8_SCALES = "int8_scales"


def quantize_int8(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric per-output-channel int8: ``w (C, ...)`` -> ``(q int8 (C, ...), scale fp32 (C,))``
    with ``w ~= q * scale`` and ``|w - q * scale| <= scale / 2``; an all-zero channel gets scale 1."""
    w = w.detach().float()
    amax = w.abs().reshape(w.shape[0], -1).amax(1)
    scale = torch.where(amax > 0, amax / 127.0, torch.ones_like(amax))
    shape = (-1,) + (1,) * (w.ndim - 1)
    q = torch.round(w / scale.view(shape)).clamp(-127, 127).to(torch.int8)
    return q, scale


def dequantize_int8(q: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`quantize_int8`: ``q (C, ...) int8``, ``scale (C,)`` -> fp32."""
    return q.float() * scale.float().view((-1,) + (1,) * (q.ndim - 1))


def load_weights(model: nn.Module, ckpt: dict[str, Any], path: str | PathLike[str]) -> nn.Module:
    """Load ``ckpt['state_dict']`` (fp32, fp16, or int8 weights with ``ckpt['int8_scales']``)
    into ``model``; returns it in eval mode. A training run's ``last.pt`` gives its EMA weights
    when it kept an EMA (:func:`training_weights`), as its validation and its export do."""
    scales = ckpt.get(INT8_SCALES) or {}
    state = {}
    for k, v in training_weights(ckpt)[0].items():
        if k in scales:
            if v.dtype != torch.int8 or scales[k].shape != (v.shape[0],):
                raise StackgraspError(f"{path}: int8 weight {k!r} does not match its scales")
            state[k] = dequantize_int8(v, scales[k])
        elif v.dtype == torch.int8:
            raise StackgraspError(f"{path}: int8 weight {k!r} has no scales ({INT8_SCALES!r})")
        else:
            state[k] = v.float() if v.is_floating_point() else v
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        raise StackgraspError(f"{path}: weights do not fit the stored config ({err})") from err
    return model.eval()


def training_weights(ckpt: dict[str, Any], use_ema: bool = True) -> tuple[dict[str, torch.Tensor], str]:
    """The weights a checkpoint of a training run stands for, and where they came from:
    the EMA of the weights when the run kept one (the weights its validation scored) and
    ``use_ema``, else the raw ``state_dict`` (``'ema'`` or ``'model'``)."""
    ema = (ckpt.get("train_state") or {}).get("ema")
    if use_ema and ema is not None:
        return dict(ema), "ema"
    return dict(ckpt["state_dict"]), "model"


def export_checkpoint(
    src: str | PathLike[str], dst: str | PathLike[str], half: bool = True, int8: bool = False, use_ema: bool = True
) -> dict[str, Any]:
    """Copy a checkpoint of either stage without its training state, weights in fp16 when
    ``half`` (geometry buffers such as anchors stay fp32); written atomically. Returns the
    exported dict.

    A ``last.pt`` of a run with an EMA exports the EMA weights (what its validation scored)
    unless ``use_ema`` is false; ``weights_source`` in the result says which.

    ``int8`` also stores every conv / linear weight (floating, 2 or more dimensions) as int8 with
    one scale per output channel (:func:`quantize_int8`): about a quarter of the fp32 size. The
    loaded model computes in fp32 with the dequantized weights, so re-measure its accuracy."""
    src = Path(src)
    if not src.is_file():
        raise MissingFileError(f"weights file not found: {src}")
    try:
        ckpt = torch.load(src, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001
        raise StackgraspError(f"{src}: not a readable checkpoint ({err})") from err
    if not isinstance(ckpt, dict) or not str(ckpt.get("kind", "")).startswith("stackgrasp."):
        raise StackgraspError(f"{src}: not a stackgrasp checkpoint")
    source, out_source = training_weights(ckpt, use_ema)
    out = {k: v for k, v in ckpt.items() if k != "train_state"}
    if "train_state" in ckpt:
        out["weights_source"] = out_source
    state, scales = {}, {}
    for k, v in source.items():
        if not v.is_floating_point() or "anchor" in k:  # geometry buffers are never rounded
            state[k] = v
        elif int8 and v.ndim >= 2:
            state[k], scale = quantize_int8(v)
            scales[k] = scale.half() if half else scale
        else:
            state[k] = v.half() if half else v
    out["state_dict"] = state
    if int8:
        out[INT8_SCALES] = scales
    torch_save_atomic(out, dst)
    return out
