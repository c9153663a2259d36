"""Evaluation metrics: Cornell grasp criterion + GPSR, and rotated-box detection AP.

See :mod:`stackgrasp.metrics.grasp` and :mod:`stackgrasp.metrics.detection` for the exact
rules (strict thresholds, tie-breaking, difficult objects).
"""

from stackgrasp.metrics.detection import (
    ClassDetections,
    ClassResult,
    DetectionEvaluation,
    ImageLabels,
    average_precision,
    average_precision_voc07,
    evaluate_detection_dirs,
    evaluate_detections,
    match_detections,
    precision_recall,
)
from stackgrasp.metrics.grasp import (
    GraspEvaluation,
    GraspImageResult,
    evaluate_grasp_dirs,
    evaluate_grasps,
    grasp_correct,
    top1_index,
)

__all__ = [
    "ClassDetections",
    "ClassResult",
    "DetectionEvaluation",
    "GraspEvaluation",
    "GraspImageResult",
    "ImageLabels",
    "average_precision",
    "average_precision_voc07",
    "evaluate_detection_dirs",
    "evaluate_detections",
    "evaluate_grasp_dirs",
    "evaluate_grasps",
    "grasp_correct",
    "match_detections",
    "precision_recall",
    "top1_index",
]
