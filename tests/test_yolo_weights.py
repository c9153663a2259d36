"""Darknet weight files: round trip, backbone-only files, other heads, and files that do not fit.

All files are synthetic, written from narrow models (no real darknet file is needed).
"""

from __future__ import annotations

import struct

import pytest
import torch

from stackgrasp.errors import FormatError, MissingFileError, StackgraspError
from stackgrasp.models.detection import (
    build_yolo_model,
    darknet_weights_nbytes,
    load_darknet_weights,
    write_darknet_weights,
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _randomised(name: str = "yolov3", **kw):
    """A narrow model with every darknet tensor (incl. BN running stats) random."""
    torch.manual_seed(kw.pop("seed", 0))
    model = build_yolo_model(name, width=kw.pop("width", 0.125), **kw)
    with torch.no_grad():
        for _, conv, bn in model.darknet_layers():
            conv.weight.normal_()
            if bn is None:
                conv.bias.normal_()
            else:
                for t in (bn.weight, bn.bias, bn.running_mean):
                    t.normal_()
                bn.running_var.uniform_(0.5, 2.0)
    return model


def _darknet_state(model, prefix: str = ""):
    return {k: v for k, v in model.state_dict().items() if k.startswith(prefix) and "num_batches_tracked" not in k}


def _assert_same(a, b, prefix: str = ""):
    sa, sb = _darknet_state(a, prefix), _darknet_state(b, prefix)
    assert sa.keys() == sb.keys() and sa
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=0, msg=k)


@pytest.mark.parametrize("name", ["yolov3", "r-yolov3", "yolov3-tiny"])
def test_round_trip(tmp_path, name):
    src = _randomised(name, num_classes=4)
    path = tmp_path / "m.weights"
    size = write_darknet_weights(src, path, seen=123456)
    assert size == path.stat().st_size == darknet_weights_nbytes(src)
    dst = build_yolo_model(name, width=0.125, num_classes=4)
    report = load_darknet_weights(dst, path, part="all")
    assert report.layout == "all" and not report.skipped and report.seen == 123456 and report.version == (0, 2, 0)
    assert len(report.loaded) == len(dst.darknet_layers())
    _assert_same(src, dst)


def test_header_layout_and_old_version(tmp_path):
    src = _randomised(num_classes=2)
    path = tmp_path / "old.weights"
    write_darknet_weights(src, path, version=(0, 1, 0), seen=7)
    raw = path.read_bytes()
    assert struct.unpack_from("<3ii", raw) == (0, 1, 0, 7)  # int32 'seen' before version 0.2
    # the first layer's BN beta follows the 16-byte header
    first = src.darknet_layers()[0][2].bias
    assert struct.unpack_from("<f", raw, 16)[0] == pytest.approx(float(first[0].detach()))
    dst = build_yolo_model("yolov3", width=0.125, num_classes=2)
    report = load_darknet_weights(dst, path)
    assert report.seen == 7 and report.layout == "all"
    _assert_same(src, dst)


def test_backbone_only_file(tmp_path):
    src = _randomised(num_classes=80)
    path = tmp_path / "darknet53.conv.74"
    write_darknet_weights(src, path, backbone_only=True)
    assert path.stat().st_size == darknet_weights_nbytes(src, backbone_only=True)
    dst = build_yolo_model("r-yolov3", width=0.125, num_classes=10)
    head_before = {k: v.clone() for k, v in _darknet_state(dst, "head.").items()}
    report = load_darknet_weights(dst, path)
    assert report.layout == "backbone"
    assert len(report.loaded) == dst.num_backbone_layers == 52
    assert len(report.skipped) == 75 - 52 and all(why == "not in the file" for _, why in report.skipped)
    _assert_same(src, dst, "backbone.")
    for k, v in _darknet_state(dst, "head.").items():
        assert torch.equal(v, head_before[k])
    # the constructor's pretrained_backbone path does the same
    again = build_yolo_model("r-yolov3", pretrained_backbone=path, width=0.125, num_classes=10)
    _assert_same(src, again, "backbone.")
    with pytest.raises(FormatError, match="part='all'.*the file has 52 conv layers"):
        load_darknet_weights(dst, path, part="all")


def _floats(layers) -> int:
    """Values of BN conv layers in a darknet file: beta, gamma, mean, var (C_out each) + weights."""
    return sum(4 * c.out_channels + c.weight.numel() for _, c, _ in layers)


