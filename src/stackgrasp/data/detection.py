"""DOTA-layout object-detection datasets for stage 1 (R-YOLOv3 / YOLOv3).

A dataset folder (the simulator's layout, :mod:`stackgrasp.simulation.dataset`)::

    images/<id>.png        RGB images (.png, .jpg, .jpeg, .bmp, .tif also accepted)
    labelTxt/<id>.txt      DOTA v1 labels ``x1 y1 ... x4 y4 class difficult`` (difficult 1 = occluded)
    splits/<name>.txt      optional split files, one image id a line (``train``, ``val``, ...)
    dataset.json           optional; its ``classes`` list fixes the class order
    masks/, scenes/        optional (simulated sets): instance masks for exact cut-outs

A sample is ``(image (3, S, S) float32 RGB in [0, 1], {'boxes': (G, 5) float32, 'labels': (G,)
int64, 'occluded': (K, 5) float32})`` with boxes ``(cx, cy, w, h, theta)`` in input pixels (``S`` = the model's input size),
``w >= h`` and ``theta`` in ``[0, 180)`` degrees CCW on screen; in ``axis_aligned`` mode the boxes
are the axis-aligned hulls ``(cx, cy, w, h, 0)`` of the rotated ones (the plain-YOLOv3 baseline).
``occluded`` holds the objects that are not targets (with ``labels='top'``, the occluded ones;
none with ``'full'``), transformed like the targets: the loss's hard negatives
(:class:`~stackgrasp.models.detection.loss.YOLOLoss`, ``occluded_noobj_weight``).

Preprocessing is a **letterbox**: the image is resized (aspect kept, ``INTER_AREA`` when
shrinking) so that its longer side is ``S`` and centred on a grey (127) square, as darknet does.
Label corners go through the same affine map (pixel centres at integer coordinates), so
rotated boxes stay exact; training augmentation composes one more affine (rotation about the
centre, scale, shift, flips) and moves the 4 corners of every box with it, refitting the box.

Labels: ``'top'`` keeps only the unoccluded objects as targets (``difficult 0``, the paper's
top-layer-only training: occluded objects are simply not objects); ``'full'`` makes every
object a target (the Table 3 ablation).

Scattered-stacking augmentation (paper section 3.2) is done on the fly: with
``stacking_copies = k`` the training set gets ``k`` extra samples per canvas image (the paper:
5 per stacked image); each one pastes 1-4 top-layer objects cut from the *training* images
(exact silhouettes when the folder has instance masks, else their rotated boxes) into its
canvas with :func:`stackgrasp.data.augment.paste_objects`, which marks an earlier
object occluded when a later paste overlaps its box with IoU > 0.2. Because the cut pool and
canvases are the training split only, nothing of the validation images leaks into training,
and each epoch draws new pastes. All randomness of a sample comes from a generator seeded by
``(seed, epoch, index)``, so a run is reproducible and resumable whatever the worker count.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from stackgrasp.data.formats import DotaLabels, MissingDataFileError, read_dota_labels
from stackgrasp.errors import FormatError, MissingFileError, StackgraspError
from stackgrasp.geometry import corners_to_rbox, normalize_obox

__all__ = [
    "IMAGE_EXTENSIONS",
    "LABEL_MODES",
    "LETTERBOX_FILL",
    "DetectionAugmentConfig",
    "DetectionDataConfig",
    "DotaDetectionDataset",
    "DotaSample",
    "available_splits",
    "axis_aligned_corners",
    "box_sizes",
    "collate_detections",
    "corners_to_boxes",
    "dataset_classes",
    "find_dota_samples",
    "image_hw",
    "letterbox",
    "letterbox_matrix",
    "read_rgb",
    "read_split",
    "split_file_used",
    "transform_corners",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
LABEL_MODES = ("top", "full")
LETTERBOX_FILL = 127  # darknet pads with 0.5 grey


# ----------------------------------------------------------------------------- configs


@dataclass
class DetectionAugmentConfig:
    """Random training augmentation of stage 1 (sizes in input pixels, angles in degrees).

    All off by default; the configs of record switch on what they use.
    """

    hflip: float = 0.0  # probability of a left-right flip
    vflip: float = 0.0  # probability of an up-down flip (a top-down camera makes both plausible)
    rotation: float = 0.0  # uniform in [-rotation, rotation] about the centre; 180 = any; rotated models only
    scale_min: float = 1.0
    scale_max: float = 1.0
    shift: float = 0.0  # uniform in [-shift, shift] per axis
    brightness: float = 0.0  # factor in [1 - b, 1 + b]
    contrast: float = 0.0
    saturation: float = 0.0
    hue: float = 0.0  # shift in [-hue, hue] degrees of hue
    # scattered-stacking augmentation (paper section 3.2), on the fly
    stacking_copies: int = 0  # extra pasted samples per canvas image and epoch (paper: 5)
    stacking_canvases: str = "stacked"  # stacked (scene kind, or images with an occluded object) | all
    stacking_min: int = 1  # objects pasted per sample: uniform in [min, max]
    stacking_max: int = 4
    stacking_iou: float = 0.2  # an earlier object overlapped with IoU > this becomes occluded
    stacking_rotate: bool = False  # also turn pasted objects by a random angle (the paper only moves them)
    stacking_masks: bool = True  # cut exact silhouettes where masks/ + scenes/ exist

    def validate(self) -> None:
        for name in ("hflip", "vflip"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise StackgraspError(f"augment.{name} is a probability in [0, 1], got {p}")
        if not 0 < self.scale_min <= self.scale_max:
            raise StackgraspError(f"augment: need 0 < scale_min <= scale_max, got {self.scale_min}, {self.scale_max}")
        for name in ("rotation", "shift", "brightness", "contrast", "saturation", "hue"):
            if getattr(self, name) < 0:
                raise StackgraspError(f"augment.{name} must be >= 0, got {getattr(self, name)}")
        if self.stacking_copies < 0:
            raise StackgraspError(f"augment.stacking_copies must be >= 0, got {self.stacking_copies}")
        if self.stacking_canvases not in ("stacked", "all"):
            raise StackgraspError(f"augment.stacking_canvases must be 'stacked' or 'all', got {self.stacking_canvases!r}")
        if not 1 <= self.stacking_min <= self.stacking_max:
            raise StackgraspError(
                f"augment: need 1 <= stacking_min <= stacking_max, got {self.stacking_min}, {self.stacking_max}"
            )
        if not 0.0 <= self.stacking_iou <= 1.0:
            raise StackgraspError(f"augment.stacking_iou must be in [0, 1], got {self.stacking_iou}")


@dataclass
class DetectionDataConfig:
    """Where the stage-1 data is, how it is split and labelled, and the training augmentation."""

    root: str = ""
    train_split: str = "train"  # splits/<name>.txt, or 'all'
    val_split: str = "val"
    labels: str = "top"  # top (occluded objects are not targets; the paper) | full (all objects)
    classes: list[str] | None = None  # class order; default dataset.json's 'classes', else sorted names
    extra_train: list[str] = field(default_factory=list)  # more DOTA folders whose images all train
    cache: bool = True  # keep the letterboxed images in memory (uint8)
    seed: int = 0
    augment: DetectionAugmentConfig = field(default_factory=DetectionAugmentConfig)


# ----------------------------------------------------------------------------- files


@dataclass(frozen=True)
class DotaSample:
    """One labelled image of a DOTA-layout folder."""

    id: str
    image: Path
    labels: Path
    root: Path


def _require_root(root: str | PathLike[str]) -> Path:
    if not str(root):
        raise StackgraspError("no dataset folder given (data.root / --data)")
    r = Path(root)
    if not r.is_dir():
        raise MissingFileError(f"dataset folder not found: {r}")
    if not (r / "labelTxt").is_dir():
        raise MissingDataFileError(r, "not a DOTA-layout dataset: no labelTxt/ folder (expected images/ + labelTxt/)")
    return r


def available_splits(root: str | PathLike[str]) -> list[str]:
    """Split names of a folder: ``'all'`` plus the stems of ``splits/*.txt``."""
    r = Path(root)
    names = sorted(p.stem for p in (r / "splits").glob("*.txt") if not p.name.startswith(".")) if (r / "splits").is_dir() else []
    return ["all", *names]


def _split_file(root: Path, split: str) -> Path:
    p = root / "splits" / f"{split}.txt"
    if p.is_file():
        return p
    if split == "test" and (root / "splits" / "val.txt").is_file():
        # the paper's protocol is an 80/20 split: the held-out 20 % is the test set
        return root / "splits" / "val.txt"
    raise StackgraspError(
        f"{root}: no split {split!r} (no file splits/{split}.txt); available: {', '.join(available_splits(root))}"
    )


def read_split(root: str | PathLike[str], split: str) -> list[str] | None:
    """Image ids of ``split`` (``splits/<split>.txt``; ``'test'`` falls back to ``val.txt``, the
    paper's 80/20 hold-out), or ``None`` for ``'all'``."""
    r = _require_root(root)
    if split == "all":
        return None
    if not split or "/" in split or "\\" in split:
        raise StackgraspError(f"bad split name {split!r}; available: {', '.join(available_splits(r))}")
    path = _split_file(r, split)
    ids: list[str] = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            ids.append(line)
    if len(set(ids)) != len(ids):
        raise FormatError(path, "an image id is listed twice")
    if not ids:
        raise FormatError(path, "the split file lists no image ids")
    return ids


def split_file_used(root: str | PathLike[str], split: str) -> str | None:
    """The split file :func:`read_split` reads for ``split`` (relative to ``root``), ``None`` for ``'all'``."""
    if split == "all":
        return None
    r = Path(root)
    return str(_split_file(r, split).relative_to(r))


def _find_image(root: Path, stem: str) -> Path | None:
    for ext in IMAGE_EXTENSIONS:
        p = root / "images" / f"{stem}{ext}"
        if p.is_file():
            return p
    return None


def find_dota_samples(root: str | PathLike[str], split: str = "all") -> list[DotaSample]:
    """The labelled images of ``split`` (every ``labelTxt/*.txt`` for ``'all'``), sorted by id.

    Raises :class:`StackgraspError` subclasses naming the folder for a missing folder, an
    unknown split, split ids without a label file or image, and an empty result.
    """
    r = _require_root(root)
    ids = read_split(r, split)
    if ids is None:
        ids = sorted(p.stem for p in (r / "labelTxt").glob("*.txt") if not p.name.startswith("."))
        if not ids:
            raise MissingDataFileError(r / "labelTxt", "no DOTA label files (*.txt) in this folder")
    samples, no_label, no_image = [], [], []
    for i in sorted(ids):
        lab = r / "labelTxt" / f"{i}.txt"
        img = _find_image(r, i)
        if not lab.is_file():
            no_label.append(i)
        elif img is None:
            no_image.append(i)
        else:
            samples.append(DotaSample(i, img, lab, r))
    if no_label:
        raise MissingDataFileError(
            r / "labelTxt", f"{len(no_label)} image(s) of split {split!r} have no label file (first: {no_label[:3]})"
        )
    if no_image:
        raise MissingDataFileError(
            r / "images", f"{len(no_image)} labelled image(s) of split {split!r} have no image file (first: {no_image[:3]})"
        )
    return samples


def dataset_classes(root: str | PathLike[str], labels: Sequence[DotaLabels] = ()) -> list[str]:
    """Class order of a folder: ``dataset.json``'s ``classes`` when present, else the sorted
    names found in ``labels``."""
    meta = Path(root) / "dataset.json"
    if meta.is_file():
        try:
            classes = json.loads(meta.read_text(encoding="utf-8")).get("classes")
        except ValueError as err:
            raise FormatError(meta, f"not valid JSON ({err})") from None
        if classes:
            return [str(c) for c in classes]
    names = sorted({c for lab in labels for c in lab.classes})
    if not names:
        raise StackgraspError(f"{root}: no class names (no dataset.json 'classes' and no labelled objects); set data.classes")
    return names


def _scene_kind(sample: DotaSample) -> str | None:
    p = sample.root / "scenes" / f"{sample.id}.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text(encoding="utf-8")).get("kind")
    except ValueError:
        return None


def read_rgb(path: str | PathLike[str]) -> np.ndarray:
    """An image file as ``(H, W, 3)`` uint8 RGB (grey images are expanded)."""
    data = np.fromfile(str(path), dtype=np.uint8) if Path(path).is_file() else None
    if data is None:
        raise MissingDataFileError(path, "no such image file")
    im = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if im is None:
        raise FormatError(path, "not a readable image")
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------- geometry


def letterbox_matrix(image_hw: tuple[int, int], size: int) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
    """The letterbox of an ``(H, W)`` image into a ``size`` square.

    Returns the affine ``(2, 3)`` source -> input pixels (pixel centres at integers:
    ``x' = sx (x + 0.5) - 0.5 + dx``), the resized size ``(w, h)`` and the offset ``(dx, dy)``.
    """
    h, w = int(image_hw[0]), int(image_hw[1])
    if h <= 0 or w <= 0:
        raise StackgraspError(f"letterbox: bad image size {image_hw}")
    s = size / max(h, w)
    nw, nh = max(1, min(size, round(w * s))), max(1, min(size, round(h * s)))
    dx, dy = (size - nw) // 2, (size - nh) // 2
    sx, sy = nw / w, nh / h
    m = np.array([[sx, 0.0, 0.5 * sx - 0.5 + dx], [0.0, sy, 0.5 * sy - 0.5 + dy]], dtype=np.float64)
    return m, (nw, nh), (dx, dy)


def letterbox(
    image: np.ndarray, size: int, fill: float = LETTERBOX_FILL, interpolation: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Resize ``image`` (``(H, W)`` or ``(H, W, C)``) into a ``size`` square, aspect kept, centred
    on ``fill``; returns ``(letterboxed, matrix (2, 3) source -> input)``."""
    m, (nw, nh), (dx, dy) = letterbox_matrix(image.shape[:2], size)
    h, w = image.shape[:2]
    if interpolation is None:
        interpolation = cv2.INTER_AREA if nw < w or nh < h else cv2.INTER_LINEAR
    resized = image if (nw, nh) == (w, h) else cv2.resize(image, (nw, nh), interpolation=interpolation)
    if resized.ndim == 2 and image.ndim == 3:
        resized = resized[..., None]
    out = np.full((size, size, *image.shape[2:]), fill, dtype=image.dtype)
    out[dy : dy + nh, dx : dx + nw] = resized
    return out, m


def transform_corners(corners: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Apply an affine ``(2, 3)`` to corners ``(N, 4, 2)``."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    return c @ matrix[:, :2].T + matrix[:, 2]


def axis_aligned_corners(corners: np.ndarray) -> np.ndarray:
    """The axis-aligned hulls of quadrilaterals ``(N, 4, 2)`` as corners ``(N, 4, 2)`` (our corner order)."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    lo, hi = c.min(1), c.max(1)
    x0, y0, x1, y1 = lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]
    return np.stack([np.stack([x0, y1], -1), np.stack([x1, y1], -1), np.stack([x1, y0], -1), np.stack([x0, y0], -1)], 1)


def corners_to_boxes(corners: np.ndarray, axis_aligned: bool) -> np.ndarray:
    """Corners ``(N, 4, 2)`` -> object boxes ``(N, 5)``: rotated (``w >= h``, ``theta`` in
    ``[0, 180)``) or the axis-aligned hull ``(cx, cy, w, h, 0)``."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    if len(c) == 0:
        return np.zeros((0, 5), dtype=np.float64)
    if axis_aligned:
        lo, hi = c.min(1), c.max(1)
        return np.concatenate([(lo + hi) / 2, hi - lo, np.zeros((len(c), 1))], 1)
    return np.asarray(normalize_obox(corners_to_rbox(c)), dtype=np.float64)


def _random_matrix(cfg: DetectionAugmentConfig, size: int, rotated: bool, rng: np.random.Generator) -> np.ndarray:
    """Random affine about the input's centre: rotation (rotated models only), scale, flips, shift."""
    ang = math.radians(rng.uniform(-cfg.rotation, cfg.rotation)) if rotated and cfg.rotation > 0 else 0.0
    s = rng.uniform(cfg.scale_min, cfg.scale_max) if cfg.scale_max > cfg.scale_min else cfg.scale_min
    # a CCW turn on screen (y down): x' = x cos + y sin, y' = -x sin + y cos
    lin = s * np.array([[math.cos(ang), math.sin(ang)], [-math.sin(ang), math.cos(ang)]])
    if cfg.hflip > 0 and rng.random() < cfg.hflip:
        lin = lin @ np.diag([-1.0, 1.0])
    if cfg.vflip > 0 and rng.random() < cfg.vflip:
        lin = lin @ np.diag([1.0, -1.0])
    c = (size - 1) / 2
    t = np.array([c, c]) - lin @ np.array([c, c])
    if cfg.shift > 0:
        t = t + rng.uniform(-cfg.shift, cfg.shift, 2)
    return np.c_[lin, t]


def _colour(image: np.ndarray, cfg: DetectionAugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Colour jitter of an ``(S, S, 3)`` float32 RGB image in [0, 1] (stays float32)."""
    x = image
    if cfg.hue > 0 or cfg.saturation > 0:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)  # float32: H in [0, 360)
        if cfg.hue > 0:
            hsv[..., 0] = np.mod(hsv[..., 0] + np.float32(rng.uniform(-cfg.hue, cfg.hue)), 360.0)
        if cfg.saturation > 0:
            hsv[..., 1] *= np.float32(rng.uniform(1 - cfg.saturation, 1 + cfg.saturation))
            np.clip(hsv[..., 1], 0.0, 1.0, out=hsv[..., 1])
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if cfg.brightness > 0:
        x = x * np.float32(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness))
    if cfg.contrast > 0:
        mean = np.float32(x.mean())
        x = (x - mean) * np.float32(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)) + mean
    return np.clip(x, 0.0, 1.0).astype(np.float32, copy=False)


# ----------------------------------------------------------------------------- dataset


class DotaDetectionDataset(Dataset):
    """Stage-1 training / validation samples of DOTA-layout folders (module docstring).

    Args:
        root: dataset folder.
        split: split name (``splits/<split>.txt``) or ``'all'``.
        input_size: network input side ``S`` (a multiple of 32).
        classes: class order (label index = position); default :func:`dataset_classes`.
            A label of another class is an error naming the file.
        labels: ``'top'`` (occluded objects are not targets) or ``'full'``.
        axis_aligned: targets are axis-aligned hulls (plain YOLOv3).
        augment: training augmentation; ``None`` = letterbox only, deterministic.
        seed: base seed; sample ``index`` of epoch ``e`` draws from ``default_rng([seed, e, index])``.
        extra_dirs: more DOTA folders whose images (all of them) join this set; their ids must
            not collide with ``root``'s.
        cache: keep letterboxed uint8 images in memory (else re-read every access).
    """

    def __init__(
        self,
        root: str | PathLike[str],
        split: str = "train",
        input_size: int = 416,
        classes: Sequence[str] | None = None,
        labels: str = "top",
        axis_aligned: bool = False,
        augment: DetectionAugmentConfig | None = None,
        seed: int = 0,
        extra_dirs: Sequence[str | PathLike[str]] = (),
        cache: bool = True,
    ):
        if labels not in LABEL_MODES:
            raise StackgraspError(f"labels must be 'top' or 'full', got {labels!r}")
        if input_size <= 0 or input_size % 32:
            raise StackgraspError(f"input_size must be a positive multiple of 32, got {input_size}")
        if augment is not None:
            augment.validate()
        self.root = Path(root)
        self.split = split
        self.input_size = int(input_size)
        self.labels_mode = labels
        self.axis_aligned = bool(axis_aligned)
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        self.cache = cache
        samples = find_dota_samples(root, split)
        for extra in extra_dirs:
            samples += find_dota_samples(extra, "all")
        seen: dict[str, Path] = {}
        for s in samples:
            if s.id in seen:
                raise StackgraspError(f"image id {s.id!r} is in both {seen[s.id]} and {s.root}; ids must be unique")
            seen[s.id] = s.root
        self.samples: list[DotaSample] = samples
        self.ids = [s.id for s in samples]
        #: source-pixel labels per image (``DotaLabels``: corners, rboxes, classes, difficult)
        self.source_labels: list[DotaLabels] = [read_dota_labels(s.labels) for s in samples]
        self.classes = list(classes) if classes else dataset_classes(self.root, self.source_labels)
        index = {c: k for k, c in enumerate(self.classes)}
        self.class_ids: list[np.ndarray] = []
        for s, lab in zip(samples, self.source_labels):
            unknown = sorted(set(lab.classes) - set(index))
            if unknown:
                raise FormatError(
                    s.labels, f"class(es) {', '.join(unknown)} not among the {len(self.classes)} classes {self.classes}"
                )
            self.class_ids.append(np.array([index[c] for c in lab.classes], dtype=np.int64))
        self._images: list[np.ndarray | None] = [None] * len(samples)
        self.matrices: list[np.ndarray] = []  # source -> input pixels, per image
        self.image_sizes: list[tuple[int, int]] = []  # source (H, W)
        for i, s in enumerate(samples):
            im = read_rgb(s.image)
            self.image_sizes.append(im.shape[:2])
            lb, m = letterbox(im, self.input_size)
            self.matrices.append(m)
            if cache:
                self._images[i] = lb
        self.corners = [transform_corners(lab.corners, m) for lab, m in zip(self.source_labels, self.matrices)]
        self._canvases: list[int] = []
        self._pool: list = []
        if augment is not None and augment.stacking_copies > 0:
            self._build_stacking_pool()

    # ------------------------------------------------------------------ pieces
    def __len__(self) -> int:
        return len(self.samples) + len(self._canvases) * (self.augment.stacking_copies if self.augment else 0)

    @property
    def num_images(self) -> int:
        """Images on disk (``len`` adds the pasted samples of the stacking augmentation)."""
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def image(self, i: int) -> np.ndarray:
        """Letterboxed ``(S, S, 3)`` uint8 RGB of image ``i``."""
        im = self._images[i]
        if im is None:
            im, _ = letterbox(read_rgb(self.samples[i].image), self.input_size)
        return im

    def input(self, i: int) -> torch.Tensor:
        """The un-augmented network input ``(3, S, S)`` float32 of image ``i``."""
        return _to_tensor(self.image(i))

    def _keep(self, difficult: np.ndarray) -> np.ndarray:
        return ~np.asarray(difficult, dtype=bool) if self.labels_mode == "top" else np.ones(len(difficult), dtype=bool)

    def target_sizes(self) -> np.ndarray:
        """``(N, 2)`` ``(w, h)`` of every un-augmented training target at input size (for k-means anchors;
        ``w >= h`` for rotated boxes)."""
        parts = []
        for i in range(len(self.samples)):
            keep = self._keep(self.source_labels[i].difficult)
            parts.append(corners_to_boxes(self.corners[i][keep], self.axis_aligned)[:, 2:4])
        return np.concatenate(parts) if parts else np.zeros((0, 2))

    def _build_stacking_pool(self) -> None:
        from stackgrasp.data.augment import _cut_object, _load_masks

        cfg = self.augment
        assert cfg is not None
        for i, s in enumerate(self.samples):
            if cfg.stacking_canvases == "all":
                self._canvases.append(i)
            else:
                kind = _scene_kind(s)
                if kind == "stacked" or (kind is None and bool(np.any(self.source_labels[i].difficult))):
                    self._canvases.append(i)
        for i, s in enumerate(self.samples):
            lab = self.source_labels[i]
            top = np.flatnonzero(~lab.difficult)
            if top.size == 0:
                continue
            masks = _load_masks(s.root, s.id, len(lab)) if cfg.stacking_masks else None
            image = self.image(i)
            for k in top:
                mask = None
                if masks is not None and masks[k] is not None:
                    mask, _ = letterbox(masks[k].astype(np.uint8), self.input_size, 0, cv2.INTER_NEAREST)
                    mask = mask.astype(bool)
                    if not mask.any():
                        mask = None
                cut = _cut_object(image, self.corners[i][k], str(self.class_ids[i][k]), mask, 2)
                if cut is not None:
                    self._pool.append(cut)
        if not self._pool:
            self._canvases = []  # nothing to paste

    def _stacked_sample(self, canvas: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        from stackgrasp.data.augment import AugmentConfig, paste_objects

        cfg = self.augment
        assert cfg is not None
        n = int(rng.integers(cfg.stacking_min, cfg.stacking_max + 1))
        picks = rng.choice(len(self._pool), size=min(n, len(self._pool)), replace=False)
        cuts = [self._pool[int(p)] for p in picks]
        names = [str(c) for c in self.class_ids[canvas]]
        img, corners, classes, flags = paste_objects(
            self.image(canvas), self.corners[canvas], names, self.source_labels[canvas].difficult, cuts, rng,
            AugmentConfig(iou_threshold=cfg.stacking_iou, rotate=cfg.stacking_rotate),
        )
        return img, corners.reshape(-1, 4, 2), np.array([int(c) for c in classes], dtype=np.int64), flags

    def raw(self, index: int, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Before the random affine: letterboxed uint8 image, corners ``(N, 4, 2)`` in input
        pixels, class ids ``(N,)`` and difficult flags ``(N,)`` (all objects, pastes included)."""
        n = len(self.samples)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        if index < n:
            return self.image(index), self.corners[index], self.class_ids[index], self.source_labels[index].difficult
        canvas = self._canvases[(index - n) // self.augment.stacking_copies]  # type: ignore[union-attr]
        return self._stacked_sample(canvas, rng if rng is not None else np.random.default_rng([self.seed, self.epoch, index]))

    def __getitem__(self, index: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        rng = np.random.default_rng([self.seed, self.epoch, index]) if self.augment is not None else None
        image, corners, cls, difficult = self.raw(index, rng)
        keep = self._keep(difficult)  # targets; the others ride along for the loss's hard negatives
        size = self.input_size
        if rng is not None:
            m = _random_matrix(self.augment, size, not self.axis_aligned, rng)  # type: ignore[arg-type]
            if not np.allclose(m, [[1, 0, 0], [0, 1, 0]]):
                image = cv2.warpAffine(
                    image, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=(LETTERBOX_FILL,) * 3,
                )
                corners = transform_corners(corners, m)
        boxes = corners_to_boxes(corners, self.axis_aligned)
        # objects moved out of the input by the augmentation are dropped (centre outside)
        inside = (boxes[:, 0] >= 0) & (boxes[:, 0] < size) & (boxes[:, 1] >= 0) & (boxes[:, 1] < size)
        inside &= (boxes[:, 2] > 0.5) & (boxes[:, 3] > 0.5)
        x = image.astype(np.float32) / np.float32(255.0)
        if rng is not None:
            x = _colour(x, self.augment, rng)  # type: ignore[arg-type]
        target = {
            "boxes": torch.from_numpy(boxes[inside & keep].astype(np.float32)).reshape(-1, 5),
            "labels": torch.from_numpy(cls[inside & keep].astype(np.int64)).reshape(-1),
            "occluded": torch.from_numpy(boxes[inside & ~keep].astype(np.float32)).reshape(-1, 5),
        }
        return _to_tensor(x), target


def _to_tensor(image: np.ndarray) -> torch.Tensor:
    """``(S, S, 3)`` uint8 or float -> ``(3, S, S)`` float32 in [0, 1]."""
    if image.dtype == np.uint8:
        image = image.astype(np.float32) / np.float32(255.0)
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32))


def collate_detections(
    batch: list[tuple[torch.Tensor, dict[str, torch.Tensor]]],
) -> tuple[torch.Tensor, list[dict[str, torch.Tensor]]]:
    """Stack images ``(B, 3, S, S)``; targets stay a list of dicts."""
    return torch.stack([b[0] for b in batch]), [b[1] for b in batch]


def image_hw(path: str | PathLike[str]) -> tuple[int, int]:
    """``(H, W)`` of an image file from its header (no decoding)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            w, h = im.size
    except FileNotFoundError:
        raise MissingDataFileError(path, "no such image file") from None
    except Exception as err:  # noqa: BLE001
        raise FormatError(path, f"not a readable image ({err})") from None
    return int(h), int(w)


def box_sizes(
    root: str | PathLike[str], split: str = "all", input_size: int = 416, labels: str = "top", axis_aligned: bool = False
) -> np.ndarray:
    """``(N, 2)`` ``(w, h)`` of the objects of ``split`` as the network sees them (letterboxed to
    ``input_size``): ``w >= h`` rotated boxes, or axis-aligned hulls; ``labels='top'`` counts only
    unoccluded objects. For k-means anchors."""
    if labels not in LABEL_MODES:
        raise StackgraspError(f"labels must be 'top' or 'full', got {labels!r}")
    parts = []
    for s in find_dota_samples(root, split):
        lab = read_dota_labels(s.labels)
        keep = ~lab.difficult if labels == "top" else np.ones(len(lab), dtype=bool)
        if not keep.any():
            continue
        m, _, _ = letterbox_matrix(image_hw(s.image), input_size)
        parts.append(corners_to_boxes(transform_corners(lab.corners[keep], m), axis_aligned)[:, 2:4])
    return np.concatenate(parts) if parts else np.zeros((0, 2))
