"""Tests of stackgrasp.data.formats: real reference files, round trips, malformed inputs."""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stackgrasp.data import formats as F
from stackgrasp.errors import FormatError
from stackgrasp.geometry import angle_diff, normalize_grasp, normalize_obox, rbox_to_corners

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RAW = DATA / "cornell-raw-fixtures"
RGD = DATA / "cornell-rgd-224"

HYPO = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"reference data not found at {path} (expected ../shared/data beside the repository)")
    return path


def assert_grasps_close(got: np.ndarray, want: np.ndarray, tol: float = 1e-6) -> None:
    """Grasps equal within tol after normalisation, theta compared modulo 180."""
    want = normalize_grasp(np.asarray(want, dtype=np.float64))
    assert got.shape == want.shape
    np.testing.assert_allclose(got[:, :4], want[:, :4], atol=tol, rtol=0)
    assert np.all(angle_diff(got[:, 4], want[:, 4]) < tol)
    assert np.all((got[:, 4] >= 0) & (got[:, 4] < 180))


# --------------------------------------------------------------------------------------
# Cornell: real files


def test_cornell_raw_fixtures_nan_rectangles_skipped(caplog: pytest.LogCaptureFixture) -> None:
    need(RAW)
    # pcd0132cpos.txt: 20 lines = 5 rectangles; the 3rd (lines 9-12) and 4th (13-16) have NaN corners.
    with caplog.at_level(logging.INFO, logger="stackgrasp.data.formats"):
        r = F.read_cornell_rects(RAW / "pcd0132cpos.txt")
    assert (len(r), r.skipped) == (3, 2)
    assert r.rects.shape == (3, 5) and r.corners.shape == (3, 4, 2)
    assert r.rects.dtype == np.float64 and r.corners.dtype == np.float64
    assert "pcd0132cpos.txt" in caplog.text and "2 rectangle" in caplog.text
    # first rectangle: (283, 286.999) (284, 315) (313, 314) (312, 285.999)
    np.testing.assert_array_equal(r.corners[0], [[283, 286.999], [284, 315], [313, 314], [312, 285.999]])
    cx, cy, w, h, theta = r.rects[0]
    assert cx == pytest.approx(298.0, abs=1e-9)
    assert cy == pytest.approx((286.999 + 315 + 314 + 285.999) / 4, abs=1e-9)
    assert w == pytest.approx(math.hypot(1, 28.001), abs=1e-9)  # p0->p1: the opening
    assert h == pytest.approx(math.hypot(29, 1), abs=1e-9)  # p1->p2: the jaw size
    # p0->p1 = (+1, +28.001) with y down: on screen it points down, i.e. -87.95 deg -> 92.05
    assert theta == pytest.approx(180 - math.degrees(math.atan2(28.001, 1)), abs=1e-9)
    np.testing.assert_array_equal(r.corners[2, 0], [233, 289.772])  # the 5th rectangle of the file

    # pcd0165cpos.txt: 12 lines = 3 rectangles, the 3rd has NaN corners; no final newline.
    r = F.read_cornell_rects(RAW / "pcd0165cpos.txt")
    assert (len(r), r.skipped) == (2, 1)
    np.testing.assert_array_equal(r.corners[1, 3], [302, 270.267])
    assert r.path.endswith("pcd0165cpos.txt")


def test_cornell_rgd_224_all_labels() -> None:
    samples = F.find_cornell_samples(need(RGD))
    assert len(samples) == 530
    assert [s.id for s in samples] == sorted(s.id for s in samples)
    assert samples[0].id == "pcd0103"
    assert all(s.image is not None and s.depth is None and s.cneg is None for s in samples)
    total = 0
    for s in samples:
        r = F.read_cornell_rects(s.cpos)
        assert r.skipped == 0 and len(r) > 0
        assert np.all(np.isfinite(r.rects)) and np.all(r.rects[:, 2:4] > 0)
        assert np.all((r.rects[:, 4] >= 0) & (r.rects[:, 4] < 180))
        # angles came quantised to 10 deg before one rotation per image: differences stay multiples of 10
        d = np.mod(r.rects[:, 4] - r.rects[0, 4], 10.0)
        assert np.all(np.minimum(d, 10.0 - d) < 0.05), s.id
        total += len(r)
    assert total == 11992 // 4  # the 530 files hold 11992 non-blank lines


