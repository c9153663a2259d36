"""Darknet weight files (``darknet53.conv.74``, ``yolov3.weights``, ``yolov3-tiny.weights``).

Format (little-endian): a header of three int32 ``major, minor, revision``, then ``seen``
(images seen in training) as int64 when ``major * 10 + minor >= 2`` (and both < 1000), else
int32; then float32 values per conv layer in cfg order (:meth:`YOLOv3.darknet_layers`): with
batch norm ``beta, gamma, running_mean, running_var`` (``C_out`` each), without it the conv
bias (``C_out``); then the conv weights ``(C_out, C_in, k, k)`` row-major. There are no
layer markers, so a file is only known to fit when its size does: the loader checks that the
file is consumed exactly and never loads a layer from the wrong offset.

What :func:`load_darknet_weights` accepts (``part='auto'``):

* the whole model (e.g. ``yolov3.weights`` into ``yolov3`` with 80 classes): all layers;
* the backbone only (``darknet53.conv.74``: 52 convs, 162,482,580 bytes): backbone layers,
  the neck and head are reported as skipped; more generally the first ``k`` conv layers
  (any ``darknet partial`` cut, e.g. ``yolov3-tiny.conv.15``): layout ``'prefix'``;
* the whole model with another output size per anchor (other class count, or with/without
  the angle: ``yolov3.weights`` into a 10-class R-YOLOv3): everything but the output convs,
  which are skipped and reported.

Anything else raises :class:`~stackgrasp.errors.FormatError` naming the file and how many
bytes were left over or missing.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np
import torch
from torch import nn

from stackgrasp.errors import FormatError, MissingFileError, StackgraspError

PARTS = ("auto", "all", "backbone")
DEFAULT_VERSION = (0, 2, 0)


def header_size(major: int, minor: int) -> int:
    """Bytes of the header: 20 (int64 ``seen``) for version >= 0.2, else 16."""
    return 20 if (major * 10 + minor >= 2 and major < 1000 and minor < 1000) else 16


def _layer_tensors(conv: nn.Conv2d, bn: nn.BatchNorm2d | None) -> list[torch.Tensor]:
    """The tensors of one conv layer in file order."""
    if bn is not None:
        return [bn.bias, bn.weight, bn.running_mean, bn.running_var, conv.weight]
    if conv.bias is None:
        raise StackgraspError("a darknet conv without batch norm must have a bias")
    return [conv.bias, conv.weight]


def _layer_floats(conv: nn.Conv2d, bn: nn.BatchNorm2d | None) -> int:
    return sum(t.numel() for t in _layer_tensors(conv, bn))


def _layers(model: nn.Module, backbone_only: bool) -> list[tuple[str, nn.Conv2d, nn.BatchNorm2d | None]]:
    layers = model.darknet_layers()
    return layers[: model.num_backbone_layers] if backbone_only else layers


def darknet_weights_nbytes(
    model: nn.Module, backbone_only: bool = False, version: tuple[int, int, int] = DEFAULT_VERSION
) -> int:
    """Size in bytes of the darknet weight file of ``model`` (or of its backbone: ``.conv.74``)."""
    floats = sum(_layer_floats(c, b) for _, c, b in _layers(model, backbone_only))
    return header_size(version[0], version[1]) + 4 * floats


def write_darknet_weights(
    model: nn.Module,
    path: str | PathLike[str],
    backbone_only: bool = False,
    version: tuple[int, int, int] = DEFAULT_VERSION,
    seen: int = 0,
) -> int:
    """Writes ``model``'s convs (all, or the backbone's) as a darknet weight file; returns its size."""
    major, minor, revision = version
    with open(path, "wb") as f:
        f.write(struct.pack("<3i", major, minor, revision))
        f.write(struct.pack("<q" if header_size(major, minor) == 20 else "<i", seen))
        for _, conv, bn in _layers(model, backbone_only):
            for t in _layer_tensors(conv, bn):
                f.write(t.detach().to("cpu", torch.float32).contiguous().numpy().astype("<f4").tobytes())
        return f.tell()


@dataclass
class DarknetLoadReport:
    """What :func:`load_darknet_weights` did: ``loaded`` and ``skipped`` layer names (with why)."""

    path: str
    version: tuple[int, int, int]
    seen: int
    layout: str  # 'all' | 'backbone' | 'prefix' | 'other-head' (see the module docstring)
    loaded: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)

    def summary(self) -> str:
        s = f"{self.path}: loaded {len(self.loaded)} conv layers"
        if self.skipped:
            s += f", skipped {len(self.skipped)}: " + "; ".join(f"{n} ({why})" for n, why in self.skipped)
        return s


def _read_header(path: Path, data: bytes) -> tuple[tuple[int, int, int], int, int]:
    if len(data) < 12:
        raise FormatError(path, f"{len(data)} bytes: too short for a darknet weights header (at least 16 bytes)")
    major, minor, revision = struct.unpack_from("<3i", data, 0)
    hs = header_size(major, minor)
    if len(data) < hs:
        raise FormatError(path, f"{len(data)} bytes: too short for a darknet weights header ({hs} bytes)")
    (seen,) = struct.unpack_from("<q" if hs == 20 else "<i", data, 12)
    return (major, minor, revision), seen, hs


def _describe_mismatch(body: int, sizes: list[int], names: list[str], backbone_floats: int, what: str) -> str:
    """Why a file of ``body`` weight bytes fits no layout: bytes left over or missing, and where it ends."""
    total = 4 * sum(sizes)
    if body > total:
        return (
            f"does not fit {what}: {body - total} bytes left over after its last conv layer "
            f"({body} bytes of weights, {total} expected; {4 * backbone_floats} would be a backbone-only file)"
        )
    # where does the file end?
    pos, i = 0, 0
    while i < len(sizes) and pos + 4 * sizes[i] <= body:
        pos += 4 * sizes[i]
        i += 1
    where = f"; it ends inside conv layer {i + 1} of {len(sizes)} ({names[i]})" if i < len(sizes) else ""
    return (
        f"does not fit {what}: {total - body} bytes missing "
        f"({body} bytes of weights, {total} expected for the whole model, "
        f"{4 * backbone_floats} for the backbone){where}"
    )


def load_darknet_weights(model: nn.Module, path: str | PathLike[str], part: str = "auto") -> DarknetLoadReport:
    """Loads a darknet weight file into ``model`` (a :class:`~.yolo.YOLOv3`), checking it fits exactly.

    Args:
        model: the detector (its :meth:`darknet_layers` give the file order).
        path: the weight file.
        part: ``'auto'`` (any of the layouts in the module docstring), ``'all'`` (the file
            must hold exactly the whole model) or ``'backbone'`` (load only the backbone, from
            any fitting file that covers it).

    Returns:
        A :class:`DarknetLoadReport`; skipped layers keep their current values.

    Raises:
        MissingFileError: no such file.
        FormatError: the file does not fit the model (message: file, bytes left over or missing).
    """
    if part not in PARTS:
        raise StackgraspError(f"part must be one of {', '.join(PARTS)}, got {part!r}")
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"darknet weights file not found: {path}")
    data = path.read_bytes()
    version, seen, hs = _read_header(path, data)
    body = len(data) - hs
    if body % 4:
        raise FormatError(
            path, f"{len(data)} bytes: the weights after the {hs}-byte header are not whole float32 values"
        )
    layers = model.darknet_layers()
    sizes = [_layer_floats(c, b) for _, c, b in layers]
    nb = model.num_backbone_layers
    per_anchor = model.box_coder.layout.per_anchor
    cfg = model.config
    what = f"this model ({cfg.backbone}, width {cfg.width}, {cfg.num_classes} classes, rotated={cfg.rotated})"

    layout, file_sizes, d_file = _match_layout(body // 4, layers, sizes, nb, per_anchor)
    if file_sizes is None:
        raise FormatError(path, _describe_mismatch(body, sizes, [n for n, _, _ in layers], sum(sizes[:nb]), what))
    n_file = sum(1 for fs in file_sizes if fs is not None)
    if part == "all" and layout != "all":
        kind = f"{d_file} outputs per anchor" if layout == "other-head" else f"{n_file} conv layers"
        raise FormatError(
            path,
            f"part='all' needs exactly the whole model ({len(layers)} conv layers, {per_anchor} outputs per anchor); "
            f"the file has {kind}",
        )
    if part == "backbone" and n_file < nb:
        raise FormatError(path, f"holds only the first {n_file} conv layers, the backbone of {what} has {nb}")

    values = np.frombuffer(data, dtype="<f4", offset=hs)
    report = DarknetLoadReport(str(path), version, seen, layout)
    pos = 0
    with torch.no_grad():
        for i, ((name, conv, bn), own, fs) in enumerate(zip(layers, sizes, file_sizes)):
            if fs is None:
                report.skipped.append((name, "not in the file"))
                continue
            if part == "backbone" and i >= nb:
                report.skipped.append((name, "part='backbone'"))
            elif fs != own:
                report.skipped.append((name, f"output conv: file has {d_file} channels per anchor, model {per_anchor}"))
            else:
                off = pos
                for t in _layer_tensors(conv, bn):
                    t.copy_(torch.from_numpy(values[off : off + t.numel()].astype(np.float32)).view_as(t))
                    off += t.numel()
                report.loaded.append(name)
            pos += fs
    if pos != body // 4:  # cannot happen: every layout above accounts for each value
        raise AssertionError(f"{path}: read {pos} of {body // 4} values")
    return report


def _match_layout(
    n: int, layers: list, sizes: list[int], nb: int, per_anchor: int
) -> tuple[str, list[int | None] | None, int]:
    """Which layout a file of ``n`` floats has: ``(layout, floats per layer or None if absent,
    channels per anchor in the file)``; ``(.., None, ..)`` when none fits."""
    if n == sum(sizes):
        return "all", list(sizes), per_anchor
    prefix = np.cumsum(sizes).tolist()
    if n in prefix:  # the first k layers, as darknet's `partial` writes them (.conv.74: k = 52)
        k = prefix.index(n) + 1
        return ("backbone" if k == nb else "prefix"), sizes[:k] + [None] * (len(sizes) - k), per_anchor
    # the same layers with D' channels per anchor in the output convs (no BN): each then
    # holds A_s * D' * (C_in k k + 1) floats
    outs = [i for i, (_, _, bn) in enumerate(layers) if bn is None]
    per_d = {i: layers[i][1].out_channels // per_anchor * (layers[i][1].weight[0].numel() + 1) for i in outs}
    rest = n - (sum(sizes) - sum(sizes[i] for i in outs))
    if outs and rest > 0 and rest % sum(per_d.values()) == 0:
        d_file = rest // sum(per_d.values())
        return "other-head", [per_d[i] * d_file if i in per_d else sz for i, sz in enumerate(sizes)], d_file
    return "", None, 0
