"""``stackgrasp eval grasps|detections`` end to end with click's CliRunner."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stackgrasp.cli import main
from stackgrasp.cli.eval import eval_group
from stackgrasp.data.formats import (
    DotaDetections,
    read_cornell_rects,
    write_dota_labels,
    write_dota_task1_dir,
    write_grasp_predictions,
)

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
CORNELL = DATA / "cornell-rgd-224"
RAW = DATA / "cornell-raw-fixtures"
SAMPLES = ["pcd0103", "pcd0104", "pcd0106"]


def test_eval_is_registered_in_the_main_cli():
    """The real entry point has the ``eval`` group (checked in a fresh interpreter)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    code = "from stackgrasp.cli import main; import sys; sys.exit(0 if 'eval' in main.commands else 3)"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, f"`stackgrasp eval` is not wired into the main CLI: {proc.stderr[-500:]}"


@pytest.fixture
def cli():
    """The main group, with ``eval`` attached if cli/__init__.py does not attach it (yet)."""
    if "eval" not in main.commands:
        main.add_command(eval_group)
    return main


def run(cli, *args: str):
    return CliRunner().invoke(cli, ["eval", *args], catch_exceptions=False)


def needs_cornell():
    if not (CORNELL / f"{SAMPLES[0]}cpos.txt").is_file():
        pytest.skip(f"shared Cornell data not found at {CORNELL} (see ../shared/data/README.md)")


# ----------------------------------------------------------------------------- grasps


@pytest.fixture
def cornell_gt(tmp_path: Path) -> Path:
    needs_cornell()
    gt = tmp_path / "gt"
    gt.mkdir()
    for sid in SAMPLES:
        shutil.copy(CORNELL / f"{sid}cpos.txt", gt / f"{sid}cpos.txt")
        shutil.copy(CORNELL / f"{sid}r.png", gt / f"{sid}r.png")
    return gt


def write_preds_from_gt(gt: Path, pred: Path, shift: float = 0.0) -> None:
    pred.mkdir()
    for cpos in sorted(gt.glob("*cpos.txt")):
        rects = read_cornell_rects(cpos).rects.copy()
        rects[:, 0] += shift
        scores = np.linspace(0.9, 0.1, len(rects))
        write_grasp_predictions(pred / (cpos.name[: -len("cpos.txt")] + ".txt"), rects, scores)


def test_grasps_gt_as_predictions_is_perfect(cli, cornell_gt: Path, tmp_path: Path):
    pred = tmp_path / "pred"
    write_preds_from_gt(cornell_gt, pred)
    out_json = tmp_path / "out" / "gpsr.json"
    res = run(cli, "grasps", "--pred", str(pred), "--gt", str(cornell_gt), "--json", str(out_json))
    assert res.exit_code == 0, res.output
    assert "GPSR (%)" in res.stdout and "100.0" in res.stdout
    data = json.loads(out_json.read_text())
    assert data["gpsr"] == 1.0
    assert (data["correct"], data["images"], data["images_without_gt"]) == (3, 3, 0)
    assert [r["id"] for r in data["per_image"]] == SAMPLES
    assert sorted(p.name for p in out_json.parent.iterdir()) == ["gpsr.json"]  # no temp file left


def test_grasps_shifted_predictions_all_fail(cli, cornell_gt: Path, tmp_path: Path):
    pred = tmp_path / "pred"
    write_preds_from_gt(cornell_gt, pred, shift=100.0)
    out_json = tmp_path / "gpsr.json"
    res = run(cli, "grasps", "--pred", str(pred), "--gt", str(cornell_gt), "--json", str(out_json))
    assert res.exit_code == 0, res.output
    data = json.loads(out_json.read_text())
    assert (data["gpsr"], data["correct"], data["images"]) == (0.0, 0, 3)


