"""Stage 1: R-YOLOv3 / YOLOv3 top-layer object detector and its parts.

* :mod:`.darknet` — Darknet-53 and yolov3-tiny backbones (``ConvBNAct``, ``ResidualBlock``).
* :mod:`.anchors` — default anchors, shape IoU, k-means anchors.
* :mod:`.box_coder` — output layout, prediction grid, box/angle (de)coding.
* :mod:`.target` — YOLOv3 target assignment and the no-object ignore mask.
* :mod:`.loss` — the loss of eq. 1-5.
* :mod:`.decode` — confidence threshold, rotated NMS, top object.
* :mod:`.yolo` — necks, head, ``YOLOv3`` model, config, named variants, checkpoints, ``model_info``.
* :mod:`.weights` — darknet weight files (read/write/size).
* :mod:`.tta` — test-time augmentation: the 8 symmetries of the top-down image, fused.
* :mod:`.registry` — the variants as :mod:`stackgrasp.models.registry` looks them up.
"""

from stackgrasp.models.detection.anchors import (
    YOLOV3_ANCHORS,
    YOLOV3_MASKS,
    YOLOV3_TINY_ANCHORS,
    YOLOV3_TINY_MASKS,
    kmeans_anchors,
    mean_best_iou,
    scale_anchors,
    shape_iou,
)
from stackgrasp.models.detection.box_coder import OutputLayout, YOLOBoxCoder, YOLOGrid, make_grid
from stackgrasp.models.detection.darknet import ConvBNAct, Darknet53, DarknetTiny, ResidualBlock, build_darknet
from stackgrasp.models.detection.decode import YOLOPostProcessor, rotated_batched_nms, top_object
from stackgrasp.models.detection.loss import YOLOLoss
from stackgrasp.models.detection.target import AssignedTargets, YOLOTargetAssigner, ignore_mask, prepare_targets
from stackgrasp.models.detection.tta import D4_VIEWS, apply_view, fuse_views, view_matrix
from stackgrasp.models.detection.weights import (
    DarknetLoadReport,
    darknet_weights_nbytes,
    load_darknet_weights,
    write_darknet_weights,
)
from stackgrasp.models.detection.yolo import (
    YOLO_MODELS,
    YOLOHead,
    YOLOModelConfig,
    YOLOv3,
    YOLOv3Neck,
    YOLOv3TinyNeck,
    build_yolo_model,
    checkpoint_payload,
    count_parameters,
    load_yolo_model,
    model_info,
)

__all__ = [
    "D4_VIEWS",
    "AssignedTargets",
    "ConvBNAct",
    "Darknet53",
    "DarknetLoadReport",
    "DarknetTiny",
    "OutputLayout",
    "ResidualBlock",
    "YOLOBoxCoder",
    "YOLOGrid",
    "YOLOHead",
    "YOLOLoss",
    "YOLOModelConfig",
    "YOLOPostProcessor",
    "YOLOTargetAssigner",
    "YOLOV3_ANCHORS",
    "YOLOV3_MASKS",
    "YOLOV3_TINY_ANCHORS",
    "YOLOV3_TINY_MASKS",
    "YOLO_MODELS",
    "YOLOv3",
    "YOLOv3Neck",
    "YOLOv3TinyNeck",
    "apply_view",
    "build_darknet",
    "build_yolo_model",
    "checkpoint_payload",
    "count_parameters",
    "darknet_weights_nbytes",
    "fuse_views",
    "ignore_mask",
    "kmeans_anchors",
    "load_darknet_weights",
    "load_yolo_model",
    "make_grid",
    "mean_best_iou",
    "model_info",
    "prepare_targets",
    "rotated_batched_nms",
    "scale_anchors",
    "shape_iou",
    "top_object",
    "view_matrix",
    "write_darknet_weights",
]
