"""Scattered-stacking augmentation, split files and the dataset card (synthetic folders, no physics)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from stackgrasp.data.formats import read_dota_labels, write_dota_labels
from stackgrasp.errors import MissingFileError
from stackgrasp.geometry import rbox_to_corners
from stackgrasp.data.augment import AugmentConfig, augment_scattered_stacking, paste_objects
from stackgrasp.simulation.card import dataset_statistics, write_dataset_card, write_splits


def _square(x0, y0, s):
    return np.array([[x0, y0 + s], [x0 + s, y0 + s], [x0 + s, y0], [x0, y0]], float)


def _folder(tmp_path):
    root = tmp_path / "src"
    (root / "images").mkdir(parents=True)
    for k in range(3):
        img = np.full((120, 120, 3), 90, np.uint8)
        img[20:50, 20 + 10 * k : 50 + 10 * k] = (0, 0, 200 + 20 * k)
        cv2.imwrite(str(root / "images" / f"{k:05d}.png"), img)
        write_dota_labels(root / "labelTxt" / f"{k:05d}.txt", _square(20 + 10 * k, 20, 29)[None], ["tape"], [0])
    return root


def test_paste_marks_the_earlier_object_occluded_when_iou_exceeds_threshold():
    from stackgrasp.data.augment import _Cut

    canvas = np.zeros((100, 100, 3), np.uint8)
    patch = np.full((20, 20, 3), 255, np.uint8)
    cut = _Cut(patch, np.ones((20, 20), bool), _square(0, 0, 19), "pen")
    rng = np.random.default_rng(0)
    # an existing object covering the whole canvas except a border: any paste overlaps it with IoU < 0.2
    img, corners, classes, flags = paste_objects(canvas, _square(0, 0, 99)[None], ["box"], np.array([False]), [cut], rng, AugmentConfig())
    assert classes == ["box", "pen"] and list(flags) == [False, False]
    assert (img == 255).all(-1).sum() == 400  # the patch is in
    # the same place twice: IoU 1 -> the first paste is occluded, the last is top layer
    cfg = AugmentConfig()
    img, corners, classes, flags = paste_objects(canvas[:15, :15], np.zeros((0, 4, 2)), [], np.zeros(0, bool), [cut], rng, cfg)
    assert classes == [] and len(flags) == 0  # a patch larger than the canvas is skipped
    img, corners, classes, flags = paste_objects(np.zeros((22, 22, 3), np.uint8), np.zeros((0, 4, 2)), [], np.zeros(0, bool), [cut, cut], rng, cfg)
    assert classes == ["pen", "pen"]
    assert list(flags) == [True, False]  # within 22 px both land nearly on top of each other


def test_augment_folder_is_deterministic(tmp_path):
    root = _folder(tmp_path)
    cfg = AugmentConfig(per_image=2, max_paste=2)
    made = augment_scattered_stacking(root, tmp_path / "a", seed=3, config=cfg)
    assert made == [f"{k:05d}_aug{a}" for k in range(3) for a in range(2)]
    again = augment_scattered_stacking(root, tmp_path / "b", seed=3, config=cfg)
    assert again == made
    for stem in made:
        assert (tmp_path / "a" / "images" / f"{stem}.png").read_bytes() == (tmp_path / "b" / "images" / f"{stem}.png").read_bytes()
        lab = read_dota_labels(tmp_path / "a" / "labelTxt" / f"{stem}.txt")
        assert 2 <= len(lab) <= 3 and not lab.difficult[-1]  # the last pasted object is always on top
    rot = augment_scattered_stacking(root, tmp_path / "c", seed=3, config=AugmentConfig(per_image=1, rotate=True))
    assert len(rot) == 3
    with pytest.raises(MissingFileError, match="no labelTxt"):
        augment_scattered_stacking(tmp_path / "nothing", tmp_path / "d")


def _fake_sim(tmp_path, n=10):
    root = tmp_path / "sim"
    (root / "scenes").mkdir(parents=True)
    kinds = ["single", "scattered", "stacked", "stacked", "stacked"]
    for i in range(n):
        objs = [
            {"category": "pen", "top_layer": True, "visible_ratio": 1.0, "labelled": True, "grasps": [{"success": True}]},
            {"category": "tape", "top_layer": False, "visible_ratio": 0.5, "labelled": True},
        ]
        rec = {"kind": kinds[i % 5], "n_objects": 2, "objects": objs}
        (root / "scenes" / f"{i:05d}.json").write_text(json.dumps(rec))
    (root / "dataset.json").write_text(json.dumps({"seed": 1, "camera": {"intrinsics": {"fx": 533.9, "width": 416, "height": 416}}}))
    return root


def test_splits_are_stratified_and_card_is_written(tmp_path):
    root = _fake_sim(tmp_path, n=20)
    splits = write_splits(root, val_fraction=0.2, seed=0)
    assert len(splits["train"]) + len(splits["val"]) == 20 and not set(splits["train"]) & set(splits["val"])
    kinds = {f"{i:05d}": ["single", "scattered", "stacked", "stacked", "stacked"][i % 5] for i in range(20)}
    assert sorted(kinds[s] for s in splits["val"]) == ["scattered", "single", "stacked", "stacked"]  # 20% of each kind
    assert (root / "splits" / "val.txt").read_text().split() == splits["val"]
    assert write_splits(root, seed=0) == splits  # deterministic
    stats = dataset_statistics(root)
    assert stats["scenes"] == 20 and stats["top_layer"] == 20 and stats["per_class"] == {"pen": 20, "tape": 20}
    assert stats["grasp_trials"] == 20 and stats["kinds"] == {"scattered": 4, "single": 4, "stacked": 12}
    card = write_dataset_card(root).read_text()
    assert "20 scenes" in card and "| pen | 20 | 20 |" in card and "16 train / 4 validation" in card
    with pytest.raises(ValueError, match="val_fraction"):
        write_splits(root, val_fraction=1.0)
    with pytest.raises(MissingFileError):
        write_splits(tmp_path / "empty")


def test_augmenting_a_split_cuts_objects_from_that_split_only(tmp_path):
    """No pixels of held-out images may leak into augmented training images."""
    (tmp_path / "images").mkdir()
    (tmp_path / "labelTxt").mkdir()
    for stem, cls, colour in (("train0", "knife", (0, 0, 255)), ("val0", "mouse", (0, 255, 0))):
        img = np.zeros((120, 120, 3), np.uint8)
        cv2.rectangle(img, (30, 50), (90, 70), colour, -1)
        cv2.imwrite(str(tmp_path / "images" / f"{stem}.png"), img)
        write_dota_labels(tmp_path / "labelTxt" / f"{stem}.txt", np.array([[60.0, 60.0, 60.0, 20.0, 0.0]]), [cls], [False])
    made = augment_scattered_stacking(tmp_path, tmp_path / "aug", seed=0, config=AugmentConfig(per_image=4, use_masks=False), stems=["train0"])
    assert len(made) == 4
    classes = {c for stem in made for c in read_dota_labels(tmp_path / "aug" / "labelTxt" / f"{stem}.txt").classes}
    assert classes == {"knife"}
    for stem in made:
        im = cv2.imread(str(tmp_path / "aug" / "images" / f"{stem}.png"))
        assert not (im[..., 1] > 200).any()  # no green (val) pixel pasted in


def test_augmented_images_carry_visible_masks_that_shrink_under_pastes(tmp_path):
    """A canvas object covered by a pasted one keeps only its visible pixels in masks/."""
    (tmp_path / "images").mkdir()
    (tmp_path / "labelTxt").mkdir()
    img = np.zeros((80, 80, 3), np.uint8)
    cv2.rectangle(img, (10, 30), (69, 49), (0, 0, 255), -1)  # 60 x 20 px bar in the middle
    cv2.imwrite(str(tmp_path / "images" / "a.png"), img)
    write_dota_labels(tmp_path / "labelTxt" / "a.txt", np.array([[39.5, 39.5, 60.0, 20.0, 0.0]]), ["knife"], [False])
    made = augment_scattered_stacking(
        tmp_path, tmp_path / "aug", seed=3, config=AugmentConfig(per_image=12, min_paste=2, max_paste=3, iou_threshold=0.2)
    )
    full = np.zeros((80, 80), np.uint8)  # the canvas object's mask before any paste (its box, no masks here)
    cv2.fillPoly(full, [np.round(rbox_to_corners(np.array([39.5, 39.5, 60.0, 20.0, 0.0]))).astype(np.int32)], 1)
    full_px = int(full.sum())
    covered = 0
    for stem in made:
        lab = read_dota_labels(tmp_path / "aug" / "labelTxt" / f"{stem}.txt")
        inst = cv2.imread(str(tmp_path / "aug" / "masks" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        rec = json.loads((tmp_path / "aug" / "scenes" / f"{stem}.json").read_text())
        assert inst.shape == (80, 80) and inst.max() <= len(lab)
        assert [o["instance_id"] for o in rec["objects"]] == list(range(1, len(lab) + 1))
        assert [not o["top_layer"] for o in rec["objects"]] == lab.difficult.tolist()
        last = inst == len(lab)  # the last paste is on top: its whole silhouette is visible
        assert last.sum() > 0 and not lab.difficult[-1]
        visible_bar = int((inst == 1).sum())
        assert visible_bar <= full_px
        if lab.difficult[0]:
            covered += 1
            assert visible_bar < full_px  # the occluded canvas object lost pixels to a paste
    assert covered >= 1
    # the augmented folder can be augmented again with exact silhouettes from its masks
    again = augment_scattered_stacking(tmp_path / "aug", tmp_path / "aug2", seed=0, config=AugmentConfig(per_image=1))
    assert len(again) == len(made)