def test_grasps_missing_prediction_file_is_a_failure_and_nan_rects_are_skipped(cli, cornell_gt, tmp_path):
    if not (RAW / "pcd0132cpos.txt").is_file():
        pytest.skip(f"shared raw Cornell fixtures not found at {RAW}")
    shutil.copy(RAW / "pcd0132cpos.txt", cornell_gt / "pcd0132cpos.txt")  # has NaN rectangles
    pred = tmp_path / "pred"
    write_preds_from_gt(cornell_gt, pred)
    (pred / "pcd0104.txt").unlink()  # no predictions for this image
    (cornell_gt / "pcd0106cpos.txt").write_text("")  # no valid GT: left out
    out_json = tmp_path / "gpsr.json"
    res = run(cli, "grasps", "--pred", str(pred), "--gt", str(cornell_gt), "--json", str(out_json),
              "--per-image")
    assert res.exit_code == 0, res.output
    data = json.loads(out_json.read_text())
    # counted: pcd0103 (correct), pcd0104 (no prediction file: failure), pcd0132 (correct)
    assert (data["correct"], data["images"], data["images_without_gt"]) == (2, 3, 1)
    assert data["gpsr"] == pytest.approx(2 / 3)
    per = {r["id"]: r for r in data["per_image"]}
    assert per["pcd0104"] == {"id": "pcd0104", "correct": False, "n_pred": 0, "n_gt": per["pcd0104"]["n_gt"]}
    assert per["pcd0132"]["n_gt"] == len(read_cornell_rects(RAW / "pcd0132cpos.txt").rects)
    assert "pcd0104" in res.stdout  # --per-image table


def test_grasps_thresholds_are_options(cli, tmp_path: Path):
    gt = tmp_path / "gt"
    gt.mkdir()
    # one 40 x 10 rectangle along x (corners with p0 -> p1 along the closing direction)
    (gt / "pcd0001cpos.txt").write_text("0 10\n40 10\n40 0\n0 0\n")
    pred = tmp_path / "pred"
    pred.mkdir()
    (pred / "pcd0001.txt").write_text("20 5 40 10 35 0.9\n")  # 35 degrees off
    assert json.loads(_json_run(cli, tmp_path, "grasps", pred, gt))["gpsr"] == 0.0
    data = json.loads(_json_run(cli, tmp_path, "grasps", pred, gt, "--angle-threshold", "40",
                                "--iou-threshold", "0.1"))
    assert data["gpsr"] == 1.0 and data["angle_threshold"] == 40.0 and data["iou_threshold"] == 0.1


def _json_run(cli, tmp_path: Path, cmd: str, pred: Path, gt: Path, *extra: str) -> str:
    out = tmp_path / f"{cmd}.json"
    res = run(cli, cmd, "--pred", str(pred), "--gt", str(gt), "--json", str(out), *extra)
    assert res.exit_code == 0, res.output
    return out.read_text()


def _tiny_grasp_dirs(tmp_path: Path) -> tuple[Path, Path]:
    gt = tmp_path / "gt"
    gt.mkdir()
    (gt / "pcd0001cpos.txt").write_text("0 10\n40 10\n40 0\n0 0\n")
    pred = tmp_path / "pred"
    pred.mkdir()
    return pred, gt


def test_grasps_missing_dirs(cli, tmp_path: Path):
    pred, gt = _tiny_grasp_dirs(tmp_path)
    res = run(cli, "grasps", "--pred", str(tmp_path / "nope"), "--gt", str(gt))
    assert res.exit_code == 2
    assert res.stderr.startswith("error: ") and str(tmp_path / "nope") in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    res = run(cli, "grasps", "--pred", str(pred), "--gt", str(tmp_path / "nogt"))
    assert res.exit_code == 2 and str(tmp_path / "nogt") in res.stderr


