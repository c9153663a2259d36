"""Feature extractors for the grasp detector: torchvision ResNets and MobileNetV3, no downloads.

A backbone maps ``(B, C_in, H, W)`` images to ``(B, C_out, H / s, W / s)`` features with
``s = feature_stride`` (32: the paper's, ResNet50 at 320 -> 10x10x2048; 16: the last stage
dropped, a finer grid for small inputs and CPUs; 8, ResNets only: the last stage dropped and the
stride-16 features upsampled onto the stride-8 ones, FPN-style, for finer grasp centres).
Pretrained weights come only from a local torchvision state-dict file.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

import torch
import torchvision
from torch import nn

from stackgrasp.errors import MissingFileError, StackgraspError

BACKBONES = ("resnet18", "resnet34", "resnet50", "mobilenet_v3_large")


class Backbone(nn.Module):
    """A feature extractor with known ``out_channels`` and ``stride`` (pixels per feature cell)."""

    def __init__(self, body: nn.Module, out_channels: int, stride: int):
        super().__init__()
        self.body = body
        self.out_channels = out_channels
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class TopDownMerge(nn.Module):
    """Stride-8 features from a ResNet without its last stage: ``lateral(C2) + up2(reduce(C3))``,
    then a 3x3 conv (FPN's top-down step). ``(B, C_in, H, W) -> (B, channels, H / 8, W / 8)``."""

    def __init__(self, to_c2: nn.Module, layer3: nn.Module, c2_channels: int, c3_channels: int, channels: int = 256):
        super().__init__()
        self.to_c2 = to_c2
        self.layer3 = layer3
        self.lateral = nn.Conv2d(c2_channels, channels, 1)
        self.reduce = nn.Conv2d(c3_channels, channels, 1)
        self.smooth = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels), nn.ReLU(inplace=True)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c2 = self.to_c2(x)
        c3 = self.layer3(c2)
        up = nn.functional.interpolate(self.reduce(c3), size=c2.shape[-2:], mode="nearest")
        return self.smooth(self.lateral(c2) + up)


def _block_channels(layer: nn.Sequential) -> int:
    last = layer[-1]
    return last.conv3.out_channels if hasattr(last, "conv3") else last.conv2.out_channels


# torchvision's ImageNet (IMAGENET1K_V1) file of each backbone, named in the missing-file message
TORCHVISION_WEIGHT_FILES = {
    "resnet18": "resnet18-f37072fd.pth",
    "resnet34": "resnet34-b627a593.pth",
    "resnet50": "resnet50-0676ba61.pth",
    "mobilenet_v3_large": "mobilenet_v3_large-8738ca79.pth",
}


def _load_state_dict(model: nn.Module, path: str | PathLike[str], name: str) -> None:
    path = Path(path)
    if not path.is_file():
        example = TORCHVISION_WEIGHT_FILES.get(name)
        raise MissingFileError(
            f"pretrained weights file not found: {path} (pass a local torchvision state dict for {name}"
            + (f", e.g. torchvision's {example}" if example else "")
            + "; nothing is downloaded)"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means "not a state dict"
        raise StackgraspError(f"{path}: cannot read a torch state dict ({err})") from err
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise StackgraspError(f"{path}: expected a state dict (mapping of tensors), got {type(state).__name__}")
    own = model.state_dict()
    classifier = ("fc.", "classifier.")
    missing = [k for k in own if k not in state and not k.startswith(classifier)]
    if missing:
        raise StackgraspError(
            f"{path}: does not fit backbone {name}: {len(missing)} of its tensors are missing "
            f"(first: {missing[:3]})"
        )
    unexpected = [k for k in state if k not in own and not k.startswith(classifier)]
    if unexpected:
        raise StackgraspError(
            f"{path}: does not fit backbone {name}: {len(unexpected)} of its tensors are not in {name} "
            f"(first: {unexpected[:3]}); is it another architecture's file?"
        )
    adapted = {}
    for k, v in state.items():
        if k.startswith(classifier) or k not in own:
            continue
        target = own[k]
        if v.shape != target.shape:
            # first conv with another channel count (e.g. RGB-D): mean of the RGB filters for extra channels
            if v.ndim == 4 and v.shape[1] == 3 and target.shape[0] == v.shape[0] and target.ndim == 4:
                extra = v.mean(1, keepdim=True).expand(-1, target.shape[1] - 3, -1, -1) if target.shape[1] > 3 else None
                v = torch.cat([v[:, : target.shape[1]], extra], 1) if extra is not None else v[:, : target.shape[1]]
            else:
                raise StackgraspError(
                    f"{path}: does not fit backbone {name}: tensor {k} has shape {tuple(v.shape)}, "
                    f"expected {tuple(target.shape)}"
                )
        adapted[k] = v
    model.load_state_dict(adapted, strict=False)


def build_backbone(
    name: str = "resnet50",
    in_channels: int = 3,
    feature_stride: int = 32,
    pretrained: str | PathLike[str] | None = None,
) -> Backbone:
    """Build a backbone by name.

    Args:
        name: one of :data:`BACKBONES`.
        in_channels: input channels (3 for RGB / RGD, 4 for RGB-D).
        feature_stride: 32 (full network), 16 (last stage dropped) or, for ResNets, 8
            (:class:`TopDownMerge` of the stride-8 and stride-16 stages, 256 channels).
        pretrained: path of a local torchvision state dict for the full classification model.
    """
    if name not in BACKBONES:
        raise StackgraspError(f"unknown backbone {name!r}; expected one of {', '.join(BACKBONES)}")
    if feature_stride not in (8, 16, 32):
        raise StackgraspError(f"feature_stride must be 8, 16 or 32, got {feature_stride}")
    if feature_stride == 8 and not name.startswith("resnet"):
        raise StackgraspError(f"feature_stride 8 is for the ResNet backbones, not {name} (use 16 or 32)")
    if name.startswith("resnet"):
        net = getattr(torchvision.models, name)(weights=None)
        if pretrained is not None:
            _load_state_dict(net, pretrained, name)
        if in_channels != 3:
            old = net.conv1
            net.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
            with torch.no_grad():
                w = old.weight
                reps = [w[:, i % 3 : i % 3 + 1] for i in range(in_channels)]
                net.conv1.weight.copy_(torch.cat(reps, 1) * 3 / in_channels)
        stem = [net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2]
        if feature_stride == 8:
            merge = TopDownMerge(nn.Sequential(*stem), net.layer3, _block_channels(net.layer2), _block_channels(net.layer3))
            return Backbone(merge, merge.lateral.out_channels, 8)
        layers = [*stem, net.layer3] + ([net.layer4] if feature_stride == 32 else [])
        return Backbone(nn.Sequential(*layers), _block_channels(layers[-1]), feature_stride)
    net = torchvision.models.mobilenet_v3_large(weights=None)
    if pretrained is not None:
        _load_state_dict(net, pretrained, name)
    if in_channels != 3:
        first = net.features[0][0]
        conv = nn.Conv2d(in_channels, first.out_channels, 3, 2, 1, bias=False)
        with torch.no_grad():
            w = first.weight
            conv.weight.copy_(torch.cat([w[:, i % 3 : i % 3 + 1] for i in range(in_channels)], 1) * 3 / in_channels)
        net.features[0][0] = conv
    feats = net.features if feature_stride == 32 else net.features[:13]
    out = 960 if feature_stride == 32 else 112
    return Backbone(feats, out, feature_stride)
