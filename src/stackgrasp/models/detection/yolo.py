"""R-YOLOv3 / YOLOv3: the stage-1 top-layer object detector (paper section 3.3, DESIGN.md section 1).

``YOLOv3`` composes a Darknet backbone (:mod:`.darknet`), the cfg's upsampling neck
(:class:`YOLOv3Neck` / :class:`YOLOv3TinyNeck`), a :class:`YOLOHead` of 1x1 output convs, a
:class:`~.box_coder.YOLOBoxCoder`, a :class:`~.target.YOLOTargetAssigner`, the
:class:`~.loss.YOLOLoss` and a :class:`~.decode.YOLOPostProcessor`. ``rotated=True`` adds the
angle outputs (R-YOLOv3), ``rotated=False`` is plain axis-aligned YOLOv3 whose layout matches
darknet's ``yolov3.weights``. Images go in as float RGB ``(B, 3, H, W)`` in ``[0, 1]`` (darknet
has no mean/std normalisation), ``H`` and ``W`` multiples of 32; boxes come out in input pixels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from os import PathLike
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from stackgrasp.errors import StackgraspError
from stackgrasp.models import count_parameters
from stackgrasp.models.checkpoint import load_weights, read_checkpoint, storage_state_dict
from stackgrasp.models.detection.anchors import (
    YOLOV3_ANCHORS,
    YOLOV3_MASKS,
    YOLOV3_TINY_ANCHORS,
    YOLOV3_TINY_MASKS,
    check_anchors,
    oriented_anchors,
)
from stackgrasp.models.detection.box_coder import THETA_ENCODINGS, YOLOBoxCoder, YOLOGrid, make_grid
from stackgrasp.models.detection.darknet import BACKBONES, ConvBNAct, build_darknet, scaled
from stackgrasp.models.detection.decode import YOLOPostProcessor
from stackgrasp.models.detection.loss import CONF_LOSSES, YOLOLoss
from stackgrasp.models.detection.target import YOLOTargetAssigner

# ------------------------------------------------------------------------------ neck and head


class DetectionBlock(nn.Module):
    """yolov3.cfg's five alternating 1x1/3x3 convs (-> ``route``, ``mid`` channels) and the
    3x3 conv before the output (-> ``out``, ``2 mid`` channels)."""

    def __init__(self, in_channels: int, mid: int):
        super().__init__()
        self.convs = nn.Sequential(
            ConvBNAct(in_channels, mid, 1),
            ConvBNAct(mid, 2 * mid, 3),
            ConvBNAct(2 * mid, mid, 1),
            ConvBNAct(mid, 2 * mid, 3),
            ConvBNAct(2 * mid, mid, 1),
        )
        self.out = ConvBNAct(mid, 2 * mid, 3)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        route = self.convs(x)
        return route, self.out(route)


class YOLOv3Neck(nn.Module):
    """The upsampling head of yolov3.cfg (layers 75-105 without the output convs).

    ``(C3, C4, C5)`` (strides 8, 16, 32) -> ``(P5, P4, P3)``, coarsest first, with
    ``(1024w, 512w, 256w)`` channels. Between scales: 1x1 conv to half the route's channels,
    2x nearest upsampling, concatenation ``[upsampled, backbone feature]`` (``[route] -1, 61``).
    """

    def __init__(self, in_channels: tuple[int, ...], width: float = 1.0):
        super().__init__()
        c3, c4, c5 = in_channels
        m5, m4, m3 = scaled(512, width), scaled(256, width), scaled(128, width)
        self.block5 = DetectionBlock(c5, m5)
        self.lateral5 = ConvBNAct(m5, m4, 1)
        self.block4 = DetectionBlock(m4 + c4, m4)
        self.lateral4 = ConvBNAct(m4, m3, 1)
        self.block3 = DetectionBlock(m3 + c3, m3)
        self.out_channels: tuple[int, ...] = (2 * m5, 2 * m4, 2 * m3)

    def forward(self, feats: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        c3, c4, c5 = feats
        r5, p5 = self.block5(c5)
        r4, p4 = self.block4(torch.cat([F.interpolate(self.lateral5(r5), scale_factor=2.0, mode="nearest"), c4], 1))
        _, p3 = self.block3(torch.cat([F.interpolate(self.lateral4(r4), scale_factor=2.0, mode="nearest"), c3], 1))
        return [p5, p4, p3]

    def darknet_groups(self, prefix: str) -> list[list[tuple[str, ConvBNAct]]]:
        """Convs in cfg order, split by the output convs: ``groups[s]`` precede output ``s``."""
        def convs(name: str) -> list[tuple[str, ConvBNAct]]:
            mod = getattr(self, name)
            return [
                (f"{prefix}{name}.{n}" if n else f"{prefix}{name}", m)
                for n, m in mod.named_modules()
                if isinstance(m, ConvBNAct)
            ]

        return [convs("block5"), convs("lateral5") + convs("block4"), convs("lateral4") + convs("block3")]


class YOLOv3TinyNeck(nn.Module):
    """yolov3-tiny.cfg's head without output convs (layers 13-21).

    ``(C4, C5)`` (strides 16, 32) -> ``(P5, P4)`` with ``(512w, 256w)`` channels.
    """

    def __init__(self, in_channels: tuple[int, ...], width: float = 1.0):
        super().__init__()
        c4, c5 = in_channels
        m = scaled(256, width)
        self.reduce = ConvBNAct(c5, m, 1)  # layer 13 (the route)
        self.out5 = ConvBNAct(m, scaled(512, width), 3)  # layer 14
        self.lateral = ConvBNAct(m, scaled(128, width), 1)  # layer 18
        self.out4 = ConvBNAct(scaled(128, width) + c4, scaled(256, width), 3)  # layer 21
        self.out_channels: tuple[int, ...] = (scaled(512, width), scaled(256, width))

    def forward(self, feats: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        c4, c5 = feats
        r = self.reduce(c5)
        p4 = self.out4(torch.cat([F.interpolate(self.lateral(r), scale_factor=2.0, mode="nearest"), c4], 1))
        return [self.out5(r), p4]

    def darknet_groups(self, prefix: str) -> list[list[tuple[str, ConvBNAct]]]:
        return [
            [(f"{prefix}reduce", self.reduce), (f"{prefix}out5", self.out5)],
            [(f"{prefix}lateral", self.lateral), (f"{prefix}out4", self.out4)],
        ]


class YOLOHead(nn.Module):
    """The per-scale 1x1 output convs (linear, with bias): ``(B, C_s, H, W) -> (B, A_s D, H, W)``.

    The objectness bias starts at ``log(0.01 / 0.99)`` (a 1% prior), so that the no-object
    term does not dominate the first steps from scratch.
    """

    def __init__(self, in_channels: tuple[int, ...], anchors_per_scale: list[int], per_anchor: int, conf_index: int):
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv2d(c, a * per_anchor, 1) for c, a in zip(in_channels, anchors_per_scale))
        self.per_anchor = per_anchor
        if any(p.is_meta for p in self.parameters()):
            return
        with torch.no_grad():
            for conv in self.convs:
                bias = conv.bias.view(-1, per_anchor)
                bias[:, conf_index] = -4.595

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        return [conv(f) for conv, f in zip(self.convs, feats)]


# ------------------------------------------------------------------------------ config


@dataclass
class YOLOModelConfig:
    """Everything needed to rebuild a stage-1 detector (stored in checkpoints).

    Sizes in network-input pixels, angles in degrees. ``anchors`` are ``(w, h)`` at
    ``input_size``; ``anchor_masks[s]`` the anchors of output ``s`` (coarsest first).
    """

    backbone: str = "darknet53"  # darknet53 | darknet-tiny
    width: float = 1.0  # channel multiplier (1.0 = the darknet cfg)
    rotated: bool = True  # R-YOLOv3 (angle output) or axis-aligned YOLOv3
    theta_encoding: str = "linear"  # linear (paper: sigmoid -> theta / 180) | cos_sin
    num_classes: int = 10
    class_names: list[str] | None = None
    input_size: int = 416
    anchors: list[list[float]] = field(default_factory=lambda: [list(a) for a in YOLOV3_ANCHORS])
    anchor_masks: list[list[int]] = field(default_factory=lambda: [list(m) for m in YOLOV3_MASKS])
    # loss (eq. 1-5)
    lambda_coord: float = 5.0
    lambda_noobj: float = 0.5
    lambda_theta: float = 1.0
    lambda_cls: float = 1.0
    conf_loss: str = "mse"  # mse (eq. 3) | bce
    ignore_threshold: float = 0.5  # paper 0.5; darknet yolov3.cfg 0.7
    occluded_noobj_weight: float = 1.0  # no-object weight on occluded objects (hard negatives); 1 = paper
    # decoding
    conf_threshold: float = 0.25
    nms_threshold: float = 0.45
    pre_nms_top_k: int = 1000
    max_detections: int = 100
    class_agnostic_nms: bool = False

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> YOLOModelConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise StackgraspError(f"unknown detection model config keys: {', '.join(unknown)}")
        return cls(**d)

    @property
    def num_scales(self) -> int:
        return 3 if self.backbone == "darknet53" else 2

    @property
    def strides(self) -> tuple[int, ...]:
        """Output strides, coarsest first."""
        return (32, 16, 8) if self.backbone == "darknet53" else (32, 16)

    @property
    def per_anchor(self) -> int:
        """Output channels per anchor: ``5 + angle channels + num_classes``."""
        return 5 + (THETA_ENCODINGS.get(self.theta_encoding, 0) if self.rotated else 0) + self.num_classes

    def validate(self) -> None:
        if self.backbone not in BACKBONES:
            raise StackgraspError(f"backbone must be one of {', '.join(BACKBONES)}, got {self.backbone!r}")
        if self.rotated and self.theta_encoding not in THETA_ENCODINGS:
            raise StackgraspError(
                f"theta_encoding must be one of {', '.join(THETA_ENCODINGS)}, got {self.theta_encoding!r}"
            )
        if self.conf_loss not in CONF_LOSSES:
            raise StackgraspError(f"conf_loss must be one of {', '.join(CONF_LOSSES)}, got {self.conf_loss!r}")
        if self.num_classes < 1:
            raise StackgraspError(f"num_classes must be >= 1, got {self.num_classes}")
        if self.class_names is not None and len(self.class_names) != self.num_classes:
            raise StackgraspError(f"{len(self.class_names)} class names for num_classes={self.num_classes}")
        if self.input_size <= 0 or self.input_size % 32:
            raise StackgraspError(f"input_size must be a positive multiple of 32, got {self.input_size}")
        check_anchors(self.anchors, self.anchor_masks)
        if len(self.anchor_masks) != self.num_scales:
            raise StackgraspError(
                f"backbone {self.backbone} has {self.num_scales} output scales "
                f"but anchor_masks has {len(self.anchor_masks)}"
            )
        if not self.occluded_noobj_weight >= 0:
            raise StackgraspError(f"occluded_noobj_weight must be >= 0, got {self.occluded_noobj_weight}")
        for name in ("ignore_threshold", "conf_threshold", "nms_threshold"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise StackgraspError(f"{name} must be in [0, 1], got {v}")


#: The named variants of ``stackgrasp model info`` / ``--model``.
YOLO_MODELS: dict[str, dict[str, Any]] = {
    "r-yolov3": {"backbone": "darknet53", "rotated": True, "input_size": 416},
    "yolov3": {"backbone": "darknet53", "rotated": False, "input_size": 416},
    "r-yolov3-tiny": {
        "backbone": "darknet-tiny", "rotated": True, "input_size": 416,
        "anchors": YOLOV3_TINY_ANCHORS, "anchor_masks": YOLOV3_TINY_MASKS,
    },
    "yolov3-tiny": {
        "backbone": "darknet-tiny", "rotated": False, "input_size": 416,
        "anchors": YOLOV3_TINY_ANCHORS, "anchor_masks": YOLOV3_TINY_MASKS,
    },
}


# ------------------------------------------------------------------------------ model


class YOLOv3(nn.Module):
    """R-YOLOv3 (``config.rotated``) or YOLOv3.

    ``forward(images)`` in eval mode returns per image ``{'boxes': (n, 5), 'scores': (n,),
    'labels': (n,)}`` sorted by score (:class:`YOLOPostProcessor`); in train mode
    ``forward(images, targets)`` (per image ``{'boxes': (G, 5), 'labels': (G,)}`` in input
    pixels) returns the loss dict of :class:`YOLOLoss`.

    Args:
        config: the model config.
        pretrained_backbone: a darknet weight file (``darknet53.conv.74`` for Darknet-53; any
            file whose layers fit and cover the backbone) whose backbone layers are loaded;
            ``darknet_report`` says what was loaded.
    """

    def __init__(self, config: YOLOModelConfig, pretrained_backbone: str | PathLike[str] | None = None):
        super().__init__()
        config.validate()
        self.config = config
        self.backbone = build_darknet(config.backbone, config.width)
        neck_cls = YOLOv3Neck if config.backbone == "darknet53" else YOLOv3TinyNeck
        self.neck = neck_cls(self.backbone.out_channels, config.width)
        self.box_coder = YOLOBoxCoder(config.num_classes, config.rotated, config.theta_encoding)
        self.head = YOLOHead(
            self.neck.out_channels, [len(m) for m in config.anchor_masks], self.box_coder.layout.per_anchor,
            self.box_coder.layout.conf,
        )
        anchors = torch.tensor(config.anchors, dtype=torch.float32)
        self.register_buffer("anchors", oriented_anchors(anchors) if config.rotated else anchors, persistent=False)
        self.loss_fn = YOLOLoss(
            self.box_coder,
            YOLOTargetAssigner(),
            config.lambda_coord,
            config.lambda_noobj,
            config.lambda_theta,
            config.lambda_cls,
            config.ignore_threshold,
            config.conf_loss,
            config.occluded_noobj_weight,
        )
        self.postprocess = YOLOPostProcessor(
            self.box_coder, config.conf_threshold, config.nms_threshold, config.pre_nms_top_k,
            config.max_detections, config.class_agnostic_nms,
        )
        self.darknet_report = None  # what pretrained_backbone loaded (a DarknetLoadReport)
        if pretrained_backbone is not None:
            from stackgrasp.models.detection.weights import load_darknet_weights

            self.darknet_report = load_darknet_weights(self, pretrained_backbone, part="backbone")

    @property
    def strides(self) -> tuple[int, ...]:
        """Output strides, coarsest first."""
        return self.config.strides

    @property
    def class_names(self) -> list[str]:
        """The config's class names, or ``'0'..'C-1'``."""
        if self.config.class_names:
            return list(self.config.class_names)
        return [str(i) for i in range(self.config.num_classes)]

    def raw_forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """``(B, 3, H, W)`` in ``[0, 1]`` -> per scale ``(B, A_s D, H / s, W / s)``, strides 32, 16(, 8)."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise StackgraspError(f"expected RGB images (B, 3, H, W), got {tuple(images.shape)}")
        if images.shape[-1] % 32 or images.shape[-2] % 32:
            raise StackgraspError(f"image height and width must be multiples of 32, got {tuple(images.shape[-2:])}")
        return self.head(self.neck(self.backbone(images)))

    def grid_for(self, outputs: list[torch.Tensor]) -> YOLOGrid:
        """The :class:`YOLOGrid` (cells, strides, anchors per prediction) of ``outputs``; the last one made
        is kept and reused while the output shapes, the anchors' device and values stay the same."""
        shapes = [(int(o.shape[-2]), int(o.shape[-1])) for o in outputs]
        key = (tuple(shapes), self.anchors.device, self.anchors._version, self.anchors.data_ptr())
        cached = getattr(self, "_grid_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        grid = make_grid(shapes, self.strides, self.anchors, self.config.anchor_masks)
        self._grid_cache = (key, grid)
        return grid

    def forward(self, images: torch.Tensor, targets: list[dict[str, torch.Tensor]] | None = None):
        outputs = self.raw_forward(images)
        grid = self.grid_for(outputs)
        if self.training:
            if targets is None:
                raise StackgraspError("YOLOv3 in train mode needs targets")
            return self.loss_fn(outputs, targets, grid)
        return self.postprocess(self.box_coder.flatten(outputs), grid)

    def darknet_layers(self) -> list[tuple[str, nn.Conv2d, nn.BatchNorm2d | None]]:
        """Every conv in darknet cfg (= weight file) order: ``(name, conv, bn or None)``.

        Backbone convs first (52 for Darknet-53), then per scale the neck convs and that
        scale's output conv (``head.convs.s``, linear with bias, no BN).
        """
        layers = [(n, m.conv, m.bn) for n, m in self.backbone.darknet_convs("backbone")]
        for s, group in enumerate(self.neck.darknet_groups("neck.")):
            layers += [(n, m.conv, m.bn) for n, m in group]
            layers.append((f"head.convs.{s}", self.head.convs[s], None))
        return layers

    @property
    def num_backbone_layers(self) -> int:
        return len(self.backbone.darknet_convs())


def _config_for(name: str, **overrides: Any) -> YOLOModelConfig:
    if name not in YOLO_MODELS:
        raise StackgraspError(f"unknown detection model {name!r}; expected one of {', '.join(YOLO_MODELS)}")
    cfg = {**YOLO_MODELS[name], **overrides}
    if cfg.get("class_names") is not None and "num_classes" not in overrides:
        cfg["num_classes"] = len(cfg["class_names"])
    cfg["anchors"] = [list(map(float, a)) for a in cfg.get("anchors", YOLOV3_ANCHORS)]
    cfg["anchor_masks"] = [list(map(int, m)) for m in cfg.get("anchor_masks", YOLOV3_MASKS)]
    return YOLOModelConfig.from_dict(cfg)


def build_yolo_model(
    name: str = "r-yolov3", pretrained_backbone: str | PathLike[str] | None = None, **overrides: Any
) -> YOLOv3:
    """A named variant (:data:`YOLO_MODELS`) with config overrides (e.g. ``num_classes=10``,
    ``width=0.5``, ``theta_encoding='cos_sin'``, ``anchors=kmeans_anchors(...)``)."""
    return YOLOv3(_config_for(name, **overrides), pretrained_backbone)


def model_info(name: str, classes: int = 10, **overrides: Any) -> dict[str, Any]:
    """``{'parameters': int, 'outputs': [[1, A_s D, H_s, W_s], ...], 'input': [1, 3, S, S], ...}``
    for a named variant at its default input size; built on the meta device (no memory, no
    forward pass)."""
    cfg = _config_for(name, num_classes=classes, **overrides)
    with torch.device("meta"):
        model = YOLOv3(cfg)
    s = cfg.input_size
    outputs = [[1, len(m) * cfg.per_anchor, s // st, s // st] for m, st in zip(cfg.anchor_masks, cfg.strides)]
    return {
        "name": name,
        "parameters": count_parameters(model),
        "input": [1, 3, s, s],
        "outputs": outputs,
        "strides": list(cfg.strides),
        "channels_per_anchor": cfg.per_anchor,
        "rotated": cfg.rotated,
    }


# ------------------------------------------------------------------------------ checkpoints

CHECKPOINT_KIND = "stackgrasp.object_detector"


def checkpoint_payload(model: YOLOv3, half: bool = False, **extra: Any) -> dict[str, Any]:
    """A checkpoint dict: weights (optionally fp16) + full model config + class names + ``extra``."""
    return {
        "kind": CHECKPOINT_KIND,
        "format_version": 1,
        "model_config": asdict(model.config),
        "class_names": model.class_names,
        "state_dict": storage_state_dict(model, half),
        **extra,
    }


def load_yolo_model(path: str | PathLike[str], map_location: str | torch.device = "cpu") -> YOLOv3:
    """Rebuild a detector from a checkpoint file alone (``--weights``), in eval mode."""
    ckpt = read_checkpoint(path, CHECKPOINT_KIND, "object-detector", map_location)
    cfg = YOLOModelConfig.from_dict(ckpt["model_config"])
    if cfg.class_names is None and ckpt.get("class_names"):
        cfg.class_names = list(ckpt["class_names"])
    return load_weights(YOLOv3(cfg), ckpt, path)
