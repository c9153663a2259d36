"""``stackgrasp model ...``: facts about the model variants."""

from __future__ import annotations

from pathlib import Path

import click

from stackgrasp.utils.io import write_json_atomic


@click.group("model")
def model_group() -> None:
    """Inspect model variants."""


@model_group.command("info")
@click.argument("name")
@click.option("--classes", type=int, default=None, help="Object classes (stage-1 detectors only).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), help="Also write the facts as JSON.")
def model_info_cmd(name: str, classes: int | None, json_path: Path | None) -> None:
    """Learnable parameters and output shapes of model NAME (e.g. g-resnet50, r-yolov3)."""
    from stackgrasp.models.registry import model_info

    info = model_info(name, classes)
    click.echo(f"model       {info['name']}")
    click.echo(f"parameters  {info['parameters']:,}")
    click.echo(f"input       {info['input']}")
    for shape in info["outputs"]:
        click.echo(f"output      {shape}")
    if json_path:
        write_json_atomic(json_path, info)


@model_group.command("export")
@click.argument("weights", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Checkpoint to write.")
@click.option("--half/--no-half", default=True, show_default=True, help="Store the weights in fp16 (about half the size).")
@click.option(
    "--int8",
    is_flag=True,
    help="Store conv/linear weights as int8 with one scale per output channel (about a quarter of fp32); "
    "re-measure the accuracy of the file.",
)
def model_export_cmd(weights: Path, out_path: Path, half: bool, int8: bool) -> None:
    """Copy a trained checkpoint (best.pt / last.pt) without training state, for shipping."""
    from stackgrasp.models.checkpoint import export_checkpoint

    export_checkpoint(weights, out_path, half, int8=int8)
    storage = ", int8 weights" if int8 else ", fp16" if half else ""
    click.echo(f"wrote {out_path} ({out_path.stat().st_size / 1e6:.1f} MB{storage})")
