"""Rotated detection metrics (VOC/DOTA style) against hand-worked and brute-force references."""

from __future__ import annotations

import json
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stackgrasp.metrics.detection import (
    ClassDetections,
    ImageLabels,
    average_precision,
    average_precision_voc07,
    evaluate_detections,
)

# ----------------------------------------------------------------------------- helpers


def box(cx: float, cy: float, w: float = 10.0, h: float = 10.0, t: float = 0.0) -> list[float]:
    return [cx, cy, w, h, t]


def far(i: int = 0) -> list[float]:
    """A box that overlaps nothing used in these tests."""
    return box(5000.0 + 100 * i, 5000.0)


def dets(*records: tuple[str, float, list[float]]) -> ClassDetections:
    return ClassDetections.from_records(records)


def labels(boxes, classes, difficult=None) -> ImageLabels:
    return ImageLabels(np.array(boxes, dtype=float).reshape(-1, 5), classes, difficult)


# three separated 10x10 ground-truth boxes of class "a" in image "img"
GT3 = {"img": labels([box(5, 5), box(105, 5), box(205, 5)], ["a", "a", "a"])}


# ----------------------------------------------------------------------------- hand-worked AP


def test_hand_worked_tp_fp_tp_fp_tp():
    # ranked: TP(gt0) FP(background) TP(gt1) FP(duplicate of gt0) TP(gt2); npos = 3
    d = dets(
        ("img", 0.9, box(5, 5)),
        ("img", 0.8, far()),
        ("img", 0.7, box(106, 5)),
        ("img", 0.6, box(5.5, 5)),
        ("img", 0.5, box(205, 6)),
    )
    res = evaluate_detections({"a": d}, GT3, score_threshold=0.5)
    a = res.classes["a"]
    # precision 1, 1/2, 2/3, 1/2, 3/5 at recall 1/3, 1/3, 2/3, 2/3, 1
    # envelope at the three recall steps: 1, 2/3, 3/5 -> AP = (1 + 2/3 + 3/5) / 3 = 34/45
    assert a.ap == pytest.approx(34 / 45, abs=1e-12)
    # 11-point: t=0..0.3 -> 1 (4 points), t=0.4..0.6 -> 2/3 (3), t=0.7..1 -> 3/5 (4)
    assert a.ap_voc07 == pytest.approx((4 * 1 + 3 * (2 / 3) + 4 * 0.6) / 11, abs=1e-12)
    assert (a.tp, a.fp, a.gt, a.detections) == (3, 2, 3, 5)
    assert a.precision == pytest.approx(3 / 5)
    assert a.recall == pytest.approx(1.0)
    assert res.map == pytest.approx(34 / 45)
    assert res.map_voc07 == pytest.approx(8.4 / 11)

    # at a score threshold of 0.65 only the first three count: TP FP TP
    res = evaluate_detections({"a": d}, GT3, score_threshold=0.65)
    assert (res.classes["a"].tp, res.classes["a"].fp) == (2, 1)
    assert res.classes["a"].precision == pytest.approx(2 / 3)
    assert res.classes["a"].recall == pytest.approx(2 / 3)
    assert res.classes["a"].ap == pytest.approx(34 / 45)  # AP does not depend on the threshold


def test_hand_worked_fp_first_and_missed_ground_truth():
    # npos = 4, ranked: FP TP TP FP; precision 0, 1/2, 2/3, 1/2; recall 0, 1/4, 1/2, 1/2
    gt = {"img": labels([box(5, 5), box(105, 5), box(205, 5), box(305, 5)], ["a"] * 4)}
    d = dets(
        ("img", 0.9, far()),
        ("img", 0.8, box(5, 5)),
        ("img", 0.7, box(105, 5)),
        ("img", 0.6, far(1)),
    )
    a = evaluate_detections({"a": d}, gt).classes["a"]
    # envelope 2/3 at both recall steps: AP = 1/4 * 2/3 + 1/4 * 2/3 = 1/3
    assert a.ap == pytest.approx(1 / 3, abs=1e-12)
    # 11-point: t = 0..0.5 (6 points) -> 2/3, t >= 0.6 -> 0
    assert a.ap_voc07 == pytest.approx(4 / 11, abs=1e-12)