def test_cornell_rgd_224_images() -> None:
    samples = F.find_cornell_samples(need(RGD))
    for s in samples:
        image = F.read_cornell_image(s.image)
        assert image.shape == (224, 224, 3) and image.dtype == np.uint8


def test_cornell_raw_image_is_rgb() -> None:
    from PIL import Image

    path = need(RAW) / "pcd0100r.png"
    image = F.read_cornell_image(path)
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8
    with Image.open(path) as pil:
        np.testing.assert_array_equal(image, np.asarray(pil.convert("RGB")))


def test_cornell_depth_tiff() -> None:
    depth = F.read_cornell_depth(need(RAW) / "pcd0100d.tiff")
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    valid = depth[np.isfinite(depth) & (depth > 0)]
    assert valid.size > 0.9 * depth.size and 0.01 < valid.min() and valid.max() < 5.0  # metres


def test_image_readers_check_kind(tmp_path: Path) -> None:
    need(RAW)
    with pytest.raises(FormatError, match=r"pcd0100d\.tiff: expected an 8-bit 3-channel"):
        F.read_cornell_image(RAW / "pcd0100d.tiff")
    with pytest.raises(FormatError, match=r"pcd0100r\.png: expected a one-channel floating-point"):
        F.read_cornell_depth(RAW / "pcd0100r.png")
    bad = tmp_path / "garbage.png"
    bad.write_bytes(b"\x89PNG not really" * 10)
    for reader in (F.read_cornell_image, F.read_cornell_depth, F.read_depth_png):
        with pytest.raises(FormatError, match="garbage.png: not a readable image"):
            reader(bad)
        with pytest.raises(F.MissingDataFileError, match="nothere.png: no such file"):
            reader(tmp_path / "nothere.png")


def test_depth_png_round_trip(tmp_path: Path) -> None:
    depth = np.array([[0.0, 0.5005, np.nan], [1.234, 65.535, 0.001]], dtype=np.float32)
    F.write_depth_png(tmp_path / "d.png", depth)
    back = F.read_depth_png(tmp_path / "d.png")
    assert back.dtype == np.float32 and back.shape == (2, 3)
    np.testing.assert_allclose(back, np.nan_to_num(depth), atol=5e-4 + 1e-6)
    with pytest.raises(ValueError, match="16-bit"):
        F.write_depth_png(tmp_path / "d.png", np.full((2, 2), 70.0))


# --------------------------------------------------------------------------------------
# Cornell: synthetic files


def test_cornell_tolerates_whitespace_crlf_blank_lines_bom(tmp_path: Path) -> None:
    text = "\ufeff10 20 \r\n\t30\t20\r\n\r\n30 25  \r\n10 25\r\n\r\n\r\n"
    path = tmp_path / "pcd0001cpos.txt"
    path.write_bytes(text.encode("utf-8"))
    r = F.read_cornell_rects(path)
    assert (len(r), r.skipped) == (1, 0)
    np.testing.assert_allclose(r.rects[0], [20, 22.5, 20, 5, 0], atol=1e-12)


@pytest.mark.parametrize("text", ["", "\n\n  \n", "\r\n"])
def test_cornell_empty_file_is_zero_rectangles(tmp_path: Path, text: str) -> None:
    path = tmp_path / "pcd0002cpos.txt"
    path.write_text(text)
    r = F.read_cornell_rects(path)
    assert len(r) == 0 and r.skipped == 0
    assert r.rects.shape == (0, 5) and r.corners.shape == (0, 4, 2)


def test_cornell_single_nan_coordinate_skips_rectangle(tmp_path: Path) -> None:
    path = tmp_path / "c.txt"
    path.write_text("0 0\n10 0\n10 5\n0 5\n1 1\nnan 2\n3 3\n4 4\n")
    r = F.read_cornell_rects(path)
    assert (len(r), r.skipped) == (1, 0 + 1)


grasp_rows = st.tuples(
    st.floats(-500, 1500), st.floats(-500, 1500), st.floats(0.5, 400), st.floats(0.5, 400), st.floats(-720, 720)
)


