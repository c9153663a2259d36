"""`stackgrasp bench grasp|grasp-train|detector`: the tables and JSON figures are consistent (never timed limits)."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from stackgrasp.cli import main
from stackgrasp.models.detection.yolo import build_yolo_model, count_parameters


@pytest.fixture
def in_tmp(tmp_path, monkeypatch, one_torch_thread):
    monkeypatch.chdir(tmp_path)  # no models/*.pt default checkpoints here
    return tmp_path


def check_rows(rows: list[dict]) -> None:
    for r in rows:
        parts = r["preprocess_ms"] + r["forward_ms"] + r["decode_nms_ms"]
        assert r["total_ms"] == pytest.approx(parts)
        assert r["total_over_forward"] == pytest.approx(r["total_ms"] / r["forward_ms"]) and r["total_over_forward"] > 1
        assert r["total_over_backbone"] == pytest.approx(r["total_ms"] / r["backbone_forward_ms"])
        assert 0 < r["backbone_forward_ms"] and r["parameters"] > 0


def test_bench_detector_json_and_table(in_tmp):
    res = CliRunner().invoke(main, ["bench", "detector", "--model", "r-yolov3-tiny", "--repeats", "1",
                                    "--size", "120x160", "--json", "d.json"])
    assert res.exit_code == 0, res.output
    assert "r-yolov3-tiny" in res.output and "total/forward" in res.output
    out = json.loads((in_tmp / "d.json").read_text())
    assert [r["name"] for r in out["models"]] == ["r-yolov3-tiny"] and out["image"] == "random 120x160 frame"
    expected = count_parameters(build_yolo_model("r-yolov3-tiny", num_classes=10))
    assert out["models"][0]["input_size"] == 416 and out["models"][0]["parameters"] == expected
    check_rows(out["models"])


@pytest.mark.parametrize("size", ["640", "ax480", "0x640"])
def test_bench_detector_bad_size_is_named(in_tmp, size):
    res = CliRunner().invoke(main, ["bench", "detector", "--model", "r-yolov3-tiny", "--size", size])
    assert res.exit_code == 2 and "--size" in res.output and "HxW" in res.output


def test_bench_detector_unknown_model_is_a_clear_error(in_tmp):
    res = CliRunner().invoke(main, ["bench", "detector", "--model", "r-yolov9", "--repeats", "1"])
    assert res.exit_code != 0 and "r-yolov9" in res.output and "r-yolov3-tiny" in res.output
    assert "Traceback" not in res.output


def test_bench_grasp_json(in_tmp):
    res = CliRunner().invoke(main, ["bench", "grasp", "--model", "g-resnet18", "--repeats", "1", "--json", "g.json"])
    assert res.exit_code == 0, res.output
    out = json.loads((in_tmp / "g.json").read_text())
    assert [r["name"] for r in out["models"]] == ["g-resnet18"]
    check_rows(out["models"])


def test_bench_detector_unreadable_image_is_named(in_tmp):
    (in_tmp / "scene.png").write_bytes(b"not a png")
    res = CliRunner().invoke(main, ["bench", "detector", "--model", "r-yolov3-tiny", "--repeats", "1", "--image", "scene.png"])
    assert res.exit_code != 0 and "scene.png" in res.output and "not a readable image" in res.output
    assert "Traceback" not in res.output


def test_bench_grasp_train_json(in_tmp):
    import torch

    from stackgrasp.engine.trainer import native_bf16
    from stackgrasp.models.grasp.detector import build_grasp_model, checkpoint_payload

    model = build_grasp_model("g-resnet18", input_size=64, head_channels=16, feature_stride=16)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    torch.save(checkpoint_payload(model), in_tmp / "tiny.pt")
    res = CliRunner().invoke(main, ["bench", "grasp-train", "--weights", "tiny.pt", "--batch-size", "2",
                                    "--repeats", "1", "--json", "t.json"])
    assert res.exit_code == 0, res.output
    assert "time / fp32" in res.output and "native bf16 on this CPU" in res.output
    out = json.loads((in_tmp / "t.json").read_text())
    assert out["native_bf16"] == native_bf16(torch.device("cpu"))
    assert [(r["name"], r["amp"], r["batch_size"]) for r in out["steps"]] == [("tiny.pt", "off", 2), ("tiny.pt", "bf16", 2)]
    for r in out["steps"]:
        assert r["step_ms"] > 0 and r["images_per_second"] == pytest.approx(2 / (r["step_ms"] / 1e3))

    from stackgrasp.benchmarks.grasp import measure_train_step

    measure_train_step(model, "tiny", batch_size=1, amp_modes=("off",), repeats=1)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # steps train a copy
    with pytest.raises(ValueError, match="off or bf16"):
        measure_train_step(model, "tiny", amp_modes=("fp16",))


def test_bench_grasp_train_bad_input_is_named(in_tmp):
    res = CliRunner().invoke(main, ["bench", "grasp-train", "--weights", "missing.pt", "--repeats", "1"])
    assert res.exit_code != 0 and "missing.pt" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(main, ["bench", "grasp-train", "--model", "g-resnet18", "--batch-size", "0"])
    assert res.exit_code == 2 and "--batch-size" in res.output
