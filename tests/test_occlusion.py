"""The depth test of covered detections (pipeline.occlusion) and its place in the target order."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from stackgrasp.errors import StackgraspError
from stackgrasp.pipeline import GraspPipeline, PipelineConfig, target_order
from stackgrasp.pipeline.depth import points_in_rbox
from stackgrasp.pipeline.occlusion import cover_area, covered

TABLE = 0.6
UNDER = np.array([100.0, 100.0, 120.0, 20.0, 0.0])  # a bar lying on the table
OVER = np.array([100.0, 100.0, 120.0, 20.0, 90.0])  # a bar across it, resting on it


def _paint(depth: np.ndarray, box: np.ndarray, z: float) -> None:
    h, w = depth.shape
    yy, xx = np.mgrid[0:h, 0:w]
    depth[points_in_rbox(np.stack([xx + 0.5, yy + 0.5], -1), box)] = z


def _crossed(under_top: float = 0.58, thickness: float = 0.015, offset: float = 0.0, over: np.ndarray = OVER) -> np.ndarray:
    d = np.full((200, 200), TABLE + offset, np.float32)
    _paint(d, UNDER, under_top + offset)
    _paint(d, over, under_top - thickness + offset)
    return d


F = (500.0, 500.0)  # fx, fy (px)


def _area(d: np.ndarray, mask: np.ndarray) -> float:
    """The area (m^2) of the pixels ``mask`` at their depths: the independent sum."""
    z = d[mask].astype(np.float64)
    return float(np.sum(z * z)) / (F[0] * F[1])


def _inside(shape: tuple[int, int], box: np.ndarray) -> np.ndarray:
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    return points_in_rbox(np.stack([xx + 0.5, yy + 0.5], -1), box)


def test_the_bar_underneath_is_covered_by_the_raised_surface_of_the_one_on_it():
    d = _crossed()
    boxes = np.stack([UNDER, OVER])
    # the overlap is the upper bar's surface (0.565 m), 15 mm above the lower bar's own part (0.58 m)
    expected = _area(d, _inside(d.shape, UNDER) & np.isclose(d, 0.565))
    assert cover_area(d, boxes, 0, F, 0.008) == pytest.approx(expected, rel=0.1)
    # the upper bar shows its own surface there, at its own top: nothing raised over it
    assert cover_area(d, boxes, 1, F, 0.008) == 0.0
    assert cover_area(d, boxes, 1, F, 0.008, occluder_margin_m=None) == 0.0
    assert covered(d, boxes, F, 0.008, 50e-6).tolist() == [True, False]
    assert covered(d, boxes, F, 0.02, 50e-6).tolist() == [False, False]  # a rise below the threshold says nothing
    assert covered(d, boxes, F, 0.008, 2 * expected).tolist() == [False, False]  # nor does too small an area
    assert covered(d, boxes[::-1], F, 0.008, 50e-6).tolist() == [False, True]  # follows the box, not its rank


def test_an_occluder_over_a_corner_of_a_loose_box_is_found_by_its_raised_points():
    """The occluder's box is loose: most of its overlap with the lower bar is the bar's own surface,
    so the overlap's median shows no rise, yet the strip the occluder really covers does."""
    d = np.full((200, 200), TABLE, np.float32)
    _paint(d, UNDER, 0.58)
    loose = np.array([150.0, 100.0, 60.0, 60.0, 0.0])  # x 120..180, y 70..130: the bar's right end and beyond
    _paint(d, np.array([155.0, 100.0, 10.0, 60.0, 0.0]), 0.565)  # the occluder itself: a 10 px strip across the bar
    boxes = np.stack([UNDER, loose])
    over = _inside(d.shape, UNDER) & _inside(d.shape, loose)
    assert np.median(d[over]) == pytest.approx(0.58)  # the overlap is mostly the bar's surface
    assert cover_area(d, boxes, 0, F, 0.008) == pytest.approx(_area(d, over & np.isclose(d, 0.565)), rel=0.15)
    assert covered(d, boxes, F, 0.008, 50e-6)[0]


def test_no_overlap_one_box_or_missing_depth_says_nothing():
    d = _crossed()
    apart = np.stack([UNDER, [100.0, 170.0, 40.0, 20.0, 0.0]])
    assert cover_area(d, apart, 0, F, 0.008) == 0.0
    assert cover_area(d, UNDER[None], 0, F, 0.008) == 0.0
    holes = d.copy()
    holes[90:111, 90:111] = np.nan  # the overlap is all holes
    assert cover_area(holes, np.stack([UNDER, OVER]), 0, F, 0.008) == 0.0
    holes[90:111, 90:111] = 0.0
    assert not covered(holes, np.stack([UNDER, OVER]), F, 0.0, 1e-9).any()


