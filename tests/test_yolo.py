"""Stage-1 detector (R-YOLOv3 / YOLOv3): architecture, parts on hand-made cases, tiny overfit.

Kept small for a busy 2-core CPU: parameter counts on the meta device, forwards at 64-96 px
on narrow variants, the overfit on one 96x96 image with one thread.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from stackgrasp.errors import MissingFileError, StackgraspError
from stackgrasp.geometry import rbox_iou, rbox_to_corners
from stackgrasp.models.detection import (
    YOLO_MODELS,
    YOLOV3_ANCHORS,
    YOLOBoxCoder,
    YOLOLoss,
    YOLOModelConfig,
    YOLOPostProcessor,
    YOLOTargetAssigner,
    YOLOv3,
    build_yolo_model,
    checkpoint_payload,
    count_parameters,
    darknet_weights_nbytes,
    ignore_mask,
    kmeans_anchors,
    load_yolo_model,
    make_grid,
    mean_best_iou,
    model_info,
    prepare_targets,
    rotated_batched_nms,
    shape_iou,
    top_object,
)
from stackgrasp.models.detection.darknet import ConvBNAct, Darknet53, ResidualBlock


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _target(boxes, labels):
    boxes = torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 5)
    return {"boxes": boxes, "labels": torch.as_tensor(labels, dtype=torch.long)}


# ------------------------------------------------------------------------------ architecture


def test_parameter_counts_match_the_darknet_cfg():
    # R-YOLOv3, 10 classes + theta: 3 * (5 + 1 + 10) = 48 output channels per scale
    r = model_info("r-yolov3", 10)
    assert r["parameters"] == 61_577_584
    assert r["outputs"] == [[1, 48, 13, 13], [1, 48, 26, 26], [1, 48, 52, 52]]
    assert r["strides"] == [32, 16, 8]
    # plain YOLOv3, 80 classes, no theta: 255 channels, the published 61,949,149
    p = model_info("yolov3", 80)
    assert p["parameters"] == 61_949_149
    assert p["outputs"] == [[1, 255, 13, 13], [1, 255, 26, 26], [1, 255, 52, 52]]
    # the difference is only the three output convs (inputs 1024 + 512 + 256)
    assert p["parameters"] - r["parameters"] == (255 - 48) * (1024 + 512 + 256 + 3)
    assert model_info("r-yolov3", 10, theta_encoding="cos_sin")["outputs"][0][1] == 3 * (5 + 2 + 10)
    t = model_info("r-yolov3-tiny", 10)
    assert t["outputs"] == [[1, 48, 13, 13], [1, 48, 26, 26]]
    assert model_info("yolov3-tiny", 80)["parameters"] == 8_852_366


def test_darknet53_has_the_cfg_layers():
    with torch.device("meta"):
        body = Darknet53()
        model = build_yolo_model("yolov3", num_classes=80)
    convs = body.darknet_convs()
    assert len(convs) == 52
    blocks = [sum(isinstance(m, ResidualBlock) for m in stage) for stage in body.stages]
    assert blocks == [1, 2, 8, 8, 4]
    assert body.out_channels == (256, 512, 1024)
    layers = model.darknet_layers()
    assert len(layers) == 75 and model.num_backbone_layers == 52
    assert sum(bn is None for _, _, bn in layers) == 3  # the linear output convs
    assert [i for i, (_, _, bn) in enumerate(layers) if bn is None] == [58, 66, 74]
    # the route convs before each upsample are 1x1 to half the channels (cfg layers 84, 96)
    assert layers[59][0] == "neck.lateral5" and layers[59][1].out_channels == 256
    assert layers[67][0] == "neck.lateral4" and layers[67][1].out_channels == 128
    assert all(isinstance(m, ConvBNAct) for _, m in convs)


def test_weight_file_sizes_follow_from_the_architecture():
    with torch.device("meta"):
        yolo = build_yolo_model("yolov3", num_classes=80)
        tiny = build_yolo_model("yolov3-tiny", num_classes=80)
    assert darknet_weights_nbytes(yolo) == 248_007_048  # yolov3.weights
    assert darknet_weights_nbytes(yolo, backbone_only=True) == 162_482_580  # darknet53.conv.74
    assert darknet_weights_nbytes(tiny) == 35_434_956  # yolov3-tiny.weights (~34 MB)
    assert darknet_weights_nbytes(yolo, version=(0, 1, 0)) == 248_007_048 - 4  # int32 'seen'


def test_tiny_output_shapes_at_416():
    model = build_yolo_model("r-yolov3-tiny", num_classes=10, width=0.25).eval()
    with torch.no_grad():
        out = model.raw_forward(torch.zeros(1, 3, 416, 416))
    assert [tuple(o.shape) for o in out] == [(1, 48, 13, 13), (1, 48, 26, 26)]
    assert count_parameters(model) == model_info("r-yolov3-tiny", 10, width=0.25)["parameters"]  # meta == real
    plain = build_yolo_model("yolov3-tiny", num_classes=80, width=0.25).eval()
    with torch.no_grad():
        out = plain.raw_forward(torch.zeros(1, 3, 416, 416))
    assert [tuple(o.shape) for o in out] == [(1, 255, 13, 13), (1, 255, 26, 26)]


def test_darknet53_forward_shapes_small_input():
    model = build_yolo_model("r-yolov3", num_classes=10, width=0.125).eval()
    with torch.no_grad():
        out = model.raw_forward(torch.zeros(2, 3, 64, 96))
    assert [tuple(o.shape) for o in out] == [(2, 48, 2, 3), (2, 48, 4, 6), (2, 48, 8, 12)]
    with pytest.raises(StackgraspError, match="multiples of 32"):
        model.raw_forward(torch.zeros(1, 3, 70, 64))


def test_registry_and_config_validation():
    assert set(YOLO_MODELS) == {"r-yolov3", "yolov3", "r-yolov3-tiny", "yolov3-tiny"}
    from stackgrasp.models import registry

    assert {"r-yolov3", "yolov3-tiny"} <= set(registry.model_names())
    assert registry.model_info("r-yolov3", 10)["parameters"] == 61_577_584
    assert registry.model_info("yolov3")["outputs"][0] == [1, 45, 13, 13]  # 10 classes by default, no theta
    with pytest.raises(StackgraspError, match="unknown detection model"):
        build_yolo_model("yolov5")
    with pytest.raises(StackgraspError, match="unknown detection model config keys"):
        YOLOModelConfig.from_dict({"num_clases": 3})
    with pytest.raises(StackgraspError, match="anchor masks"):
        YOLOv3(YOLOModelConfig(anchor_masks=[[0, 1, 2], [3, 4, 5], [6, 7, 7]]))
    with pytest.raises(StackgraspError, match="output scales"):
        YOLOv3(YOLOModelConfig(backbone="darknet-tiny"))  # 9 anchors in 3 masks for a 2-scale net
    with pytest.raises(StackgraspError, match="theta_encoding"):
        YOLOv3(YOLOModelConfig(theta_encoding="sin"))
    with pytest.raises(StackgraspError, match="class names"):
        YOLOv3(YOLOModelConfig(num_classes=3, class_names=["a", "b"]))
    with pytest.raises(StackgraspError, match="occluded_noobj_weight"):
        YOLOv3(YOLOModelConfig(occluded_noobj_weight=-2.0))
    m = build_yolo_model("r-yolov3-tiny", width=0.25, class_names=["pen", "knife"])
    assert m.config.num_classes == 2 and m.class_names == ["pen", "knife"]
    # rotated models use anchors as (long, short): w is the box's long side
    assert m.anchors[:, 0].ge(m.anchors[:, 1]).all()
    plain = build_yolo_model("yolov3-tiny", width=0.25).anchors
    assert torch.equal(plain, torch.tensor(YOLO_MODELS["yolov3-tiny"]["anchors"], dtype=torch.float32))


def test_checkpoint_round_trip(tmp_path):
    model = build_yolo_model("r-yolov3-tiny", width=0.25, class_names=["a", "b", "c"], theta_encoding="cos_sin").eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    path = tmp_path / "det.pt"
    torch.save(checkpoint_payload(model, epoch=3), path)
    loaded = load_yolo_model(path)
    assert loaded.config == model.config and loaded.class_names == ["a", "b", "c"] and not loaded.training
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        for a, b in zip(model.raw_forward(x), loaded.raw_forward(x)):
            torch.testing.assert_close(a, b)
    with pytest.raises(MissingFileError):
        load_yolo_model(tmp_path / "nope.pt")
    torch.save({"kind": "stackgrasp.grasp_detector"}, tmp_path / "g.pt")
    with pytest.raises(StackgraspError, match="not a stackgrasp object-detector checkpoint"):
        load_yolo_model(tmp_path / "g.pt")


# ------------------------------------------------------------------------------ anchors


def test_shape_iou_and_kmeans():
    iou = shape_iou(torch.tensor([[100.0, 80.0]]), torch.tensor(YOLOV3_ANCHORS, dtype=torch.float32))
    assert int(iou.argmax()) == 6
    assert float(iou[0, 6]) == pytest.approx(8000 / (116 * 90))
    rng = np.random.default_rng(0)
    centres = np.array([[12.0, 8.0], [40.0, 15.0], [120.0, 60.0]])
    wh = np.concatenate([c * rng.uniform(0.9, 1.1, size=(50, 2)) for c in centres])
    anchors = kmeans_anchors(wh, k=3, seed=1)
    assert np.allclose(anchors, centres, rtol=0.08)  # recovered, sorted by area
    assert kmeans_anchors(wh, k=3, seed=1) == anchors  # deterministic
    assert mean_best_iou(wh, anchors) > 0.8
    with pytest.raises(StackgraspError, match="distinct"):
        kmeans_anchors(np.ones((20, 2)), k=3)


# ------------------------------------------------------------------------------ layout + assignment


def test_flatten_order_matches_the_grid():
    coder = YOLOBoxCoder(num_classes=2, rotated=True)
    d = coder.layout.per_anchor
    assert d == 8 and coder.layout.conf == 5 and coder.layout.classes == slice(6, 8)
    plain = YOLOBoxCoder(num_classes=80, rotated=False).layout  # darknet's (x, y, w, h, conf, classes)
    assert (plain.per_anchor, plain.conf, plain.classes) == (85, 4, slice(5, 85))
    outs = [torch.randn(2, 3 * d, 2, 3), torch.randn(2, 3 * d, 4, 6)]
    grid = make_grid([(2, 3), (4, 6)], [32, 16], torch.ones(6, 2), [[3, 4, 5], [0, 1, 2]])
    flat = coder.flatten(outs)
    assert flat.shape == (2, 3 * 6 + 3 * 24, d)
    for s, a, i, j in [(0, 2, 1, 0), (1, 1, 3, 5), (1, 0, 0, 0)]:
        k = grid.flat_index(s, a, i, j)
        torch.testing.assert_close(flat[1, k], outs[s][1, a * d : (a + 1) * d, i, j])
        assert (int(grid.cell_x[k]), int(grid.cell_y[k]), int(grid.stride[k])) == (j, i, [32, 16][s])
        assert int(grid.anchor[k]) == [[3, 4, 5], [0, 1, 2]][s][a]


def _yolov3_grid(rotated: bool):
    anchors = torch.tensor(YOLOV3_ANCHORS, dtype=torch.float32)
    if rotated:
        anchors = torch.stack([anchors.amax(1), anchors.amin(1)], 1)
    return make_grid([(13, 13), (26, 26), (52, 52)], [32, 16, 8], anchors, [[6, 7, 8], [3, 4, 5], [0, 1, 2]])


def test_target_assignment_picks_best_of_all_nine_anchors():
    grid = _yolov3_grid(rotated=False)
    # 100x80 -> anchor 6 (116, 90): stride 32, first anchor of that scale, cell (row 3, col 6)
    # 20x25 -> anchor 1 (16, 30): stride 8, second anchor of that scale, cell (row 37, col 6)
    boxes, labels = prepare_targets([_target([[200, 100, 100, 80, 0], [50, 300, 20, 25, 0]], [4, 2])], False, 10)
    a = YOLOTargetAssigner()(boxes, labels, grid)
    assert a.num_positives == 2
    assert a.index.tolist() == [grid.flat_index(0, 0, 3, 6), grid.flat_index(2, 1, 37, 6)]
    assert a.labels.tolist() == [4, 2] and a.gt.tolist() == [0, 1]
    t = YOLOBoxCoder.encode_box(a.boxes, a.index, grid)
    torch.testing.assert_close(t[0], torch.tensor([0.25, 0.125, math.log(100 / 116), math.log(80 / 90)]))
    torch.testing.assert_close(t[1], torch.tensor([50 / 8 - 6, 300 / 8 - 37, math.log(20 / 16), math.log(25 / 30)]))


def test_target_assignment_rotated_normalises_and_later_gt_wins():
    grid = _yolov3_grid(rotated=True)
    # given as w < h: normalised to (25, 20, theta + 90) and matched to (30, 16) = anchor 1
    boxes, labels = prepare_targets([_target([[50, 300, 20, 25, 10], [52, 301, 25, 20, 100]], [0, 1])], True, 2)
    torch.testing.assert_close(boxes[0][0], torch.tensor([50.0, 300, 25, 20, 100]))
    a = YOLOTargetAssigner()(boxes, labels, grid)
    # both land on the same prediction: the later ground truth wins, as in darknet
    assert a.index.tolist() == [grid.flat_index(2, 1, 37, 6)] and a.gt.tolist() == [1] and a.labels.tolist() == [1]
    empty = YOLOTargetAssigner()(*prepare_targets([_target(np.zeros((0, 5)), [])], True, 2), grid)
    assert empty.num_positives == 0 and empty.boxes.shape == (0, 5)
    with pytest.raises(StackgraspError, match="labels must be in"):
        prepare_targets([_target([[5, 5, 4, 2, 0]], [3])], True, 2)


def test_axis_aligned_targets_use_the_hull_of_rotated_boxes():
    boxes, _ = prepare_targets([_target([[50, 50, 40, 10, 90]], [0])], False, 1)
    torch.testing.assert_close(boxes[0], torch.tensor([[50.0, 50, 10, 40, 0]]), atol=1e-4, rtol=0)
    boxes, _ = prepare_targets([{"boxes": torch.tensor([[50.0, 50, 10, 40]]), "labels": torch.tensor([0])}], False, 1)
    torch.testing.assert_close(boxes[0], torch.tensor([[50.0, 50, 10, 40, 0]]))


def test_ignore_mask():
    gt = [torch.tensor([[48.0, 48, 40, 12, 30]])]
    pred = torch.tensor([[[48.0, 48, 40, 12, 30], [49, 48, 38, 12, 32], [48, 48, 40, 12, 120], [10, 10, 8, 8, 0]]])
    m = ignore_mask(pred, gt, 0.5, rotated=True)
    assert m.tolist() == [[True, True, False, False]]  # the crossed box overlaps little (exact rotated IoU)
    assert not ignore_mask(pred, gt, 1.0, rotated=True).any()
    assert not ignore_mask(pred, [torch.zeros(0, 5)], 0.5, rotated=True).any()
    # axis-aligned: the crossed box is an axis-aligned 40x12 box here too (theta ignored)
    assert ignore_mask(pred, gt, 0.5, rotated=False).tolist() == [[True, True, True, False]]


# ------------------------------------------------------------------------------ loss


def _one_scale_case(theta_encoding: str = "linear"):
    coder = YOLOBoxCoder(num_classes=2, rotated=True, theta_encoding=theta_encoding)
    d = coder.layout.per_anchor
    grid = make_grid([(2, 2)], [32], torch.tensor([[32.0, 16.0], [64.0, 64.0]]), [[0, 1]])
    out = torch.zeros(2, 2 * d, 2, 2)
    # GT (40, 20, 40, 20, 45): anchor 0 (shape IoU 0.64 vs 0.195), cell row 0, col 1
    target = [_target([[40, 20, 40, 20, 45]], [1]), _target(np.zeros((0, 5)), [])]
    a, i, j = 0, 0, 1
    out[0, a * d + 2, i, j] = 0.1  # tw
    out[0, a * d + 3, i, j] = -0.2  # th
    out[0, a * d + coder.layout.conf, i, j] = 1.0
    out[0, a * d + coder.layout.classes.start, i, j] = 0.5
    out[0, a * d + coder.layout.classes.start + 1, i, j] = -0.5
    if theta_encoding == "cos_sin":
        out[0, a * d + 4, i, j] = 0.3
        out[0, a * d + 5, i, j] = 0.4
    return coder, grid, [out], target


def _softplus(x: float) -> float:
    return math.log1p(math.exp(x))


@pytest.mark.parametrize("theta_encoding", ["linear", "cos_sin"])
def test_loss_equals_manual_computation(theta_encoding):
    coder, grid, outs, target = _one_scale_case(theta_encoding)
    loss = YOLOLoss(coder, YOLOTargetAssigner(), ignore_threshold=1.0)(outs, target, grid)
    sig = lambda v: 1 / (1 + math.exp(-v))  # noqa: E731
    xy = (0.5 - 0.25) ** 2 + (0.5 - 0.625) ** 2  # centre (40, 20) -> offsets (1.25 - 1, 0.625 - 0)
    wh = (0.1 - math.log(40 / 32)) ** 2 + (-0.2 - math.log(20 / 16)) ** 2
    box = 5.0 * (xy + wh)
    # 8 predictions per image: 1 positive; 7 + 8 negatives at sigmoid(0) = 0.5
    conf = (sig(1.0) - 1) ** 2 + 0.5 * (7 + 8) * 0.25
    cls = _softplus(0.5) + _softplus(0.5)  # BCE(logit 0.5, 0) + BCE(logit -0.5, 1)
    theta = (0.5 - 45 / 180) ** 2 if theta_encoding == "linear" else (0.3 - 0.0) ** 2 + (0.4 - 1.0) ** 2
    assert float(loss["num_pos"]) == 1
    assert float(loss["loss_xywh"]) == pytest.approx(box / 2, rel=1e-5)
    assert float(loss["loss_conf"]) == pytest.approx(conf / 2, rel=1e-5)
    assert float(loss["loss_cls"]) == pytest.approx(cls / 2, rel=1e-5)
    assert float(loss["loss_theta"]) == pytest.approx(theta / 2, rel=1e-5)
    assert float(loss["loss"]) == pytest.approx((box + conf + cls + theta) / 2, rel=1e-5)


def _anchor_1_onto_the_gt(outs, image: int, d: int) -> None:
    """Image ``image``'s anchor 1 (64x64) of cell (0, 1) decodes exactly onto ``(40, 20, 40, 20, 45)``."""
    outs[0][image, d + 0, 0, 1] = _logit(40 / 32 - 1)
    outs[0][image, d + 1, 0, 1] = _logit(20 / 32)
    outs[0][image, d + 2, 0, 1] = math.log(40 / 64)
    outs[0][image, d + 3, 0, 1] = math.log(20 / 64)
    outs[0][image, d + 4, 0, 1] = math.log(0.25 / 0.75)  # sigmoid -> 0.25 = 45 / 180


