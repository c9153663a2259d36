"""Cornell-layout grasp datasets for stage 2: loading, input channels, splits, augmentation.

A sample is ``(image (C, S, S) float32 in [0, 1], grasps (G, 5) float32)`` in input pixels
(``S = input_size``). Channels by config: ``rgb``; ``rgd`` (red, green, depth: the depth comes
from ``pcdNNNNd.tiff`` when present, or from the png's blue channel when ``depth_in_blue`` —
Chu et al.'s preprocessed images); ``rgbd`` (4 channels, depth from the tiff).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from stackgrasp.data.crop import normalise_depth as _normalise_depth  # one rule for Cornell and object crops
from stackgrasp.data.formats import (
    CornellSample,
    find_cornell_samples,
    read_cornell_depth,
    read_cornell_image,
    read_cornell_rects,
)
from stackgrasp.data.transforms import (
    GraspAugment,
    GraspAugmentConfig,
    compose,
    crop_resize_matrix,
    transform_grasps,
    warp,
)
from stackgrasp.errors import FormatError, StackgraspError


@dataclass
class CornellDataConfig:
    """Where the data is, how it is split, and the training augmentation.

    How an image becomes network input (channels, crop, input size) belongs to the model:
    see :class:`~stackgrasp.models.grasp.detector.GraspModelConfig`.
    """

    root: str = ""
    split: str = "image"  # image | object | all (no validation: needs train.val_every=0)
    val_fraction: float = 0.2
    folds: int = 0  # >0: k-fold cross-validation, `fold` is the held-out part
    fold: int = 0
    # > 0: validate on this share of the training part (of the fold, with `folds`) and leave the
    # held-out part out entirely: for choosing a recipe without looking at any test part
    inner_val: float = 0.0
    # < 1: an epoch is this seeded-random share of the training set, another share each epoch
    # (for large sets: a checkpoint, a validation and a resume point every fraction of a pass)
    epoch_fraction: float = 1.0
    seed: int = 0
    objects_file: str | None = None  # object-wise split: lines "pcdNNNN object_id"
    augment: GraspAugmentConfig = field(default_factory=GraspAugmentConfig)

    def validate(self) -> CornellDataConfig:
        """Raise a one-line :class:`StackgraspError` naming the ``data.`` field that is out of range."""
        if self.split not in ("image", "object", "all"):
            raise StackgraspError(f"data.split must be 'image', 'object' or 'all', got {self.split!r}")
        if not 0.0 < self.val_fraction < 1.0:
            raise StackgraspError(f"data.val_fraction must be in (0, 1), got {self.val_fraction}")
        if not 0.0 <= self.inner_val < 1.0:
            raise StackgraspError(f"data.inner_val must be in [0, 1) (0: off), got {self.inner_val}")
        if not 0.0 < self.epoch_fraction <= 1.0:
            raise StackgraspError(f"data.epoch_fraction must be in (0, 1], got {self.epoch_fraction}")
        if self.folds and not (self.folds >= 2 and 0 <= self.fold < self.folds):
            raise StackgraspError(f"data.folds must be >= 2 (0: off) with 0 <= data.fold < data.folds, got folds={self.folds}, fold={self.fold}")
        if self.folds < 0:
            raise StackgraspError(f"data.folds must be >= 2 (0: off), got {self.folds}")
        return self


def load_cornell_input(sample: CornellSample, channels: str, depth_in_blue: bool, as_uint8: bool = False) -> np.ndarray:
    """``(H, W, C)`` float32 in ``[0, 1]`` with the configured channels.

    ``as_uint8``: where the input is the png alone (``rgb``, or ``rgd`` with ``depth_in_blue``),
    return its uint8 pixels instead (``/ 255`` gives the float input exactly; a quarter of the
    memory, for large sets kept in memory); inputs with a depth tiff stay float32.
    """
    if sample.image is None:
        raise FormatError(sample.cpos, f"no image pcdNNNNr.png found for {sample.id}")
    png = read_cornell_image(sample.image)
    if channels == "rgb":
        if depth_in_blue:
            raise StackgraspError("channels=rgb but depth_in_blue=true: these images have no blue channel")
        return png if as_uint8 else png.astype(np.float32) / 255.0
    if channels not in ("rgd", "rgbd"):
        raise StackgraspError(f"channels must be rgb, rgd or rgbd, got {channels!r}")
    if depth_in_blue:
        if channels == "rgbd":
            raise StackgraspError("channels=rgbd needs depth tiffs; these images hold depth in the blue channel (use rgd)")
        return png if as_uint8 else png.astype(np.float32) / 255.0
    rgb = png.astype(np.float32) / 255.0
    if sample.depth is None:
        raise FormatError(
            sample.image,
            f"channels={channels} needs a depth image {sample.id}d.tiff beside it "
            "(or set depth_in_blue for R,G,D pngs)",
        )
    depth = _normalise_depth(read_cornell_depth(sample.depth))
    if depth.shape != rgb.shape[:2]:
        raise FormatError(sample.depth, f"depth shape {depth.shape} differs from image shape {rgb.shape[:2]}")
    if channels == "rgd":
        return np.dstack([rgb[..., 0], rgb[..., 1], depth])
    return np.dstack([rgb, depth])


class StoredImages(Sequence):
    """Images kept in memory as loaded (uint8 or float32), served as float32 in ``[0, 1]``;
    indexing by a slice gives a list."""

    def __init__(self, stored: list[np.ndarray]):
        self._stored = stored

    def __len__(self) -> int:
        return len(self._stored)

    @staticmethod
    def _float(a: np.ndarray) -> np.ndarray:
        return a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return [self._float(a) for a in self._stored[index]]
        return self._float(self._stored[index])

    def shape(self, index: int) -> tuple[int, ...]:
        """Shape of image ``index`` without converting it."""
        return self._stored[index].shape


class CornellGraspDataset(Dataset):
    """Cornell-layout samples as network input; images are decoded once and kept in memory.

    Args:
        samples: the samples to serve (e.g. one split).
        channels: ``rgb``, ``rgd`` or ``rgbd``.
        depth_in_blue: the png's blue channel holds depth (Chu et al.'s R,G,D images).
        crop_size: centred square crop in source pixels (``None``: the largest square).
        input_size: network input side ``S`` in pixels.
        augment: random training augmentation; ``None`` = deterministic crop + resize only.
        seed: base seed of the augmentation; each (epoch, index) gets its own generator.
    """

    def __init__(
        self,
        samples: Sequence[CornellSample],
        channels: str = "rgd",
        depth_in_blue: bool = False,
        crop_size: int | None = None,
        input_size: int = 320,
        augment: GraspAugmentConfig | None = None,
        seed: int = 0,
    ):
        self.samples = list(samples)
        self.channels = channels
        self.crop_size = crop_size
        self.input_size = input_size
        self.train = augment is not None
        self.seed = seed
        self.epoch = 0
        self.images = StoredImages([load_cornell_input(s, channels, depth_in_blue, as_uint8=True) for s in self.samples])
        self.grasps = [read_cornell_rects(s.cpos).rects for s in self.samples]
        depth_channel = 2 if channels == "rgd" else (3 if channels == "rgbd" else None)
        colour = (0, 1) if channels == "rgd" else (0, 1, 2)
        self.augment = GraspAugment(augment or GraspAugmentConfig(), colour, depth_channel)

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def base_matrix(self, index: int) -> np.ndarray:
        """The deterministic crop + resize of sample ``index`` (source -> input pixels)."""
        h, w = self.images.shape(index)[:2]
        return crop_resize_matrix((h, w), self.crop_size, self.input_size)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        image = self.images[index]
        m = self.base_matrix(index)
        size = self.input_size
        rng = None
        if self.train:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            m = compose(self.augment.random_matrix(size, rng), m)
        x = warp(image, m, size)
        if rng is not None:
            x = self.augment.colour(x, rng)
        g = transform_grasps(self.grasps[index], m)
        return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1), dtype=np.float32)), torch.from_numpy(
            g.astype(np.float32)
        )


class EpochSubset(Dataset):
    """Each epoch, a seeded-random ``fraction`` of ``base`` (``ceil(fraction * N)`` samples);
    the shares of consecutive epochs differ, and epoch ``e``'s share depends only on ``(seed, e)``."""

    def __init__(self, base: CornellGraspDataset, fraction: float, seed: int = 0):
        if not 0 < fraction <= 1:
            raise StackgraspError(f"epoch_fraction must be in (0, 1], got {fraction}")
        self.base = base
        self.seed = seed
        self.size = max(1, int(np.ceil(fraction * len(base))))
        self.set_epoch(0)

    def set_epoch(self, epoch: int) -> None:
        self.base.set_epoch(epoch)
        self.indices = np.random.default_rng([self.seed, 7919, epoch]).permutation(len(self.base))[: self.size]

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.base[int(self.indices[index])]


