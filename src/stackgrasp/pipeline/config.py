"""Settings of the two-stage pipeline (metres, pixels, degrees)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from stackgrasp.data.crop import DEFAULT_MARGIN, DEFAULT_MIN_SIDE
from stackgrasp.errors import StackgraspError
from stackgrasp.pipeline.collision import COLLISION_MODES
from stackgrasp.pipeline.depth import DEPTH_RULES

__all__ = ["TARGET_CHOICES", "PipelineConfig"]

TARGET_CHOICES = ("score", "clear")


@dataclass
class PipelineConfig:
    """How a frame becomes ranked 3D grasps.

    Attributes:
        depth_rule: ``corners`` (the paper's) | ``centre`` | ``top`` (:mod:`~stackgrasp.pipeline.depth`).
        collision_aware: ``off`` | ``reject`` | ``rank`` (:mod:`~stackgrasp.pipeline.collision`).
        target_choice: ``score`` (the paper's: the best-scored detection) | ``clear`` (the
            best-scored of the first ``target_candidates`` whose best grasp is free of
            collisions, else the best-scored: :mod:`~stackgrasp.pipeline.pipeline`).
        target_candidates: how many detections ``clear`` may run stage 2 on.
        clear_min_score_ratio: ``clear`` moves from the first target only to a detection scoring
            at least this fraction of the first target's score (0: any of the candidates). 0.9:
            on the first frames of bench sim's 840 piles of seeds 0, 1 and 2 (models + TTA), the
            moves scoring below it left a top-layer object of its class for another object 17
            times and the other way once; those above it, 0 times and 6 times.
        cover_rise_m, cover_min_area_m2: a detection is *covered* when, where its box overlaps
            another detection's, the depth image shows at least ``cover_min_area_m2`` of that one's
            surface more than ``cover_rise_m`` above its own top (:mod:`~stackgrasp.pipeline.occlusion`);
            covered detections among the first ``target_candidates`` are tried after the others
            (``cover_rise_m=None``: no test, the paper's order).
        cover_band_m: the detection's own top is taken within this distance (metres) of the
            overlap (``None``: over all of its part outside the other box).
        avoid_iou: a detection overlapping one of the caller's ``avoid_boxes`` at a rotated IoU
            above this is tried last (:mod:`~stackgrasp.pipeline.pipeline`).
        stroke_m: the gripper's widest opening (2F-85: 0.085 m); openings are clamped to it.
        finger_width_m, finger_thickness_m: finger pad size across / along the closing direction.
        zone_width: landing-zone width from the ``gripper`` (``finger_width_m``) or the ``rect``'s ``h``.
        collision_tolerance_m: a zone point higher than the fingertips (or a palm-footprint point
            higher than the palm) by more than this is a collision. 0.5 mm: only rounding is
            forgiven (in bench sim, grasps executed with a clearance between -3 and 0 mm touched
            a neighbour 9 times in 10; with a 3 mm tolerance they counted as clear).
        finger_length_m: fingertips to the palm's underside (``None``: no palm check, no bite cap).
        min_bite_m, min_clearance_m: the thin-object rule of :mod:`~stackgrasp.pipeline.depth`: the TCP
            goes at least ``min_bite_m`` below the object's top but stays ``min_clearance_m`` above
            the corners' surface (``None``: off). Top-1 success of the simulated gripper on 354 held-out
            objects (``eval sim-grasps --scenes 138 --seed 1``, rank): 89.0 % with it, 87.0 % without.
        raise_min_bite_m, raise_min_bite_fraction: with the collision-aware choice on, a colliding
            grasp is raised until clear (``min_clearance_m`` above what stopped it) when its
            fingertips stay ``max(raise_min_bite_m, raise_min_bite_fraction * bite)`` below the
            target's top, ``bite`` being how far below it they were (the rule "Raise" of
            :mod:`~stackgrasp.pipeline.collision`; ``None``: never raised).
        palm_margin_m: the TCP goes at most ``finger_length_m - palm_margin_m`` below the object's
            top (the bite cap of :mod:`~stackgrasp.pipeline.depth`).
        sweep_check: also check the strip the closing fingers sweep, off the target box
            (:func:`~stackgrasp.pipeline.collision.sweep_clearance`).
        palm_along_m, palm_across_m: the palm's footprint along / across the closing direction.
            Defaults: the simulated gripper's (``GripperConfig``: 45 mm fingers, a 13 x 4 cm palm,
            the labels' 5 mm palm margin).
        centre_too_wide: a rectangle wider than the stroke is moved along its closing line to the
            middle of what it straddles, with the stroke as its opening, when that fits
            (:func:`~stackgrasp.pipeline.collision.centre_in_stroke`); else it stays as predicted.
        opening_margin_m: added to the rectangle's opening (the simulated labels' ``w`` already
            holds a 2 cm margin, so 0 by default).
        grasp_depth_m: ``centre`` / ``top``: how far below the surface the TCP goes.
        surface_clearance_m: the TCP stops this far above the surface the corners rule finds.
        depth_window_px: radius ``r`` of the ``(2r+1)^2`` depth windows (fallbacks, ``centre``).
        crop_margin, crop_min_side: the stage-2 crop (:func:`~stackgrasp.data.crop.crop_matrix`);
            they must match the crops the grasp model was trained on.
        target_dilation: a grasp is kept when its centre lies in the target box with ``w`` and
            ``h`` times this factor.
        max_grasps: at most this many grasps in the result (best first; 0 = all).
        detector_conf_threshold: stage-1 score threshold (``None``: the detector's own).
        detector_tta: stage-1 test-time augmentation: ``None`` (one view) or view names of
            :data:`~stackgrasp.models.detection.tta.D4_VIEWS` whose detections are fused (each
            view costs one more stage-1 forward).
        stage2_pre_nms_top_k: best stage-2 anchors decoded and passed to its rotated NMS
            (``None``: the grasp model's own ``pre_nms_top_k``). The top grasp never depends on
            it; the NMS cost grows with its square (100 candidates cost ~10-20 ms on one CPU thread).
        rigid_tolerance: tolerance of the ``T_base_cam`` rigidity check.
    """

    depth_rule: str = "corners"
    collision_aware: str = "off"
    target_choice: str = "score"
    target_candidates: int = 3
    clear_min_score_ratio: float = 0.9
    cover_rise_m: float | None = 0.008
    cover_min_area_m2: float = 50e-6
    cover_band_m: float | None = 0.012
    avoid_iou: float = 0.5
    stroke_m: float = 0.085
    finger_width_m: float = 0.022
    finger_thickness_m: float = 0.008
    zone_width: str = "gripper"
    collision_tolerance_m: float = 0.0005
    finger_length_m: float | None = 0.045
    palm_margin_m: float = 0.005
    min_bite_m: float | None = 0.008
    min_clearance_m: float = 0.002
    raise_min_bite_m: float | None = 0.01
    raise_min_bite_fraction: float = 0.5
    palm_along_m: float = 0.13
    palm_across_m: float = 0.04
    sweep_check: bool = True
    opening_margin_m: float = 0.0
    centre_too_wide: bool = True
    grasp_depth_m: float = 0.02
    surface_clearance_m: float = 0.005
    depth_window_px: int = 2
    crop_margin: float = DEFAULT_MARGIN
    crop_min_side: float = DEFAULT_MIN_SIDE
    target_dilation: float = 1.15
    max_grasps: int = 10
    detector_conf_threshold: float | None = None
    detector_tta: tuple[str, ...] | None = None
    stage2_pre_nms_top_k: int | None = None
    rigid_tolerance: float = 1e-4

    def validate(self) -> PipelineConfig:
        """Raise a one-line :class:`StackgraspError` on a bad value; returns ``self``."""
        if self.depth_rule not in DEPTH_RULES:
            raise StackgraspError(f"depth_rule must be one of {', '.join(DEPTH_RULES)}, got {self.depth_rule!r}")
        if self.collision_aware not in COLLISION_MODES:
            raise StackgraspError(f"collision_aware must be one of {', '.join(COLLISION_MODES)}, got {self.collision_aware!r}")
        if self.detector_tta is not None:
            from stackgrasp.models.detection.tta import check_views

            self.detector_tta = check_views(self.detector_tta)
        if self.target_choice not in TARGET_CHOICES:
            raise StackgraspError(f"target_choice must be one of {', '.join(TARGET_CHOICES)}, got {self.target_choice!r}")
        if isinstance(self.target_candidates, bool) or not isinstance(self.target_candidates, int) or self.target_candidates < 1:
            raise StackgraspError(f"target_candidates must be a whole number >= 1, got {self.target_candidates!r}")
        if not 0.0 <= self.clear_min_score_ratio <= 1.0:
            raise StackgraspError(f"clear_min_score_ratio must be in [0, 1], got {self.clear_min_score_ratio}")
        if self.cover_rise_m is not None and not self.cover_rise_m >= 0:
            raise StackgraspError(f"cover_rise_m must be >= 0 (or None), got {self.cover_rise_m}")
        if not self.cover_min_area_m2 > 0:
            raise StackgraspError(f"cover_min_area_m2 must be > 0 (m^2), got {self.cover_min_area_m2}")
        if self.cover_band_m is not None and not 0 < self.cover_band_m < float("inf"):
            raise StackgraspError(f"cover_band_m must be > 0 metres (or None), got {self.cover_band_m}")
        if not 0.0 <= self.avoid_iou < 1.0:
            raise StackgraspError(f"avoid_iou must be in [0, 1), got {self.avoid_iou}")
        if self.zone_width not in ("gripper", "rect"):
            raise StackgraspError(f"zone_width must be 'gripper' or 'rect', got {self.zone_width!r}")
        for name in ("stroke_m", "finger_width_m", "finger_thickness_m", "target_dilation", "crop_min_side"):
            if not getattr(self, name) > 0:
                raise StackgraspError(f"{name} must be positive, got {getattr(self, name)}")
        if self.finger_length_m is not None and not self.finger_length_m > self.palm_margin_m:
            raise StackgraspError(f"finger_length_m must exceed palm_margin_m ({self.palm_margin_m}), got {self.finger_length_m}")
        for name in ("palm_along_m", "palm_across_m"):
            if not getattr(self, name) > 0:
                raise StackgraspError(f"{name} must be positive, got {getattr(self, name)}")
        if self.raise_min_bite_m is not None and not self.raise_min_bite_m >= 0:
            raise StackgraspError(f"raise_min_bite_m must be >= 0 (metres, or None), got {self.raise_min_bite_m}")
        if not 0.0 <= self.raise_min_bite_fraction <= 1.0:
            raise StackgraspError(f"raise_min_bite_fraction must be in [0, 1], got {self.raise_min_bite_fraction}")
        if self.min_bite_m is not None and not self.min_bite_m >= 0:
            raise StackgraspError(f"min_bite_m must be >= 0 (or None), got {self.min_bite_m}")
        for name in ("palm_margin_m", "min_clearance_m", "collision_tolerance_m", "opening_margin_m", "grasp_depth_m", "surface_clearance_m", "crop_margin",
                     "depth_window_px", "max_grasps"):
            if not getattr(self, name) >= 0:
                raise StackgraspError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.stage2_pre_nms_top_k is not None and self.stage2_pre_nms_top_k < 1:
            raise StackgraspError(f"stage2_pre_nms_top_k must be at least 1 (or None), got {self.stage2_pre_nms_top_k}")
        return self

    @property
    def max_bite_m(self) -> float | None:
        """The deepest the TCP goes below the object's top, ``finger_length_m - palm_margin_m`` (``None``: no cap)."""
        return None if self.finger_length_m is None else self.finger_length_m - self.palm_margin_m

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PipelineConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise StackgraspError(f"unknown pipeline config keys: {', '.join(unknown)}")
        return cls(**d).validate()
