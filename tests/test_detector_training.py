"""Stage-1 training side: DOTA detection dataset, training task, evaluation, CLI commands.

A tiny synthetic DOTA-layout folder (drawn rotated bars on non-square images, split files in
the simulator's layout), a narrow tiny model at 64 px and one thread: the CPU is shared.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from stackgrasp.cli.detector import (
    anchors_cmd,
    eval_detector,
    predict_detector,
    train_detector,
)
from stackgrasp.data.detection import (
    DetectionAugmentConfig,
    DotaDetectionDataset,
    box_sizes,
    find_dota_samples,
    letterbox_matrix,
    read_split,
)
from stackgrasp.data.formats import write_dota_labels
from stackgrasp.utils.config import load_config
from stackgrasp.engine.detector import (
    DetectorTrainConfig,
    DetectorTrainTask,
    resolve_model_config,
)
from stackgrasp.engine.trainer import Trainer
from stackgrasp.errors import MissingFileError, StackgraspError
from stackgrasp.geometry import fit_rbox, rbox_iou, rbox_to_corners
from stackgrasp.metrics.detection import evaluate_detection_dirs
from stackgrasp.models.detection import load_yolo_model
from stackgrasp.models.detection.evaluation import evaluate_detector

H, W = 80, 112  # non-square: the letterbox pads top and bottom
CLASSES = ["bar", "block"]
COLOURS = {"bar": (250, 40, 40), "block": (40, 250, 40)}
BG = (40, 40, 40)
N_IMAGES, VAL = 8, ("00006", "00007")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_tiny_dota(root: Path, n: int = N_IMAGES, seed: int = 0) -> Path:
    """``n`` images, each: one top-layer ``bar`` and ``block`` drawn over one occluded ``bar``."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    (root / "splits").mkdir()
    for i in range(n):
        img = np.full((H, W, 3), BG, np.uint8)
        boxes, classes, flags = [], [], []
        # the occluded one first (drawn underneath), then two unoccluded ones
        for name, difficult, (cx, cy) in (("bar", 1, (30, 40)), ("bar", 0, (75, 30)), ("block", 0, (70, 60))):
            cx, cy = cx + rng.uniform(-4, 4), cy + rng.uniform(-4, 4)
            w, h = (40, 10) if name == "bar" else (20, 14)
            box = np.array([cx, cy, w, h, rng.uniform(0, 180)])
            cv2.fillPoly(img, [np.round(rbox_to_corners(box)).astype(np.int32)], COLOURS[name])
            boxes.append(box)
            classes.append(name)
            flags.append(difficult)
        sid = f"{i:05d}"
        cv2.imwrite(str(root / "images" / f"{sid}.png"), img[..., ::-1])
        write_dota_labels(root / "labelTxt" / f"{sid}.txt", np.array(boxes), classes, np.array(flags))
    ids = [f"{i:05d}" for i in range(n)]
    (root / "splits" / "train.txt").write_text("".join(f"{i}\n" for i in ids if i not in VAL))
    (root / "splits" / "val.txt").write_text("".join(f"{i}\n" for i in VAL))
    (root / "dataset.json").write_text(json.dumps({"classes": CLASSES}))
    return root


@pytest.fixture(scope="module")
def tiny_dota(tmp_path_factory) -> Path:
    return make_tiny_dota(tmp_path_factory.mktemp("dota") / "ds")


def colour_mask(image_chw: torch.Tensor, name: str) -> np.ndarray:
    x = image_chw.numpy().transpose(1, 2, 0)
    ch = 0 if name == "bar" else 1
    return (x[..., ch] > 0.57) & (x[..., 1 - ch] < 0.57)


TINY = [
    "name=r-yolov3-tiny", "model.width=0.125", "model.input_size=64", "model.pre_nms_top_k=100",
    "train.epochs=1", "train.batch_size=3", "train.threads=1", "train.amp='off'",
]


def tiny_cfg(root: Path, *extra: str) -> DetectorTrainConfig:
    return load_config(DetectorTrainConfig, None, [f"data.root={root}", *TINY, *extra])


# ------------------------------------------------------------------------------ dataset