@HYPO
@given(st.lists(grasp_rows, max_size=8))
def test_cornell_round_trip(tmp_path: Path, rows: list[tuple[float, ...]]) -> None:
    grasps = np.array(rows, dtype=np.float64).reshape(-1, 5)
    path = tmp_path / "pcd0003cpos.txt"
    F.write_cornell_rects(path, grasps)
    r = F.read_cornell_rects(path)
    assert r.skipped == 0
    assert_grasps_close(r.rects, grasps)
    F.write_cornell_rects(path, r.corners)  # corners go through exactly
    np.testing.assert_array_equal(F.read_cornell_rects(path).corners, r.corners)


def test_cornell_writer_rejects_bad_input_and_is_atomic(tmp_path: Path) -> None:
    path = tmp_path / "pcd0004cpos.txt"
    F.write_cornell_rects(path, np.array([[10.0, 10, 4, 2, 30]]))
    before = path.read_bytes()
    with pytest.raises(ValueError, match="shape"):
        F.write_cornell_rects(path, np.zeros((2, 4)))
    with pytest.raises(ValueError, match="non-finite"):
        F.write_cornell_rects(path, np.array([[10.0, np.nan, 4, 2, 30]]))
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["pcd0004cpos.txt"]  # no temporary file left
    F.write_cornell_rects(tmp_path / "new" / "sub" / "x.txt", np.zeros((0, 5)))
    assert (tmp_path / "new" / "sub" / "x.txt").read_text() == ""


def test_find_cornell_samples_layouts(tmp_path: Path) -> None:
    for folder, sample in [("02", "pcd0205"), ("01", "pcd0100"), ("01", "pcd0101")]:
        (tmp_path / folder).mkdir(exist_ok=True)
        (tmp_path / folder / f"{sample}cpos.txt").write_text("")
    (tmp_path / "01" / "pcd0100r.png").write_bytes(b"")
    (tmp_path / "01" / "pcd0100d.tiff").write_bytes(b"")
    (tmp_path / "01" / "pcd0100cneg.txt").write_text("")
    (tmp_path / "01" / "._pcd0100cpos.txt").write_text("")  # macOS metadata file, ignored
    samples = F.find_cornell_samples(tmp_path)
    assert [s.id for s in samples] == ["pcd0100", "pcd0101", "pcd0205"]
    s = samples[0]
    assert (s.image, s.depth, s.cneg) == (
        tmp_path / "01" / "pcd0100r.png", tmp_path / "01" / "pcd0100d.tiff", tmp_path / "01" / "pcd0100cneg.txt"
    )
    assert samples[1].image is None and samples[2].cpos == tmp_path / "02" / "pcd0205cpos.txt"

    (tmp_path / "02" / "pcd0100cpos.txt").write_text("")
    with pytest.raises(FormatError, match="pcd0100.*also found"):
        F.find_cornell_samples(tmp_path)
    with pytest.raises(FormatError, match="missing_dir: no such directory"):
        F.find_cornell_samples(tmp_path / "missing_dir")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError, match=r"empty: no Cornell grasp files \(\*cpos.txt\)"):
        F.find_cornell_samples(tmp_path / "empty")
    with pytest.raises(FormatError, match="is not a directory"):
        F.find_cornell_samples(tmp_path / "01" / "pcd0100cneg.txt")


# --------------------------------------------------------------------------------------
# Jacquard


def test_jacquard_angle_sign_and_fields(tmp_path: Path) -> None:
    path = tmp_path / "0_abc_grasps.txt"
    path.write_text("100;50;30;40;10\n 7.5 ; 8 ; -90 ; 12 ; 3 \r\n\n")
    g = F.read_jacquard_grasps(path)
    np.testing.assert_allclose(g, [[100, 50, 40, 10, 150], [7.5, 8, 12, 3, 90]], atol=1e-12)
    # Jacquard theta=30 is a math angle in the y-down image: direction (cos 30, sin 30), clockwise on screen
    c = rbox_to_corners(g[:1])[0]
    d = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
    assert abs(abs(d @ [math.cos(math.radians(30)), math.sin(math.radians(30))]) - 1) < 1e-12
    assert np.linalg.norm(c[1] - c[0]) == pytest.approx(40)  # w is the opening, along theta


