"""G-ResNet: the stage-2 oriented-anchor grasp detector (paper section 3.4, DESIGN.md section 1).

``GraspDetector`` composes a backbone, an :class:`OrientedAnchorGenerator`, a
:class:`GraspHead`, a :class:`GraspMatcher`, a :class:`GraspBoxCoder`, the :class:`GraspLoss`
and a :class:`GraspPostProcessor`. Images go in as float tensors ``(B, C, H, W)`` in ``[0, 1]``
(normalised inside the model with the config's mean/std); grasps come out in input pixels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from os import PathLike
from typing import Any

import torch
from torch import nn

from stackgrasp.errors import StackgraspError
from stackgrasp.models.checkpoint import load_weights, read_checkpoint, storage_state_dict
from stackgrasp.models.backbones import build_backbone
from stackgrasp.models.grasp.anchors import OrientedAnchorGenerator
from stackgrasp.models.grasp.box_coder import GraspBoxCoder
from stackgrasp.models.grasp.head import GraspHead
from stackgrasp.models.grasp.loss import GraspLoss
from stackgrasp.models.grasp.matcher import GraspMatcher
from stackgrasp.models.grasp.postprocess import GraspPostProcessor

CHANNELS = {"rgb": 3, "rgd": 3, "rgbd": 4}


@dataclass
class GraspModelConfig:
    """Everything needed to rebuild a grasp detector (stored in checkpoints).

    Sizes are in input pixels, angles in degrees.
    """

    backbone: str = "resnet50"
    # preprocessing: how a source image becomes the (C, S, S) input
    channels: str = "rgd"  # rgb | rgd | rgbd
    depth_in_blue: bool = False  # R,G,D pngs (Chu et al.): the blue channel holds depth
    crop_size: int | None = None  # centred square crop in source pixels; None = largest square
    input_size: int = 320  # S
    feature_stride: int = 32
    num_angles: int = 6
    anchor_sizes: list[list[float]] = field(default_factory=lambda: [[24.0, 12.0], [40.0, 16.0], [64.0, 24.0]])
    head_channels: int = 512
    angle_threshold: float = 15.0  # matching: 90 / num_angles
    match_neighbours: bool = False  # not in the paper: also match the 2 adjacent cells nearest a centre
    neg_ratio: int = 3
    reg_weight: float = 10.0
    score_threshold: float = 0.0
    nms_threshold: float = 0.3
    pre_nms_top_k: int = 100  # best anchors decoded and passed to NMS (300 makes NMS ~25x slower)
    max_detections: int = 20
    # not in the paper: a per-anchor localisation-quality logit trained to predict the IoU of the
    # decoded grasp; candidates are ranked by p ** (1 - quality_power) * q ** quality_power
    quality: bool = False
    quality_weight: float = 1.0
    quality_power: float = 0.5
    pixel_mean: list[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])
    pixel_std: list[float] = field(default_factory=lambda: [0.25, 0.25, 0.25])

    @property
    def in_channels(self) -> int:
        return CHANNELS[self.channels]

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GraspModelConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise StackgraspError(f"unknown grasp model config keys: {', '.join(unknown)}")
        return cls(**d)

    def validate(self) -> None:
        if self.channels not in CHANNELS:
            raise StackgraspError(f"channels must be one of {', '.join(CHANNELS)}, got {self.channels!r}")
        if len(self.pixel_mean) != self.in_channels or len(self.pixel_std) != self.in_channels:
            raise StackgraspError(
                f"pixel_mean/pixel_std need {self.in_channels} values for channels={self.channels!r}"
            )
        if self.input_size % self.feature_stride:
            raise StackgraspError(f"input_size {self.input_size} must be a multiple of feature_stride {self.feature_stride}")
        if not 0.0 <= self.quality_power <= 1.0:
            raise StackgraspError(f"quality_power must be in [0, 1], got {self.quality_power}")


#: The named variants of ``stackgrasp model info`` / ``--model``.
GRASP_MODELS: dict[str, dict[str, Any]] = {
    "g-resnet50": {"backbone": "resnet50", "input_size": 320, "feature_stride": 32, "head_channels": 512},
    "g-resnet34": {"backbone": "resnet34", "input_size": 320, "feature_stride": 32, "head_channels": 512},
    "g-resnet18": {"backbone": "resnet18", "input_size": 320, "feature_stride": 32, "head_channels": 512},
    "g-mobilenet-v3": {"backbone": "mobilenet_v3_large", "input_size": 320, "feature_stride": 32, "head_channels": 256},
}


class GraspDetector(nn.Module):
    """Oriented-anchor grasp detector.

    ``forward(images)`` in eval mode returns per image ``{'grasps': (n, 5), 'scores': (n,)}``
    sorted by score; in train mode ``forward(images, targets)`` (targets: per image ``(G, 5)``
    grasps in input pixels) returns the loss dict of :class:`GraspLoss`.
    """

    def __init__(self, config: GraspModelConfig, pretrained_backbone: str | PathLike[str] | None = None):
        super().__init__()
        config.validate()
        self.config = config
        self.backbone = build_backbone(config.backbone, config.in_channels, config.feature_stride, pretrained_backbone)
        self.anchor_generator = OrientedAnchorGenerator(config.anchor_sizes, config.num_angles)
        self.head = GraspHead(
            self.backbone.out_channels,
            self.anchor_generator.num_anchors_per_cell,
            config.head_channels,
            quality=config.quality,
        )
        self.box_coder = GraspBoxCoder(config.num_angles)
        self.matcher = GraspMatcher(config.angle_threshold, config.match_neighbours)
        self.loss_fn = GraspLoss(self.box_coder, config.neg_ratio, config.reg_weight, quality_weight=config.quality_weight)
        self.postprocess = GraspPostProcessor(
            self.box_coder,
            config.score_threshold,
            config.nms_threshold,
            config.pre_nms_top_k,
            config.max_detections,
            quality_power=config.quality_power,
        )
        self.register_buffer("pixel_mean", torch.tensor(config.pixel_mean).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(config.pixel_std).view(1, -1, 1, 1), persistent=False)

    @property
    def stride(self) -> int:
        return self.backbone.stride

    def raw_forward(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, C, H, W)`` in ``[0, 1]`` -> raw head output ``(B, 7A, H/s, W/s)`` (``8A`` with quality)."""
        if images.ndim != 4 or images.shape[1] != self.config.in_channels:
            raise StackgraspError(
                f"expected images (B, {self.config.in_channels}, H, W) for channels={self.config.channels!r}, "
                f"got {tuple(images.shape)}"
            )
        x = (images - self.pixel_mean) / self.pixel_std
        return self.head(self.backbone(x))

    def anchors_for(self, raw: torch.Tensor) -> torch.Tensor:
        return self.anchor_generator((raw.shape[-2], raw.shape[-1]), self.stride)

    def match(self, anchors_grid: tuple[int, int], targets: list[torch.Tensor]) -> list[torch.Tensor]:
        angles = self.anchor_generator.cell_anchors()[:, 2]
        return [self.matcher(t, anchors_grid, self.stride, angles) for t in targets]

    def forward(self, images: torch.Tensor, targets: list[torch.Tensor] | None = None):
        raw = self.raw_forward(images)
        offsets, logits, quality = self.head.flatten(raw)
        anchors = self.anchors_for(raw)
        if self.training:
            if targets is None:
                raise StackgraspError("GraspDetector in train mode needs targets")
            matches = self.match((raw.shape[-2], raw.shape[-1]), targets)
            return self.loss_fn(offsets, logits, anchors, matches, targets, quality)
        return self.postprocess(offsets, logits, anchors, quality)


