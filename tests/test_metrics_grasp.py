"""Cornell rectangle criterion and GPSR, against hand-computed cases and real Cornell files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from stackgrasp.errors import FormatError, MissingFileError
from stackgrasp.metrics.grasp import (
    evaluate_grasp_dirs,
    evaluate_grasps,
    grasp_correct,
    top1_index,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CORNELL = DATA / "cornell-rgd-224"
RAW = DATA / "cornell-raw-fixtures"


def g(cx, cy, w=20.0, h=20.0, t=0.0):
    return [cx, cy, w, h, t]


# ----------------------------------------------------------------------------- criterion


@pytest.mark.parametrize(
    "pred_theta, gt_theta, expected",
    [
        (0.0, 0.0, True),
        (29.0, 0.0, True),
        (30.0, 0.0, False),  # strict: a difference of exactly 30 degrees fails
        (150.0, 0.0, False),  # 150 == -30 modulo 180
        (151.0, 0.0, True),
        (179.0, 0.0, True),  # a grasp and its half-turn are the same: difference 1
        (5.0, 175.0, True),
        (90.0, 0.0, False),
        (210.0, 0.0, False),  # 210 == 30 modulo 180
    ],
)
def test_angle_criterion(pred_theta, gt_theta, expected):
    # a 20x20 square turned about its centre keeps IoU > 0.7, so only the angle decides
    assert grasp_correct(np.array(g(50, 50, t=pred_theta)), np.array([g(50, 50, t=gt_theta)])) is expected


def test_iou_criterion_is_strict():
    gt = np.array([[20.0, 5.0, 40.0, 10.0, 0.0]])  # 40 x 10, area 400
    inside_100 = np.array([5.0, 5.0, 10.0, 10.0, 0.0])  # inside it: IoU = 100 / 400 = 0.25 exactly
    inside_110 = np.array([5.5, 5.0, 11.0, 10.0, 0.0])  # IoU = 110 / 400 = 0.275
    assert grasp_correct(inside_100, gt) is False
    assert grasp_correct(inside_110, gt) is True
    assert grasp_correct(inside_100, gt, iou_threshold=0.24) is True
    # shifted by half its width along x: overlap 10 x 10 of union 300 -> IoU 1/3
    shifted = np.array([[10.0, 10.0, 20.0, 10.0, 0.0]])
    assert grasp_correct(np.array([20.0, 10.0, 20.0, 10.0, 0.0]), shifted, iou_threshold=0.33) is True
    assert grasp_correct(np.array([20.0, 10.0, 20.0, 10.0, 0.0]), shifted, iou_threshold=0.34) is False


def test_both_criteria_must_hold_for_the_same_ground_truth():
    pred = np.array(g(50, 50))  # 20 x 20 square, closing along x
    gts = np.array(
        [
            g(50, 50, t=90),  # same square (IoU 1) but closing along y: angle off by 90
            g(150, 50, t=0),  # right angle, no overlap
        ]
    )
    assert grasp_correct(pred, gts) is False
    assert grasp_correct(pred, np.vstack([gts, [g(52, 50, t=10)]])) is True


def test_batched_and_empty():
    gts = np.array([g(50, 50)])
    preds = np.array([g(50, 50), g(200, 200), g(51, 50, t=45)])
    out = grasp_correct(preds, gts)
    assert isinstance(out, np.ndarray) and out.dtype == bool
    assert out.tolist() == [True, False, False]
    assert grasp_correct(preds, np.zeros((0, 5))).tolist() == [False, False, False]
    assert grasp_correct(np.zeros((0, 5)), gts).shape == (0,)
    assert grasp_correct(np.array(g(50, 50)), np.zeros((0, 5))) is False


def test_top1_ties_go_to_first():
    assert top1_index(np.array([0.2, 0.9, 0.9, 0.1])) == 1
    with pytest.raises(ValueError):
        top1_index(np.array([]))


# ----------------------------------------------------------------------------- GPSR in memory


def p(rect, score):
    return list(rect) + [score]


def test_gpsr_hand_counted():
    truth = g(50, 50, w=30, h=10, t=20)
    wrong = g(150, 150, w=30, h=10, t=20)
    ground_truth = {
        "pcd0001": np.array([truth]),
        "pcd0002": np.array([truth]),
        "pcd0003": np.array([truth]),
        "pcd0004": np.zeros((0, 5)),  # no valid GT: left out
        "pcd0005": np.array([[np.nan] * 5]),  # only a NaN rectangle: left out as well
    }
    predictions = {
        "pcd0001": np.array([p(wrong, 0.1), p(truth, 0.8)]),  # top-1 correct
        "pcd0002": np.array([p(wrong, 0.9), p(truth, 0.8)]),  # top-1 wrong, 2nd right: failure
        # pcd0003 has no predictions: failure
        "pcd0004": np.array([p(truth, 0.9)]),
    }
    res = evaluate_grasps(predictions, ground_truth)
    assert res.images == 3 and res.correct == 1
    assert res.gpsr == pytest.approx(1 / 3)
    assert res.images_without_gt == ("pcd0004", "pcd0005")
    records = {r.id: r for r in res.per_image}
    assert records["pcd0001"].correct and not records["pcd0002"].correct
    assert (records["pcd0003"].n_pred, records["pcd0003"].n_gt, records["pcd0003"].correct) == (0, 1, False)
    assert records["pcd0002"].n_pred == 2

    out = res.to_json()
    json.dumps(out, allow_nan=False)
    assert {"gpsr", "correct", "images", "images_without_gt"} <= set(out)
    assert (out["correct"], out["images"], out["images_without_gt"]) == (1, 3, 2)
    assert out["gpsr"] == pytest.approx(1 / 3)
    assert len(out["per_image"]) == 3
    assert "per_image" not in res.to_json(per_image=False)


def test_gpsr_nan_rectangles_do_not_poison_valid_ones():
    truth = g(50, 50, w=30, h=10, t=20)
    ground_truth = {"pcd0001": np.array([[np.nan] * 5, truth])}
    res = evaluate_grasps({"pcd0001": np.array([p(truth, 0.5)])}, ground_truth)
    assert res.gpsr == 1.0 and res.per_image[0].n_gt == 1


def test_gpsr_score_ties_use_file_order():
    truth = g(50, 50, w=30, h=10)
    wrong = g(150, 50, w=30, h=10)
    gt = {"pcd0001": np.array([truth])}
    assert evaluate_grasps({"pcd0001": np.array([p(truth, 0.5), p(wrong, 0.5)])}, gt).gpsr == 1.0
    assert evaluate_grasps({"pcd0001": np.array([p(wrong, 0.5), p(truth, 0.5)])}, gt).gpsr == 0.0


def test_gpsr_thresholds_are_passed_on():
    gt = {"pcd0001": np.array([g(50, 50, t=0)])}
    preds = {"pcd0001": np.array([p(g(50, 50, t=35), 1.0)])}
    assert evaluate_grasps(preds, gt).gpsr == 0.0
    res = evaluate_grasps(preds, gt, angle_threshold=40.0)
    assert res.gpsr == 1.0 and res.to_json()["angle_threshold"] == 40.0


def test_gpsr_unknown_prediction_ids_warn():
    gt = {"pcd0001": np.array([g(50, 50)])}
    preds = {"pcd0001": np.array([p(g(50, 50), 1.0)]), "pcd9999": np.array([p(g(50, 50), 1.0)])}
    with pytest.warns(UserWarning, match="pcd9999"):
        res = evaluate_grasps(preds, gt)
    assert res.unmatched_predictions == ("pcd9999",) and res.images == 1


def test_gpsr_rejects_nan_scores_and_bad_shapes():
    gt = {"pcd0001": np.array([g(50, 50)])}
    with pytest.raises(ValueError, match="not finite"):
        evaluate_grasps({"pcd0001": np.array([p(g(50, 50), np.nan)])}, gt)
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        evaluate_grasps({"pcd0001": np.array([g(50, 50)])}, gt)


def test_gpsr_without_any_ground_truth_is_none():
    res = evaluate_grasps({}, {"pcd0001": np.zeros((0, 5))})
    assert res.gpsr is None and res.images == 0
    json.dumps(res.to_json(), allow_nan=False)


# ----------------------------------------------------------------------------- directories


def test_grasp_dirs_on_all_real_cornell_images(tmp_path: Path):
    """Every GT rectangle written back as a prediction (top-1 = a random GT rectangle) scores 1.0."""
    if not CORNELL.is_dir():
        pytest.skip(f"shared Cornell data not found at {CORNELL} (see ../shared/data/README.md)")
    from stackgrasp.data.formats import find_cornell_samples, read_cornell_rects, write_grasp_predictions

    rng = np.random.default_rng(0)
    pred = tmp_path / "pred"
    samples = find_cornell_samples(CORNELL)
    for s in samples:
        rects = read_cornell_rects(s.cpos).rects
        write_grasp_predictions(pred / f"{s.id}.txt", rects, rng.random(len(rects)))
    res = evaluate_grasp_dirs(pred, CORNELL)
    assert res.images == len(samples) == 530
    assert res.gpsr == 1.0 and res.images_without_gt == ()


def test_grasp_dirs_failure_modes(tmp_path: Path):
    gt = tmp_path / "gt"
    gt.mkdir()
    (gt / "pcd0001cpos.txt").write_text("0 10\n40 10\n40 0\n0 0\n")
    with pytest.raises(MissingFileError, match="nope"):
        evaluate_grasp_dirs(tmp_path / "nope", gt)
    (tmp_path / "file.txt").write_text("")
    with pytest.raises(FormatError, match="directory"):
        evaluate_grasp_dirs(tmp_path / "file.txt", gt)
    pred = tmp_path / "pred"
    pred.mkdir()
    with pytest.raises(FormatError, match="cpos"):
        evaluate_grasp_dirs(pred, pred)  # no Cornell files in the GT folder
    with pytest.warns(UserWarning, match="no prediction files"):
        res = evaluate_grasp_dirs(pred, gt)
    assert (res.gpsr, res.images) == (0.0, 1)
    (pred / "pcd0001.txt").write_text("20 5 40 10 0 0.9\n20 5 40 inf 0 0.8\n")
    with pytest.raises(FormatError) as err:
        evaluate_grasp_dirs(pred, gt)
    assert err.value.line == 2 and err.value.path == str(pred / "pcd0001.txt")


def test_grasp_dirs_raw_fixture_with_nan_corners(tmp_path: Path):
    if not (RAW / "pcd0165cpos.txt").is_file():
        pytest.skip(f"shared raw Cornell fixtures not found at {RAW}")
    gt = tmp_path / "gt"
    gt.mkdir()
    shutil.copy(RAW / "pcd0165cpos.txt", gt)
    from stackgrasp.data.formats import read_cornell_rects

    cr = read_cornell_rects(gt / "pcd0165cpos.txt")
    assert cr.skipped > 0  # the fixture really has NaN rectangles
    pred = tmp_path / "pred"
    pred.mkdir()
    best = cr.rects[-1]
    (pred / "pcd0165.txt").write_text(" ".join(repr(float(v)) for v in [*best, 0.99]) + "\n")
    res = evaluate_grasp_dirs(pred, gt)
    assert res.gpsr == 1.0 and res.per_image[0].n_gt == len(cr.rects)