@HYPO
@given(st.lists(grasp_rows, max_size=8))
def test_jacquard_round_trip(tmp_path: Path, rows: list[tuple[float, ...]]) -> None:
    grasps = np.array(rows, dtype=np.float64).reshape(-1, 5)
    path = tmp_path / "j.txt"
    F.write_jacquard_grasps(path, grasps)
    for line in path.read_text().splitlines():
        assert -90 <= float(line.split(";")[2]) <= 90
    assert_grasps_close(F.read_jacquard_grasps(path), grasps)


# --------------------------------------------------------------------------------------
# DOTA labels


def test_dota_labels_read(tmp_path: Path) -> None:
    path = tmp_path / "P0001.txt"
    path.write_text(
        "imagesource:GoogleEarth\ngsd:0.146\n"
        "10 10 50 10 50 30 10 30 pen 0\n"
        "\n"
        "0 0 0 -20 4 -20 4 0 wrench 1\n"
        "0 0 10 0 10 10 0 10 tape\n"
        "0 0 4 0 4 20 0 20 pen 1\n"
    )
    lab = F.read_dota_labels(path)
    assert lab.header == {"imagesource": "GoogleEarth", "gsd": "0.146"}
    assert lab.classes == ["pen", "wrench", "tape", "pen"]
    assert lab.difficult.tolist() == [False, True, False, True] and lab.difficult.dtype == bool
    assert lab.corners.shape == (4, 4, 2) and len(lab) == 4
    np.testing.assert_allclose(lab.rboxes[0], [30, 20, 40, 20, 0], atol=1e-12)
    # first edge (0,0)->(0,-20) is the long side and points up on screen: 90 deg
    np.testing.assert_allclose(lab.rboxes[1], [2, -10, 20, 4, 90], atol=1e-12)
    # first edge (0,0)->(10,0) of a square: 0 deg, no swap
    np.testing.assert_allclose(lab.rboxes[2], [5, 5, 10, 10, 0], atol=1e-12)
    # first edge is the short one (4 px at 0 deg): swapped to w=20, h=4 along 90 deg
    np.testing.assert_allclose(lab.rboxes[3], [2, 10, 20, 4, 90], atol=1e-12)
    assert np.all(lab.rboxes[:, 2] >= lab.rboxes[:, 3])


def test_dota_empty_and_header_only(tmp_path: Path) -> None:
    path = tmp_path / "e.txt"
    path.write_text("imagesource:sim\n")
    lab = F.read_dota_labels(path)
    assert len(lab) == 0 and lab.corners.shape == (0, 4, 2) and lab.rboxes.shape == (0, 5)
    assert lab.difficult.shape == (0,) and lab.header == {"imagesource": "sim"}


class_names = st.from_regex(r"[A-Za-z][A-Za-z0-9_-]{0,12}", fullmatch=True)
obox_rows = st.tuples(
    st.floats(-200, 1200), st.floats(-200, 1200), st.floats(1, 300), st.floats(1, 300), st.floats(-360, 360)
).filter(lambda r: abs(r[2] - r[3]) > 1e-3)


@HYPO
@given(
    st.lists(st.tuples(obox_rows, class_names, st.booleans()), max_size=8),
    st.dictionaries(
        st.from_regex(r"[A-Za-z][A-Za-z0-9_]{0,8}", fullmatch=True),
        st.from_regex(r"([!-~]([ -~]*[!-~])?)?", fullmatch=True),
        max_size=3,
    ),
)
def test_dota_labels_round_trip(tmp_path: Path, objects: list, header: dict[str, str]) -> None:
    boxes = np.array([o[0] for o in objects], dtype=np.float64).reshape(-1, 5)
    classes = [o[1] for o in objects]
    difficult = np.array([o[2] for o in objects], dtype=bool)
    path = tmp_path / "P0002.txt"
    F.write_dota_labels(path, boxes, classes, difficult, header=header)
    lab = F.read_dota_labels(path)
    want = normalize_obox(boxes)
    np.testing.assert_allclose(lab.rboxes[:, :4], want[:, :4], atol=1e-6, rtol=0)
    assert np.all(angle_diff(lab.rboxes[:, 4], want[:, 4]) < 1e-6)
    assert lab.classes == classes and lab.difficult.tolist() == difficult.tolist()
    assert lab.header == header
    F.write_dota_labels(path, lab.corners, lab.classes, lab.difficult.astype(int), header=lab.header)
    again = F.read_dota_labels(path)
    np.testing.assert_array_equal(again.corners, lab.corners)


