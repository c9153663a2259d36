"""Stage-2 data: affine augmentation keeps grasps on their pixels, crop/resize maths, splits,
object lists, and the Cornell dataset on synthetic files and on real cornell-rgd-224 files."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from stackgrasp.data.cornell import (
    CornellDataConfig,
    CornellGraspDataset,
    collate_grasps,
    image_wise_split,
    kfold_split,
    load_cornell_input,
    load_cornell_splits,
    read_object_map,
    split_samples,
)
from stackgrasp.data.formats import CornellSample, find_cornell_samples, read_cornell_rects
from stackgrasp.data.transforms import (
    GraspAugment,
    GraspAugmentConfig,
    compose,
    crop_resize_matrix,
    transform_grasps,
    warp,
)
from stackgrasp.errors import FormatError, StackgraspError
from stackgrasp.geometry import angle_diff, fit_rbox, rbox_iou, rbox_to_corners

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CORNELL = DATA / "cornell-rgd-224"
RAW = DATA / "cornell-raw-fixtures"


# ------------------------------------------------------------------------------ helpers


def draw_grasp(shape: tuple[int, int], g) -> np.ndarray:
    """Float mask of the pixels whose centres lie inside grasp ``g`` (computed here, by hand)."""
    cx, cy, w, h, t = g
    ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    dx, dy = xs - cx, ys - cy
    r = math.radians(t)
    u = dx * math.cos(r) - dy * math.sin(r)  # along (cos t, -sin t): CCW on screen, y down
    v = -dx * math.sin(r) - dy * math.cos(r)
    return ((np.abs(u) <= w / 2) & (np.abs(v) <= h / 2)).astype(np.float32)


def pixel_iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0.5, b > 0.5
    return float((a & b).sum() / (a | b).sum())


def principal_angle(mask: np.ndarray) -> float:
    """Direction of a mask's long axis, in degrees CCW on screen, in [0, 180)."""
    ys, xs = np.nonzero(mask)
    pts = np.stack([xs, ys], 1).astype(np.float64)
    pts -= pts.mean(0)
    evals, evecs = np.linalg.eigh(pts.T @ pts)
    ex, ey = evecs[:, np.argmax(evals)]
    return math.degrees(math.atan2(-ey, ex)) % 180.0


class MaxRng:
    """Stands in for a Generator: uniform draws give the upper bound, random() gives 0."""

    def uniform(self, low, high, size=None):
        return high if size is None else np.full(size, float(high))

    def random(self):
        return 0.0

    def choice(self, a, size=None):
        return np.ones(size) if size is not None else 1.0


# -------------------------------------------------------------------- affine transforms


def test_crop_resize_matrix_by_hand():
    # 6 x 10 image, largest centred square = 6, scaled x2 to 12: source centre (4.5, 2.5) -> (5.5, 5.5)
    m = crop_resize_matrix((6, 10), None, 12)
    assert np.allclose(m, [[2.0, 0.0, -3.5], [0.0, 2.0, 0.5]])
    # a horizontal ramp (value = source x) warps to value = source x of each output pixel centre
    ramp = np.tile(np.arange(10, dtype=np.float32), (6, 1))[..., None]
    out = warp(ramp, m, 12)[..., 0]
    assert out.shape == (12, 12)
    xs_out = np.arange(12)
    assert np.allclose(out[5, 1:11], ((xs_out - 5.5) / 2 + 4.5)[1:11], atol=1e-3)
    # 640 x 480 view, 320 crop -> 160: crop edges go to the output's edges, centres to centres
    m = crop_resize_matrix((480, 640), 320, 160)
    pts = np.array([[319.5, 239.5], [159.5, 79.5], [479.5, 399.5], [160.0, 80.0]])
    mapped = pts @ m[:, :2].T + m[:, 2]
    assert np.allclose(mapped, [[79.5, 79.5], [-0.5, -0.5], [159.5, 159.5], [-0.25, -0.25]])
    g = transform_grasps(np.array([[319.5, 239.5, 40.0, 20.0, 30.0], [339.5, 219.5, 10.0, 4.0, 170.0]]), m)
    assert np.allclose(g, [[79.5, 79.5, 20.0, 10.0, 30.0], [89.5, 69.5, 5.0, 2.0, 170.0]], atol=1e-9)
    assert transform_grasps(np.zeros((0, 5)), m).shape == (0, 5)


