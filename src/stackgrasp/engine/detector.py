"""Stage-1 training task: R-YOLOv3 / YOLOv3 on a DOTA-layout dataset, scored by validation AP50.

``DetectorTrainConfig`` is the config of ``stackgrasp train detector`` (YAML + ``key=value``
overrides). Its defaults are the paper's (section 4.2): R-YOLOv3 (Darknet-53, 416 px),
top-layer-only labels, Adam lr 1e-4, batch 8, lr x0.9 after each epoch, 60 epochs, no warm-up.

Validation fitness = mAP at IoU > 0.5 (all-point) on the validation split. By default it is
scored the top-layer way whatever the training labels (``eval_labels='top'``: occluded objects
are removed from the ground truth and detections on them are false positives), because the
task is to find the top layer; ``eval_labels='full'`` scores every object.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn

from stackgrasp.data.cornell import split_digest
from stackgrasp.data.detection import (
    LABEL_MODES,
    DetectionAugmentConfig,
    DetectionDataConfig,
    DotaDetectionDataset,
    collate_detections,
)
from stackgrasp.engine.trainer import TrainConfig, unwrap_model
from stackgrasp.errors import StackgraspError
from stackgrasp.models.detection.anchors import (
    YOLOV3_ANCHORS,
    kmeans_anchors,
    mean_best_iou,
    scale_anchors,
)
from stackgrasp.models.detection.evaluation import evaluate_dataset
from stackgrasp.models.checkpoint import load_weights, read_checkpoint
from stackgrasp.models.detection.yolo import (
    CHECKPOINT_KIND,
    YOLO_MODELS,
    YOLOModelConfig,
    YOLOv3,
    checkpoint_payload,
)

__all__ = ["DetectorTrainConfig", "DetectorTrainTask", "paper_train_config", "resolve_model_config"]

ANCHOR_DESIGN_SIZE = 416  # the variants' default anchors are for a 416x416 input


def paper_train_config() -> TrainConfig:
    """The paper's stage-1 optimisation: Adam 1e-4, batch 8, x0.9 per epoch, 60 epochs, no warm-up."""
    return TrainConfig(
        epochs=60, batch_size=8, optimizer="adam", lr=1e-4, weight_decay=0.0, scheduler="exponential",
        gamma=0.9, warmup_epochs=0.0,
    )


@dataclass
class DetectorTrainConfig:
    """Config of ``stackgrasp train detector``."""

    name: str = "r-yolov3"  # a YOLO_MODELS variant; `model` overrides its fields
    model: dict[str, Any] = field(default_factory=dict)
    anchors: str = "default"  # default (the variant's, rescaled to input_size) | kmeans (on the training targets) | config
    pretrained: str | None = None  # darknet weight file for the backbone (darknet53.conv.74)
    # a stackgrasp detector checkpoint to start from (fine-tuning, e.g. at another input size):
    # all its weights, and its anchors rescaled to model.input_size (unless anchors=config)
    weights: str | None = None
    eval_labels: str = "top"  # top (occluded objects are not objects) | full
    eval_conf_threshold: float = 0.005  # decoding threshold while scoring AP
    eval_score_threshold: float = 0.5  # precision / recall at this score
    eval_batch_size: int = 8
    data: DetectionDataConfig = field(default_factory=lambda: DetectionDataConfig(augment=DetectionAugmentConfig()))
    train: TrainConfig = field(default_factory=paper_train_config)


def resolve_model_config(cfg: DetectorTrainConfig, classes: list[str]) -> YOLOModelConfig:
    """The variant ``cfg.name`` with ``cfg.model`` overrides and the data's classes; the default
    anchors are rescaled from 416 px to ``input_size`` unless ``model.anchors`` is given."""
    if cfg.name not in YOLO_MODELS:
        raise StackgraspError(f"unknown detection model {cfg.name!r}; expected one of {', '.join(YOLO_MODELS)}")
    over = dict(cfg.model)
    if "num_classes" in over:
        raise StackgraspError("model.num_classes comes from the data (data.classes); do not set it")
    if over.get("class_names") is not None and list(over["class_names"]) != list(classes):
        raise StackgraspError(f"model.class_names {over['class_names']} differ from the data's classes {classes}")
    d = {**YOLO_MODELS[cfg.name], **over, "num_classes": len(classes), "class_names": list(classes)}
    size = int(d.get("input_size", ANCHOR_DESIGN_SIZE))
    anchors = d.get("anchors", YOLOV3_ANCHORS)
    if "anchors" not in over and size != ANCHOR_DESIGN_SIZE:
        anchors = scale_anchors(anchors, ANCHOR_DESIGN_SIZE, size)
    d["anchors"] = [[float(a) for a in pair] for pair in anchors]
    if "anchor_masks" in d:
        d["anchor_masks"] = [[int(i) for i in m] for m in d["anchor_masks"]]
    mc = YOLOModelConfig.from_dict(d)
    mc.validate()
    return mc


