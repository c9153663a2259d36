"""The stage-2 object crop (data/crop.py) and the export that uses it (simulation/export.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stackgrasp.data.crop import crop_matrix, crop_object, normalise_depth
from stackgrasp.data.transforms import transform_grasps
from stackgrasp.errors import StackgraspError
from stackgrasp.geometry import angle_diff, rbox_to_corners


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:, :2].T + m[:, 2]


# --------------------------------------------------------------------------------------
# the matrix


def test_matrix_by_hand_axis_aligned_box():
    # box 40 x 20 at (100, 50), theta 0: bounds 40 x 20 -> side 40 * 1.5 = 60 -> scale 60 / 60 = 1
    m, side = crop_matrix(np.array([100.0, 50.0, 40.0, 20.0, 0.0]), 60, margin=0.5, min_side=10)
    assert side == pytest.approx(60.0)
    np.testing.assert_allclose(m, [[1.0, 0.0, 29.5 - 100.0], [0.0, 1.0, 29.5 - 50.0]])
    # out size 120: scale 2, the box centre goes to the crop centre (pixel-centre convention)
    m2, _ = crop_matrix(np.array([100.0, 50.0, 40.0, 20.0, 0.0]), 120, margin=0.5, min_side=10)
    np.testing.assert_allclose(_apply(m2, np.array([[100.0, 50.0]])), [[59.5, 59.5]])
    np.testing.assert_allclose(m2[:, :2], 2 * np.eye(2))
    # the square's edges, side/2 = 30 px from the centre, land on the crop's outer pixel edges
    np.testing.assert_allclose(_apply(m2, np.array([[70.0, 20.0], [130.0, 80.0]])), [[-0.5, -0.5], [119.5, 119.5]])


def test_matrix_of_a_rotated_box_uses_the_bounds_of_its_corners():
    # a 45-degree box w x h has axis-aligned bounds (w + h) / sqrt(2) in both directions
    w, h = 60.0, 20.0
    _, side = crop_matrix(np.array([0.0, 0.0, w, h, 45.0]), 100, margin=0.25, min_side=1)
    assert side == pytest.approx((w + h) / math.sqrt(2) * 1.25)
    # theta 90: the long side is vertical, bounds 20 x 60
    _, side90 = crop_matrix(np.array([0.0, 0.0, w, h, 90.0]), 100, margin=0.0, min_side=1)
    assert side90 == pytest.approx(60.0)


def test_min_side_for_small_objects_and_bad_arguments():
    _, side = crop_matrix(np.array([50.0, 50.0, 10.0, 4.0, 30.0]), 224, margin=0.4, min_side=80)
    assert side == 80.0
    for bad in (dict(out_size=0), dict(margin=-0.1), dict(min_side=0.0)):
        kw = dict(out_size=224, margin=0.4, min_side=80.0) | bad
        with pytest.raises(StackgraspError):
            crop_matrix(np.array([50.0, 50.0, 10.0, 4.0, 30.0]), **kw)
    with pytest.raises(StackgraspError, match="finite object box"):
        crop_matrix(np.array([50.0, np.nan, 10.0, 4.0, 30.0]), 224)


@settings(max_examples=60, deadline=None)
@given(
    cx=st.floats(-50, 500), cy=st.floats(-50, 500), w=st.floats(1, 300), h=st.floats(1, 300),
    theta=st.floats(0, 180, exclude_max=True), margin=st.floats(0, 1), size=st.integers(16, 320),
)
def test_corners_map_inside_the_square_crop(cx, cy, w, h, theta, margin, size):
    box = np.array([cx, cy, w, h, theta])
    m, side = crop_matrix(box, size, margin, min_side=8.0)
    c = _apply(m, rbox_to_corners(box))
    assert np.all(c >= -0.5 - 1e-6) and np.all(c <= size - 0.5 + 1e-6)
    # square: one scale for x and y, no rotation; the centre maps to the crop centre
    assert m[0, 0] == pytest.approx(m[1, 1]) and m[0, 1] == 0 and m[1, 0] == 0
    np.testing.assert_allclose(_apply(m, box[None, :2]), [[(size - 1) / 2] * 2], atol=1e-6)
    # with margin the object fills at most 1 / (1 + margin) of the crop along its larger extent
    extent = c.max(0) - c.min(0)
    assert extent.max() <= size / (1 + margin) + 1e-6


# --------------------------------------------------------------------------------------
# pixels


def _frame(h: int = 120, w: int = 160, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 0.7, (h, w)).astype(np.float32)
    return rgb, depth


def test_unit_scale_crop_is_a_shifted_window_with_zeros_outside():
    rgb, depth = _frame()
    depth[40, 75] = 0.0
    depth[41, 76] = np.nan
    # box at (99.5, 49.5), bounds 40 -> side 60 at out size 60: x' = x - 70, y' = y - 20
    crop = crop_object(rgb, depth, np.array([99.5, 49.5, 40.0, 20.0, 0.0]), 60, "rgb", margin=0.5, min_side=10)
    np.testing.assert_allclose(crop.matrix, [[1, 0, -70], [0, 1, -20]])
    np.testing.assert_array_equal(crop.rgb, rgb[20:80, 70:130])
    np.testing.assert_array_equal(crop.image, rgb[20:80, 70:130].astype(np.float32) / 255)
    expect = np.where(np.isfinite(depth) & (depth > 0), depth, 0)[20:80, 70:130]
    np.testing.assert_array_equal(crop.depth, expect)
    assert crop.depth[20, 5] == 0 and crop.depth[21, 6] == 0  # holes (0 and NaN) stay 0
    # a box near the image corner: the part outside the image is 0 in every channel
    c2 = crop_object(rgb, depth, np.array([5.5, 5.5, 20.0, 20.0, 0.0]), 40, "rgd", margin=1.0, min_side=10)
    assert np.all(c2.rgb[:14] == 0) and np.all(c2.rgb[:, :14] == 0) and np.all(c2.depth[:14] == 0)
    np.testing.assert_array_equal(c2.rgb[14:, 14:], rgb[:26, :26])


def test_depth_is_resampled_nearest_and_normalised_like_cornell():
    rgb, depth = _frame()
    depth[:, 80:] = 0.55  # a step: nearest resampling never mixes the two levels
    crop = crop_object(rgb, depth, np.array([80.0, 60.0, 30.0, 10.0, 20.0]), 128, "rgd", margin=0.3, min_side=10)
    src = set(np.unique(np.where(np.isfinite(depth) & (depth > 0), depth, 0)).tolist())
    assert set(np.unique(crop.depth).tolist()) <= src
    assert crop.image.shape == (128, 128, 3) and crop.image.dtype == np.float32
    np.testing.assert_array_equal(crop.image[..., 2], normalise_depth(crop.depth))
    np.testing.assert_array_equal(crop.image[..., :2], crop.rgb[..., :2].astype(np.float32) / 255)
    rgbd = crop_object(rgb, depth, np.array([80.0, 60.0, 30.0, 10.0, 20.0]), 128, "rgbd", margin=0.3, min_side=10)
    assert rgbd.image.shape == (128, 128, 4)
    np.testing.assert_array_equal(rgbd.image[..., 3], crop.image[..., 2])
    # normalise_depth by hand: 1st..99th percentile of the valid readings -> [0, 1], holes 0
    d = np.array([[0.0, 1.0], [2.0, np.nan]], np.float32)
    lo, hi = np.percentile([1.0, 2.0], [1, 99])
    np.testing.assert_allclose(normalise_depth(d), [[0, np.clip((1 - lo) / (hi - lo), 0, 1)], [1, 0]], atol=1e-6)


def test_bad_inputs_are_one_line_errors():
    rgb, depth = _frame()
    box = np.array([80.0, 60.0, 30.0, 10.0, 20.0])
    with pytest.raises(StackgraspError, match="channels must be one of"):
        crop_object(rgb, depth, box, 64, "rgbx")
    with pytest.raises(StackgraspError, match="depth shape"):
        crop_object(rgb, depth[:-1], box, 64, "rgd")
    with pytest.raises(StackgraspError, match="needs a depth image"):
        crop_object(rgb, None, box, 64, "rgd")
    with pytest.raises(StackgraspError, match="uint8 RGB"):
        crop_object(rgb.astype(np.float32), depth, box, 64, "rgd")
    assert crop_object(rgb, None, box, 64, "rgb").image.shape == (64, 64, 3)


def test_grasp_round_trip_crop_to_image():
    box = np.array([200.0, 150.0, 120.0, 30.0, 33.0])
    crop = crop_object(*_frame(300, 400), box, 224, "rgd")
    g = np.array([[210.0, 140.0, 50.0, 20.0, 123.0], [190.0, 160.0, 35.5, 18.0, 0.5]])
    in_crop = transform_grasps(g, crop.matrix)
    k = crop.matrix[0, 0]
    np.testing.assert_allclose(in_crop[:, 2:4], g[:, 2:4] * k)  # sizes scale, angles stay
    assert np.all(angle_diff(in_crop[:, 4], g[:, 4]) < 1e-9)
    back = transform_grasps(in_crop, crop.inverse)
    np.testing.assert_allclose(back[:, :4], g[:, :4], atol=1e-9)
    assert np.all(angle_diff(back[:, 4], g[:, 4]) < 1e-9)
    # the crop centre maps back to the box centre
    np.testing.assert_allclose(_apply(crop.inverse, np.array([[111.5, 111.5]])), [[200.0, 150.0]])


# --------------------------------------------------------------------------------------
# export == pipeline crop


def test_exported_sample_read_by_the_cornell_loader_equals_the_pipeline_crop(tmp_path):
    pytest.importorskip("pybullet")
    from stackgrasp.data.cornell import load_cornell_input
    from stackgrasp.data.detection import read_rgb
    from stackgrasp.data.formats import find_cornell_samples, read_cornell_rects, read_depth_png
    from stackgrasp.simulation.dataset import simulate_dataset
    from stackgrasp.simulation.export import export_cornell
    from stackgrasp.simulation.grasps import GraspConfig

    ds = tmp_path / "ds"
    simulate_dataset(ds, scenes=1, seed=2, kind_mix=(1, 0, 0), grasp_config=GraspConfig(trials_per_object=3), progress=False)
    n = export_cornell(ds, tmp_path / "c", crop_size=96, min_positive=0, margin=0.5, min_side=40)
    assert n == 1
    (sample,) = find_cornell_samples(tmp_path / "c")
    rec = json.loads((ds / "scenes" / "00000.json").read_text())
    (obj,) = rec["objects"]
    rgb = read_rgb(ds / rec["files"]["image"])
    depth = read_depth_png(ds / rec["files"]["depth"])
    crop = crop_object(rgb, depth, np.asarray(obj["rbox"]), 96, "rgd", margin=0.5, min_side=40)
    loaded = load_cornell_input(sample, "rgd", False)
    np.testing.assert_array_equal(loaded, crop.image)  # training input == inference input, bit for bit
    index = json.loads((tmp_path / "c" / "index.json").read_text())[sample.id]
    np.testing.assert_allclose(index["matrix"], crop.matrix)
    rects = np.array([g["rect"] for g in obj["grasps"] if g["success"]]).reshape(-1, 5)
    np.testing.assert_allclose(read_cornell_rects(sample.cpos).rects, transform_grasps(rects, crop.matrix), atol=1e-3)