def test_compose_applies_right_then_left():
    a = np.array([[0.0, -1.0, 10.0], [1.0, 0.0, 0.0]])
    b = np.array([[2.0, 0.0, 1.0], [0.0, 2.0, 3.0]])
    p = np.array([1.0, 2.0])
    pb = b[:, :2] @ p + b[:, 2]
    expected = a[:, :2] @ pb + a[:, 2]
    c = compose(a, b)
    assert np.allclose(c[:, :2] @ p + c[:, 2], expected)


def test_random_affine_moves_grasps_with_the_pixels():
    cfg = GraspAugmentConfig(shift_min=3, shift_max=12, rotation=180, scale_min=0.9, scale_max=1.1, hflip=0.5, vflip=0.5)
    aug = GraspAugment(cfg)
    size = 160
    flips = set()
    for seed in range(12):
        rng = np.random.default_rng(seed)
        g = np.array([80 + rng.uniform(-6, 6), 80 + rng.uniform(-6, 6), 80.0, 36.0, rng.uniform(0, 180)])
        image = draw_grasp((size, size), g)[..., None]
        m = aug.random_matrix(size, rng)
        flips.add(bool(np.linalg.det(m[:, :2]) < 0))
        moved = warp(image, m, size)[..., 0] > 0.5
        g2 = transform_grasps(g[None], m)[0]
        iou = float(rbox_iou(fit_rbox(moved)[None], g2[None])[0, 0])
        assert iou > 0.9, (seed, iou, g2)
        # pixel for pixel: the warped mask is the transformed grasp drawn afresh
        assert pixel_iou(moved, draw_grasp((size, size), g2)) > 0.95, seed
        ys, xs = np.nonzero(moved)
        assert np.hypot(xs.mean() - g2[0], ys.mean() - g2[1]) < 0.3, seed
        # the grasp's closing direction follows the image's long axis (w > h here)
        assert float(angle_diff(principal_angle(moved), g2[4])) < 2.0, (seed, principal_angle(moved), g2)
        scale = math.sqrt(abs(np.linalg.det(m[:, :2])))
        assert np.allclose(g2[2:4], scale * g[2:4], rtol=1e-9)
    assert flips == {True, False}  # both handednesses were exercised


def test_rotation_is_ccw_on_screen_and_flips_mirror_the_angle():
    size = 96
    g = np.array([[47.5, 47.5, 50.0, 16.0, 0.0]])
    image = draw_grasp((size, size), g[0])[..., None]
    # +20 degrees of rotation: the grasp turns to 20 and the image's long axis points up-right
    m = GraspAugment(GraspAugmentConfig(shift_max=0.0, rotation=20.0)).random_matrix(size, MaxRng())
    moved = warp(image, m, size)[..., 0] > 0.5
    assert np.allclose(transform_grasps(g, m)[0], [47.5, 47.5, 50.0, 16.0, 20.0], atol=1e-9)
    assert abs(principal_angle(moved) - 20.0) < 1.5
    ys, xs = np.nonzero(moved)
    right = xs > 47.5 + 15
    assert ys[right].mean() < 47.5 - 3  # its right end went up on screen
    # flips: theta -> 180 - theta, about the image centre
    g30 = np.array([[40.0, 50.0, 60.0, 24.0, 30.0]])
    image30 = draw_grasp((size, size), g30[0])[..., None]
    for flip in ({"hflip": 1.0}, {"vflip": 1.0}):
        m = GraspAugment(GraspAugmentConfig(shift_max=0.0, **flip)).random_matrix(size, MaxRng())
        got = transform_grasps(g30, m)[0]
        centre = [95 - 40.0, 50.0] if "hflip" in flip else [40.0, 95 - 50.0]
        assert np.allclose(got, [*centre, 60.0, 24.0, 150.0], atol=1e-9), flip
        moved = warp(image30, m, size)[..., 0] > 0.5
        assert abs(principal_angle(moved) - 150.0) < 1.5
        assert float(rbox_iou(fit_rbox(moved)[None], got[None])[0, 0]) > 0.9
        assert pixel_iou(moved, draw_grasp((size, size), got)) > 0.95


def test_random_shift_range_and_colour_jitter():
    aug = GraspAugment(GraspAugmentConfig(shift_min=20, shift_max=50), colour_channels=(0, 1), depth_channel=2)
    rng = np.random.default_rng(0)
    for _ in range(20):
        m = aug.random_matrix(64, rng)
        assert np.allclose(m[:, :2], np.eye(2))
        assert np.all((np.abs(m[:, 2]) >= 20) & (np.abs(m[:, 2]) <= 50))
    image = np.random.default_rng(1).uniform(0.2, 0.8, (8, 8, 3)).astype(np.float32)
    out = aug.colour(image, np.random.default_rng(2))
    assert out.dtype == np.float32 and out.min() >= 0 and out.max() <= 1
    assert np.array_equal(out[..., 2], image[..., 2])  # depth is not colour-jittered
    assert not np.allclose(out[..., :2], image[..., :2])