def test_voc07_threshold_exactly_reached():
    # 10 GT, 3 TPs: recall reaches exactly 0.3, which counts for t = 0.3 (np.arange would miss it)
    gt = {"img": labels([box(5 + 100 * i, 5) for i in range(10)], ["a"] * 10)}
    d = dets(*[("img", 1.0 - 0.1 * i, box(5 + 100 * i, 5)) for i in range(3)])
    a = evaluate_detections({"a": d}, gt).classes["a"]
    assert a.ap_voc07 == pytest.approx(4 / 11, abs=1e-12)
    assert a.ap == pytest.approx(0.3, abs=1e-12)


def test_ap_functions_on_curves():
    assert average_precision(np.array([]), np.array([])) == 0.0
    assert average_precision_voc07(np.array([]), np.array([])) == 0.0
    # perfect ranking of 2 GT: AP 1
    assert average_precision(np.array([0.5, 1.0]), np.array([1.0, 1.0])) == pytest.approx(1.0)
    assert average_precision_voc07(np.array([0.5, 1.0]), np.array([1.0, 1.0])) == pytest.approx(1.0)
    # a dip in precision is filled by the envelope: P = 1, 0.5, 2/3 at R = .5, .5, 1 -> .5*1 + .5*2/3
    r, p = np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])
    assert average_precision(r, p) == pytest.approx(0.5 + 1 / 3)


# ----------------------------------------------------------------------------- matching rules


def test_iou_threshold_is_strict():
    # the detection covers exactly the left half of the GT: IoU = 50 / 100 = 0.5 exactly
    gt = {"img": labels([box(5, 5)], ["a"])}
    d = {"a": dets(("img", 0.9, box(2.5, 5, w=5, h=10)))}
    assert evaluate_detections(d, gt, iou_threshold=0.5).classes["a"].tp == 0
    assert evaluate_detections(d, gt, iou_threshold=0.5).classes["a"].ap == 0.0
    assert evaluate_detections(d, gt, iou_threshold=0.49).classes["a"].tp == 1
    assert evaluate_detections(d, gt, iou_threshold=0.49).classes["a"].ap == pytest.approx(1.0)


def test_score_threshold_is_inclusive():
    d = {"a": dets(("img", 0.5, box(5, 5)))}
    assert evaluate_detections(d, GT3, score_threshold=0.5).classes["a"].tp == 1
    assert evaluate_detections(d, GT3, score_threshold=0.5000001).classes["a"].tp == 0
    assert evaluate_detections(d, GT3, score_threshold=0.5000001).classes["a"].precision == 0.0


def test_duplicates_are_false_positives():
    d = {"a": dets(*[("img", 0.9 - 0.01 * i, box(5 + 0.1 * i, 5)) for i in range(4)])}
    a = evaluate_detections(d, GT3, score_threshold=0.0).classes["a"]
    assert (a.tp, a.fp) == (1, 3)
    # precision 1, 1/2, 1/3, 1/4 at recall 1/3: AP = 1/3
    assert a.ap == pytest.approx(1 / 3)


def test_best_iou_ground_truth_taken_means_fp_even_if_another_overlaps():
    # VOC rule: a detection only looks at its best-IoU GT. A and B overlap (IoU 2/3).
    gt = {"img": labels([box(5, 5), box(7, 5)], ["a", "a"])}
    d = {"a": dets(("img", 0.9, box(5, 5)), ("img", 0.8, box(5.5, 5)))}  # 2nd: IoU .905 with A, .739 with B
    a = evaluate_detections(d, gt, score_threshold=0.0).classes["a"]
    assert (a.tp, a.fp, a.gt) == (1, 1, 2)
    assert a.ap == pytest.approx(0.5)  # P 1, 1/2 at R 1/2, 1/2


def test_score_ties_keep_input_order():
    gt = {"img": labels([box(5, 5)], ["a"])}
    fp_first = {"a": dets(("img", 0.7, far()), ("img", 0.7, box(5, 5)))}
    tp_first = {"a": dets(("img", 0.7, box(5, 5)), ("img", 0.7, far()))}
    assert evaluate_detections(fp_first, gt).classes["a"].ap == pytest.approx(0.5)
    assert evaluate_detections(tp_first, gt).classes["a"].ap == pytest.approx(1.0)


def test_rotated_match_uses_exact_iou():
    # the same rectangle given with theta 0 and (w, h swapped, theta 90) is the same box: TP;
    # turned by 45 degrees a thin box overlaps less than half: FP
    gt = {"img": labels([box(50, 50, w=40, h=10, t=0)], ["a"])}
    same = {"a": dets(("img", 0.9, box(50, 50, w=10, h=40, t=90)))}
    turned = {"a": dets(("img", 0.9, box(50, 50, w=40, h=10, t=45)))}
    assert evaluate_detections(same, gt).classes["a"].tp == 1
    assert evaluate_detections(turned, gt).classes["a"].tp == 0


