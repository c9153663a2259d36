"""Test-time augmentation of the stage-1 detector: view maps, fusion, equivariance."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from stackgrasp.data.detection import corners_to_boxes, transform_corners
from stackgrasp.errors import StackgraspError
from stackgrasp.geometry import angle_diff, normalize_obox, rbox_iou, rbox_to_corners
from stackgrasp.models.detection import YOLOModelConfig, YOLOv3
from stackgrasp.models.detection.inference import decoding, detect_inputs
from stackgrasp.models.detection.tta import D4_VIEWS, apply_view, check_views, fuse_views, view_matrix


def _det(boxes, scores, labels=None):
    boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
    return {
        "boxes": boxes,
        "scores": np.asarray(scores, np.float32),
        "labels": np.zeros(len(boxes), np.int64) if labels is None else np.asarray(labels, np.int64),
    }


def _in_view(boxes: np.ndarray, view: str, size: int) -> np.ndarray:
    """Where ``boxes`` (input frame) appear in ``view``: an independent path via the corners."""
    return corners_to_boxes(transform_corners(rbox_to_corners(boxes), view_matrix(view, size)), False)


@pytest.mark.parametrize("view", D4_VIEWS)
def test_view_matrix_says_where_each_pixel_goes(view):
    size = 7
    x = torch.arange(size * size, dtype=torch.float32).reshape(1, size, size)
    y = apply_view(x, view)
    m = view_matrix(view, size)
    for r in range(size):
        for c in range(size):
            u, v = (m @ np.array([c, r, 1.0])).round().astype(int)
            assert y[0, v, u] == x[0, r, c], (view, r, c)
    # each view is a bijection of the pixel grid: the inverse matrix is integral and maps back
    inv = np.linalg.inv(np.vstack([m, [0, 0, 1]]))[:2]
    assert np.allclose(inv, inv.round())


def test_views_are_the_eight_distinct_symmetries():
    x = torch.rand(2, 3, 5, 5)
    outs = [apply_view(x, v) for v in D4_VIEWS]
    for i in range(8):
        for j in range(i):
            assert not torch.equal(outs[i], outs[j]), (D4_VIEWS[i], D4_VIEWS[j])
    assert torch.equal(apply_view(apply_view(x, "rot90"), "rot270"), x)
    assert torch.equal(apply_view(apply_view(x, "transpose"), "transpose"), x)


def test_bad_views_are_refused():
    with pytest.raises(StackgraspError, match="unknown test-time augmentation view"):
        check_views(["identity", "rot45"])
    with pytest.raises(StackgraspError, match="repeat"):
        check_views(["hflip", "hflip"])
    with pytest.raises(StackgraspError, match="at least one"):
        check_views([])
    with pytest.raises(StackgraspError, match="square"):
        apply_view(torch.zeros(3, 4, 5), "rot90")
    with pytest.raises(StackgraspError, match="2 detection sets for 1 views"):
        fuse_views([_det([], []), _det([], [])], ["identity"], 64, False)


def test_one_identity_view_changes_nothing_but_the_box_convention():
    boxes = np.array([[30.0, 20.0, 10.0, 40.0, 30.0], [50.0, 50.0, 30.0, 12.0, 170.0]])
    out = fuse_views([_det(boxes, [0.4, 0.9])], ["identity"], 64, False)
    assert out["scores"].tolist() == pytest.approx([0.9, 0.4])
    np.testing.assert_allclose(out["boxes"], normalize_obox(boxes[::-1]), atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    cx=st.floats(10, 90), cy=st.floats(10, 90), w=st.floats(6, 60), h=st.floats(3, 30),
    theta=st.floats(0, 180, exclude_max=True), score=st.floats(0.05, 1.0),
)
def test_an_object_seen_alike_in_every_view_fuses_to_itself(cx, cy, w, h, theta, score):
    size = 101
    box = np.array([[cx, cy, w, h, theta]])
    dets = [_det(_in_view(box, v, size), [score]) for v in D4_VIEWS]
    out = fuse_views(dets, D4_VIEWS, size, False)
    assert len(out["boxes"]) == 1 and out["scores"][0] == pytest.approx(score, rel=1e-6)
    ref = normalize_obox(box)[0]
    got = out["boxes"][0]
    np.testing.assert_allclose(got[:2], ref[:2], atol=1e-6)
    assert rbox_iou(got[None], ref[None])[0, 0] > 0.99999  # (a square's angle is only defined mod 90)
    if ref[2] - ref[3] > 1e-3:
        np.testing.assert_allclose(got[2:4], ref[2:4], atol=1e-6)
        assert angle_diff(got[4], ref[4]) < 1e-6


def test_angles_near_0_and_180_and_swapped_sides_average_correctly():
    # the same thin box as theta 179 and theta 3, and once written with w < h
    a = [50.0, 50.0, 60.0, 10.0, 179.0]
    b = [50.0, 50.0, 60.0, 10.0, 3.0]
    c = [50.0, 50.0, 10.0, 60.0, 91.0]  # = (60, 10, 1)
    # boxes are given in each view's pixels: b and c are put where those views would see them
    direct = fuse_views(
        [_det([a], [0.8]), _det(_in_view(np.array([b]), "hflip", 101), [0.8]), _det(_in_view(np.array([c]), "vflip", 101), [0.8])],
        ["identity", "hflip", "vflip"], 101, False,
    )
    got = direct["boxes"][0]
    assert got[2] == pytest.approx(60.0) and got[3] == pytest.approx(10.0)
    assert angle_diff(got[4], 1.0) < 1e-6  # mean of -1, 3, 1 -- not 90
    assert direct["scores"].tolist() == pytest.approx([0.8])


def test_score_counts_the_views_that_saw_the_object_and_classes_never_mix():
    box = np.array([[40.0, 40.0, 30.0, 10.0, 20.0]])
    seen = _det(box, [0.9])
    unseen = _det([], [])
    out = fuse_views([seen, unseen, unseen, unseen], D4_VIEWS[:1] + ("transpose", "rot180", "vflip"), 81, False)
    assert out["scores"].tolist() == pytest.approx([0.9 / 4])
    # two views, two classes at the same place: two detections, each at half its score
    other = {**_det(_in_view(box, "hflip", 81), [0.6]), "labels": np.array([1])}
    out = fuse_views([seen, other], ["identity", "hflip"], 81, False)
    assert sorted(out["labels"].tolist()) == [0, 1]
    assert sorted(out["scores"].tolist()) == pytest.approx([0.3, 0.45])
    # from one view only its best member counts: a duplicate in the same view adds nothing
    dup = _det(np.vstack([box, box + [1, 0, 0, 0, 0]]), [0.9, 0.8])
    out = fuse_views([dup, _det(_in_view(box, "transpose", 81), [0.5])], ["identity", "transpose"], 81, False)
    assert out["scores"].tolist() == pytest.approx([(0.9 + 0.5) / 2])


def test_axis_aligned_fusion_stays_axis_aligned():
    size = 64
    box = np.array([[20.0, 30.0, 10.0, 24.0, 0.0]])
    dets = [_det(_in_view(box, v, size), [0.7]) for v in D4_VIEWS]
    # an axis-aligned model reports (cx, cy, w, h, 0) in each view
    dets = [{**d, "boxes": corners_to_boxes(rbox_to_corners(d["boxes"]), True)} for d in dets]
    out = fuse_views(dets, D4_VIEWS, size, True)
    np.testing.assert_allclose(out["boxes"], box, atol=1e-6)


def _random_model() -> YOLOv3:
    torch.manual_seed(0)
    cfg = YOLOModelConfig(backbone="darknet-tiny", width=0.125, input_size=64, num_classes=2, rotated=True,
                          theta_encoding="cos_sin", anchors=[[10, 6], [20, 8], [30, 12], [40, 16], [50, 20], [60, 24]],
                          anchor_masks=[[3, 4, 5], [0, 1, 2]])
    return YOLOv3(cfg).eval()


def test_full_tta_is_equivariant_to_the_symmetries():
    """With all 8 views, detecting on a turned image gives the turned detections of the original
    (the set of views is the same, only its order differs)."""
    model = _random_model()
    x = torch.rand(3, 64, 64)
    with decoding(model, 0.002):
        (base,) = detect_inputs(model, [x], tta=D4_VIEWS)
        assert len(base["boxes"]) > 0
        for view in ("rot90", "transpose"):
            (turned,) = detect_inputs(model, [apply_view(x, view)], tta=D4_VIEWS)
            expect = normalize_obox(_in_view(base["boxes"], view, 64))
            assert len(turned["boxes"]) == len(expect)
            iou = rbox_iou(turned["boxes"], expect)
            assert (iou.max(1) > 0.99).all(), view
            np.testing.assert_allclose(np.sort(turned["scores"]), np.sort(base["scores"]), atol=1e-4)


def test_tta_scores_respect_the_decoding_threshold_and_none_means_off():
    model = _random_model()
    x = [torch.rand(3, 64, 64) for _ in range(2)]
    with decoding(model, 0.004):
        plain = detect_inputs(model, x)
        one = detect_inputs(model, x, tta=["identity"])
        fused = detect_inputs(model, x, tta=D4_VIEWS)
    for p, o in zip(plain, one):
        np.testing.assert_allclose(o["scores"], p["scores"], rtol=1e-6)
    assert all(len(d["scores"]) and (d["scores"] >= 0.004).all() for d in fused)
