"""ONNX export of both stages' networks and the ONNX Runtime backend (models.onnx, load_pipeline(backend=...))."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stackgrasp.errors import StackgraspError
from stackgrasp.models import onnx as sg_onnx

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")


def _detector():
    from stackgrasp.models.detection.yolo import build_yolo_model

    torch.manual_seed(0)
    return build_yolo_model("r-yolov3-tiny", num_classes=3, width=0.25, input_size=128).eval()


def _grasp(**kw):
    from stackgrasp.models.grasp.detector import build_grasp_model

    torch.manual_seed(0)
    return build_grasp_model("g-resnet18", input_size=64, head_channels=16, feature_stride=16, **kw).eval()


@pytest.mark.parametrize("make", [_detector, _grasp])
def test_export_matches_pytorch_for_any_batch_and_keeps_the_model_as_it_was(make, tmp_path):
    model = make()
    size = model.config.input_size
    x = torch.rand(3, model.config.in_channels if hasattr(model.config, "in_channels") else 3, size, size)
    with torch.no_grad():
        ref = model.raw_forward(x)
    info = sg_onnx.export_onnx(model, tmp_path / "m.onnx", "abc123")
    assert not model.training and next(model.parameters()).dtype == torch.float32  # eval mode kept (the exporter flips it)
    assert (info.input_size, info.opset, info.weights_sha256) == (size, sg_onnx.DEFAULT_OPSET, "abc123")
    assert sg_onnx.onnx_info(tmp_path / "m.onnx") == info
    ort_model = sg_onnx.use_onnxruntime(make(), tmp_path / "m.onnx", "abc123")
    with torch.no_grad():
        got = ort_model.raw_forward(x)  # batch 3 through a file exported at batch 1
        ref_l = ref if isinstance(ref, list) else [ref]
        got_l = got if isinstance(got, list) else [got]
        assert type(got) is type(ref) and len(got_l) == len(ref_l) == info.outputs
        for a, b in zip(ref_l, got_l):
            assert a.shape == b.shape
            assert float((a - b).abs().max()) < 1e-3
        # decoding runs on the ONNX outputs unchanged: the same detections
        a, b = model(x[:1])[0], ort_model(x[:1])[0]
        for k in a:
            assert torch.allclose(a[k].float(), b[k].float(), atol=1e-3), k


def test_a_file_for_another_model_or_checkpoint_is_refused(tmp_path):
    det, grasp = _detector(), _grasp()
    sg_onnx.export_onnx(det, tmp_path / "det.onnx", "aaaa")
    with pytest.raises(StackgraspError, match="exported from a stackgrasp.object_detector"):
        sg_onnx.use_onnxruntime(grasp, tmp_path / "det.onnx")
    with pytest.raises(StackgraspError, match="another checkpoint"):
        sg_onnx.use_onnxruntime(_detector(), tmp_path / "det.onnx", "bbbb")
    other_size = _grasp()
    other_size.config.input_size = 96
    sg_onnx.export_onnx(grasp, tmp_path / "grasp.onnx")
    with pytest.raises(StackgraspError, match="at 64 px"):
        sg_onnx.use_onnxruntime(other_size, tmp_path / "grasp.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not onnx")
    with pytest.raises(StackgraspError, match="not a readable ONNX file"):
        sg_onnx.onnx_info(tmp_path / "junk.onnx")
    with pytest.raises(StackgraspError, match="not found"):
        sg_onnx.onnx_info(tmp_path / "missing.onnx")
    ort_det = sg_onnx.use_onnxruntime(_detector(), tmp_path / "det.onnx")
    with pytest.raises(StackgraspError, match=r"takes \(B, 3, 128, 128\)"):
        ort_det.raw_forward(torch.zeros(1, 3, 64, 64))


def test_onnx_for_uses_the_file_beside_the_checkpoint_only_when_it_names_it(tmp_path, monkeypatch):
    from stackgrasp.models.detection.yolo import checkpoint_payload
    from stackgrasp.utils.io import file_sha256

    monkeypatch.setenv("STACKGRASP_CACHE", str(tmp_path / "cache"))
    det = _detector()
    weights = tmp_path / "det.pt"
    torch.save(checkpoint_payload(det), weights)
    sha = file_sha256(weights)
    got = sg_onnx.onnx_for(det, weights)
    assert got.parent == tmp_path / "cache" / "onnx" and sg_onnx.onnx_info(got).weights_sha256 == sha
    assert sg_onnx.onnx_for(det, weights) == got  # exported once
    sg_onnx.export_onnx(det, tmp_path / "det.onnx", sha)
    assert sg_onnx.onnx_for(det, weights) == tmp_path / "det.onnx"
    sg_onnx.export_onnx(det, tmp_path / "det.onnx", "stale")
    assert sg_onnx.onnx_for(det, weights) == got


def test_backend_names_are_checked_and_the_default_is_onnxruntime_where_installed():
    assert sg_onnx.default_backend() == "onnxruntime"
    assert sg_onnx.check_backend(None) == "onnxruntime" and sg_onnx.check_backend("torch") == "torch"
    with pytest.raises(StackgraspError, match="backend must be one of torch, onnxruntime"):
        sg_onnx.check_backend("tensorrt")


def test_a_missing_extra_is_named(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_ort(name, *a, **k):
        if name == "onnxruntime":
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ort)
    assert sg_onnx.default_backend() == "torch"
    with pytest.raises(StackgraspError, match=r'pip install "stackgrasp\[onnx\]"'):
        sg_onnx.check_backend("onnxruntime")


def test_the_pipeline_on_onnxruntime_gives_the_same_target_and_grasps(tmp_path, monkeypatch):
    from stackgrasp.models.detection.yolo import checkpoint_payload as det_payload
    from stackgrasp.models.grasp.detector import checkpoint_payload as grasp_payload
    from stackgrasp.pipeline import PipelineConfig, load_pipeline

    monkeypatch.setenv("STACKGRASP_CACHE", str(tmp_path / "cache"))
    det = _detector()
    det.postprocess.conf_threshold = 0.0  # an untrained net: keep whatever it finds
    torch.save(det_payload(det), tmp_path / "det.pt")
    torch.save(grasp_payload(_grasp(channels="rgd")), tmp_path / "grasp.pt")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 0.6, (128, 128)).astype(np.float32)
    from types import SimpleNamespace

    cam = SimpleNamespace(fx=300.0, fy=300.0, cx=64.0, cy=64.0, width=128, height=128)
    T = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.6], [0, 0, 0, 1]])
    cfg = PipelineConfig(detector_conf_threshold=0.0)
    a = load_pipeline(tmp_path / "det.pt", tmp_path / "grasp.pt", cfg)(rgb, depth, cam, T)
    pipe = load_pipeline(tmp_path / "det.pt", tmp_path / "grasp.pt", cfg, backend="onnxruntime")
    assert pipe.backend == "onnxruntime"
    b = pipe(rgb, depth, cam, T)
    assert a.target == b.target is not None
    np.testing.assert_allclose(a.detections["boxes"], b.detections["boxes"], atol=1e-3)
    assert len(a.grasps) == len(b.grasps)
    for g, h in zip(a.grasps, b.grasps):
        np.testing.assert_allclose(g.rect_px, h.rect_px, atol=1e-3)