# ----------------------------------------------------------------------------- difficult


GT_DIFF = {"img": labels([box(5, 5), box(105, 5)], ["a", "a"], [True, False])}
D_DIFF = {"a": dets(("img", 0.9, box(5, 5)), ("img", 0.8, box(105, 5)))}


def test_difficult_ignore_mode_is_dota_behaviour():
    a = evaluate_detections(D_DIFF, GT_DIFF, score_threshold=0.0).classes["a"]
    assert (a.gt, a.tp, a.fp, a.ignored) == (1, 1, 0, 1)
    assert a.ap == pytest.approx(1.0)
    assert a.precision == pytest.approx(1.0)


def test_difficult_remove_mode_makes_detections_on_occluded_objects_fp():
    a = evaluate_detections(D_DIFF, GT_DIFF, score_threshold=0.0, difficult="remove").classes["a"]
    assert (a.gt, a.tp, a.fp, a.ignored) == (1, 1, 1, 0)
    assert a.ap == pytest.approx(0.5)  # FP TP: P 0, 1/2 at R 0, 1
    assert a.precision == pytest.approx(0.5)


def test_difficult_keep_mode_counts_everything():
    a = evaluate_detections(D_DIFF, GT_DIFF, score_threshold=0.0, difficult="keep").classes["a"]
    assert (a.gt, a.tp, a.fp, a.ignored) == (2, 2, 0, 0)
    assert a.ap == pytest.approx(1.0)


def test_difficult_ground_truth_missed_costs_nothing():
    d = {"a": dets(("img", 0.8, box(105, 5)))}
    assert evaluate_detections(d, GT_DIFF).classes["a"].ap == pytest.approx(1.0)
    assert evaluate_detections(d, GT_DIFF, difficult="keep").classes["a"].ap == pytest.approx(0.5)


def test_detection_whose_best_match_is_difficult_is_ignored_even_over_a_normal_one():
    # normal B overlaps the difficult A; the detection sits on A: ignored, not a TP for B
    gt = {"img": labels([box(5, 5), box(7, 5)], ["a", "a"], [True, False])}
    d = {"a": dets(("img", 0.9, box(5, 5)))}
    a = evaluate_detections(d, gt, score_threshold=0.0).classes["a"]
    assert (a.tp, a.fp, a.ignored, a.gt) == (0, 0, 1, 1)
    assert a.ap == 0.0


def test_bad_difficult_mode():
    with pytest.raises(ValueError, match="difficult"):
        evaluate_detections(D_DIFF, GT_DIFF, difficult="drop")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- classes and images


def test_class_separation_and_classes_without_gt():
    gt = {"img": labels([box(5, 5)], ["a"])}
    # class b detects exactly on the class-a object: FP for b, nothing for a
    d = {"b": dets(("img", 0.9, box(5, 5)))}
    res = evaluate_detections(d, gt)
    assert res.classes["a"].ap == 0.0 and res.classes["a"].gt == 1
    assert res.classes["b"].gt == 0 and res.classes["b"].ap is None and res.classes["b"].recall is None
    assert res.classes["b"].fp == 1 and res.classes["b"].precision == 0.0
    assert res.map == 0.0  # only class a (npos > 0) is in the mean
    # adding a perfect class-a detection: map = 1 (b still not in the mean)
    d["a"] = dets(("img", 0.9, box(5, 5)))
    assert evaluate_detections(d, gt).map == pytest.approx(1.0)


def test_mean_over_classes():
    gt = {"img": labels([box(5, 5), box(105, 5), box(205, 5)], ["a", "b", "b"])}
    d = {"a": dets(("img", 0.9, box(5, 5))), "b": dets(("img", 0.9, box(105, 5)))}
    res = evaluate_detections(d, gt)
    assert res.classes["a"].ap == pytest.approx(1.0)
    assert res.classes["b"].ap == pytest.approx(0.5)
    assert res.map == pytest.approx(0.75)
    assert res.recall == pytest.approx(2 / 3)  # micro over classes
    assert res.precision == pytest.approx(1.0)


def test_matching_is_per_image():
    gt = {"img1": labels([box(5, 5)], ["a"]), "img2": labels([], [])}
    d = {"a": dets(("img2", 0.9, box(5, 5)), ("img1", 0.8, box(5, 5)))}
    a = evaluate_detections(d, gt, score_threshold=0.0).classes["a"]
    # detection on the empty image is an FP ranked first: P 0, 1/2 at R 0, 1
    assert (a.tp, a.fp) == (1, 1)
    assert a.ap == pytest.approx(0.5)