def test_only_the_first_candidates_are_tested():
    d = _crossed()
    boxes = np.stack([OVER, UNDER])
    assert covered(d, boxes, F, 0.008, 50e-6, candidates=1).tolist() == [False, False]
    assert covered(d, boxes, F, 0.008, 50e-6, candidates=2).tolist() == [False, True]


@settings(max_examples=40, deadline=None)
@given(theta=st.floats(0, 180), thickness=st.floats(0.003, 0.05), under_top=st.floats(0.50, 0.595),
       offset=st.floats(-0.2, 0.2))
def test_the_raised_area_is_the_upper_objects_pixels_at_their_depth_at_any_crossing_angle_and_height(theta, thickness,
                                                                                                      under_top, offset):
    over = np.array([100.0, 100.0, 120.0, 20.0, theta])
    d = _crossed(under_top, thickness, offset, over)
    boxes = np.stack([UNDER, over])
    assert cover_area(d, boxes, 1, F, 0.001, occluder_margin_m=None) == 0.0  # the upper bar: its own top in the overlap
    if abs(np.sin(np.radians(theta))) < 0.2:  # nearly parallel: the upper bar hides most of the lower one
        return
    upper = _inside(d.shape, UNDER) & np.isclose(d, under_top - thickness + offset)
    assert cover_area(d, boxes, 0, F, 0.5 * thickness) == pytest.approx(_area(d, upper), rel=0.15)
    assert cover_area(d, boxes, 0, F, 1.5 * thickness) == 0.0  # no point rises that far


def test_an_object_tilted_over_another_is_not_covered_by_it():
    """A box resting with one end on a low bar: its raised end, over the bar, rises above the rest of
    it, yet far above all the bar shows of itself, so the bar is not taken for its occluder."""
    d = np.full((200, 200), TABLE, np.float32)
    bar = np.array([60.0, 100.0, 20.0, 120.0, 0.0])  # a bar 10 mm high along y at x = 60
    _paint(d, bar, TABLE - 0.010)
    tilted = np.array([100.0, 100.0, 100.0, 60.0, 0.0])  # x 50..150: its left end lies on the bar
    inside = _inside(d.shape, tilted)
    xx = np.mgrid[0:200, 0:200][1]
    top = TABLE - 0.040 - 0.030 * (150 - (xx + 0.5)) / 100  # 40 mm high at the right end, 70 mm over the bar
    d[inside] = top[inside]
    boxes = np.stack([tilted, bar])
    # against all of its own part and without the occluder check: covered
    assert cover_area(d, boxes, 0, F, 0.008, occluder_margin_m=None, band_m=None) > 50e-6
    assert cover_area(d, boxes, 0, F, 0.008, occluder_margin_m=None) == 0.0  # next to the bar it is as high: not
    assert not covered(d, boxes, F, 0.008, 50e-6)[0]
    assert covered(d, boxes, F, 0.008, 50e-6)[1]  # the bar is under it


def _propped() -> tuple[np.ndarray, np.ndarray]:
    """A thin pen lying on the table with its end propped on a block 25 mm high: along x, on the
    table (x < 45), then rising steeply (45..60) onto the block (x >= 60); its box is 2 px wider
    than the pen, so the block shows beside it where the boxes overlap. (depth, boxes [pen, block])."""
    d = np.full((200, 200), TABLE, np.float32)
    block = np.array([110.0, 100.0, 100.0, 60.0, 0.0])  # x 60..160, y 70..130
    _paint(d, block, TABLE - 0.025)
    xx = np.mgrid[0:200, 0:200][1] + 0.5
    under = np.interp(xx, [45.0, 60.0], [0.0, 0.025])  # what the pen rests on: table, ramp, block
    pen_px = _inside(d.shape, np.array([75.0, 100.0, 130.0, 6.0, 0.0]))  # x 10..140, 6 px wide
    d[pen_px] = (TABLE - under - 0.007)[pen_px]
    return d, np.stack([np.array([75.0, 100.0, 130.0, 8.0, 0.0]), block])


def test_a_pen_propped_on_a_block_is_not_covered_by_the_block_beside_it():
    """Against the pen's whole own part (mostly on the table), the block's surface beside it in the
    overlap rises 25 mm: the pen would read covered. Next to the overlap the pen is already up on
    the block, and the block shows nothing above it there."""
    d, boxes = _propped()
    assert covered(d, boxes, F, 0.008, 50e-6, band_m=None).tolist() == [True, False]  # the rule without the band
    assert cover_area(d, boxes, 0, F, 0.008) == 0.0
    assert covered(d, boxes, F, 0.008, 50e-6).tolist() == [False, False]  # a 7 mm pen on the block: below the 8 mm rise
    flat = d.copy()  # a 20 mm bar lying flat on the block, overhanging it, covers the block, band or not
    flat[_inside(d.shape, np.array([75.0, 100.0, 130.0, 6.0, 0.0]))] = TABLE - 0.045
    assert covered(flat, boxes, F, 0.008, 50e-6).tolist() == [False, True]
    assert covered(flat, boxes, F, 0.008, 50e-6, band_m=None).tolist() == [False, True]


