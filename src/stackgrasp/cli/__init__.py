"""The ``stackgrasp`` command line: a thin layer over the library.

Each verb lives in its own module (``cli/eval.py``, ``cli/bench.py``, ...) and only parses
arguments, calls library functions and prints results.
"""

from __future__ import annotations

import sys

import click

from stackgrasp.cli.options import pipeline_options
from stackgrasp import __version__
from stackgrasp.errors import StackgraspError


class _Group(click.Group):
    """A click group that turns the package's input errors into one clear line, not a traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except StackgraspError as err:
            click.echo(f"error: {err}", err=True)
            sys.exit(2)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="stackgrasp")
def main() -> None:
    """Two-stage grasp detection for clearing stacked piles (R-YOLOv3 + G-ResNet)."""


@main.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False), help="Run folder [default: runs/demo-DATE-TIME].")
@click.option("--objects", "n_objects", default=5, show_default=True, type=int, help="Objects in the pile.")
@click.option("--seed", default=0, show_default=True, type=int, help="Pile seed.")
@click.option("--detector-weights", type=click.Path(dir_okay=False), help="Stage-1 checkpoint [default: models/sim-detector.pt].")
@click.option("--grasp-weights", type=click.Path(dir_okay=False),
              help="Stage-2 checkpoint [default: models/sim-grasp.pt; models/cornell-rgd.pt while it does not exist].")
@pipeline_options("on")
@click.option("--threads", default=2, show_default=True, type=int, help="torch intra-op threads (0: leave as is).")
def demo(out_dir: str | None, n_objects: int, seed: int, detector_weights: str | None, grasp_weights: str | None,
         collision_aware: str, depth_rule: str, clearance: float, tta: bool, backend: str, threads: int) -> None:
    """Clear a simulated pile of stacked objects end to end with the committed models: a line per attempt,
    an annotated frame per step, a contact sheet and a summary in the run folder."""
    from stackgrasp.loop.demo import run_demo

    if threads:
        import torch

        torch.set_num_threads(threads)
    run_demo(out_dir, n_objects, seed, detector_weights, grasp_weights, collision_aware, echo=click.echo,
             depth_rule=depth_rule, clearance=clearance, backend=None if backend == "auto" else backend, tta=tta)


def _register() -> None:
    from stackgrasp.cli import bench, calibrate, data, eval as eval_cli, model, predict, run, train

    main.add_command(data.data_group)
    main.add_command(train.train_group)
    main.add_command(eval_cli.eval_group)
    main.add_command(predict.predict_group)
    main.add_command(model.model_group)
    main.add_command(bench.bench_group)
    main.add_command(run.run_group)
    main.add_command(calibrate.calibrate_group)

    from stackgrasp.cli import detector

    train.train_group.add_command(detector.train_detector)
    eval_cli.eval_group.add_command(detector.eval_detector)
    predict.predict_group.add_command(detector.predict_detector)
    data.data_group.add_command(detector.anchors_cmd)


_register()