def test_splits_and_samples(tiny_dota):
    assert read_split(tiny_dota, "val") == list(VAL)
    assert read_split(tiny_dota, "test") == list(VAL)  # the paper's 80/20 hold-out
    assert read_split(tiny_dota, "all") is None
    assert [s.id for s in find_dota_samples(tiny_dota, "train")] == [f"{i:05d}" for i in range(6)]
    assert len(find_dota_samples(tiny_dota, "all")) == N_IMAGES


def test_letterboxed_sample_shapes_and_boxes_on_the_drawn_pixels(tiny_dota):
    ds = DotaDetectionDataset(tiny_dota, "train", input_size=64, labels="full")
    assert len(ds) == 6 and ds.classes == CLASSES
    x, t = ds[0]
    assert x.shape == (3, 64, 64) and x.dtype == torch.float32 and 0 <= float(x.min()) <= float(x.max()) <= 1
    assert t["boxes"].shape == (3, 5) and t["boxes"].dtype == torch.float32 and t["labels"].tolist() == [0, 0, 1]
    _m, (nw, nh), (dx, dy) = letterbox_matrix((H, W), 64)
    assert (nw, nh, dx) == (64, 46, 0) and dy == 9
    assert float(x[:, 2, 32].mean()) == pytest.approx(127 / 255, abs=1e-6)  # grey padding
    # the (unoccluded) block: the fitted box of its pixels in the input is the target box
    block = t["boxes"][2].double().numpy()
    fitted = fit_rbox(colour_mask(x, "block"))  # fillPoly draws ~1 px beyond the box edges
    assert np.hypot(*(block[:2] - fitted[:2])) < 1.0 and float(rbox_iou(block[None], fitted[None])[0, 0]) > 0.6
    assert block[2] >= block[3] and 0 <= block[4] < 180
    # its corners, pulled 1 px inwards, land on block pixels
    c = rbox_to_corners(block)
    inner = c + 1.0 * (block[:2] - c) / np.linalg.norm(block[:2] - c, axis=1, keepdims=True)
    mask = colour_mask(x, "block")
    assert all(mask[round(py), round(px)] for px, py in inner)


def test_top_labels_drop_occluded_objects_full_keeps_them(tiny_dota):
    top = DotaDetectionDataset(tiny_dota, "val", input_size=64, labels="top")
    full = DotaDetectionDataset(tiny_dota, "val", input_size=64, labels="full")
    assert top[0][1]["labels"].tolist() == [0, 1] and full[0][1]["labels"].tolist() == [0, 0, 1]
    assert torch.equal(top[0][0], full[0][0])
    assert torch.allclose(top[0][1]["boxes"], full[0][1]["boxes"][1:])
    # the occluded object rides along as a hard negative; 'full' has none
    assert torch.allclose(top[0][1]["occluded"], full[0][1]["boxes"][:1]) and full[0][1]["occluded"].shape == (0, 5)


def test_axis_aligned_targets_are_hulls(tiny_dota):
    rot = DotaDetectionDataset(tiny_dota, "val", input_size=64, labels="full")
    aa = DotaDetectionDataset(tiny_dota, "val", input_size=64, labels="full", axis_aligned=True)
    b_rot, b_aa = rot[1][1]["boxes"].double(), aa[1][1]["boxes"].double()
    assert torch.all(b_aa[:, 4] == 0)
    c = rbox_to_corners(b_rot)
    assert torch.allclose(b_aa[:, 2], c[..., 0].amax(-1) - c[..., 0].amin(-1), atol=0.05)
    assert torch.allclose(b_aa[:, 3], c[..., 1].amax(-1) - c[..., 1].amin(-1), atol=0.05)
    assert torch.allclose(b_aa[:, :2], (c.amax(1) + c.amin(1)) / 2, atol=0.05)  # letterbox x, y scales differ by <1 %