def test_the_band_takes_the_own_top_next_to_the_overlap():
    """A bar under a crossing one, its own part high next to the crossing and low further away: the
    crossing bar rises 10 mm above the bar's part next to it (covered with the band), yet not 8 mm
    above its higher quarter overall when that is far from the crossing (here: nothing raised)."""
    d = np.full((200, 200), TABLE, np.float32)
    bar = np.array([100.0, 100.0, 160.0, 20.0, 0.0])  # x 20..180
    inside = _inside(d.shape, bar)
    xx = np.mgrid[0:200, 0:200][1] + 0.5
    d[inside] = np.where(np.abs(xx - 100) < 25, 0.58, 0.565)[inside]  # low (20 mm) in the middle, 35 mm further out
    over = np.array([100.0, 100.0, 120.0, 20.0, 90.0])  # across the middle (x 90..110)
    d[_inside(d.shape, over)] = 0.57  # 10 mm above the bar's middle, 5 mm below its far parts
    boxes = np.stack([bar, over])
    assert covered(d, boxes, F, 0.008, 50e-6, band_m=0.012).tolist()[0]
    assert not covered(d, boxes, F, 0.008, 50e-6, band_m=None)[0]


def test_target_order_puts_covered_after_uncovered_and_avoided_after_both():
    boxes = np.array([[10.0, 10, 20, 10, 0], [50.0, 50, 20, 10, 0], [90.0, 90, 20, 10, 0]])
    cov = np.array([True, False, False])
    assert target_order(boxes, None, covered=cov) == [1, 2, 0]
    assert target_order(boxes, boxes[1:2], covered=cov) == [2, 0, 1]  # avoided goes last even when uncovered
    assert target_order(boxes, None, covered=np.ones(3, bool)) == [0, 1, 2]  # all covered: the score order
    with pytest.raises(StackgraspError, match="covered flags"):
        target_order(boxes, None, covered=np.ones(2, bool))


class _StubStage2(torch.nn.Module):
    def __init__(self):
        super().__init__()
        from types import SimpleNamespace

        from stackgrasp.models.grasp.detector import GraspModelConfig

        self.config = GraspModelConfig(channels="rgd", input_size=64)
        self.postprocess = SimpleNamespace(pre_nms_top_k=100)

    def forward(self, x):
        return [{"grasps": torch.tensor([[32.0, 32.0, 20.0, 8.0, 90.0]]), "scores": torch.tensor([0.9])}]


@pytest.mark.parametrize("rise, target", [(0.008, 1), (None, 0)])
def test_the_pipeline_takes_an_uncovered_detection_of_its_own_detector_first(rise, target):
    from types import SimpleNamespace

    d = _crossed()
    rgb = np.zeros((200, 200, 3), np.uint8)
    cam = SimpleNamespace(fx=500.0, fy=500.0, cx=100.0, cy=100.0, width=200, height=200)
    T = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.6], [0, 0, 0, 1]])
    dets = {"boxes": np.stack([UNDER, OVER]), "scores": np.array([0.9, 0.8], np.float32), "labels": np.zeros(2, np.int64)}
    pipe = GraspPipeline(None, _StubStage2(), PipelineConfig(cover_rise_m=rise), class_names=["bar"])
    pipe.detect = lambda image: dets  # stage 1 stand-in
    res = pipe(rgb, d, cam, T)
    assert res.target == target and res.counts["covered"] == (1 if rise else 0)
    given_ = pipe(rgb, d, cam, T, detections=dets)  # caller-given (oracle) detections are taken as they are
    assert given_.target == 0 and given_.counts["covered"] == 0


def test_cover_rise_and_area_are_validated():
    with pytest.raises(StackgraspError, match="cover_rise_m"):
        PipelineConfig(cover_rise_m=-0.001).validate()
    with pytest.raises(StackgraspError, match="cover_min_area_m2"):
        PipelineConfig(cover_min_area_m2=0.0).validate()
    for band in (0.0, -0.01, float("nan"), float("inf")):
        with pytest.raises(StackgraspError, match="cover_band_m"):
            PipelineConfig(cover_band_m=band).validate()
    assert PipelineConfig(cover_band_m=None).validate().cover_band_m is None
    assert PipelineConfig(cover_rise_m=None).validate().cover_rise_m is None