def test_grasps_malformed_line_names_file_and_line(cli, tmp_path: Path):
    pred, gt = _tiny_grasp_dirs(tmp_path)
    (pred / "pcd0001.txt").write_text("20 5 40 10 0 0.9\n20 5 40 10 0.9\n")
    res = run(cli, "grasps", "--pred", str(pred), "--gt", str(gt))
    assert res.exit_code == 2
    assert f"{pred / 'pcd0001.txt'}:2:" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_grasps_nan_score_names_file_and_line(cli, tmp_path: Path):
    pred, gt = _tiny_grasp_dirs(tmp_path)
    (pred / "pcd0001.txt").write_text("\n20 5 40 10 0 0.9\n20 5 40 10 0 nan\n")
    res = run(cli, "grasps", "--pred", str(pred), "--gt", str(gt))
    assert res.exit_code == 2
    assert f"{pred / 'pcd0001.txt'}:3:" in res.stderr and "score" in res.stderr


def test_grasps_malformed_ground_truth(cli, tmp_path: Path):
    pred, gt = _tiny_grasp_dirs(tmp_path)
    (gt / "pcd0001cpos.txt").write_text("0 10\n40 10\n40 zero\n0 0\n")
    res = run(cli, "grasps", "--pred", str(pred), "--gt", str(gt))
    assert res.exit_code == 2 and f"{gt / 'pcd0001cpos.txt'}:3:" in res.stderr


def test_grasps_prediction_for_unknown_image_warns(cli, tmp_path: Path):
    pred, gt = _tiny_grasp_dirs(tmp_path)
    (pred / "pcd0001.txt").write_text("20 5 40 10 0 0.9\n")
    (pred / "pcd0777.txt").write_text("20 5 40 10 0 0.9\n")
    out = tmp_path / "o.json"
    res = run(cli, "grasps", "--pred", str(pred), "--gt", str(gt), "--json", str(out))
    assert res.exit_code == 0, res.output
    assert "warning:" in res.stderr and "pcd0777" in res.stderr
    data = json.loads(out.read_text())
    assert data["gpsr"] == 1.0 and data["images"] == 1 and data["unmatched_predictions"] == ["pcd0777"]


# ----------------------------------------------------------------------------- detections


def rect_corners(cx: float, cy: float, w: float = 40.0, h: float = 10.0) -> list[list[float]]:
    return [[cx - w / 2, cy - h / 2], [cx + w / 2, cy - h / 2], [cx + w / 2, cy + h / 2], [cx - w / 2, cy + h / 2]]


@pytest.fixture
def dota_dirs(tmp_path: Path) -> tuple[Path, Path]:
    gt = tmp_path / "labels"
    gt.mkdir()
    write_dota_labels(gt / "img1.txt", np.array([rect_corners(50, 50), rect_corners(150, 50)]), ["pen", "pen"])
    write_dota_labels(
        gt / "img2.txt", np.array([rect_corners(50, 50), rect_corners(150, 150)]), ["pen", "knife"], [1, 0]
    )
    write_dota_labels(gt / "img3.txt", np.zeros((0, 4, 2)), [])  # an image without objects
    pred = tmp_path / "dets"
    c = rect_corners
    dets = {
        # ranked: on the difficult pen (.95), TP, TP, FP on the empty image (.6)
        "pen": DotaDetections.from_boxes(
            ["img2", "img1", "img1", "img3"], [0.95, 0.9, 0.8, 0.6],
            np.array([c(50, 50), c(50, 50), c(151, 50), c(50, 50)]),
        ),
        # ranked: FP (on the pen), TP at score 0.4
        "knife": DotaDetections.from_boxes(
            ["img1", "img2"], [0.9, 0.4], np.array([c(50, 50), c(150, 150)])
        ),
    }
    write_dota_task1_dir(pred, dets)
    return pred, gt