def collate_grasps(batch: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Stack images ``(B, C, S, S)``; grasps stay a list of ``(G_i, 5)``."""
    return torch.stack([b[0] for b in batch]), [b[1] for b in batch]


# ---------------------------------------------------------------------------------- splits


def image_wise_split(ids: Sequence[str], val_fraction: float = 0.2, seed: int = 0) -> tuple[list[str], list[str]]:
    """Seeded random split of image ids into (train, val), ``round(val_fraction * N)`` for val."""
    if not 0 < val_fraction < 1:
        raise StackgraspError(f"val_fraction must be in (0, 1), got {val_fraction}")
    ids = sorted(ids)
    perm = np.random.default_rng(seed).permutation(len(ids))
    n_val = int(round(val_fraction * len(ids)))
    val = sorted(ids[i] for i in perm[:n_val])
    train = sorted(ids[i] for i in perm[n_val:])
    return train, val


def kfold_split(groups: dict[str, str], folds: int, fold: int, seed: int = 0) -> tuple[list[str], list[str]]:
    """k-fold split over groups (``id -> group``: the id itself image-wise, the object id
    object-wise): fold ``fold`` of ``folds`` seeded-random group partitions is held out."""
    if folds < 2 or not 0 <= fold < folds:
        raise StackgraspError(f"need folds >= 2 and 0 <= fold < folds, got folds={folds}, fold={fold}")
    keys = sorted(set(groups.values()))
    if len(keys) < folds:
        raise StackgraspError(f"{len(keys)} groups cannot be split into {folds} folds")
    perm = np.random.default_rng(seed).permutation(len(keys))
    held = {keys[i] for j, i in enumerate(perm) if j % folds == fold}
    train = sorted(i for i, g in groups.items() if g not in held)
    val = sorted(i for i, g in groups.items() if g in held)
    return train, val


def read_object_map(path: str | PathLike[str]) -> dict[str, str]:
    """Object ids per image from a file of lines ``pcdNNNN object_id`` (blank lines and ``#`` comments ok)."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "object list not found (lines 'pcdNNNN object_id')")
    out: dict[str, str] = {}
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise FormatError(path, f"expected 'image_id object_id', got {line!r}", n)
        if parts[0] in out:
            raise FormatError(path, f"image {parts[0]} listed twice", n)
        out[parts[0]] = parts[1]
    return out


def split_samples(samples: Sequence[CornellSample], cfg: CornellDataConfig) -> tuple[list[CornellSample], list[CornellSample]]:
    """Train / val samples by the config's split (image-wise or object-wise, optional k-fold).

    Raises:
        StackgraspError: a ``data.`` setting out of range (:meth:`CornellDataConfig.validate`)."""
    cfg.validate()
    by_id = {s.id: s for s in samples}
    if cfg.split == "all":
        # every image trains, none validates (the final model of a recipe chosen elsewhere)
        if cfg.folds or cfg.inner_val:
            raise StackgraspError("split=all has no held-out part: it does not combine with folds or inner_val")
        return [by_id[i] for i in sorted(by_id)], []
    if cfg.split == "image":
        groups = {i: i for i in by_id}
    else:  # object (validate() admits no other)
        if not cfg.objects_file:
            raise StackgraspError(
                "an object-wise split needs the dataset's object list (objects_file: lines 'pcdNNNN object_id'); "
                "this dataset provides none — use split=image"
            )
        omap = read_object_map(cfg.objects_file)
        missing = sorted(set(by_id) - set(omap))
        if missing:
            raise StackgraspError(f"{cfg.objects_file}: no object id for {len(missing)} images (first: {missing[:3]})")
        groups = {i: omap[i] for i in by_id}
    if cfg.folds:
        train, val = kfold_split(groups, cfg.folds, cfg.fold, cfg.seed)
    elif cfg.split == "image":
        train, val = image_wise_split(list(by_id), cfg.val_fraction, cfg.seed)
    else:
        keys = sorted(set(groups.values()))
        tr_keys, va_keys = image_wise_split(keys, cfg.val_fraction, cfg.seed)
        va = set(va_keys)
        train = sorted(i for i, g in groups.items() if g not in va)
        val = sorted(i for i, g in groups.items() if g in va)
    if cfg.inner_val:
        # the same grouping again, inside the training part; the held-out part is dropped
        keys = sorted({groups[i] for i in train})
        _, va_keys = image_wise_split(keys, cfg.inner_val, cfg.seed + 1)
        va = set(va_keys)
        val = sorted(i for i in train if groups[i] in va)
        train = sorted(i for i in train if groups[i] not in va)
    return [by_id[i] for i in train], [by_id[i] for i in val]


def split_digest(ids: Sequence[str]) -> str:
    """A short fingerprint of a list of ids (recorded in checkpoints and model cards)."""
    return hashlib.sha256("\n".join(sorted(ids)).encode()).hexdigest()[:16]


def load_cornell_splits(cfg: CornellDataConfig) -> tuple[list[CornellSample], list[CornellSample]]:
    """Find the samples under ``cfg.root`` and split them."""
    return split_samples(find_cornell_samples(cfg.root), cfg)