# ------------------------------------------------------------------- synthetic dataset


def write_sample(folder: Path, sid: str, shape=(90, 120), grasp=(60.0, 45.0, 60.0, 26.0, 35.0)) -> np.ndarray:
    mask = draw_grasp(shape, grasp)
    rgb = np.zeros((*shape, 3), np.uint8)
    rgb[mask > 0] = (250, 200, 220)
    cv2.imwrite(str(folder / f"{sid}r.png"), rgb[..., ::-1])
    corners = rbox_to_corners(np.array([grasp]))[0]
    (folder / f"{sid}cpos.txt").write_text("".join(f"{x:.3f} {y:.3f}\n" for x, y in corners))
    return np.array(grasp)


def test_dataset_augmented_grasp_stays_on_its_pixels(tmp_path):
    g = write_sample(tmp_path, "pcd0001")
    samples = find_cornell_samples(tmp_path)
    cfg = GraspAugmentConfig(shift_min=0, shift_max=6, rotation=180, hflip=0.5, vflip=0.5)
    ds = CornellGraspDataset(samples, channels="rgb", input_size=96, augment=cfg, seed=5)
    for epoch in range(6):
        ds.set_epoch(epoch)
        image, grasps = ds[0]
        assert image.dtype == torch.float32 and image.shape == (3, 96, 96)
        assert grasps.dtype == torch.float32 and grasps.shape == (1, 5)
        red = image[0].numpy()
        mask = red > 0.5 * red.max()
        iou = float(rbox_iou(fit_rbox(mask)[None], grasps.double().numpy())[0, 0])
        assert iou > 0.9, (epoch, iou)
        assert float(angle_diff(principal_angle(mask), float(grasps[0, 4]))) < 2.5
        assert pixel_iou(mask, draw_grasp((96, 96), grasps[0].double().numpy())) > 0.9
    # without augmentation: only the centre crop (90 x 90 of 120) and the resize to 96
    plain = CornellGraspDataset(samples, channels="rgb", input_size=96)
    image, grasps = plain[0]
    s = 96 / 90
    expected = [(g[0] - 59.5) * s + 47.5, (g[1] - 44.5) * s + 47.5, g[2] * s, g[3] * s, g[4]]
    assert np.allclose(grasps[0].numpy(), expected, atol=1e-2)
    plain.set_epoch(7)
    assert torch.equal(plain[0][0], image)


def test_load_input_channel_rules(tmp_path):
    write_sample(tmp_path, "pcd0002")
    (sample,) = find_cornell_samples(tmp_path)
    with pytest.raises(StackgraspError, match="depth_in_blue"):
        load_cornell_input(sample, "rgb", depth_in_blue=True)
    with pytest.raises(FormatError, match="depth"):
        load_cornell_input(sample, "rgd", depth_in_blue=False)  # no pcd0002d.tiff
    with pytest.raises(StackgraspError, match="rgbd"):
        load_cornell_input(sample, "rgbd", depth_in_blue=True)
    with pytest.raises(StackgraspError, match="channels"):
        load_cornell_input(sample, "xyz", depth_in_blue=False)
    x = load_cornell_input(sample, "rgd", depth_in_blue=True)
    assert x.dtype == np.float32 and x.shape == (90, 120, 3) and x.max() <= 1.0


@pytest.mark.skipif(not (RAW / "pcd0100d.tiff").is_file(), reason=f"Cornell raw fixtures not found at {RAW}")
def test_rgbd_input_from_a_real_depth_tiff():
    sample = CornellSample("pcd0100", RAW / "pcd0100r.png", RAW / "pcd0100d.tiff", RAW / "none.txt", None)
    x = load_cornell_input(sample, "rgbd", depth_in_blue=False)
    assert x.dtype == np.float32 and x.shape == (480, 640, 4)
    assert 0.0 <= x.min() and x.max() <= 1.0
    assert x[..., 3].std() > 0.01
    rgd = load_cornell_input(sample, "rgd", depth_in_blue=False)
    assert np.array_equal(rgd[..., :2], x[..., :2]) and np.array_equal(rgd[..., 2], x[..., 3])


# ------------------------------------------------------------------------- real Cornell