def test_detections_on_unknown_images_are_ignored_with_a_warning():
    d = {"a": dets(("elsewhere", 0.9, far()), ("img", 0.8, box(5, 5)))}
    with pytest.warns(UserWarning, match="elsewhere"):
        res = evaluate_detections(d, GT3)
    assert res.unmatched_images == ("elsewhere",)
    assert res.classes["a"].detections == 1 and res.classes["a"].fp == 0


def test_empty_predictions_give_ap_zero():
    res = evaluate_detections({}, GT3)
    assert res.classes["a"].ap == 0.0 and res.classes["a"].ap_voc07 == 0.0
    assert res.map == 0.0 and res.precision == 0.0 and res.recall == 0.0


def test_no_ground_truth_at_all():
    res = evaluate_detections({"a": dets(("img", 0.9, box(5, 5)))}, {"img": labels([], [])})
    assert res.map is None and res.map_voc07 is None and res.recall is None
    json.dumps(res.to_json(), allow_nan=False)


def test_explicit_class_list():
    res = evaluate_detections({}, GT3, classes=["a", "pen"])
    assert list(res.classes) == ["a", "pen"]
    assert res.classes["pen"].ap is None


def test_invalid_inputs():
    with pytest.raises(ValueError, match="not finite"):
        ClassDetections(["img"], np.array([np.nan]), np.array([box(5, 5)]))
    with pytest.raises(ValueError, match="same length"):
        ClassDetections(["img", "img"], np.array([0.5]), np.array([box(5, 5)]))
    with pytest.raises(ValueError, match="same length"):
        ImageLabels(np.zeros((2, 5)), ["a"])


def test_json_keys():
    d = {"a": dets(("img", 0.9, box(5, 5)))}
    out = evaluate_detections(d, GT3).to_json()
    json.dumps(out, allow_nan=False)
    assert {"map", "map_voc07", "classes"} <= set(out)
    assert {"ap", "ap_voc07", "precision", "recall", "gt"} <= set(out["classes"]["a"])
    assert out["classes"]["a"]["gt"] == 3
    assert out["map"] == pytest.approx(1 / 3)


# ----------------------------------------------------------------------------- brute force


def reference(det_records, gt_objects, npos_mode: str, score_threshold: float):
    """Independent reference on a *symbolic* scene.

    det_records: list of (image, score, target) where target is the index of the GT object
    it sits on (or None for background). gt_objects: dict (image, index) -> difficult.
    Returns AP (all-point) and AP07 as Fractions-based floats, plus TP/FP at the threshold.
    """
    if npos_mode == "remove":
        gt_objects = {k: False for k, v in gt_objects.items() if not v}
        det_records = [(i, s, t if (i, t) in gt_objects else None) for i, s, t in det_records]
    elif npos_mode == "keep":
        gt_objects = {k: False for k in gt_objects}
    npos = sum(1 for v in gt_objects.values() if not v)
    ranked = sorted(range(len(det_records)), key=lambda k: (-det_records[k][1], k))
    taken: set = set()
    seq = []  # (score, 'tp'|'fp'|'ign')
    for k in ranked:
        image, score, target = det_records[k]
        if target is None:
            seq.append((score, "fp"))
        elif gt_objects[(image, target)]:
            seq.append((score, "ign"))
        elif (image, target) in taken:
            seq.append((score, "fp"))
        else:
            taken.add((image, target))
            seq.append((score, "tp"))
    counted = [o for _, o in seq if o != "ign"]
    precisions, recalls, tp = [], [], 0
    for n, o in enumerate(counted, start=1):
        tp += o == "tp"
        precisions.append(Fraction(tp, n))
        recalls.append(Fraction(tp, npos) if npos else None)
    if npos == 0:
        ap = ap07 = None
    else:
        # AP = sum over each TP (a recall step of 1/npos) of the best precision at or below it
        ap = sum(
            (max(precisions[j:]) for j, o in enumerate(counted) if o == "tp"), Fraction(0)
        ) / npos
        ap07 = Fraction(0)
        for i in range(11):
            t = Fraction(i, 10)
            ok = [p for p, r in zip(precisions, recalls) if r >= t]
            ap07 += max(ok) if ok else 0
        ap07 /= 11
    tp_thr = sum(1 for s, o in seq if s >= score_threshold and o == "tp")
    fp_thr = sum(1 for s, o in seq if s >= score_threshold and o == "fp")
    return ap, ap07, tp_thr, fp_thr, npos