def test_dota_writer_rejects_bad_arguments(tmp_path: Path) -> None:
    box = np.array([[10.0, 10, 8, 4, 0]])
    for classes, difficult, match in [
        (["a", "b"], None, "expected 1 names"),
        (["two words"], None, "whitespace"),
        (["3"], None, "must not be a number"),
        (["pen"], [2], "0 or 1"),
        (["pen"], [0, 1], "shape"),
    ]:
        with pytest.raises(ValueError, match=match):
            F.write_dota_labels(tmp_path / "x.txt", box, classes, difficult)
    with pytest.raises(ValueError, match="one line"):
        F.write_dota_labels(tmp_path / "x.txt", box, ["pen"], header={"gsd": "a\nb"})
    assert not (tmp_path / "x.txt").exists()


def test_dota_label_dir(tmp_path: Path) -> None:
    F.write_dota_labels(tmp_path / "b.txt", np.array([[10.0, 10, 8, 4, 0]]), ["pen"])
    F.write_dota_labels(tmp_path / "a.txt", np.zeros((0, 5)), [])
    (tmp_path / "notes.md").write_text("ignored")
    labels = F.read_dota_label_dir(tmp_path)
    assert list(labels) == ["a", "b"] and len(labels["a"]) == 0 and labels["b"].classes == ["pen"]
    (tmp_path / "c.txt").write_text("1 2 3 4 5 6 7 8 pen 0\n1 2 3\n")
    with pytest.raises(FormatError, match=r"c\.txt:2:"):
        F.read_dota_label_dir(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError, match="empty: no DOTA label files"):
        F.read_dota_label_dir(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="nope: no such directory"):
        F.read_dota_label_dir(tmp_path / "nope")


# --------------------------------------------------------------------------------------
# DOTA task-1 results


image_ids = st.from_regex(r"[A-Za-z0-9_.-]{1,12}", fullmatch=True)


@HYPO
@given(
    st.dictionaries(
        class_names,
        st.lists(st.tuples(image_ids, st.floats(-1e3, 1e3), obox_rows), max_size=6),
        max_size=4,
    )
)
def test_dota_task1_round_trip(tmp_path: Path, per_class: dict) -> None:
    out = tmp_path / "task1"
    dets = {
        name: F.DotaDetections.from_boxes(
            [r[0] for r in rows], [r[1] for r in rows], np.array([r[2] for r in rows]).reshape(-1, 5)
        )
        for name, rows in per_class.items()
    }
    F.write_dota_task1_dir(out, dets, classes=["zz-always"])
    back = F.read_dota_task1_dir(out)
    assert list(back) == sorted({*per_class, "zz-always"})
    assert len(back["zz-always"]) == 0 or "zz-always" in per_class
    for name, det in dets.items():
        got = back[name]
        assert got.image_ids == det.image_ids  # file order kept
        np.testing.assert_array_equal(got.scores, det.scores)
        np.testing.assert_array_equal(got.corners, det.corners)
        np.testing.assert_allclose(got.rboxes, det.rboxes, atol=1e-9)


def test_dota_task1_dir_replaces_stale_files(tmp_path: Path) -> None:
    one = F.DotaDetections.from_boxes(["P1"], [0.9], np.array([[10.0, 10, 8, 4, 30]]))
    F.write_dota_task1_dir(tmp_path, {"old": one, "pen": one})
    (tmp_path / "readme.txt").write_text("kept")
    F.write_dota_task1_dir(tmp_path, {"pen": one})
    assert sorted(os.listdir(tmp_path)) == ["Task1_pen.txt", "readme.txt"]
    F.write_dota_task1(tmp_path / "Task1_x.txt", ["0001"], [1.5], one.corners)
    assert F.read_dota_task1(tmp_path / "Task1_x.txt").image_ids == ["0001"]
    with pytest.raises(ValueError, match="non-finite"):
        F.DotaDetections.from_boxes(["P1"], [math.inf], one.corners)
    with pytest.raises(ValueError, match="lengths differ"):
        F.DotaDetections.from_boxes(["P1", "P2"], [0.1], one.corners)
    (tmp_path / "none").mkdir()
    with pytest.raises(FormatError, match=r"none: no DOTA task-1 result files"):
        F.read_dota_task1_dir(tmp_path / "none")


