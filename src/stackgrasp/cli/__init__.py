"""The ``stackgrasp`` command line: a thin layer over the library.

Each verb lives in its own module (``cli/eval.py``, ``cli/bench.py``, ...) and only parses
arguments, calls library functions and prints results.
"""

from __future__ import annotations

import sys

import click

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
def demo() -> None:
    """Clear a simulated pile end to end (not built yet)."""
    click.echo(
        "stackgrasp demo: the simulated pile-clearing demo is not built yet "
        "(it needs the simulator, both trained models and the sequential loop). "
        "Try `stackgrasp eval --help` or `stackgrasp bench --help`."
    )


def _register() -> None:
    from stackgrasp.cli import bench, data, eval as eval_cli, model, predict, train

    main.add_command(data.data_group)
    main.add_command(train.train_group)
    main.add_command(eval_cli.eval_group)
    main.add_command(predict.predict_group)
    main.add_command(model.model_group)
    main.add_command(bench.bench_group)

    from stackgrasp.cli import detector

    train.train_group.add_command(detector.train_detector)
    eval_cli.eval_group.add_command(detector.eval_detector)
    predict.predict_group.add_command(detector.predict_detector)
    data.data_group.add_command(detector.anchors_cmd)


_register()