def test_loss_ignores_good_unassigned_predictions():
    coder, grid, outs, target = _one_scale_case()
    d = coder.layout.per_anchor
    # anchor 1 (64x64) of the GT's cell moved and shrunk onto the GT (IoU 1): not a positive, ignored
    _anchor_1_onto_the_gt(outs, 0, d)
    full = YOLOLoss(coder, YOLOTargetAssigner(), ignore_threshold=1.0)(outs, target, grid)
    ign = YOLOLoss(coder, YOLOTargetAssigner(), ignore_threshold=0.5)(outs, target, grid)
    assert int(ign["num_ignored"]) == 1 and int(full["num_ignored"]) == 0
    assert float(full["loss_conf"] - ign["loss_conf"]) == pytest.approx(0.5 * 0.25 / 2, rel=1e-5)


def test_loss_weights_no_object_terms_on_occluded_objects():
    coder, grid, outs, target = _one_scale_case()
    d = coder.layout.per_anchor
    # image 1 has no target; its anchor 1 of cell (0, 1) decodes onto an occluded object (IoU 1)
    _anchor_1_onto_the_gt(outs, 1, d)
    occluded = [{**target[0], "occluded": torch.zeros((0, 5))},
                {**target[1], "occluded": torch.tensor([[40.0, 20.0, 40.0, 20.0, 45.0]])}]
    plain = YOLOLoss(coder, YOLOTargetAssigner(), ignore_threshold=0.5)(outs, target, grid)
    same = YOLOLoss(coder, YOLOTargetAssigner(), ignore_threshold=0.5)(outs, occluded, grid)
    hard = YOLOLoss(coder, YOLOTargetAssigner(), ignore_threshold=0.5, occluded_noobj_weight=5.0)(outs, occluded, grid)
    assert float(same["loss_conf"]) == pytest.approx(float(plain["loss_conf"]), rel=1e-6)  # weight 1: the paper's loss
    # one negative at C = 0.5 (mse 0.25, lambda_noobj 0.5) now counts 5 times, over a batch of 2
    assert float(hard["loss_conf"] - plain["loss_conf"]) == pytest.approx(4 * 0.5 * 0.25 / 2, rel=1e-5)
    # an occluded object far from every prediction changes nothing
    far = [{**t, "occluded": torch.tensor([[500.0, 500.0, 40.0, 20.0, 0.0]])} for t in target]
    assert float(YOLOLoss(coder, YOLOTargetAssigner(), occluded_noobj_weight=5.0)(outs, far, grid)["loss"]) == pytest.approx(
        float(plain["loss"]), rel=1e-6)
    with pytest.raises(StackgraspError, match="occluded_noobj_weight"):
        YOLOLoss(coder, YOLOTargetAssigner(), occluded_noobj_weight=-1.0)


