"""Rotated-box geometry: conversions, normalisation, exact vs fast IoU, NMS, fitting."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from stackgrasp.geometry import (
    angle_diff,
    corners_to_rbox,
    fit_rbox,
    normalize_angle,
    normalize_grasp,
    normalize_obox,
    rbox_area,
    rbox_iou,
    rbox_iou_fast,
    rbox_nms,
    rbox_to_corners,
)

coord = st.floats(-200, 600, allow_nan=False, width=64)
size = st.floats(0.5, 150, allow_nan=False, width=64)
angle = st.floats(-720, 720, allow_nan=False, width=64)
box = st.tuples(coord, coord, size, size, angle).map(lambda t: np.array(t, dtype=np.float64))


def boxes(n_min: int = 1, n_max: int = 8):
    return st.lists(box, min_size=n_min, max_size=n_max).map(lambda bs: np.stack(bs) if bs else np.zeros((0, 5)))


def shoelace(pts: np.ndarray) -> float:
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


# ---------------------------------------------------------------------------- corners


def test_corners_axis_aligned_order_and_direction():
    c = rbox_to_corners(np.array([10.0, 20.0, 4.0, 2.0, 0.0]))
    # p0 -> p1 along +x (theta = 0), length w; p1 -> p2 length h
    np.testing.assert_allclose(c, [[8, 21], [12, 21], [12, 19], [8, 19]])


def test_theta_is_counter_clockwise_on_screen():
    # theta = 90 deg points "up" on screen, i.e. towards -y
    c = rbox_to_corners(np.array([0.0, 0.0, 10.0, 2.0, 90.0]))
    d = c[1] - c[0]
    np.testing.assert_allclose(d, [0.0, -10.0], atol=1e-12)
    c = rbox_to_corners(np.array([0.0, 0.0, 10.0, 2.0, 45.0]))
    d = c[1] - c[0]
    assert d[0] > 0 and d[1] < 0


@given(box)
def test_corners_round_trip(b):
    back = corners_to_rbox(rbox_to_corners(b))
    np.testing.assert_allclose(back[:4], b[:4], rtol=1e-9, atol=1e-9)
    assert angle_diff(back[4], b[4]) < 1e-7
    assert 0 <= back[4] < 180


@given(box)
def test_corners_form_the_right_rectangle(b):
    c = rbox_to_corners(b)
    assert shoelace(c) == pytest.approx(b[2] * b[3], rel=1e-9)
    np.testing.assert_allclose(np.linalg.norm(c[1] - c[0]), b[2], rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(c[2] - c[1]), b[3], rtol=1e-9)
    np.testing.assert_allclose(c.mean(0), b[:2], atol=1e-9)


def test_corners_to_rbox_ignores_winding():
    b = np.array([30.0, 40.0, 20.0, 6.0, 30.0])
    c = rbox_to_corners(b)
    mirrored = c[[1, 0, 3, 2]]  # clockwise, p0->p1 still along the closing direction
    got = corners_to_rbox(mirrored)
    np.testing.assert_allclose(got[:4], b[:4], atol=1e-9)
    assert angle_diff(got[4], b[4]) < 1e-9  # a grasp and its 180-degree turn are the same


def test_torch_and_numpy_agree_and_keep_type():
    b = np.array([[1.0, 2.0, 3.0, 4.0, 33.0], [5.0, 6.0, 7.0, 1.0, 170.0]])
    ct = rbox_to_corners(torch.from_numpy(b))
    assert isinstance(ct, torch.Tensor)
    np.testing.assert_allclose(ct.numpy(), rbox_to_corners(b))
    rt = corners_to_rbox(ct)
    assert isinstance(rt, torch.Tensor)
    np.testing.assert_allclose(rt.numpy(), corners_to_rbox(rbox_to_corners(b)))
    nt = normalize_obox(torch.from_numpy(b))
    np.testing.assert_allclose(nt.numpy(), normalize_obox(b))


def test_corners_to_rbox_is_differentiable():
    c = rbox_to_corners(torch.tensor([[5.0, 5.0, 4.0, 2.0, 10.0]], requires_grad=True))
    c.sum().backward()


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(\.\.\., 5\)"):
        rbox_to_corners(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 2\)"):
        corners_to_rbox(np.zeros((3, 3, 2)))


# ------------------------------------------------------------------------ normalisation


@pytest.mark.parametrize(
    "a,b,expected", [(178, 0, 2), (0, 178, 2), (90, 270, 0), (10, 100, 90), (-5, 5, 10), (359, 1, 2), (45, 225, 0)]
)
def test_angle_diff_examples(a, b, expected):
    assert angle_diff(float(a), float(b)) == pytest.approx(expected)


@given(angle, angle)
def test_angle_diff_properties(a, b):
    d = angle_diff(a, b)
    assert 0 <= d <= 90
    assert d == pytest.approx(angle_diff(b, a), abs=1e-9)
    assert angle_diff(a, b + 180) == pytest.approx(d, abs=1e-7)


def test_normalize_angle_edges():
    out = normalize_angle(np.array([-1e-15, 180.0, 360.0, -90.0, 540.5]))
    assert np.all((out >= 0) & (out < 180))
    np.testing.assert_allclose(out[1:], [0, 0, 90, 0.5])


@given(box)
def test_normalize_obox_same_rectangle(b):
    n = normalize_obox(b)
    assert n[2] >= n[3] and 0 <= n[4] < 180
    assert rbox_iou(b[None], n[None])[0, 0] == pytest.approx(1.0, abs=1e-6)


def test_normalize_obox_swaps():
    np.testing.assert_allclose(normalize_obox(np.array([0, 0, 2.0, 10.0, 30.0])), [0, 0, 10, 2, 120])
    np.testing.assert_allclose(normalize_obox(np.array([0, 0, 10.0, 2.0, 190.0])), [0, 0, 10, 2, 10])


def test_normalize_grasp_keeps_w_h():
    np.testing.assert_allclose(normalize_grasp(np.array([0, 0, 2.0, 10.0, -30.0])), [0, 0, 2, 10, 150])


# ------------------------------------------------------------------------------- IoU


def shapely_reference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Loop-based IoU with one shapely polygon pair at a time (independent of the vectorised path)."""
    out = np.zeros((len(a), len(b)))
    for i, x in enumerate(a):
        pa = shapely.Polygon(rbox_to_corners(x))
        for j, y in enumerate(b):
            pb = shapely.Polygon(rbox_to_corners(y))
            inter = pa.intersection(pb).area
            union = pa.area + pb.area - inter
            out[i, j] = inter / union if union > 0 else 0.0
    return out