@pytest.mark.skipif(not CORNELL.is_dir(), reason=f"real Cornell data not found at {CORNELL}")
def test_real_cornell_samples_and_determinism():
    samples = find_cornell_samples(CORNELL)[:4]
    aug = GraspAugmentConfig(shift_min=2, shift_max=8, rotation=30, hflip=0.5)
    ds = CornellGraspDataset(samples, channels="rgd", depth_in_blue=True, input_size=64, augment=aug, seed=3)
    assert len(ds) == 4
    for i in range(4):
        image, grasps = ds[i]
        assert image.dtype == torch.float32 and image.shape == (3, 64, 64)
        assert 0.0 <= float(image.min()) and float(image.max()) <= 1.0 and float(image.std()) > 0.01
        n = len(read_cornell_rects(samples[i].cpos))
        assert grasps.dtype == torch.float32 and grasps.shape == (n, 5) and n > 0
        assert torch.isfinite(grasps).all() and ((grasps[:, 4] >= 0) & (grasps[:, 4] < 180)).all()
    a_img, a_g = ds[1]
    b_img, b_g = ds[1]
    assert torch.equal(a_img, b_img) and torch.equal(a_g, b_g)
    twin = CornellGraspDataset(samples, channels="rgd", depth_in_blue=True, input_size=64, augment=aug, seed=3)
    assert torch.equal(twin[1][0], a_img) and torch.equal(twin[1][1], a_g)
    ds.set_epoch(1)
    c_img, c_g = ds[1]
    assert not torch.equal(c_img, a_img) and not torch.equal(c_g, a_g)
    ds.set_epoch(0)
    assert torch.equal(ds[1][0], a_img)
    other_seed = CornellGraspDataset(samples, channels="rgd", depth_in_blue=True, input_size=64, augment=aug, seed=4)
    assert not torch.equal(other_seed[1][0], a_img)
    # validation: crop + resize only; 224 -> 64 scales the ground truth by 64 / 224 about the centres
    val = CornellGraspDataset(samples, channels="rgd", depth_in_blue=True, input_size=64)
    raw = read_cornell_rects(samples[2].cpos).rects
    s = 64 / 224
    expected = np.c_[(raw[:, :2] - 111.5) * s + 31.5, raw[:, 2:4] * s]
    got = val[2][1].double().numpy()
    assert np.allclose(got[:, :4], expected, atol=1e-3)
    assert np.all(np.asarray(angle_diff(got[:, 4], raw[:, 4])) < 1e-3)
    images, targets = collate_grasps([val[0], val[1]])
    assert images.shape == (2, 3, 64, 64) and isinstance(targets, list) and targets[1].shape[1] == 5


@pytest.mark.skipif(not CORNELL.is_dir(), reason=f"real Cornell data not found at {CORNELL}")
def test_real_cornell_image_wise_split_sizes():
    train, val = load_cornell_splits(CornellDataConfig(root=str(CORNELL), val_fraction=0.2, seed=0))
    n = len(train) + len(val)
    assert n == len(find_cornell_samples(CORNELL))
    assert len(val) == round(0.2 * n)
    assert not {s.id for s in train} & {s.id for s in val}


# ------------------------------------------------------------------------------- splits


IDS = [f"pcd{i:04d}" for i in range(100, 150)]


def test_image_wise_split_is_deterministic_disjoint_and_sized():
    train, val = image_wise_split(IDS, 0.2, seed=3)
    assert len(val) == 10 and len(train) == 40
    assert set(train) | set(val) == set(IDS) and not set(train) & set(val)
    assert (train, val) == image_wise_split(list(reversed(IDS)), 0.2, seed=3)  # input order does not matter
    assert val != image_wise_split(IDS, 0.2, seed=4)[1]
    assert len(image_wise_split(IDS[:7], 0.3)[1]) == 2  # round(2.1)
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(StackgraspError, match="val_fraction"):
            image_wise_split(IDS, bad)


def test_kfold_folds_partition_the_ids():
    groups = {i: i for i in IDS[:23]}
    vals = [kfold_split(groups, 5, f, seed=1)[1] for f in range(5)]
    assert sorted(sum(vals, [])) == sorted(groups)  # every id held out exactly once
    assert sorted(len(v) for v in vals) == [4, 4, 5, 5, 5]
    for f in range(5):
        train, val = kfold_split(groups, 5, f, seed=1)
        assert not set(train) & set(val) and set(train) | set(val) == set(groups)
    assert vals[0] == kfold_split(groups, 5, 0, seed=1)[1]
    # object-wise: the images of one object never straddle train and val
    objects = {i: f"obj{k // 3}" for k, i in enumerate(IDS)}
    for f in range(4):
        train, val = kfold_split(objects, 4, f)
        assert not {objects[i] for i in train} & {objects[i] for i in val}
    for folds, fold in ((1, 0), (5, 5), (5, -1)):
        with pytest.raises(StackgraspError, match="folds"):
            kfold_split(groups, folds, fold)
    with pytest.raises(StackgraspError, match="groups"):
        kfold_split({"a": "x", "b": "x"}, 2, 0)


