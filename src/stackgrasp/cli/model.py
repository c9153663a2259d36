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
@click.option("--ema/--no-ema", "use_ema", default=True, show_default=True,
              help="From a last.pt of a run with an EMA, export the EMA weights (what its validation scored).")
def model_export_cmd(weights: Path, out_path: Path, half: bool, int8: bool, use_ema: bool) -> None:
    """Copy a trained checkpoint (best.pt / last.pt) without training state, for shipping."""
    from stackgrasp.models.checkpoint import export_checkpoint

    out = export_checkpoint(weights, out_path, half, int8=int8, use_ema=use_ema)
    storage = ", int8 weights" if int8 else ", fp16" if half else ""
    source = f", {out['weights_source']} weights" if "weights_source" in out else ""
    click.echo(f"wrote {out_path} ({out_path.stat().st_size / 1e6:.1f} MB{storage}{source})")


@model_group.command("export-onnx")
@click.argument("weights", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False, path_type=Path), help="ONNX file to write.")
@click.option("--opset", default=17, show_default=True, type=click.IntRange(min=11), help="ONNX opset.")
@click.option("--frames", "n_frames", default=4, show_default=True, type=click.IntRange(min=0),
              help="Simulated stacked piles for the parity check (0: none; needs the sim extra).")
@click.option("--cornell", "cornell_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Also check a grasp model on the validation images of this Cornell-layout folder.")
@click.option("--images", "n_images", default=20, show_default=True, type=click.IntRange(min=1), help="Cornell images to check.")
def model_export_onnx_cmd(weights: Path, out_path: Path, opset: int, n_frames: int, cornell_dir: Path | None, n_images: int) -> None:
    """Export the network of a stage-1 or stage-2 checkpoint to ONNX (decoding and NMS stay in the package),
    then check it against PyTorch: the largest raw-output difference and the agreement of the decoded
    top-1 results on simulated frames (and Cornell crops)."""
    import torch

    from stackgrasp.benchmarks.backends import compare_networks, cornell_inputs, top1_box, top1_grasp
    from stackgrasp.models.detection.yolo import CHECKPOINT_KIND as DET
    from stackgrasp.models.onnx import export_onnx, use_onnxruntime
    from stackgrasp.pipeline.models import checkpoint_kind, load_detector, load_grasp_detector
    from stackgrasp.utils.io import file_sha256

    if not weights.is_file():
        raise click.UsageError(f"weights not found: {weights}")
    is_detector = checkpoint_kind(weights) == DET
    model = load_detector(weights) if is_detector else load_grasp_detector(weights)
    info = export_onnx(model, out_path, file_sha256(weights), opset)
    click.echo(f"wrote {out_path} ({out_path.stat().st_size / 1e6:.1f} MB): {info.kind}, input (batch, {info.channels}, "
               f"{info.input_size}, {info.input_size}), opset {info.opset}, batch dynamic")
    ort_model = use_onnxruntime(load_detector(weights) if is_detector else load_grasp_detector(weights), out_path)
    checks: list[tuple[str, list[torch.Tensor]]] = []
    if n_frames:
        checks.append((f"{n_frames} simulated frames" if is_detector else f"objects of {n_frames} simulated frames",
                       _sim_inputs(model, n_frames, is_detector)))
    if cornell_dir is not None:
        if is_detector:
            raise click.UsageError("--cornell checks grasp models; this is an object detector")
        checks.append((f"Cornell {cornell_dir.name}", cornell_inputs(cornell_dir, model, n_images)))
    for what, inputs in checks:
        row = compare_networks(model, ort_model, inputs, top1_box if is_detector else top1_grasp)
        click.echo(f"parity on {what}: max |raw diff| {row['max_abs_diff']:.2e}, decoded top-1 agree "
                   f"{int(row['top1_agree'])}/{int(row['inputs'])}")


def _sim_inputs(model, n_frames: int, is_detector: bool) -> list:
    """Stage-1 inputs of ``n_frames`` simulated piles, or stage-2 crops of their top-layer objects."""
    import numpy as np
    import torch

    from stackgrasp.data.crop import crop_object
    from stackgrasp.models.detection.inference import preprocess
    from stackgrasp.simulation import simulate_scene

    out = []
    for i in range(n_frames):
        scene = simulate_scene(i, seed=0, kind="stacked", n_objects=3 + i % 3)
        if is_detector:
            out.append(preprocess(scene.rgb, model.config.input_size)[0])
            continue
        for obj in scene.record["objects"]:
            if obj.get("top_layer") and obj.get("rbox") is not None:
                c = crop_object(scene.rgb, scene.depth, np.asarray(obj["rbox"]), model.config.input_size, model.config.channels)
                out.append(torch.from_numpy(np.ascontiguousarray(c.image.transpose(2, 0, 1))))
    return out