# --------------------------------------------------------------------------------------
# grasp predictions


@HYPO
@given(st.lists(st.tuples(grasp_rows, st.floats(-10, 10)), max_size=8))
def test_grasp_predictions_round_trip(tmp_path: Path, rows: list) -> None:
    grasps = np.array([r[0] for r in rows], dtype=np.float64).reshape(-1, 5)
    scores = np.array([r[1] for r in rows], dtype=np.float64)
    path = tmp_path / "pcd0100.txt"
    F.write_grasp_predictions(path, grasps, scores)
    back = F.read_grasp_predictions(path)
    assert back.shape == (len(rows), 6) and back.dtype == np.float64
    np.testing.assert_array_equal(back[:, 5], scores)  # file order, not sorted
    np.testing.assert_array_equal(back[:, :4], grasps[:, :4])
    assert_grasps_close(back[:, :5], grasps, tol=1e-9)


def test_grasp_predictions_accept_tensors_and_dir(tmp_path: Path) -> None:
    import torch

    g = torch.tensor([[1.0, 2, 3, 4, 190], [5, 6, 7, 8, 0]], requires_grad=True)
    F.write_grasp_predictions(tmp_path / "b.txt", g * 1, torch.tensor([0.2, 0.9]))
    F.write_grasp_predictions(tmp_path / "a.txt", np.zeros((0, 5)), np.zeros(0))
    preds = F.read_grasp_prediction_dir(tmp_path)
    assert list(preds) == ["a", "b"] and preds["a"].shape == (0, 6)
    np.testing.assert_allclose(preds["b"], [[1, 2, 3, 4, 10, 0.2], [5, 6, 7, 8, 0, 0.9]], atol=1e-6)
    with pytest.raises(ValueError, match="expected 2 values"):
        F.write_grasp_predictions(tmp_path / "c.txt", g, [0.5])
    with pytest.raises(ValueError, match=">= 0"):
        F.write_grasp_predictions(tmp_path / "c.txt", [[1, 2, -3, 4, 0]], [0.5])


# --------------------------------------------------------------------------------------
# malformed inputs, for every text parser

CORNELL = F.read_cornell_rects
JACQUARD = F.read_jacquard_grasps
DOTA = F.read_dota_labels
TASK1 = F.read_dota_task1
PRED = F.read_grasp_predictions
RECT = "1 2\n3 4\n5 6\n7 8\n"
OBJ = "1 2 3 4 5 6 7 8 pen 0\n"
DET = "P0001 0.9 1 2 3 4 5 6 7 8\n"
PRE = "10 20 30 8 45 0.75\n"

