"""Stage-2 training task: G-ResNet on a Cornell-layout dataset, scored by validation GPSR."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from stackgrasp.data.cornell import (
    CornellDataConfig,
    CornellGraspDataset,
    EpochSubset,
    collate_grasps,
    load_cornell_splits,
    split_digest,
)
from stackgrasp.engine.trainer import TrainConfig, unwrap_model
from stackgrasp.errors import StackgraspError
from stackgrasp.metrics.grasp import evaluate_grasps
from stackgrasp.models.checkpoint import load_weights, read_checkpoint
from stackgrasp.models.grasp.anchors import kmeans_anchor_sizes
from stackgrasp.models.grasp.detector import CHECKPOINT_KIND, GRASP_MODELS, GraspDetector, GraspModelConfig, checkpoint_payload
from stackgrasp.models.grasp.inference import predict_grasps


@dataclass
class GraspTrainConfig:
    """Config of ``stackgrasp train grasp`` (YAML file + ``key=value`` overrides)."""

    name: str = "g-resnet50"  # a GRASP_MODELS variant; `model` overrides its fields
    model: dict[str, Any] = field(default_factory=dict)
    anchors: str = "kmeans"  # kmeans (3 sizes over the training grasps) | config (model.anchor_sizes)
    pretrained: str | None = None  # local torchvision state dict of the backbone
    # fine-tune: start from all weights of a stage-2 checkpoint (e.g. models/cornell-rgd.pt); its
    # anchors (rescaled to model.input_size) replace k-means ones, since its head was trained on them
    weights: str | None = None
    data: CornellDataConfig = field(default_factory=CornellDataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def model_config(self) -> GraspModelConfig:
        if self.name not in GRASP_MODELS:
            raise StackgraspError(f"unknown model name {self.name!r}; expected one of {', '.join(GRASP_MODELS)}")
        return GraspModelConfig.from_dict({**GRASP_MODELS[self.name], **self.model})


class GraspTrainTask:
    """The :class:`~stackgrasp.engine.trainer.TrainTask` of stage 2."""

    def __init__(self, cfg: GraspTrainConfig):
        self.cfg = cfg
        self.model_cfg = cfg.model_config()
        self.model_cfg.validate()
        self.train_samples, self.val_samples = load_cornell_splits(cfg.data)
        if cfg.data.split == "all" and self.train_samples and cfg.train.val_every != 0:
            raise StackgraspError("data.split=all leaves no validation images: set train.val_every=0")
        if not self.train_samples or (not self.val_samples and cfg.data.split != "all"):
            raise StackgraspError(
                f"split of {cfg.data.root} gave {len(self.train_samples)} training and {len(self.val_samples)} validation images"
            )
        mc = self.model_cfg
        common = dict(channels=mc.channels, depth_in_blue=mc.depth_in_blue, crop_size=mc.crop_size, input_size=mc.input_size)
        self._train = CornellGraspDataset(self.train_samples, augment=cfg.data.augment, seed=cfg.data.seed, **common)
        self._val = CornellGraspDataset(self.val_samples, augment=None, **common)
        self._init: dict[str, Any] | None = self._read_init_weights() if cfg.weights else None
        if self._init is not None:
            scale = self.model_cfg.input_size / float(self._init["model_config"]["input_size"])
            self.model_cfg.anchor_sizes = (np.asarray(self._init["anchor_sizes"], dtype=np.float64) * scale).round(3).tolist()
        elif cfg.anchors == "kmeans":
            # k-means on the ground truth as the network sees it (deterministic crop + resize)
            wh = np.concatenate([self._val_like_train_sizes(i) for i in range(len(self._train))])
            self.model_cfg.anchor_sizes = kmeans_anchor_sizes(wh, 3, seed=cfg.data.seed).round(3).tolist()
        elif cfg.anchors != "config":
            raise StackgraspError(f"anchors must be 'kmeans' or 'config', got {cfg.anchors!r}")

    def _read_init_weights(self) -> dict[str, Any]:
        """The checkpoint of ``cfg.weights``, checked against this run's architecture."""
        path = self.cfg.weights
        ckpt = read_checkpoint(path, CHECKPOINT_KIND, "grasp-detector")
        src = GraspModelConfig.from_dict(ckpt["model_config"])
        mc = self.model_cfg
        for key in ("backbone", "channels", "feature_stride", "num_angles", "head_channels", "quality"):
            if getattr(src, key) != getattr(mc, key):
                raise StackgraspError(
                    f"weights={path}: model.{key} is {getattr(src, key)!r} there but {getattr(mc, key)!r} in this run"
                )
        return ckpt

    def _val_like_train_sizes(self, i: int) -> np.ndarray:
        from stackgrasp.data.transforms import transform_grasps

        return transform_grasps(self._train.grasps[i], self._train.base_matrix(i))[:, 2:4]

    # --- TrainTask
    def build_model(self) -> nn.Module:
        model = GraspDetector(self.model_cfg, self.cfg.pretrained)
        if self._init is not None:
            load_weights(model, self._init, self.cfg.weights).train()
        return model

    def train_dataset(self) -> CornellGraspDataset | EpochSubset:
        if self.cfg.data.epoch_fraction < 1:
            return EpochSubset(self._train, self.cfg.data.epoch_fraction, self.cfg.data.seed)
        return self._train

    def collate(self, batch):
        return collate_grasps(batch)

    def loss(self, model: nn.Module, batch, device: torch.device) -> dict[str, torch.Tensor]:
        images, targets = batch
        return model(images.to(device), [t.to(device) for t in targets])

    def evaluate(self, model: nn.Module, device: torch.device) -> dict[str, float]:
        core = unwrap_model(model)
        preds = predict_grasps(core, self._val.images, device=device)
        pred_map = {s.id: np.c_[g, sc] for s, (g, sc) in zip(self.val_samples, preds)}
        gt_map = {s.id: gt for s, gt in zip(self.val_samples, self._val.grasps)}
        ev = evaluate_grasps(pred_map, gt_map)
        return {"fitness": float(ev.gpsr or 0.0), "gpsr": float(ev.gpsr or 0.0), "correct": float(ev.correct), "images": float(ev.images)}

    def checkpoint(self, model: nn.Module, half: bool = False) -> dict[str, Any]:
        core = unwrap_model(model)
        return checkpoint_payload(
            core,
            half=half,
            split={
                "train_ids_sha": split_digest([s.id for s in self.train_samples]),
                "train_images": len(self.train_samples),
                "val_ids": [s.id for s in self.val_samples],
            },
        )

    def describe(self) -> dict[str, Any]:
        return asdict(self.cfg)


def train_grasp_run(
    config_path: str | PathLike[str] | None,
    overrides: Sequence[str],
    out_dir: str | PathLike[str],
    resume: bool = True,
    quiet: bool = False,
    on_start: Callable[[GraspTrainTask], None] | None = None,
) -> tuple[GraspTrainConfig, dict[str, Any]]:
    """One stage-2 training run: the config (``config_path`` plus ``key=value`` ``overrides``) is
    written to ``out_dir/config.yaml``, then trained (resuming ``out_dir/last.pt`` when ``resume``);
    ``on_start`` sees the task (its splits) before the first epoch. Returns the config and the
    trainer's result."""
    from stackgrasp.engine.trainer import Trainer
    from stackgrasp.utils.config import dump_yaml, load_config
    from stackgrasp.utils.io import write_text_atomic

    cfg = load_config(GraspTrainConfig, config_path, list(overrides))
    task = GraspTrainTask(cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.yaml", dump_yaml(cfg))
    if on_start is not None:
        on_start(task)
    return cfg, Trainer(task, cfg.train, out, resume=resume, quiet=quiet).run()