@st.composite
def scenes(draw):
    n_images = draw(st.integers(1, 3))
    gt_objects = {}
    for image in range(n_images):
        for idx in range(draw(st.integers(0, 4))):
            gt_objects[(f"im{image}", idx)] = draw(st.booleans())  # difficult?
    n_det = draw(st.integers(0, 10))
    records = []
    for _ in range(n_det):
        image = f"im{draw(st.integers(0, n_images - 1))}"
        targets = [idx for (im, idx) in gt_objects if im == image]
        target = draw(st.sampled_from([None] + targets))
        score = draw(st.sampled_from([0.1, 0.3, 0.5, 0.7, 0.9, 0.95]))  # ties are likely
        records.append((image, score, target))
    mode = draw(st.sampled_from(["ignore", "remove", "keep"]))
    return n_images, gt_objects, records, mode


@settings(max_examples=150, deadline=None)
@given(scenes(), st.integers(0, 2**31 - 1))
def test_matches_brute_force_reference(scene, seed):
    n_images, gt_objects, records, mode = scene
    rng = np.random.default_rng(seed)
    # GT objects: separated 20x12 boxes with random angles; detections on a target are the
    # target shifted by < 1 px (IoU > 0.8); background detections are far away.
    ground_truth = {}
    for image in range(n_images):
        name = f"im{image}"
        idxs = sorted(idx for (im, idx) in gt_objects if im == name)
        boxes = [box(100 * idx + 50, 50, 20, 12, float(rng.uniform(0, 180))) for idx in idxs]
        ground_truth[name] = labels(boxes, ["a"] * len(idxs), [gt_objects[(name, i)] for i in idxs])
    det_list = []
    for k, (image, score, target) in enumerate(records):
        if target is None:
            b = far(k)
        else:
            g = ground_truth[image].rboxes[target]
            b = [g[0] + rng.uniform(-0.5, 0.5), g[1] + rng.uniform(-0.5, 0.5), g[2], g[3], g[4] + rng.uniform(-2, 2)]
        det_list.append((image, score, b))
    res = evaluate_detections(
        {"a": dets(*det_list)}, ground_truth, score_threshold=0.5, difficult=mode
    ).classes.get("a")
    ap, ap07, tp_thr, fp_thr, npos = reference(records, gt_objects, mode, 0.5)
    if res is None:  # no GT and no detection of class "a" at all
        assert not records and not gt_objects
        return
    assert res.gt == npos
    assert (res.tp, res.fp) == (tp_thr, fp_thr)
    if ap is None:
        assert res.ap is None and res.ap_voc07 is None
    else:
        assert res.ap == pytest.approx(float(ap), abs=1e-12)
        assert res.ap_voc07 == pytest.approx(float(ap07), abs=1e-12)


# ----------------------------------------------------------------------------- directories


def test_detection_dirs(tmp_path):
    from stackgrasp.data.formats import DotaDetections, write_dota_labels, write_dota_task1_dir
    from stackgrasp.errors import FormatError, MissingFileError
    from stackgrasp.metrics.detection import evaluate_detection_dirs

    gt, pred = tmp_path / "gt", tmp_path / "pred"
    gt.mkdir()
    write_dota_labels(gt / "a.txt", np.array([box(50, 50, 40, 10, 30)]), ["pen"])
    write_dota_labels(gt / "b.txt", np.array([box(50, 50, 40, 10, 120)]), ["pen"], [1])
    write_dota_task1_dir(
        pred,
        {"pen": DotaDetections.from_boxes(["b", "a"], [0.9, 0.8], np.array([box(50, 50, 40, 10, 120),
                                                                             box(50, 50, 10, 40, 120)]))},
    )
    res = evaluate_detection_dirs(pred, gt)
    assert res.images == 2 and res.classes["pen"].gt == 1
    assert (res.classes["pen"].tp, res.classes["pen"].ignored) == (1, 1)
    assert res.map == pytest.approx(1.0)
    assert evaluate_detection_dirs(pred, gt, difficult="remove").map == pytest.approx(0.5)
    with pytest.raises(MissingFileError):
        evaluate_detection_dirs(tmp_path / "missing", gt)
    with pytest.raises(MissingFileError):
        evaluate_detection_dirs(pred, tmp_path / "missing")
    with pytest.raises(FormatError):
        evaluate_detection_dirs(gt, gt)  # no Task1_*.txt there
