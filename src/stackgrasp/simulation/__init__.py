"""Stacked-pile simulation in PyBullet (DIRECT mode, CPU TinyRenderer, no assets downloaded).

* :mod:`~stackgrasp.simulation.objects` -- the 22-instance object catalogue and body builder.
* :mod:`~stackgrasp.simulation.scene` -- table, piles (VGN-style drop box), settling.
* :mod:`~stackgrasp.simulation.camera` -- D415-like top-down RGB-D camera.
* :mod:`~stackgrasp.simulation.labels` -- visibility, top-layer flags, rotated boxes, support graph.
* :mod:`~stackgrasp.simulation.gripper`, :mod:`~stackgrasp.simulation.grasps` -- a 2F-85-like
  gripper and grasp labels validated by trying them.
* :mod:`~stackgrasp.simulation.dataset` -- resumable, deterministic dataset generation.
* :mod:`~stackgrasp.simulation.export` -- stage-2 crops in Cornell layout.
* the paper's scattered-stacking augmentation lives in :mod:`stackgrasp.data.augment` (a data transform; re-exported here).
* :mod:`~stackgrasp.simulation.card` -- split files and the dataset card.
* :mod:`~stackgrasp.simulation.preview` -- labels drawn over images.
* :mod:`~stackgrasp.simulation.bullet` -- the one PyBullet import (clear error when missing).

PyBullet (and torch, through :mod:`stackgrasp.geometry`) are imported lazily, so importing
this package is cheap and works without PyBullet.
"""

from stackgrasp.data.augment import AugmentConfig, augment_scattered_stacking
from stackgrasp.simulation.camera import CameraIntrinsics, SimCamera, d415_intrinsics, top_down_pose
from stackgrasp.simulation.card import dataset_statistics, write_dataset_card, write_splits
from stackgrasp.simulation.dataset import RenderConfig, simulate_dataset, simulate_scene
from stackgrasp.simulation.export import export_cornell
from stackgrasp.simulation.grasps import GraspConfig
from stackgrasp.simulation.objects import CATALOGUE, CATEGORIES, ObjectSpec, get_spec
from stackgrasp.simulation.preview import draw_labels, render_preview
from stackgrasp.simulation.scene import PileWorld, SceneConfig, make_scene

__all__ = [
    "CATALOGUE",
    "CATEGORIES",
    "AugmentConfig",
    "CameraIntrinsics",
    "GraspConfig",
    "ObjectSpec",
    "PileWorld",
    "RenderConfig",
    "SceneConfig",
    "SimCamera",
    "augment_scattered_stacking",
    "d415_intrinsics",
    "dataset_statistics",
    "draw_labels",
    "export_cornell",
    "get_spec",
    "make_scene",
    "render_preview",
    "simulate_dataset",
    "simulate_scene",
    "top_down_pose",
    "write_dataset_card",
    "write_splits",
]
