"""Click options shared by the commands that run the pipeline (``demo``, ``run sim``, ``bench sim``, ``predict scene``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

__all__ = ["avoid_failed_option", "backend_option", "collision_aware_option", "executor_options", "pipeline_options"]

COLLISION_CHOICES = ("on", "off", "rank", "reject")
"""The keys of :data:`stackgrasp.loop.demo.COLLISION_CHOICES` (not imported: the CLI starts without torch)."""


def collision_aware_option(default: str) -> Callable[[Any], Any]:
    return click.option(
        "--collision-aware", type=click.Choice(list(COLLISION_CHOICES)), default=default, show_default=True,
        help="on: colliding grasps (fingers or palm landing on something higher) go last and a detection whose best "
             "grasp is clear is preferred; rank / reject: act on the grasps only; off: only report.")


backend_option = click.option(
    "--backend", type=click.Choice(["auto", "torch", "onnxruntime"]), default="auto", show_default=True,
    help="Where the two networks run: eager PyTorch or ONNX Runtime (exported once per checkpoint); auto: "
         "onnxruntime where it is installed (the faster one: stackgrasp bench backends), else torch.")


def pipeline_options(collision_default: str) -> Callable[[Any], Any]:
    """``--collision-aware`` (default ``collision_default``), ``--depth-rule``, ``--clearance``, ``--tta`` and ``--backend``."""
    options = (
        collision_aware_option(collision_default),
        click.option("--depth-rule", type=click.Choice(["corners", "centre", "top"]), default="corners", show_default=True,
                     help="Grasp depth rule of the pipeline (corners: the paper's)."),
        click.option("--clearance", default=0.005, show_default=True, type=float,
                     help="Metres the TCP stops above the surface the corners rule finds (the pipeline's surface_clearance_m)."),
        click.option("--tta", is_flag=True,
                     help="Stage-1 test-time augmentation: fuse the detections of the 8 flips / quarter turns of each frame "
                          "(8 stage-1 forwards per frame; the pipeline's detector_tta)."),
        backend_option,
    )

    def decorate(f: Any) -> Any:
        for option in reversed(options):
            f = option(f)
        return f

    return decorate


avoid_failed_option = click.option(
    "--avoid-failed/--repeat-failed", "avoid_failed", default=True, show_default=True,
    help="Skip grasps that repeat one that failed and try other objects before one that failed, until the next "
         "success (--repeat-failed: the paper's loop).")


def executor_options(f: Any) -> Any:
    """``--executor local|ray`` and ``--address`` (:func:`stackgrasp.utils.parallel.run_jobs`)."""
    f = click.option("--address", default=None,
                     help="Ray cluster to join ('auto', or ray://HOST:10001) [default: start a local Ray with --workers CPUs].")(f)
    return click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
                        help="local: worker processes on this machine; ray: Ray tasks (a local instance, or the cluster "
                             "at --address). The output does not depend on it.")(f)