def build_grasp_model(
    name: str = "g-resnet50", pretrained_backbone: str | PathLike[str] | None = None, **overrides: Any
) -> GraspDetector:
    """A named variant (:data:`GRASP_MODELS`) with config overrides."""
    if name not in GRASP_MODELS:
        raise StackgraspError(f"unknown grasp model {name!r}; expected one of {', '.join(GRASP_MODELS)}")
    cfg = {**GRASP_MODELS[name], **overrides}
    return GraspDetector(GraspModelConfig.from_dict(cfg), pretrained_backbone)


# ------------------------------------------------------------------------------ checkpoints

CHECKPOINT_KIND = "stackgrasp.grasp_detector"


def checkpoint_payload(model: GraspDetector, half: bool = False, **extra: Any) -> dict[str, Any]:
    """A checkpoint dict: weights (optionally fp16) + full model config + anchors + ``extra``."""
    return {
        "kind": CHECKPOINT_KIND,
        "format_version": 1,
        "model_config": asdict(model.config),
        "anchor_sizes": model.anchor_generator.sizes.tolist(),
        # anchors are geometry (pixels), not weights: fp16 would round them (37.123 -> 37.125)
        "state_dict": storage_state_dict(model, half, keep_fp32=("anchor_generator.",)),
        **extra,
    }


def load_grasp_model(path: str | PathLike[str], map_location: str | torch.device = "cpu") -> GraspDetector:
    """Rebuild a grasp detector from a checkpoint file alone (``--weights``), in eval mode."""
    ckpt = read_checkpoint(path, CHECKPOINT_KIND, "grasp-detector", map_location)
    cfg = GraspModelConfig.from_dict(ckpt["model_config"])
    cfg.anchor_sizes = ckpt["anchor_sizes"]
    return load_weights(GraspDetector(cfg), ckpt, path)
