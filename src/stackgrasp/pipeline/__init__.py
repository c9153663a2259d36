"""The two-stage pipeline: an RGB-D frame -> the top-layer object and ranked 3D grasps on it.

* :mod:`~stackgrasp.pipeline.pipeline` -- :class:`GraspPipeline`, :class:`PipelineResult`,
  :class:`Grasp3D`, :func:`load_pipeline` (the steps and their order).
* :mod:`~stackgrasp.pipeline.config` -- :class:`PipelineConfig`.
* :mod:`~stackgrasp.pipeline.depth` -- the grasp depth rules (``corners``, ``centre``, ``top``).
* :mod:`~stackgrasp.pipeline.frames` -- rectangle + depth -> pose, :func:`check_rigid`.
* :mod:`~stackgrasp.pipeline.collision` -- finger landing zones, collision-aware order.
* :mod:`~stackgrasp.pipeline.models` -- default model files and loading.
* :mod:`~stackgrasp.pipeline.io` -- depth / intrinsics / pose files of one frame.
* :mod:`~stackgrasp.pipeline.overlay` -- the annotated frame.

Usage::

    from stackgrasp.pipeline import PipelineConfig, load_pipeline
    pipe = load_pipeline("models/sim-detector.pt", "models/sim-grasp.pt", PipelineConfig(collision_aware="rank"))
    res = pipe(rgb, depth, intrinsics, T_base_cam)        # T_base_cam = T_base_hand @ T_hand_eye
    if res.grasps:
        T_base_grasp, width = res.grasps[0].T_base_grasp, res.grasps[0].opening_m
"""

from stackgrasp.pipeline.config import PipelineConfig
from stackgrasp.pipeline.frames import check_rigid
from stackgrasp.pipeline.models import default_weights, resolve_weights
from stackgrasp.pipeline.pipeline import Grasp3D, GraspPipeline, PipelineResult, load_pipeline, target_order

__all__ = [
    "Grasp3D",
    "GraspPipeline",
    "PipelineConfig",
    "PipelineResult",
    "check_rigid",
    "default_weights",
    "load_pipeline",
    "resolve_weights",
    "target_order",
]
