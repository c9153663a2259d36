"""``stackgrasp predict scene``: the pipeline on one simulated frame with the committed models, and its errors.

One stacked pile of 3 objects is simulated once (about a second); the models are
``models/sim-detector.pt`` and ``models/cornell-rgd.pt`` (``models/sim-grasp.pt``, the default,
is trained on simulated crops in another part of the work).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from stackgrasp.cli import main
from stackgrasp.geometry import rbox_iou
from stackgrasp.pipeline import check_rigid
from stackgrasp.simulation.camera import CameraIntrinsics

REPO = Path(__file__).resolve().parents[1]
DETECTOR = REPO / "models" / "sim-detector.pt"
GRASP = REPO / "models" / "cornell-rgd.pt"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def frame(tmp_path_factory) -> dict:
    pytest.importorskip("pybullet")
    if not (DETECTOR.is_file() and GRASP.is_file()):
        pytest.skip("committed models not found")
    from stackgrasp.simulation.dataset import save_scene, simulate_scene

    root = tmp_path_factory.mktemp("scene")
    scene = simulate_scene(3, seed=1, kind="stacked", n_objects=3)
    save_scene(scene, root, save_float_depth=True)
    cam = scene.record["camera"]
    (root / "intr.json").write_text(json.dumps({k: cam["intrinsics"][k] for k in ("fx", "fy", "cx", "cy")}))
    np.savetxt(root / "pose.txt", np.array(cam["T_world_cam"]))
    return {"root": root, "scene": scene, "rgb": root / "images/00003.png", "depth": root / "depth/00003.png",
            "tiff": root / "depth/00003.tiff", "intr": root / "intr.json", "pose": root / "pose.txt"}


def run(*args, code: int = 0):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == code, (result.output, result.exception)
    return result


def fails(*args, match: str):
    result = run(*args, code=2)
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error: ") and match in lines[-1], result.output
    assert len([ln for ln in lines if ln.startswith("error")]) == 1
    return lines[-1]


def _base(frame: dict, out: Path, *extra) -> list:
    return ["predict", "scene", frame["rgb"], "--depth", frame["depth"], "--intrinsics", frame["intr"], "--out", out,
            "--detector-weights", DETECTOR, "--grasp-weights", GRASP, *extra]


def test_predict_scene_end_to_end(frame, tmp_path):
    out = tmp_path / "o.png"
    result = run(*_base(frame, out, "--pose", frame["pose"], "--collision-aware", "rank", "--json", tmp_path / "r.json"))
    assert "target:" in result.output and "ms: stage1" in result.output
    overlay = cv2.imread(str(out))
    assert overlay.shape == frame["scene"].rgb.shape
    d = json.loads((tmp_path / "r.json").read_text())
    assert set(d["timings_ms"]) == {"stage1", "crop", "stage2", "depth_3d", "total"}
    assert d["target"] == 0 and d["config"]["collision_aware"] == "rank"
    # the target is a truly unoccluded object of the pile
    top = [lab.rbox for lab in frame["scene"].labels if lab.top_layer and lab.rbox is not None]
    assert rbox_iou(np.array([d["target_box"]]), np.array(top)).max() > 0.5
    assert d["grasps"], d["counts"]
    intr = CameraIntrinsics.from_dict(frame["scene"].record["camera"]["intrinsics"])
    T_base_cam = np.loadtxt(frame["pose"])
    collided = [g["collision"] for g in d["grasps"]]
    assert collided == sorted(collided)  # rank: clear grasps first
    for g in d["grasps"]:
        T_cam, T_base = np.array(g["T_cam_grasp"]), np.array(g["T_base_grasp"])
        check_rigid(T_cam, "T_cam_grasp")
        np.testing.assert_allclose(intr.project(T_cam[:3, 3]), g["rect_px"][:2], atol=1e-6)
        np.testing.assert_allclose(T_base, T_base_cam @ T_cam, atol=1e-12)
        assert 0.0 < T_base[2, 3] < 0.2  # the TCP between the table (z = 0) and the pile's top
        np.testing.assert_allclose(T_base[:3, 2], [0, 0, -1], atol=1e-9)  # top-down approach
        assert 0 < g["opening_m"] <= 0.085
        c = np.array(g["rect_px"][:2])
        box = np.array(d["target_box"])
        assert np.linalg.norm(c - box[:2]) <= box[2] / 2 * 1.15 + 1e-6  # on the target
    # the float TIFF (metres) gives the same result as the 16-bit PNG (mm) up to the mm rounding
    tiff = tmp_path / "t.json"
    run("predict", "scene", frame["rgb"], "--depth", frame["tiff"], "--intrinsics", frame["intr"], "--pose", frame["pose"],
        "--out", tmp_path / "t.png", "--detector-weights", DETECTOR, "--grasp-weights", GRASP, "--json", tiff,
        "--collision-aware", "rank")
    dt = json.loads(tiff.read_text())
    assert dt["target_box"] == d["target_box"]
    assert abs(dt["grasps"][0]["depth_m"] - d["grasps"][0]["depth_m"]) < 0.002


def test_identity_pose_by_default_and_a_dataset_json_as_intrinsics(frame, tmp_path):
    ds_json = tmp_path / "dataset.json"
    ds_json.write_text(json.dumps({"camera": frame["scene"].record["camera"]}))
    run("predict", "scene", frame["rgb"], "--depth", frame["depth"], "--intrinsics", ds_json, "--out", tmp_path / "o.png",
        "--detector-weights", DETECTOR, "--grasp-weights", GRASP, "--depth-rule", "top")
    d = json.loads((tmp_path / "o.json").read_text())
    for g in d["grasps"]:
        np.testing.assert_allclose(g["T_base_grasp"], g["T_cam_grasp"])
        assert g["depth_rule"].startswith("top")


def test_bad_inputs_exit_2_with_one_line(frame, tmp_path):
    out = tmp_path / "o.png"
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.imread(str(frame["depth"]), cv2.IMREAD_UNCHANGED)[:-8])
    fails("predict", "scene", frame["rgb"], "--depth", small, "--intrinsics", frame["intr"], "--out", out,
          "--detector-weights", DETECTOR, "--grasp-weights", GRASP, match="depth is 416x408 px but the image")
    no_fx = tmp_path / "nofx.json"
    no_fx.write_text(json.dumps({"fy": 500.0, "cx": 200.0, "cy": 200.0}))
    fails("predict", "scene", frame["rgb"], "--depth", frame["depth"], "--intrinsics", no_fx, "--out", out,
          "--detector-weights", DETECTOR, "--grasp-weights", GRASP, match="missing fx")
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"fx": 500.0, "fy": 500.0, "cx": 200.0, "cy": 200.0, "width": 640}))
    fails(*_base(frame, out)[:6], wrong, *_base(frame, out)[7:], match="width 640 differs")
    for name, matrix, match in (("singular", np.diag([0.0, 0, 0, 1]), "singular"),
                                ("scaled", np.diag([1.0, 1, 2, 1]), "not orthonormal"),
                                ("short", np.eye(3), "4x4")):
        p = tmp_path / f"{name}.txt"
        np.savetxt(p, matrix)
        fails(*_base(frame, out, "--pose", p), match=match)
    fails(*_base(frame, out)[:-4], "--detector-weights", tmp_path / "none.pt", "--grasp-weights", GRASP,
          match="detector weights not found")
    fails(*_base(frame, out)[:-4], "--detector-weights", GRASP, "--grasp-weights", GRASP,
          match="a grasp-detector (stage 2) checkpoint given as the detector model (--detector-weights)")
    fails(*_base(frame, out)[:-4], "--detector-weights", DETECTOR, "--grasp-weights", DETECTOR,
          match="an object-detector (stage 1) checkpoint given as the grasp model (--grasp-weights)")
    junk = tmp_path / "junk.pt"
    torch.save({"kind": "something"}, junk)
    fails(*_base(frame, out)[:-4], "--detector-weights", DETECTOR, "--grasp-weights", junk, match="not a stackgrasp")
    assert not out.exists()


def test_missing_default_grasp_model_names_the_option(frame, tmp_path, monkeypatch):
    import stackgrasp.pipeline.models as models

    monkeypatch.setattr(models, "MODELS_DIR", tmp_path / "no-models")
    line = fails("predict", "scene", frame["rgb"], "--depth", frame["depth"], "--intrinsics", frame["intr"],
                 "--out", tmp_path / "o.png", "--detector-weights", DETECTOR, match="--grasp-weights")
    assert "sim-grasp.pt does not exist" in line
    fails("predict", "scene", frame["rgb"], "--depth", frame["depth"], "--intrinsics", frame["intr"],
          "--out", tmp_path / "o.png", match="pass --detector-weights")


def test_bench_pipeline_on_a_dataset_folder(frame, tmp_path):
    out = tmp_path / "b.json"
    result = run("bench", "pipeline", "--data", frame["root"], "--frames", "1", "--repeats", "2",
                 "--detector-weights", DETECTOR, "--grasp-weights", GRASP, "--json", out)
    assert "total / forwards" in result.output and "depth_3d" in result.output
    d = json.loads(out.read_text())
    assert d["frames"] == d["frames_with_target"] == 1 and d["repeats"] == 2
    steps = d["steps_ms"]
    assert set(steps) == {"stage1", "crop", "stage2", "depth_3d", "total"}
    assert d["total_over_forwards"] == pytest.approx(steps["total"] / (d["stage1_forward_ms"] + d["stage2_forward_ms"]))
    fails("bench", "pipeline", "--data", tmp_path / "nowhere", "--grasp-weights", GRASP, match="no scenes")