def test_the_test_runs_in_the_given_order_and_stops_at_the_wanted_uncovered():
    d = _crossed()
    apart = np.array([40.0, 170.0, 40.0, 20.0, 0.0])
    boxes = np.stack([UNDER, OVER, apart])
    assert covered(d, boxes, F, 0.008, 50e-6).tolist() == [True, False, False]
    assert covered(d, boxes, F, 0.008, 50e-6, wanted=1).tolist() == [True, False, False]  # 0 covered, 1 clear: stop
    assert covered(d, boxes, F, 0.008, 50e-6, order=[1, 0, 2], wanted=1).tolist() == [False, False, False]  # 1 clear first
    assert covered(d, boxes, F, 0.008, 50e-6, order=[2, 0, 1], wanted=2, candidates=2).tolist() == [True, False, False]


def test_clear_never_moves_to_a_covered_detection():
    """``clear`` leaves an uncovered target whose grasps all collide only for another uncovered one."""
    from types import SimpleNamespace

    d = _crossed()
    rgb = np.zeros((200, 200, 3), np.uint8)
    cam = SimpleNamespace(fx=500.0, fy=500.0, cx=100.0, cy=100.0, width=200, height=200)
    T = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.6], [0, 0, 0, 1]])
    apart = np.array([40.0, 170.0, 40.0, 20.0, 0.0])
    tried = []

    def on_target(rgb, depth, intr, T, det, k, times):  # stage 2 + 3D stand-in: only the covered bar has a free grasp
        tried.append(k)
        return [SimpleNamespace(collision=k not in (0, 2), raised=False)], None, {}, {}, k

    for boxes, expected, order in ((np.stack([UNDER, OVER]), 1, [1]), (np.stack([UNDER, OVER, apart]), 2, [1, 2])):
        dets = {"boxes": boxes, "scores": np.linspace(0.9, 0.7, len(boxes)).astype(np.float32), "labels": np.zeros(len(boxes), np.int64)}
        pipe = GraspPipeline(None, _StubStage2(), PipelineConfig(target_choice="clear", target_candidates=3, clear_min_score_ratio=0.0),
                             class_names=["bar"])
        pipe.detect = lambda image, dets=dets: dets
        pipe._on_target = on_target
        tried.clear()
        res = pipe(rgb, d, cam, T)
        # UNDER (0) is covered: never tried while OVER (1) or the apart box (2) is not
        assert (res.target, tried) == (expected, order)


@pytest.mark.parametrize("second_score, ratio, target, tried", [
    (0.73, 0.9, 2, [1, 2]),  # 0.73 >= 0.9 * 0.8: a candidate, and its grasp is clear
    (0.71, 0.9, 1, [1]),  # below: the first target stays, its colliding grasps and all
    (0.71, 0.0, 2, [1, 2]),
    (0.71, 0.88, 2, [1, 2]),
])
def test_clear_moves_only_to_a_detection_scoring_near_the_first(second_score, ratio, target, tried):
    """``clear_min_score_ratio``: the first target (OVER, 0.8: UNDER is covered) is left for the apart
    box, whose best grasp is clear, only when that one scores at least the ratio times 0.8."""
    from types import SimpleNamespace

    d = _crossed()
    rgb = np.zeros((200, 200, 3), np.uint8)
    cam = SimpleNamespace(fx=500.0, fy=500.0, cx=100.0, cy=100.0, width=200, height=200)
    T = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.6], [0, 0, 0, 1]])
    seen = []

    def on_target(rgb, depth, intr, T, det, k, times):
        seen.append(k)
        return [SimpleNamespace(collision=k != 2, raised=False)], None, {}, {}, k

    dets = {"boxes": np.stack([UNDER, OVER, np.array([40.0, 170.0, 40.0, 20.0, 0.0])]),
            "scores": np.array([0.9, 0.8, second_score], np.float32), "labels": np.zeros(3, np.int64)}
    pipe = GraspPipeline(None, _StubStage2(), PipelineConfig(target_choice="clear", clear_min_score_ratio=ratio), class_names=["bar"])
    pipe.detect = lambda image: dets
    pipe._on_target = on_target
    res = pipe(rgb, d, cam, T)
    assert (res.target, seen) == (target, tried)


@pytest.mark.parametrize("ratio", [-0.1, 1.01, float("nan")])
def test_clear_min_score_ratio_outside_0_1_is_a_named_error(ratio):
    with pytest.raises(StackgraspError, match="clear_min_score_ratio"):
        PipelineConfig(clear_min_score_ratio=ratio).validate()