def test_iou_known_values():
    a = np.array([[0.0, 0.0, 10.0, 10.0, 0.0]])
    b = np.array(
        [
            [5.0, 0.0, 10.0, 10.0, 0.0],  # half overlap -> 50 / 150
            [0.0, 0.0, 10.0, 10.0, 45.0],  # square and its 45-degree turn: octagon
            [20.0, 0.0, 10.0, 10.0, 0.0],  # disjoint
            [10.0, 0.0, 10.0, 10.0, 0.0],  # touching edge
        ]
    )
    octagon = 100 * 2 * (math.sqrt(2) - 1)  # area of the intersection of a square and its 45-deg turn
    expected = [1 / 3, octagon / (200 - octagon), 0.0, 0.0]
    for fn in (rbox_iou, rbox_iou_fast):
        np.testing.assert_allclose(fn(a, b)[0], expected, atol=1e-12)


def test_iou_box_inside_box_is_area_ratio():
    small = np.array([[50.0, 50.0, 10.0, 10.0, 0.0]])
    big = np.array([[50.0, 50.0, 100.0, 100.0, 0.0], [45.0, 52.0, 100.0, 100.0, 37.0]])
    for fn in (rbox_iou, rbox_iou_fast):
        np.testing.assert_allclose(fn(small, big), [[0.01, 0.01]], atol=1e-12)