def test_augmentation_moves_boxes_with_the_pixels_and_is_seeded(tiny_dota):
    aug = DetectionAugmentConfig(rotation=180, hflip=0.5, vflip=0.5, scale_min=0.9, scale_max=1.1, shift=3)
    ds = DotaDetectionDataset(tiny_dota, "train", input_size=64, labels="top", augment=aug, seed=3)
    for index in range(3):
        x, t = ds[index]
        assert x.dtype == torch.float32
        block = t["boxes"][t["labels"] == 1]
        assert len(block) == 1
        fitted = fit_rbox(colour_mask(x, "block"))
        assert np.hypot(*(block[0, :2].double().numpy() - fitted[:2])) < 1.0
        assert float(rbox_iou(block.double().numpy(), fitted[None])[0, 0]) > 0.6
    a, b = ds[1], ds[1]
    assert torch.equal(a[0], b[0]) and torch.equal(a[1]["boxes"], b[1]["boxes"])
    # the occluded objects move with the same augmentation: targets + occluded = every object
    full = DotaDetectionDataset(tiny_dota, "train", input_size=64, labels="full", augment=aug, seed=3)
    for index in range(3):
        t, f = ds[index][1], full[index][1]
        both = torch.cat([t["boxes"], t["occluded"]])
        assert len(both) == len(f["boxes"]) and len(t["occluded"]) >= 1
        assert all(torch.isclose(f["boxes"], row, atol=1e-4).all(1).any() for row in both)
    ds.set_epoch(1)
    assert not torch.equal(ds[1][0], a[0])
    # colour jitter keeps float32 in [0, 1]
    jit = DotaDetectionDataset(tiny_dota, "val", input_size=64,
                               augment=DetectionAugmentConfig(brightness=0.3, contrast=0.3, saturation=0.3, hue=10))
    x, _ = jit[0]
    assert x.dtype == torch.float32 and 0 <= float(x.min()) and float(x.max()) <= 1


def test_stacking_augmentation_adds_pasted_samples_from_training_images_only(tiny_dota):
    aug = DetectionAugmentConfig(stacking_copies=2, stacking_canvases="all", stacking_min=2, stacking_max=2)
    ds = DotaDetectionDataset(tiny_dota, "train", input_size=64, labels="full", augment=aug)
    assert ds.num_images == 6 and len(ds) == 6 + 2 * 6
    assert len(ds._pool) == 12  # 2 unoccluded objects x 6 training images, no validation image
    _img, corners, cls, flags = ds.raw(6 + 5)
    assert len(cls) == 5 and len(flags) == 5 and corners.shape == (5, 4, 2)
    x, t = ds[6 + 5]
    assert x.shape == (3, 64, 64) and len(t["labels"]) >= 3
    top = DotaDetectionDataset(tiny_dota, "train", input_size=64, labels="top", augment=aug)
    _, _, _, flags = top.raw(6 + 5)
    assert len(top[6 + 5][1]["labels"]) == int((~flags).sum())