MALFORMED = [
    # reader, content, line, message fragment
    (CORNELL, RECT + "1 2\nabc 5\n5 6\n7 8\n", 6, "corner x must be a number, got 'abc'"),
    (CORNELL, "1 2 3\n3 4\n5 6\n7 8\n", 1, "expected two numbers 'x y'"),
    (CORNELL, "1 2\n3\n5 6\n7 8\n", 2, "got 1 fields"),
    (CORNELL, "1 2\n3 inf\n5 6\n7 8\n", 2, "corner y must be a finite number, got 'inf'"),
    (CORNELL, "1 2\n3 4\n5 6\n7 1e999\n", 4, "overflows to infinity"),
    (CORNELL, "1 2\n3 4\n5 6\n7 0x10\n", 4, "must be a number"),
    (CORNELL, RECT + "\n9 10 \n11 12\n", 6, "not a multiple of 4"),
    (CORNELL, "1 2\n3 4\n5 6\n", 1, "has 3 of its 4 corners"),
    (CORNELL, RECT + "x\n", 5, "expected two numbers"),
    (JACQUARD, "1;2;3;4;5\n1;2;x;4;5\n", 2, "theta must be a number, got 'x'"),
    (JACQUARD, "1;2;3;4\n", 1, "expected 5 fields 'x;y;theta;w;h'"),
    (JACQUARD, "1;2;3;4;5;6\n", 1, "got 6"),
    (JACQUARD, "1 2 3 4 5\n", 1, "got 1"),
    (JACQUARD, "\n\n1;2;-inf;4;5\n", 3, "finite"),
    (JACQUARD, "1;2;nan;4;5\n", 1, "finite"),
    (JACQUARD, "1;2;3;-4;5\n", 1, ">= 0"),
    (JACQUARD, "1;2;3;;5\n", 1, "opening w must be a number, got ''"),
    (DOTA, "gsd:0.1\n1 2 3 4 5 6 7 8\n", 2, "no class name"),
    (DOTA, OBJ + "1 2 3 4 5 6 7 8 0\n", 2, "class name missing"),
    (DOTA, OBJ + "1 2 3 4 5 6 7 8 1 0\n", 2, "got the number '1'"),
    (DOTA, "1 2 3 4 5 6 7 8 pen 2\n", 1, "difficult must be 0 or 1, got '2'"),
    (DOTA, "1 2 3 4 5 6 7 8 pen yes\n", 1, "difficult must be 0 or 1"),
    (DOTA, "1 2 3 4 5 6 7 8 pen 0 extra\n", 1, "got 11 fields"),
    (DOTA, "1 2 a 4 5 6 7 8 pen 0\n", 1, "x2 must be a number, got 'a'"),
    (DOTA, "1 2 3 4 5 6 7 inf pen 0\n", 1, "y4 must be a finite number"),
    (DOTA, OBJ + "gsd:0.5\n", 2, "header lines must come first"),
    (DOTA, "gsd:0.5\ngsd:0.6\n", 2, "given twice"),
    (DOTA, "1 2 3 4 5 6 7 pen 0\n", 1, "y4 must be a number, got 'pen'"),
    (TASK1, DET + "P0001 0.9 1 2 3 4 5 6 7\n", 2, "expected 10 fields 'image_id score"),
    (TASK1, "P0001 high 1 2 3 4 5 6 7 8\n", 1, "score must be a number, got 'high'"),
    (TASK1, "P0001 inf 1 2 3 4 5 6 7 8\n", 1, "score must be a finite number"),
    (TASK1, "P0001 nan 1 2 3 4 5 6 7 8\n", 1, "score must be a finite number"),
    (TASK1, DET + DET + "P0001 0.5 1 2 3 4 5 6 7 z\n", 3, "y4 must be a number"),
    (PRED, PRE + "10 20 30 8 45\n", 2, "expected 6 numbers 'cx cy w h theta score', got 5"),
    (PRED, "10 20 30 8 45 0.7 1\n", 1, "got 7"),
    (PRED, "10 20 30 8 nan 0.7\n", 1, "theta must be a finite number"),
    (PRED, "10 20 30 8 45 inf\n", 1, "score must be a finite number"),
    (PRED, "10 20 -30 8 45 0.7\n", 1, ">= 0"),
    (PRED, "10 twenty 30 8 45 0.7\n", 1, "cy must be a number"),
]


@pytest.mark.parametrize(("reader", "content", "line", "fragment"), MALFORMED)
def test_malformed_inputs(tmp_path: Path, reader, content: str, line: int, fragment: str) -> None:
    path = tmp_path / "bad_file.txt"
    path.write_text(content)
    with pytest.raises(FormatError) as info:
        reader(path)
    assert info.value.line == line
    assert f"bad_file.txt:{line}: " in str(info.value)
    assert fragment in str(info.value)


READERS = [CORNELL, JACQUARD, DOTA, TASK1, PRED]


@pytest.mark.parametrize("reader", READERS)
def test_missing_file_binary_and_directory(tmp_path: Path, reader) -> None:
    with pytest.raises(FormatError, match=r"gone\.txt: no such file") as info:
        reader(tmp_path / "gone.txt")
    assert isinstance(info.value, FileNotFoundError)

    nul = tmp_path / "nul.txt"
    nul.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR")
    with pytest.raises(FormatError, match=r"nul\.txt:3: binary data"):
        reader(nul)

    latin = tmp_path / "latin.txt"
    latin.write_bytes(b"1 2\n3 4\n\xe9\xff\xfe 5\n")
    with pytest.raises(FormatError, match=r"latin\.txt:3: not UTF-8 text"):
        reader(latin)

    rng = np.random.default_rng(0)
    noise = tmp_path / "noise.txt"
    noise.write_bytes(rng.integers(1, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(FormatError, match=r"noise\.txt"):
        reader(noise)

    with pytest.raises(FormatError, match="is a directory"):
        reader(tmp_path)