def test_loss_without_ground_truth_is_finite_and_trains():
    model = build_yolo_model("r-yolov3-tiny", num_classes=3, width=0.25).train()
    x = torch.rand(2, 3, 64, 64)
    loss = model(x, [_target(np.zeros((0, 5)), []), _target(np.zeros((0, 5)), [])])
    assert torch.isfinite(loss["loss"]) and int(loss["num_pos"]) == 0
    assert all(float(loss[k].detach()) == 0.0 for k in ("loss_xywh", "loss_cls", "loss_theta"))
    loss["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    plain = build_yolo_model("yolov3-tiny", num_classes=3, width=0.25).train()
    loss = plain(x, [_target([[20, 30, 16, 10, 0]], [2]), _target(np.zeros((0, 5)), [])])
    assert torch.isfinite(loss["loss"]) and float(loss["loss_theta"]) == 0.0 and int(loss["num_pos"]) == 1
    with pytest.raises(StackgraspError, match="needs targets"):
        plain(x)


# ------------------------------------------------------------------------------ decoding


def _logit(p: float) -> float:
    return math.log(p / (1 - p))


def test_decode_crafted_output():
    coder = YOLOBoxCoder(num_classes=3, rotated=True)
    d = coder.layout.per_anchor
    grid = make_grid([(3, 3)], [32], torch.tensor([[32.0, 16.0], [64.0, 32.0]]), [[0, 1]])
    out = torch.full((1, 2 * d, 3, 3), -10.0)

    def put(a, i, j, tx, ty, w, h, theta, conf, cls):
        aw, ah = grid.anchors[a].tolist()
        vals = [_logit(tx), _logit(ty), math.log(w / aw), math.log(h / ah), _logit(theta / 180), _logit(conf)]
        for k, v in enumerate(vals):
            out[0, a * d + k, i, j] = v
        out[0, a * d + 6 + cls, i, j] = 6.0

    put(0, 1, 2, 0.5, 0.25, 60, 20, 100, 0.9, cls=1)  # centre (80, 40)
    put(1, 1, 2, 0.5, 0.25, 58, 21, 101, 0.6, cls=1)  # near duplicate, lower score: suppressed
    put(1, 2, 0, 0.5, 0.5, 20, 50, 10, 0.8, cls=2)  # w < h: comes out as (50, 20, 100)
    put(0, 0, 0, 0.5, 0.5, 30, 10, 5, 0.1, cls=0)  # below the confidence threshold
    post = YOLOPostProcessor(coder, conf_threshold=0.25, nms_threshold=0.45)
    det = post(coder.flatten([out]), grid)[0]
    p_cls = 1 / (1 + math.exp(-6.0))
    assert det["labels"].tolist() == [1, 2]
    torch.testing.assert_close(det["scores"], torch.tensor([0.9 * p_cls, 0.8 * p_cls]))
    torch.testing.assert_close(det["boxes"][0], torch.tensor([80.0, 40, 60, 20, 100]), atol=1e-3, rtol=0)
    torch.testing.assert_close(det["boxes"][1], torch.tensor([16.0, 80, 50, 20, 100]), atol=1e-3, rtol=0)
    top = top_object(det)
    assert int(top["label"]) == 1 and float(top["score"]) == pytest.approx(0.9 * p_cls, rel=1e-5)
    assert top_object({"boxes": torch.zeros(0, 5), "scores": torch.zeros(0), "labels": torch.zeros(0)}) is None


def test_cos_sin_decoding_is_continuous_across_0_180():
    coder = YOLOBoxCoder(num_classes=1, rotated=True, theta_encoding="cos_sin")
    for theta in [0.0, 1.0, 90.0, 179.0]:
        t = coder.encode_theta(torch.tensor([theta]))
        raw = torch.zeros(1, coder.layout.per_anchor)
        raw[0, 4:6] = t[0]
        got = float(coder.decode_theta(raw)[0])
        assert min(abs(got - theta), 180 - abs(got - theta)) < 1e-3
    # 179 and 1 degrees are close in the cos/sin targets, far apart in the linear ones
    c = coder.encode_theta(torch.tensor([179.0, 1.0]))
    lin = YOLOBoxCoder(1).encode_theta(torch.tensor([179.0, 1.0]))
    assert float((c[0] - c[1]).norm()) < 0.1 < float((lin[0] - lin[1]).abs())


def test_rotated_nms_is_per_class():
    boxes = torch.tensor([[50.0, 50, 40, 10, 30], [50, 50, 40, 10, 32], [50, 50, 40, 10, 31]])
    scores = torch.tensor([0.9, 0.8, 0.7])
    assert rotated_batched_nms(boxes, scores, torch.tensor([0, 0, 1]), 0.5).tolist() == [0, 2]
    assert rotated_batched_nms(boxes, scores, torch.tensor([0, 0, 0]), 0.5).tolist() == [0]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_train_and_decode_on_cuda():
    model = build_yolo_model("r-yolov3-tiny", num_classes=2, width=0.25).cuda().train()
    x = torch.rand(2, 3, 64, 64, device="cuda")
    targets = [_target([[30, 20, 24, 10, 30]], [1]), _target(np.zeros((0, 5)), [])]
    targets = [{k: v.cuda() for k, v in t.items()} for t in targets]
    loss = model(x, targets)
    assert torch.isfinite(loss["loss"]) and int(loss["num_pos"]) == 1
    loss["loss"].backward()
    model.eval()
    model.postprocess.conf_threshold = 0.0
    with torch.no_grad():
        det = model(x)[0]
    assert det["boxes"].device.type == "cuda" and det["boxes"].shape[1] == 5


# ------------------------------------------------------------------------------ overfit


def _two_rectangles_image():
    gt = torch.tensor([[32.0, 36, 48, 16, 30], [62, 64, 40, 14, 125]])
    img = np.full((96, 96, 3), 40, np.uint8)
    for b, col in zip(gt, [(230, 60, 60), (60, 200, 230)]):
        cv2.fillPoly(img, [np.round(rbox_to_corners(b.numpy())).astype(np.int32)], col)
    return torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255, gt


def test_tiny_model_overfits_one_image():
    torch.manual_seed(0)
    x, gt = _two_rectangles_image()
    model = build_yolo_model(
        "r-yolov3-tiny", num_classes=2, width=0.25, input_size=96,
        anchors=[[12, 6], [20, 8], [30, 12], [44, 16], [60, 24], [80, 40]],
    ).train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    target = [{"boxes": gt, "labels": torch.tensor([0, 1])}]
    first = None
    for _ in range(100):
        loss = model(x, target)
        opt.zero_grad()
        loss["loss"].backward()
        opt.step()
        first = first if first is not None else float(loss["loss"].detach())
    assert float(loss["loss"].detach()) < 0.05 * first
    model.eval()
    with torch.no_grad():
        det = model(x)[0]
    assert det["boxes"].shape[0] >= 2
    top2 = det["boxes"][:2]
    iou = rbox_iou(top2, gt)
    match = iou.argmax(1)
    assert sorted(match.tolist()) == [0, 1]
    assert (iou.amax(1) > 0.5).all(), iou
    assert det["labels"][:2].tolist() == match.tolist()