def test_bad_inputs_give_clear_errors(tiny_dota, tmp_path):
    with pytest.raises(MissingFileError, match="dataset folder not found"):
        DotaDetectionDataset(tmp_path / "nope", "train")
    with pytest.raises(StackgraspError, match="no split 'bogus'.*available: all, train, val"):
        DotaDetectionDataset(tiny_dota, "bogus")
    with pytest.raises(StackgraspError, match="labels must be"):
        DotaDetectionDataset(tiny_dota, "train", labels="some")
    with pytest.raises(StackgraspError, match="multiple of 32"):
        DotaDetectionDataset(tiny_dota, "train", input_size=100)
    with pytest.raises(StackgraspError, match="not among"):
        DotaDetectionDataset(tiny_dota, "train", input_size=64, classes=["bar"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(StackgraspError, match="no labelTxt"):
        find_dota_samples(tmp_path / "empty")


# ------------------------------------------------------------------------------ config, training, evaluation


def test_config_of_record_defaults_are_the_papers():
    cfg = DetectorTrainConfig()
    t = cfg.train
    assert (cfg.name, cfg.data.labels, cfg.eval_labels) == ("r-yolov3", "top", "top")
    assert (t.optimizer, t.lr, t.batch_size, t.scheduler, t.gamma, t.epochs, t.warmup_epochs) == (
        "adam", 1e-4, 8, "exponential", 0.9, 60, 0.0)
    root = Path(__file__).resolve().parents[1] / "configs" / "detector"
    for f in ("r-yolov3.yaml", "yolov3.yaml", "r-yolov3-tiny-cpu.yaml", "r-yolov3-full.yaml"):
        loaded = load_config(DetectorTrainConfig, root / f)
        resolve_model_config(loaded, [f"c{i}" for i in range(10)])
    assert load_config(DetectorTrainConfig, root / "yolov3.yaml").name == "yolov3"
    assert load_config(DetectorTrainConfig, root / "r-yolov3-full.yaml").data.labels == "full"


def test_anchors_rescale_with_the_input_size():
    cfg = load_config(DetectorTrainConfig, None, ["name=r-yolov3-tiny", "model.input_size=224"])
    mc = resolve_model_config(cfg, CLASSES)
    assert mc.anchors[0] == pytest.approx([10 * 224 / 416, 14 * 224 / 416]) and mc.num_classes == 2 and mc.class_names == CLASSES


@pytest.fixture(scope="module")
def trained(tiny_dota, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    cfg = tiny_cfg(tiny_dota, "anchors=kmeans", "data.augment.hflip=0.5")
    task = DetectorTrainTask(cfg)
    assert len(task.model_cfg.anchors) == 6 and task.anchor_fit["mean_best_iou"] > 0.5
    res = Trainer(task, cfg.train, out, quiet=True).run()
    assert res["epochs"] == 1
    return out


def test_one_epoch_writes_a_loadable_best_checkpoint(trained, tiny_dota):
    hist = json.loads((trained / "results.json").read_text())["history"]
    assert len(hist) == 1 and hist[0]["train_loss"] > 0
    assert {"val_fitness", "val_map", "val_map_voc07", "val_precision", "val_recall"} <= set(hist[0])
    model = load_yolo_model(trained / "best.pt")
    assert model.config.input_size == 64 and model.class_names == CLASSES and model.config.rotated
    ckpt = torch.load(trained / "best.pt", weights_only=True)
    assert ckpt["split"]["val_ids"] == list(VAL) and ckpt["data"]["labels"] == "top"


def test_evaluate_detector_keys_and_rescorable_files(trained, tiny_dota, tmp_path):
    model = load_yolo_model(trained / "best.pt")
    ev = evaluate_detector(model, tiny_dota, "test", "top", tmp_path / "pred")
    js = ev.to_json()
    assert {"map", "map_voc07", "precision", "recall", "classes", "ms_per_image"} <= set(js)
    assert set(js["classes"]) == set(CLASSES)
    assert {"ap", "ap_voc07", "precision", "recall", "gt"} <= set(js["classes"]["bar"])
    assert js["classes"]["bar"]["gt"] == 2 and js["images"] == 2 and js["ms_per_image"] > 0  # occluded bars removed
    assert sorted(p.name for p in (tmp_path / "pred").glob("Task1_*.txt")) == ["Task1_bar.txt", "Task1_block.txt"]
    again = evaluate_detection_dirs(tmp_path / "pred", tmp_path / "pred" / "gt", difficult="remove")
    assert again.map == pytest.approx(ev.map)
    full = evaluate_detector(model, tiny_dota, "val", "full")
    assert full.metrics.classes["bar"].gt == 4 and full.pred_dir is None


def test_fine_tuning_starts_from_the_checkpoint_at_another_input_size(trained, tiny_dota, tmp_path):
    """weights=CKPT: every tensor is the checkpoint's and its anchors are rescaled to the new
    input size (not refitted by k-means), so the head's outputs keep their meaning."""
    src = load_yolo_model(trained / "best.pt")
    cfg = tiny_cfg(tiny_dota, "anchors=kmeans", "model.input_size=96", f"weights={trained / 'best.pt'}")
    task = DetectorTrainTask(cfg)
    assert task.model_cfg.input_size == 96
    np.testing.assert_allclose(task.model_cfg.anchors, np.asarray(src.config.anchors) * 1.5)
    model = task.build_model()
    assert model.training
    for k, v in src.state_dict().items():
        assert torch.equal(model.state_dict()[k], v), k
    # it trains and writes its checkpoints like any run
    res = Trainer(task, cfg.train, tmp_path / "ft", quiet=True).run()
    assert res["epochs"] == 1 and load_yolo_model(tmp_path / "ft" / "best.pt").config.input_size == 96
    # anchors=config keeps the configured anchors
    own = [[8.0, 4.0], [16.0, 8.0], [24.0, 12.0], [32.0, 16.0], [40.0, 20.0], [48.0, 24.0]]
    cfg2 = tiny_cfg(tiny_dota, "anchors=config", f"model.anchors={own}", f"weights={trained / 'best.pt'}")
    assert DetectorTrainTask(cfg2).model_cfg.anchors == own


def test_fine_tuning_refuses_a_checkpoint_that_does_not_fit(trained, tiny_dota, tmp_path):
    with pytest.raises(StackgraspError, match="model.width"):
        DetectorTrainTask(tiny_cfg(tiny_dota, "model.width=0.25", f"weights={trained / 'best.pt'}"))
    with pytest.raises(StackgraspError, match="model.rotated"):
        DetectorTrainTask(tiny_cfg(tiny_dota, "name=yolov3-tiny", f"weights={trained / 'best.pt'}"))
    with pytest.raises(StackgraspError, match="weights file not found"):
        DetectorTrainTask(tiny_cfg(tiny_dota, f"weights={tmp_path / 'nope.pt'}"))
    ckpt = torch.load(trained / "best.pt", weights_only=True)
    ckpt["class_names"] = ckpt["model_config"]["class_names"] = ["block", "cup"]
    torch.save(ckpt, tmp_path / "other.pt")
    with pytest.raises(StackgraspError, match="classes"):
        DetectorTrainTask(tiny_cfg(tiny_dota, f"weights={tmp_path / 'other.pt'}"))


def test_axis_aligned_baseline_trains_and_scores_against_hulls(tiny_dota, tmp_path):
    cfg = tiny_cfg(tiny_dota, "name=yolov3-tiny")
    task = DetectorTrainTask(cfg)
    assert task.train_dataset().axis_aligned
    model = task.build_model()
    ev = evaluate_detector(model, tiny_dota, "val", "top", tmp_path / "pred")
    gt = (tmp_path / "pred" / "gt" / "00006.txt").read_text().split()
    xs = [float(v) for v in gt[0:8:2]]
    assert len(set(xs)) == 2  # hull corners: two distinct x values
    assert ev.map is not None


def test_task_rejects_bad_configs(tiny_dota, tmp_path):
    with pytest.raises(StackgraspError, match="both 'train'"):
        DetectorTrainTask(tiny_cfg(tiny_dota, "data.val_split=train"))
    with pytest.raises(StackgraspError, match="eval_labels"):
        DetectorTrainTask(tiny_cfg(tiny_dota, "eval_labels=most"))
    with pytest.raises(StackgraspError, match="unknown detection model"):
        DetectorTrainTask(tiny_cfg(tiny_dota, "name=yolov9"))
    with pytest.raises(StackgraspError, match="no split 'tset'"):
        DetectorTrainTask(tiny_cfg(tiny_dota, "data.val_split=tset"))
    # offline-augmented images made from a validation image are refused
    extra = tmp_path / "aug"
    (extra / "images").mkdir(parents=True)
    cv2.imwrite(str(extra / "images" / "00006_aug0.png"), np.zeros((H, W, 3), np.uint8))
    write_dota_labels(extra / "labelTxt" / "00006_aug0.txt", np.zeros((0, 5)), [], np.zeros(0, bool))
    with pytest.raises(StackgraspError, match="made from validation images"):
        DetectorTrainTask(tiny_cfg(tiny_dota, f"data.extra_train=[{extra}]"))


# ------------------------------------------------------------------------------ CLI


def test_cli_eval_predict_anchors(trained, tiny_dota, tmp_path):
    runner = CliRunner()
    weights = trained / "best.pt"
    js = tmp_path / "m.json"
    r = runner.invoke(eval_detector, ["--weights", str(weights), "--data", str(tiny_dota), "--split", "test",
                                      "--pred-out", str(tmp_path / "p"), "--json", str(js), "--device", "cpu",
                                      "--timing-images", "2"])
    assert r.exit_code == 0, r.output
    assert "mean" in r.output and "ms/image" in r.output
    data = json.loads(js.read_text())
    assert {"map", "map_voc07", "classes", "ms_per_image"} <= set(data) and data["split_file"] == "splits/val.txt"
    assert data["ms_per_image"] > 0 and data["timing_images"] == 2

    png = tmp_path / "o.png"
    r = runner.invoke(predict_detector, [str(tiny_dota / "images" / "00006.png"), "--weights", str(weights),
                                         "--out", str(png), "--conf-threshold", "0.0", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert cv2.imread(str(png)).shape == (H, W, 3)
    pj = json.loads(png.with_suffix(".json").read_text())
    assert pj["top"] == 0 and pj["objects"] and {"class", "score", "cx", "theta", "corners"} <= set(pj["objects"][0])
    scores = [o["score"] for o in pj["objects"]]
    assert scores == sorted(scores, reverse=True)

    # test-time augmentation: 8 views fused, said so in the output and the JSON
    r = runner.invoke(eval_detector, ["--weights", str(weights), "--data", str(tiny_dota), "--split", "test", "--tta",
                                      "--pred-out", str(tmp_path / "pt"), "--json", str(tmp_path / "t.json"),
                                      "--device", "cpu", "--timing-images", "0"])
    assert r.exit_code == 0, r.output
    assert "TTA x8" in r.output and json.loads((tmp_path / "t.json").read_text())["tta"][1] == "rot90"
    assert data["tta"] is None
    r = runner.invoke(predict_detector, [str(tiny_dota / "images" / "00006.png"), "--weights", str(weights), "--tta",
                                         "--out", str(tmp_path / "t.png"), "--conf-threshold", "0.0", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert len(json.loads((tmp_path / "t.json").read_text())["tta"]) == 8

    r = runner.invoke(anchors_cmd, [str(tiny_dota), "--k", "3", "--input-size", "64", "--json", str(tmp_path / "a.json")])
    assert r.exit_code == 0, r.output
    a = json.loads((tmp_path / "a.json").read_text())
    assert len(a["anchors"]) == 3 and a["boxes"] == 16 and 0.5 < a["mean_best_iou"] <= 1
    assert "model.anchors=[[" in r.output
    wh = box_sizes(tiny_dota, "all", 64, "full", axis_aligned=True)
    assert wh.shape == (24, 2)


def test_cli_train_and_errors(tiny_dota, tmp_path):
    runner = CliRunner()
    out = tmp_path / "run"
    r = runner.invoke(train_detector, ["--out", str(out), "--quiet", f"data.root={tiny_dota}", *TINY, "train.batch_size=6"])
    assert r.exit_code == 0, r.output
    assert (out / "best.pt").is_file() and (out / "config.yaml").is_file() and "best validation AP50" in r.output
    r = runner.invoke(train_detector, ["--out", str(tmp_path / "r2"), f"data.root={tmp_path / 'missing'}", *TINY])
    assert isinstance(r.exception, MissingFileError) and "dataset folder not found" in str(r.exception)
    r = runner.invoke(train_detector, ["--out", str(tmp_path / "r3"), "--pretrained", str(tmp_path / "none.conv.74"),
                                       f"data.root={tiny_dota}", *TINY])
    assert isinstance(r.exception, MissingFileError) and "no download" in str(r.exception)
    r = runner.invoke(eval_detector, ["--weights", str(out / "best.pt"), "--data", str(tiny_dota), "--split", "bogus"])
    assert isinstance(r.exception, StackgraspError) and "no split 'bogus'" in str(r.exception)
    r = runner.invoke(eval_detector, ["--weights", str(tmp_path / "nope.pt"), "--data", str(tiny_dota)])
    assert isinstance(r.exception, MissingFileError)


def test_simulated_layout_with_instance_mask_cuts(tmp_path):
    pytest.importorskip("pybullet")
    from stackgrasp.simulation.card import write_splits
    from stackgrasp.simulation.dataset import simulate_dataset
    from stackgrasp.simulation.scene import SceneConfig

    root = tmp_path / "sim"
    simulate_dataset(root, scenes=3, seed=5, kind_mix=(0, 0, 1), scene_config=SceneConfig(max_objects=3), progress=False)
    splits = write_splits(root, val_fraction=0.34)
    aug = DetectionAugmentConfig(stacking_copies=1, rotation=180)
    ds = DotaDetectionDataset(root, "train", input_size=128, augment=aug)
    assert ds.classes[0] == "wrench" and len(ds.classes) == 10  # dataset.json's class order
    assert ds.ids == splits["train"] and len(ds) == 2 * ds.num_images  # every scene is stacked
    n_top = sum(int((~lab.difficult).sum()) for lab in ds.source_labels)
    assert len(ds._pool) == n_top
    # silhouettes from the instance masks, not the filled boxes
    boxes_only = DotaDetectionDataset(root, "train", input_size=128, augment=DetectionAugmentConfig(
        stacking_copies=1, stacking_masks=False))
    assert any(a.alpha.sum() < b.alpha.sum() for a, b in zip(ds._pool, boxes_only._pool))
    for i in range(len(ds)):
        x, t = ds[i]
        assert x.shape == (3, 128, 128) and t["boxes"].shape[1] == 5