def fake_samples(ids):
    return [CornellSample(i, None, None, Path(f"{i}cpos.txt"), None) for i in ids]


def test_object_wise_split(tmp_path):
    with pytest.raises(StackgraspError, match="objects_file"):
        split_samples(fake_samples(IDS), CornellDataConfig(split="object"))
    objects = tmp_path / "objects.txt"
    objects.write_text("# image object\n" + "".join(f"{i} obj{k // 5}  # note\n" for k, i in enumerate(IDS)) + "\n")
    train, val = split_samples(fake_samples(IDS), CornellDataConfig(split="object", objects_file=str(objects), seed=2))
    omap = read_object_map(objects)
    assert len(omap) == 50 and omap["pcd0107"] == "obj1"
    assert len({omap[s.id] for s in val}) == 2  # round(0.2 * 10 objects)
    assert not {omap[s.id] for s in train} & {omap[s.id] for s in val}
    assert len(train) + len(val) == 50
    with pytest.raises(StackgraspError, match="no object id"):
        split_samples(fake_samples(IDS + ["pcd0999"]), CornellDataConfig(split="object", objects_file=str(objects)))
    with pytest.raises(StackgraspError, match="split"):
        split_samples(fake_samples(IDS), CornellDataConfig(split="scene"))
    train, val = split_samples(fake_samples(IDS), CornellDataConfig(folds=5, fold=2))
    assert len(val) == 10 and not {s.id for s in train} & {s.id for s in val}


@pytest.mark.parametrize("field, value, match", [
    ("split", "objects", "data.split must be"),
    ("val_fraction", 1.0, r"data.val_fraction must be in \(0, 1\)"),
    ("inner_val", 1.5, r"data.inner_val must be in \[0, 1\)"),
    ("inner_val", -0.1, "data.inner_val"),
    ("epoch_fraction", 0.0, r"data.epoch_fraction must be in \(0, 1\]"),
    ("folds", 1, "data.folds must be >= 2"),
    ("folds", -3, "data.folds must be >= 2"),
])
def test_data_config_names_the_field_out_of_range(field, value, match):
    assert CornellDataConfig().validate() == CornellDataConfig()
    with pytest.raises(StackgraspError, match=match):
        CornellDataConfig(**{field: value}).validate()
    with pytest.raises(StackgraspError, match="data.folds"):
        CornellDataConfig(folds=5, fold=5).validate()


def test_read_object_map_errors_name_file_and_line(tmp_path):
    bad = tmp_path / "objs.txt"
    bad.write_text("pcd0100 3\n\n# comment\npcd0101 3 extra\n")
    with pytest.raises(FormatError) as err:
        read_object_map(bad)
    assert f"{bad}:4" in str(err.value) and err.value.line == 4
    bad.write_text("pcd0100 3\npcd0101\n")
    with pytest.raises(FormatError, match=r"objs\.txt:2"):
        read_object_map(bad)
    bad.write_text("pcd0100 3\npcd0101 4\npcd0100 5\n")
    with pytest.raises(FormatError, match=r"objs\.txt:3: .*twice"):
        read_object_map(bad)
    with pytest.raises(FormatError, match="not found"):
        read_object_map(tmp_path / "missing.txt")


def test_epoch_subset_draws_a_fresh_share_each_epoch(tiny_cornell):
    from stackgrasp.data.cornell import EpochSubset
    from stackgrasp.data.formats import find_cornell_samples

    base = CornellGraspDataset(find_cornell_samples(tiny_cornell), channels="rgd", depth_in_blue=True, input_size=64)
    sub = EpochSubset(base, 0.25, seed=3)
    assert len(sub) == 2  # ceil(0.25 * 8)
    shares = []
    for e in range(6):
        sub.set_epoch(e)
        assert len(set(sub.indices.tolist())) == 2 and base.epoch == e
        shares.append(tuple(sub.indices.tolist()))
    assert len(set(shares)) > 1
    again = EpochSubset(base, 0.25, seed=3)
    again.set_epoch(4)
    assert tuple(again.indices.tolist()) == shares[4]
    x, _ = sub[1]
    y, _ = base[int(sub.indices[1])]
    assert torch.equal(x, y)
    with pytest.raises(StackgraspError, match="epoch_fraction"):
        EpochSubset(base, 0.0)