def test_any_partial_cut_loads_its_layers(tmp_path):
    src = _randomised("yolov3-tiny", num_classes=80)
    layers = src.darknet_layers()
    path = tmp_path / "yolov3-tiny.conv.15"  # darknet partial ... 15: the first 9 convs
    full = tmp_path / "full.weights"
    write_darknet_weights(src, full)
    path.write_bytes(full.read_bytes()[: 20 + 4 * _floats(layers[:9])])
    dst = build_yolo_model("yolov3-tiny", width=0.125, num_classes=80)
    report = load_darknet_weights(dst, path)
    assert report.layout == "prefix" and report.loaded == [n for n, _, _ in layers[:9]]
    assert [n for n, _ in report.skipped] == [n for n, _, _ in layers[9:]]
    short = tmp_path / "short.conv.3"  # less than the backbone: refused as a pretrained backbone
    short.write_bytes(full.read_bytes()[: 20 + 4 * _floats(layers[:3])])
    assert load_darknet_weights(dst, short).loaded == [n for n, _, _ in layers[:3]]
    with pytest.raises(FormatError, match="only the first 3 conv layers.*has 7"):
        build_yolo_model("yolov3-tiny", pretrained_backbone=short, width=0.125, num_classes=80)


def test_other_class_count_skips_only_the_output_convs(tmp_path):
    src = _randomised("yolov3", num_classes=80)  # like yolov3.weights: 85 channels per anchor
    path = tmp_path / "yolov3.weights"
    write_darknet_weights(src, path)
    dst = build_yolo_model("r-yolov3", width=0.125, num_classes=10)  # 16 per anchor
    report = load_darknet_weights(dst, path)
    assert report.layout == "other-head"
    assert [n for n, _ in report.skipped] == ["head.convs.0", "head.convs.1", "head.convs.2"]
    assert all("85 channels per anchor, model 16" in why for _, why in report.skipped)
    assert "skipped 3" in report.summary() and "head.convs.2" in report.summary()
    _assert_same(src, dst, "backbone.")
    _assert_same(src, dst, "neck.")
    # part='backbone' from a whole-model file: backbone only, the rest reported
    dst2 = build_yolo_model("r-yolov3", width=0.125, num_classes=10)
    rep2 = load_darknet_weights(dst2, path, part="backbone")
    assert len(rep2.loaded) == 52 and len(rep2.skipped) == 23
    _assert_same(src, dst2, "backbone.")


def test_files_that_do_not_fit_are_refused(tmp_path):
    src = _randomised(num_classes=3)
    good = tmp_path / "good.weights"
    write_darknet_weights(src, good)
    data = good.read_bytes()
    dst = build_yolo_model("yolov3", width=0.125, num_classes=3)

    short = tmp_path / "short.weights"
    short.write_bytes(data[:-400])
    msg = r"short\.weights.*400 bytes missing.*ends inside conv layer 75 of 75 \(head\.convs\.2\)"
    with pytest.raises(FormatError, match=msg):
        load_darknet_weights(dst, short)

    extra = tmp_path / "extra.weights"
    extra.write_bytes(data + b"\0" * 12)
    with pytest.raises(FormatError, match=r"extra\.weights.*12 bytes left over"):
        load_darknet_weights(dst, extra)

    ragged = tmp_path / "ragged.weights"
    ragged.write_bytes(data + b"\0")
    with pytest.raises(FormatError, match="not whole float32"):
        load_darknet_weights(dst, ragged)

    tiny = tmp_path / "tiny.weights"
    tiny.write_bytes(data[:10])
    with pytest.raises(FormatError, match="too short"):
        load_darknet_weights(dst, tiny)

    other = build_yolo_model("yolov3", width=0.25, num_classes=3)  # another width: nothing fits
    with pytest.raises(FormatError, match="does not fit"):
        load_darknet_weights(other, good)

    with pytest.raises(MissingFileError):
        load_darknet_weights(dst, tmp_path / "absent.weights")
    with pytest.raises(MissingFileError, match="darknet53.conv.74"):
        build_yolo_model("r-yolov3", pretrained_backbone=tmp_path / "darknet53.conv.74", width=0.125)
    with pytest.raises(StackgraspError, match="part must be"):
        load_darknet_weights(dst, good, part="head")
    # a refused file leaves the model untouched
    before = {k: v.clone() for k, v in _darknet_state(dst).items()}
    with pytest.raises(FormatError):
        load_darknet_weights(dst, short)
    for k, v in _darknet_state(dst).items():
        assert torch.equal(v, before[k])
