"""The ``predict scene`` overlay: detections, the target, the ranked grasps and the best grasp's finger zones."""

from __future__ import annotations

import cv2
import numpy as np

from stackgrasp.geometry import rbox_to_corners
from stackgrasp.models.detection.inference import draw_detections
from stackgrasp.pipeline.collision import finger_zones
from stackgrasp.pipeline.config import PipelineConfig
from stackgrasp.pipeline.frames import Pinhole
from stackgrasp.pipeline.pipeline import PipelineResult
from stackgrasp.visualize import draw_grasps

__all__ = ["draw_result"]


def draw_result(rgb: np.ndarray, result: PipelineResult, intrinsics: Pinhole | None = None,
                config: PipelineConfig | None = None, top_k: int = 5) -> np.ndarray:
    """A copy of ``rgb`` ``(H, W, 3)`` uint8 with every detection (the target thick, yellow, ``TOP``),
    up to ``top_k`` grasps (best thick) and, given the intrinsics, the best grasp's two finger
    landing zones (green: clear, red: collision)."""
    out = draw_detections(rgb, result.detections, result.class_names) if len(result.detections["scores"]) else rgb.copy()
    if not result.grasps:
        return out
    rects = np.stack([g.rect_px for g in result.grasps])
    out = draw_grasps(out, rects, np.array([g.score for g in result.grasps]), top_k)
    if intrinsics is not None:
        cfg = config or PipelineConfig()
        best = result.grasps[0]
        zones = finger_zones(best.rect_px[None], np.array([best.depth_m]), np.array([best.opening_m]), intrinsics,
                             cfg.finger_width_m, cfg.finger_thickness_m, cfg.zone_width)[0]
        colour = (255, 0, 0) if best.collision else (0, 220, 0)
        for zone in zones:
            pts = np.round(rbox_to_corners(zone)).astype(np.int32)
            cv2.polylines(out, [pts], True, colour, 1, cv2.LINE_AA)
    return out
