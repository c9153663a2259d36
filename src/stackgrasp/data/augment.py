"""The paper's simulated scattered-stacking augmentation (section 3.2), on DOTA-labelled images.

For each labelled image (the *canvas*), ``per_image`` new images are made: 1 to
``max_paste`` top-layer objects are cut from random images of the set and pasted one after
another at random positions. When the IoU of two objects' boxes exceeds ``iou_threshold``
(0.2), the one placed first counts as occluded: it is marked ``difficult 1`` (the paper drops
it from the top-layer labels, which is what ``difficult`` means here). The canvas's own
objects count as placed before any pasted one.

An object is cut as its rotated box (the paper's way, works for any DOTA set) or, where the
folder has instance masks (``masks/<id>.png`` + ``scenes/<id>.json`` of a simulated set) and
``use_masks`` is on, as its exact silhouette. Optional random rotation of the pasted object
is off by default (the paper only moves them).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stackgrasp.errors import MissingFileError
from stackgrasp.utils.io import write_bytes_atomic, write_json_atomic

__all__ = ["AugmentConfig", "augment_scattered_stacking", "paste_objects"]


@dataclass(frozen=True)
class AugmentConfig:
    """Parameters of the augmentation (paper: 5 images per stacked image, 1-4 objects, IoU 0.2)."""

    per_image: int = 5
    min_paste: int = 1
    max_paste: int = 4
    iou_threshold: float = 0.2
    use_masks: bool = True
    rotate: bool = False
    margin: int = 2


@dataclass
class _Cut:
    patch: np.ndarray  # (h, w, 3) BGR
    alpha: np.ndarray  # (h, w) bool
    corners: np.ndarray  # (4, 2) in patch coordinates
    category: str


def _cut_object(image: np.ndarray, corners: np.ndarray, category: str, mask: np.ndarray | None, margin: int) -> _Cut | None:
    import cv2

    H, W = image.shape[:2]
    if mask is None:
        mask = np.zeros((H, W), np.uint8)
        cv2.fillPoly(mask, [np.round(corners).astype(np.int32)], 1)
        mask = mask.astype(bool)
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return None
    x0, x1 = max(int(xs.min()) - margin, 0), min(int(xs.max()) + margin + 1, W)
    y0, y1 = max(int(ys.min()) - margin, 0), min(int(ys.max()) + margin + 1, H)
    return _Cut(image[y0:y1, x0:x1].copy(), mask[y0:y1, x0:x1].copy(), corners - [x0, y0], category)


def _rotate_cut(cut: _Cut, angle_deg: float) -> _Cut:
    import cv2

    h, w = cut.alpha.shape
    c = ((w - 1) / 2, (h - 1) / 2)
    M = cv2.getRotationMatrix2D(c, angle_deg, 1.0)
    cos, sin = abs(M[0, 0]), abs(M[0, 1])
    nw, nh = int(np.ceil(h * sin + w * cos)), int(np.ceil(h * cos + w * sin))
    M[0, 2] += (nw - 1) / 2 - c[0]
    M[1, 2] += (nh - 1) / 2 - c[1]
    patch = cv2.warpAffine(cut.patch, M, (nw, nh), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpAffine(cut.alpha.astype(np.uint8), M, (nw, nh), flags=cv2.INTER_NEAREST).astype(bool)
    corners = np.c_[cut.corners, np.ones(4)] @ M.T
    return _Cut(patch, alpha, corners, cut.category)


def paste_objects(
    canvas: np.ndarray,
    corners: np.ndarray,
    classes: list[str],
    difficult: np.ndarray,
    cuts: list[_Cut],
    rng: np.random.Generator,
    config: AugmentConfig,
    instance_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """Paste ``cuts`` one after another at random positions; returns image, corners ``(N, 4, 2)``, classes, difficult ``(N,)``.

    ``instance_mask`` ``(H, W)`` uint8 (label index + 1 per pixel, 0 = none), when given, is
    updated in place: a pasted object takes its pixels, so earlier objects' visible masks shrink.
    """
    from stackgrasp.geometry import corners_to_rbox, normalize_obox, rbox_iou

    img = canvas.copy()
    H, W = img.shape[:2]
    all_corners = [np.asarray(c, dtype=np.float64) for c in corners]
    all_classes = list(classes)
    flags = [bool(f) for f in difficult]
    for cut in cuts:
        if config.rotate:
            cut = _rotate_cut(cut, float(rng.uniform(0.0, 360.0)))
        h, w = cut.alpha.shape
        if h >= H or w >= W:
            continue
        x0 = int(rng.integers(0, W - w + 1))
        y0 = int(rng.integers(0, H - h + 1))
        region = img[y0 : y0 + h, x0 : x0 + w]
        region[cut.alpha] = cut.patch[cut.alpha]
        if instance_mask is not None:
            if len(all_corners) + 1 > 255:
                raise ValueError("paste_objects: an 8-bit instance mask holds at most 255 objects")
            instance_mask[y0 : y0 + h, x0 : x0 + w][cut.alpha] = len(all_corners) + 1
        new = cut.corners + [x0, y0]
        if all_corners:
            prev = normalize_obox(corners_to_rbox(np.stack(all_corners)))
            ious = np.asarray(rbox_iou(prev, normalize_obox(corners_to_rbox(new[None]))))[:, 0]
            for k in np.flatnonzero(ious > config.iou_threshold):
                flags[k] = True
        all_corners.append(new)
        all_classes.append(cut.category)
        flags.append(False)
    out_corners = np.stack(all_corners) if all_corners else np.zeros((0, 4, 2))
    return img, out_corners, all_classes, np.array(flags, dtype=bool)


def _load_masks(root: Path, stem: str, n_labels: int) -> list[np.ndarray | None] | None:
    """Per-label visible masks of a simulated scene (labels are the objects with a box, in order)."""
    import cv2

    mp, sp = root / "masks" / f"{stem}.png", root / "scenes" / f"{stem}.json"
    if not (mp.is_file() and sp.is_file()):
        return None
    ids = [o["instance_id"] for o in json.loads(sp.read_text())["objects"] if o.get("labelled")]
    if len(ids) != n_labels:
        return None
    m = cv2.imread(str(mp), cv2.IMREAD_UNCHANGED)
    return [m == i for i in ids]


def _canvas_instances(root: Path, stem: str, lab, hw: tuple[int, int], use_masks: bool) -> np.ndarray:
    """``(H, W)`` uint8 label index + 1 of the canvas's objects: their visible masks where the
    source has them, else their boxes rasterised in label order."""
    import cv2

    inst = np.zeros(hw, np.uint8)
    masks = _load_masks(root, stem, len(lab)) if use_masks else None
    for k in range(len(lab)):
        if masks is not None and masks[k] is not None:
            inst[masks[k]] = k + 1
        else:
            cv2.fillPoly(inst, [np.round(lab.corners[k]).astype(np.int32)], k + 1)
    return inst


def augment_scattered_stacking(
    src_dir: str | Path,
    out_dir: str | Path,
    seed: int = 0,
    config: AugmentConfig | None = None,
    stems: list[str] | None = None,
    cut_from: list[str] | None = None,
) -> list[str]:
    """Augment a DOTA-layout folder (``images/``, ``labelTxt/``) into ``out_dir``; returns the new stems.

    Args:
        src_dir: folder with ``images/<id>.png`` and ``labelTxt/<id>.txt`` (and optionally
            ``masks/`` + ``scenes/`` of a simulated set).
        out_dir: gets ``images/<id>_aug<k>.png``, ``labelTxt/<id>_aug<k>.txt`` and the visible
            instance masks ``masks/<id>_aug<k>.png`` (+ ``scenes/<id>_aug<k>.json`` naming
            them), so an object covered by a later paste keeps only its visible pixels. Where
            the source has no masks, a canvas object's mask is its box (later labels on top).
        seed: the output depends only on it and the inputs.
        stems: canvases to augment (default: all labelled images).
        cut_from: images whose top-layer objects may be cut (default: the canvases), so
            augmenting a training split never borrows pixels from validation images.
    """
    import cv2

    from stackgrasp.data.formats import read_dota_labels, write_dota_labels

    cfg = config or AugmentConfig()
    if not (1 <= cfg.min_paste <= cfg.max_paste):
        raise ValueError(f"AugmentConfig: need 1 <= min_paste <= max_paste, got {cfg.min_paste}, {cfg.max_paste}")
    root = Path(src_dir)
    label_files = sorted((root / "labelTxt").glob("*.txt"))
    if not label_files:
        raise MissingFileError(f"{root}: no labelTxt/*.txt label files")
    images: dict[str, np.ndarray] = {}
    labels = {}
    pool: list[tuple[str, int]] = []  # (stem, label index) of top-layer objects
    cut_from = set(cut_from) if cut_from is not None else (None if stems is None else set(stems))
    for lf in label_files:
        stem = lf.stem
        lab = read_dota_labels(lf)
        labels[stem] = lab
        if cut_from is None or stem in cut_from:
            pool += [(stem, k) for k in range(len(lab)) if not lab.difficult[k]]
    if not pool:
        raise MissingFileError(f"{root}: no top-layer (difficult 0) objects to cut")

    def image(stem: str) -> np.ndarray:
        if stem not in images:
            p = root / "images" / f"{stem}.png"
            im = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if im is None:
                raise MissingFileError(f"{p}: missing or unreadable image")
            images[stem] = im
        return images[stem]

    masks_cache: dict[str, list | None] = {}

    def cut(stem: str, k: int) -> _Cut | None:
        mask = None
        if cfg.use_masks:
            if stem not in masks_cache:
                masks_cache[stem] = _load_masks(root, stem, len(labels[stem]))
            ms = masks_cache[stem]
            mask = None if ms is None else ms[k]
        lab = labels[stem]
        return _cut_object(image(stem), lab.corners[k], lab.classes[k], mask, cfg.margin)

    out = Path(out_dir)
    made: list[str] = []
    for ci, stem in enumerate(stems if stems is not None else sorted(labels)):
        if stem not in labels:
            raise MissingFileError(f"{root}: no label file for {stem!r}")
        for a in range(cfg.per_image):
            rng = np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(ci, a)))
            n = int(rng.integers(cfg.min_paste, cfg.max_paste + 1))
            picks = [pool[int(i)] for i in rng.choice(len(pool), size=min(n, len(pool)), replace=False)]
            cuts = [c for c in (cut(s, k) for s, k in picks) if c is not None]
            lab = labels[stem]
            inst = _canvas_instances(root, stem, lab, image(stem).shape[:2], cfg.use_masks)
            img, corners, classes, flags = paste_objects(image(stem), lab.corners, lab.classes, lab.difficult, cuts, rng, cfg, inst)
            new = f"{stem}_aug{a}"
            ok, buf = cv2.imencode(".png", img)
            if not ok:
                raise ValueError("augment: OpenCV could not encode a PNG")
            write_bytes_atomic(out / "images" / f"{new}.png", buf.tobytes())
            write_dota_labels(out / "labelTxt" / f"{new}.txt", corners, classes, flags)
            ok, buf = cv2.imencode(".png", inst)
            if not ok:
                raise ValueError("augment: OpenCV could not encode a mask PNG")
            write_bytes_atomic(out / "masks" / f"{new}.png", buf.tobytes())
            objects = [
                {"instance_id": k + 1, "category": c, "labelled": True, "top_layer": not bool(f)}
                for k, (c, f) in enumerate(zip(classes, flags))
            ]
            write_json_atomic(out / "scenes" / f"{new}.json", {"format": "stackgrasp.augmented/1", "source": stem, "objects": objects})
            made.append(new)
    return made