@pytest.mark.parametrize(
    "delta",
    [
        [0, 0, 0, 0, 1e-3],
        [1e-3, 0, 0, 0, 0],
        [0, 1e-3, 1e-3, 0, 0],
        [0, 0, 0, 0, 180.0],
        [0, 0, 0, 0, -180.0 + 1e-3],
        [1e-3, -1e-3, 1e-3, 1e-3, 1e-3],
    ],
)
@pytest.mark.parametrize("theta", [0.0, 30.0, 45.0, 89.999, 90.0, 135.0])
def test_iou_near_identical_is_one(delta, theta):
    """The detectron2-derived kernels return ~0.33 on some of these (DESIGN.md section 7)."""
    a = np.array([[100.0, 80.0, 60.0, 20.0, theta]])
    b = a + np.array(delta)
    for fn in (rbox_iou, rbox_iou_fast):
        assert fn(a, b)[0, 0] == pytest.approx(1.0, abs=2e-4)


@settings(max_examples=150, deadline=None)
@given(boxes(1, 6), boxes(1, 6))
def test_fast_iou_agrees_with_exact(a, b):
    exact = rbox_iou(a, b)
    np.testing.assert_allclose(rbox_iou_fast(a, b), exact, atol=1e-9)
    np.testing.assert_allclose(exact, shapely_reference(a, b), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_fast_iou_agrees_on_grid_aligned_boxes(seed):
    """Integer boxes at right angles share edges and corners exactly: the degenerate cases."""
    rng = np.random.default_rng(seed)
    n = 12
    b = np.c_[rng.integers(0, 30, (n, 2)), rng.integers(1, 15, (n, 2)), rng.choice([0, 90, 180, 270], n)]
    b = b.astype(np.float64)
    np.testing.assert_allclose(rbox_iou_fast(b, b), shapely_reference(b, b), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(boxes(1, 5))
def test_iou_properties(a):
    m = rbox_iou(a, a)
    assert np.all((m >= 0) & (m <= 1))
    np.testing.assert_allclose(m, m.T, atol=1e-12)
    np.testing.assert_allclose(np.diag(m), 1.0, atol=1e-9)
    turned = a.copy()
    turned[:, 4] += 180.0  # a grasp and its 180-degree turn are the same rectangle
    np.testing.assert_allclose(rbox_iou(a, turned), m, atol=1e-9)
    np.testing.assert_allclose(rbox_iou_fast(a, turned), m, atol=1e-9)


def test_iou_shapes_types_and_errors():
    a = np.zeros((0, 5))
    b = np.array([[0.0, 0.0, 1.0, 1.0, 0.0]])
    assert rbox_iou(a, b).shape == (0, 1)
    assert rbox_iou_fast(b, a).shape == (1, 0)
    t = rbox_iou(torch.tensor(b, dtype=torch.float32), b)
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
    with pytest.raises(ValueError, match="finite"):
        rbox_iou(np.array([[0.0, 0.0, np.nan, 1.0, 0.0]]), b)
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        rbox_iou(np.zeros((2, 4)), b)
    with pytest.raises(ValueError, match=">= 0"):
        rbox_iou_fast(np.array([[0.0, 0.0, -1.0, 1.0, 0.0]]), b)


def test_zero_area_boxes_have_iou_zero():
    a = np.array([[0.0, 0.0, 0.0, 0.0, 0.0]])
    for fn in (rbox_iou, rbox_iou_fast):
        assert fn(a, a)[0, 0] == 0.0


def test_area():
    assert rbox_area(np.array([1.0, 2.0, 3.0, 4.0, 50.0])) == 12.0


# ------------------------------------------------------------------------------- NMS


def test_nms_keeps_box_inside_box():
    b = np.array([[50.0, 50.0, 100.0, 100.0, 0.0], [50.0, 50.0, 10.0, 10.0, 0.0]])
    s = np.array([0.9, 0.8])
    for exact in (True, False):
        assert rbox_nms(b, s, 0.5, exact=exact).tolist() == [0, 1]


def test_nms_removes_near_duplicates_and_orders_by_score():
    b = np.array(
        [
            [10.0, 10.0, 20.0, 8.0, 30.0],
            [10.001, 10.0, 20.0, 8.0, 30.001],
            [100.0, 100.0, 20.0, 8.0, 0.0],
            [100.0, 100.0, 20.0, 8.0, 180.0],
        ]
    )
    s = np.array([0.5, 0.6, 0.9, 0.1])
    assert rbox_nms(b, s, 0.5).tolist() == [2, 1]


def greedy_reference(b: np.ndarray, s: np.ndarray, thr: float) -> list[int]:
    alive = list(np.argsort(-s, kind="stable"))
    keep = []
    while alive:
        i = alive.pop(0)
        keep.append(int(i))
        alive = [j for j in alive if shapely_reference(b[i : i + 1], b[j : j + 1])[0, 0] <= thr]
    return keep


@settings(max_examples=60, deadline=None)
@given(boxes(0, 10), st.floats(0.05, 0.95), st.integers(0, 1000))
def test_nms_matches_reference(b, thr, seed):
    b[:, :2] = np.clip(b[:, :2], 0, 100)  # crowd them so that suppression happens
    s = np.random.default_rng(seed).random(len(b))
    keep = rbox_nms(b, s, thr)
    assert keep.tolist() == greedy_reference(b, s, thr)
    assert np.all(np.diff(s[keep]) <= 0)


def test_nms_torch_and_errors():
    b = torch.tensor([[0.0, 0.0, 5.0, 5.0, 0.0], [0.0, 0.0, 5.0, 5.0, 1.0]])
    keep = rbox_nms(b, torch.tensor([0.2, 0.3]), 0.5)
    assert isinstance(keep, torch.Tensor) and keep.tolist() == [1]
    with pytest.raises(ValueError, match="scores"):
        rbox_nms(b, torch.tensor([0.2]), 0.5)
    assert rbox_nms(np.zeros((0, 5)), np.zeros(0), 0.5).tolist() == []


# ---------------------------------------------------------------------------- fitting


def test_fit_mask_axis_aligned():
    m = np.zeros((40, 60), dtype=bool)
    m[10:13, 20:40] = True  # rows 10..12, columns 20..39
    np.testing.assert_allclose(fit_rbox(m), [29.5, 11.0, 20.0, 3.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(fit_rbox(m.T), [11.0, 29.5, 20.0, 3.0, 90.0], atol=1e-4)


@settings(max_examples=40, deadline=None)
@given(
    st.floats(100, 150),
    st.floats(100, 150),
    st.floats(30, 80),
    st.floats(8, 25),
    st.floats(0, 180, exclude_max=True),
)
def test_fit_mask_of_rendered_rectangle(cx, cy, w, h, theta):
    """Rasterise a rotated rectangle (pixel in when its centre is inside), fit it back."""
    b = np.array([cx, cy, w, h, theta])
    ys, xs = np.mgrid[0:260, 0:260]
    m = shapely.contains_xy(shapely.Polygon(rbox_to_corners(b)), xs, ys)
    fit = fit_rbox(m)
    assert fit[2] >= fit[3] and 0 <= fit[4] < 180
    np.testing.assert_allclose(fit[:2], b[:2], atol=1.0)
    np.testing.assert_allclose(fit[2:4], b[2:4], atol=1.5)
    assert angle_diff(fit[4], theta) < 3.0
    assert rbox_iou(fit[None], b[None])[0, 0] > 0.8


@given(box.filter(lambda b: abs(b[2] - b[3]) > 1.0))
def test_fit_points_recovers_rectangle(b):
    c = rbox_to_corners(b)
    pts = np.concatenate([c, c.mean(0, keepdims=True)])
    fit = fit_rbox(pts)
    ref = normalize_obox(b)
    np.testing.assert_allclose(fit[:4], ref[:4], atol=2e-3 * max(1.0, abs(b[:2]).max()))
    assume(ref[2] - ref[3] > 1.0)
    assert angle_diff(fit[4], ref[4]) < 0.05


def test_fit_errors():
    with pytest.raises(ValueError, match="empty"):
        fit_rbox(np.zeros((5, 5), dtype=bool))
    with pytest.raises(ValueError, match="no points"):
        fit_rbox(np.zeros((0, 2)))
    with pytest.raises(ValueError, match="boolean mask"):
        fit_rbox(np.zeros((5, 5, 3)))