def test_detections_hand_computed(cli, dota_dirs, tmp_path: Path):
    pred, gt = dota_dirs
    out = tmp_path / "det.json"
    res = run(cli, "detections", "--pred", str(pred), "--gt", str(gt), "--json", str(out))
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    pen, knife = data["classes"]["pen"], data["classes"]["knife"]
    # pen (ignore mode): ignored, TP, TP, FP; npos 2 -> AP 1; at score >= .5: P 2/3, R 1
    assert pen["gt"] == 2 and pen["ap"] == pytest.approx(1.0) and pen["ap_voc07"] == pytest.approx(1.0)
    assert pen["precision"] == pytest.approx(2 / 3) and pen["recall"] == pytest.approx(1.0)
    # knife: FP, TP; npos 1 -> P 0, 1/2 at R 0, 1 -> AP 1/2 (both ways); at .5: P 0, R 0
    assert knife["gt"] == 1 and knife["ap"] == pytest.approx(0.5) and knife["ap_voc07"] == pytest.approx(0.5)
    assert knife["precision"] == 0.0 and knife["recall"] == 0.0
    assert data["map"] == pytest.approx(0.75) and data["map_voc07"] == pytest.approx(0.75)
    for line in ("pen", "knife", "mean"):
        assert any(row.startswith(line) for row in res.stdout.splitlines())
    assert "75.0" in res.stdout


def test_detections_difficult_remove_and_thresholds(cli, dota_dirs, tmp_path: Path):
    pred, gt = dota_dirs
    data = json.loads(_json_run(cli, tmp_path, "detections", pred, gt, "--difficult", "remove",
                                "--score-threshold", "0.3"))
    pen = data["classes"]["pen"]
    # remove: FP TP TP FP -> P 0, 1/2, 2/3, 1/2 at R 0, 1/2, 1, 1 -> AP = 1/2 * 2/3 + 1/2 * 2/3
    assert pen["ap"] == pytest.approx(2 / 3)
    assert (pen["tp"], pen["fp"]) == (2, 2) and pen["precision"] == pytest.approx(0.5)
    assert data["classes"]["knife"]["recall"] == 1.0  # its TP has score 0.4 >= 0.3
    assert data["score_threshold"] == 0.3 and data["difficult"] == "remove"
    # a tighter IoU threshold: the shifted pen detection (IoU 39/41 = 0.951) stops matching
    data = json.loads(_json_run(cli, tmp_path, "detections", pred, gt, "--iou-threshold", "0.96"))
    assert data["classes"]["pen"]["ap"] == pytest.approx(0.5) and data["iou_threshold"] == 0.96


def test_detections_malformed_task1_line(cli, dota_dirs):
    pred, gt = dota_dirs
    path = pred / "Task1_pen.txt"
    lines = path.read_text().splitlines()
    lines[1] = "img1 0.9 1 2 3 4 5 6 7"
    path.write_text("\n".join(lines) + "\n")
    res = run(cli, "detections", "--pred", str(pred), "--gt", str(gt))
    assert res.exit_code == 2
    assert f"{path}:2:" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_detections_nan_score(cli, dota_dirs):
    pred, gt = dota_dirs
    path = pred / "Task1_knife.txt"
    path.write_text("img1 nan 0 0 10 0 10 10 0 10\n")
    res = run(cli, "detections", "--pred", str(pred), "--gt", str(gt))
    assert res.exit_code == 2 and f"{path}:1:" in res.stderr


def test_detections_missing_dirs(cli, dota_dirs, tmp_path: Path):
    pred, gt = dota_dirs
    res = run(cli, "detections", "--pred", str(tmp_path / "none"), "--gt", str(gt))
    assert res.exit_code == 2 and res.stderr.startswith("error: ") and str(tmp_path / "none") in res.stderr
    res = run(cli, "detections", "--pred", str(pred), "--gt", str(tmp_path / "none"))
    assert res.exit_code == 2 and str(tmp_path / "none") in res.stderr


def test_detections_on_unknown_images_warn(cli, dota_dirs, tmp_path: Path):
    pred, gt = dota_dirs
    (gt / "img3.txt").unlink()  # img3 is no longer an evaluated image
    out = tmp_path / "d.json"
    res = run(cli, "detections", "--pred", str(pred), "--gt", str(gt), "--json", str(out))
    assert res.exit_code == 0, res.output
    assert "warning:" in res.stderr and "img3" in res.stderr
    data = json.loads(out.read_text())
    assert data["unmatched_images"] == ["img3"]
    assert data["classes"]["pen"]["fp"] == 0 and data["classes"]["pen"]["precision"] == 1.0