class DetectorTrainTask:
    """The :class:`~stackgrasp.engine.trainer.TrainTask` of stage 1."""

    def __init__(self, cfg: DetectorTrainConfig):
        self.cfg = cfg
        dc = cfg.data
        if dc.labels not in LABEL_MODES:
            raise StackgraspError(f"data.labels must be 'top' or 'full', got {dc.labels!r}")
        if cfg.eval_labels not in LABEL_MODES:
            raise StackgraspError(f"eval_labels must be 'top' or 'full', got {cfg.eval_labels!r}")
        if cfg.anchors not in ("default", "kmeans", "config"):
            raise StackgraspError(f"anchors must be 'default', 'kmeans' or 'config', got {cfg.anchors!r}")
        if cfg.anchors == "config" and "anchors" not in cfg.model:
            raise StackgraspError("anchors=config needs model.anchors")
        if dc.train_split == dc.val_split and dc.train_split != "all":
            raise StackgraspError(f"data.train_split and data.val_split are both {dc.train_split!r}")
        # the model's input size and box type decide the data's; classes may come from the data
        if cfg.name not in YOLO_MODELS:
            raise StackgraspError(f"unknown detection model {cfg.name!r}; expected one of {', '.join(YOLO_MODELS)}")
        probe = {**YOLO_MODELS[cfg.name], **cfg.model}
        common = {
            "input_size": int(probe.get("input_size", ANCHOR_DESIGN_SIZE)), "labels": dc.labels,
            "axis_aligned": not probe.get("rotated", True), "cache": dc.cache,
        }
        self._train = DotaDetectionDataset(
            dc.root, dc.train_split, classes=dc.classes or cfg.model.get("class_names"), augment=dc.augment, seed=dc.seed, extra_dirs=dc.extra_train,
            **common,
        )
        classes = self._train.classes
        self._val = DotaDetectionDataset(dc.root, dc.val_split, classes=classes, augment=None, **common)
        overlap = sorted(set(self._train.ids) & set(self._val.ids))
        if overlap:
            raise StackgraspError(
                f"{len(overlap)} image(s) are in both the training and the validation set (first: {overlap[:3]})"
            )
        self._check_extra_leak()
        self.model_cfg = resolve_model_config(cfg, classes)
        self.anchor_fit: dict[str, float] = {}
        if cfg.anchors == "kmeans":
            wh = self._train.target_sizes()
            k = len(self.model_cfg.anchors)
            self.model_cfg.anchors = kmeans_anchors(wh, k, seed=dc.seed)
            self.anchor_fit = {"mean_best_iou": mean_best_iou(wh, self.model_cfg.anchors)}
            self.model_cfg.validate()
        self._init: dict[str, Any] | None = self._read_init_weights() if cfg.weights else None

    def _read_init_weights(self) -> dict[str, Any]:
        """The checkpoint of ``cfg.weights``, checked against this run's model; its anchors
        (rescaled to this input size) replace default / k-means ones, since the head was trained on them."""
        path = self.cfg.weights
        ckpt = read_checkpoint(path, CHECKPOINT_KIND, "object-detector")
        src = YOLOModelConfig.from_dict(ckpt["model_config"])
        mc = self.model_cfg
        names = list(src.class_names or ckpt.get("class_names") or [])
        if names != list(mc.class_names or []):
            raise StackgraspError(f"weights={path}: classes {names} differ from the data's {mc.class_names}")
        for key in ("backbone", "width", "rotated", "theta_encoding", "anchor_masks"):
            if getattr(src, key) != getattr(mc, key):
                raise StackgraspError(
                    f"weights={path}: model.{key} is {getattr(src, key)!r} there but {getattr(mc, key)!r} in this run"
                )
        if self.cfg.anchors != "config":
            mc.anchors = scale_anchors(src.anchors, src.input_size, mc.input_size)
            self.anchor_fit = {}
            mc.validate()
        return ckpt

    def _check_extra_leak(self) -> None:
        """Offline-augmented images (``<id>_aug<k>``) made from a validation image would leak it."""
        val = set(self._val.ids)
        bad = [
            s.id for s in self._train.samples
            if s.root != self._train.root and "_aug" in s.id and s.id.rsplit("_aug", 1)[0] in val
        ]
        if bad:
            raise StackgraspError(
                f"{len(bad)} extra training image(s) were made from validation images (first: {bad[:3]}); "
                "augment the training split only"
            )

    @property
    def val_dataset(self) -> DotaDetectionDataset:
        return self._val

    # --- TrainTask
    def build_model(self) -> nn.Module:
        model = YOLOv3(YOLOModelConfig.from_dict(asdict(self.model_cfg)), self.cfg.pretrained)
        if self._init is not None:
            load_weights(model, self._init, self.cfg.weights).train()
        return model

    def train_dataset(self) -> DotaDetectionDataset:
        return self._train

    def collate(self, batch):
        return collate_detections(batch)

    def loss(self, model: nn.Module, batch, device: torch.device) -> dict[str, torch.Tensor]:
        images, targets = batch
        targets = [{k: v.to(device) for k, v in t.items()} for t in targets]
        return model(images.to(device), targets)

    def evaluate(self, model: nn.Module, device: torch.device) -> dict[str, float]:
        core = unwrap_model(model)
        ev, _ = evaluate_dataset(
            core, self._val, self.cfg.eval_labels, self.cfg.eval_batch_size, device,
            self.cfg.eval_conf_threshold, 0.5, self.cfg.eval_score_threshold,
        )
        ap = ev.map
        return {
            "fitness": float(ap or 0.0),
            "map": float(ap or 0.0),
            "map_voc07": float(ev.map_voc07 or 0.0),
            "precision": float(ev.precision),
            "recall": float(ev.recall or 0.0),
        }

    def checkpoint(self, model: nn.Module, half: bool = False) -> dict[str, Any]:
        core = unwrap_model(model)
        return checkpoint_payload(
            core,
            half=half,
            split={
                "train_split": self.cfg.data.train_split,
                "val_split": self.cfg.data.val_split,
                "train_ids_sha": split_digest(self._train.ids),
                "val_ids": list(self._val.ids),
            },
            data={"root": self.cfg.data.root, "labels": self.cfg.data.labels, "eval_labels": self.cfg.eval_labels},
        )

    def describe(self) -> dict[str, Any]:
        return asdict(self.cfg)
