"""``stackgrasp bench ...``: benchmarks that print figures (never unit tests)."""

from __future__ import annotations

import click

from stackgrasp.utils.io import write_json_atomic


@click.group("bench")
def bench_group() -> None:
    """Time the package's hot paths; each prints a table and ratios to a baseline from the same run."""


def _report_latency(rows: list, repeats: int, json_path: str | None, image: str | None = None) -> None:
    """Print a latency table and its run settings (``image``: what the models ran on, when it
    is not the default); write them as JSON when asked."""
    import torch

    from stackgrasp.benchmarks.timing import latency_table

    click.echo(latency_table(rows))
    click.echo(f"torch threads = {torch.get_num_threads()}; medians of {repeats} runs; batch 1, fp32"
               + (f"; input: {image}" if image else ""))
    if json_path:
        extra = {"image": image} if image else {}
        write_json_atomic(json_path, {"threads": torch.get_num_threads(), **extra, "models": [r.to_json() for r in rows]})


@bench_group.command("geometry")
@click.option("--boxes", "n_iou", default=1000, show_default=True, help="N for the N x N rbox_iou timing.")
@click.option("--nms-boxes", "n_nms", default=1000, show_default=True, help="Boxes for the NMS timing.")
@click.option("--repeats", default=5, show_default=True, help="Timed runs per operation (median reported).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the figures as JSON.")
def bench_geometry(n_iou: int, n_nms: int, repeats: int, json_path: str | None) -> None:
    """rbox_iou and rbox_nms: exact (shapely) vs fast (torch) path."""
    from stackgrasp.benchmarks.geometry import run_geometry_benchmark

    result = run_geometry_benchmark(n_iou=n_iou, n_nms=n_nms, repeats=repeats)
    click.echo(result.table())
    if json_path:
        write_json_atomic(json_path, result.to_json())


@bench_group.command("grasp")
@click.option("--weights", type=click.Path(dir_okay=False), multiple=True,
              help="Checkpoint(s) to time besides the paper's g-resnet50 at 320 [default: models/cornell-rgd.pt if present].")
@click.option("--model", "names", multiple=True, default=("g-resnet50",), show_default=True,
              help="Named variants to time with random weights.")
@click.option("--repeats", default=20, show_default=True, help="Timed runs per step (median reported).")
@click.option("--threads", default=0, help="torch intra-op threads (0: leave as is).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the figures as JSON.")
def bench_grasp(weights: tuple[str, ...], names: tuple[str, ...], repeats: int, threads: int, json_path: str | None) -> None:
    """Per-image latency (batch 1, CPU): preprocess / forward / decode+NMS, and total / forward and / bare backbone."""
    from pathlib import Path

    import torch

    from stackgrasp.benchmarks.grasp import measure_grasp_latency
    from stackgrasp.models.grasp.detector import build_grasp_model, load_grasp_model

    if threads:
        torch.set_num_threads(threads)
    rows = [measure_grasp_latency(build_grasp_model(n), n, repeats=repeats) for n in names]
    if not weights and Path("models/cornell-rgd.pt").is_file():
        weights = ("models/cornell-rgd.pt",)
    for w in weights:
        rows.append(measure_grasp_latency(load_grasp_model(w), Path(w).name, repeats=repeats))
    _report_latency(rows, repeats, json_path)


@bench_group.command("grasp-train")
@click.option("--weights", type=click.Path(dir_okay=False),
              help="Checkpoint whose architecture to time [default: models/cornell-rgd.pt if present, else --model].")
@click.option("--model", "name", default="g-resnet18", show_default=True, help="Named variant, when no checkpoint is used.")
@click.option("--batch-size", default=16, show_default=True, type=click.IntRange(min=1), help="Images per training step.")
@click.option("--repeats", default=3, show_default=True, type=click.IntRange(min=1), help="Timed steps per mode (median reported).")
@click.option("--threads", default=0, help="torch intra-op threads (0: leave as is).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the figures as JSON.")
def bench_grasp_train(weights: str | None, name: str, batch_size: int, repeats: int, threads: int, json_path: str | None) -> None:
    """Training-step time (forward + loss + backward + AdamW, CPU) in fp32 and under bf16 autocast,
    and whether this CPU computes bf16 natively (what train.amp=auto decides on)."""
    from pathlib import Path

    import torch

    from stackgrasp.benchmarks.grasp import measure_train_step
    from stackgrasp.engine.trainer import native_bf16
    from stackgrasp.models.grasp.detector import build_grasp_model, load_grasp_model

    if threads:
        torch.set_num_threads(threads)
    if weights is None and Path("models/cornell-rgd.pt").is_file():
        weights = "models/cornell-rgd.pt"
    model, label = (load_grasp_model(weights), Path(weights).name) if weights else (build_grasp_model(name), name)
    rows = measure_train_step(model, label, batch_size=batch_size, repeats=repeats)
    base = rows[0].step_ms
    click.echo(f"{'model':<16} {'amp':<5} {'step (ms)':>10} {'img/s':>7} {'time / fp32':>12}")
    for r in rows:
        click.echo(f"{r.name:<16} {r.amp:<5} {r.step_ms:>10.0f} {r.images_per_second:>7.1f} {r.step_ms / base:>12.2f}")
    native = native_bf16(torch.device("cpu"))
    click.echo(f"torch threads = {torch.get_num_threads()}; batch {batch_size}; medians of {repeats} steps; "
               f"native bf16 on this CPU: {'yes' if native else 'no'} (train.amp=auto uses {'bf16' if native else 'fp32'})")
    if json_path:
        write_json_atomic(json_path, {"threads": torch.get_num_threads(), "native_bf16": native, "steps": [r.to_json() for r in rows]})


@bench_group.command("detector")
@click.option("--weights", type=click.Path(dir_okay=False), multiple=True,
              help="Checkpoint(s) to time besides the named variants [default: models/sim-detector.pt if present].")
@click.option("--model", "names", multiple=True, default=("r-yolov3", "r-yolov3-tiny"), show_default=True,
              help="Named variants (416 px, 10 classes) to time with random weights.")
@click.option("--image", "image_path", type=click.Path(dir_okay=False, exists=True),
              help="Time on this RGB image (a scene gives a trained model a realistic NMS load) [default: a random frame].")
@click.option("--size", default="480x640", show_default=True, help="HxW of the random frame.")
@click.option("--repeats", default=20, show_default=True, help="Timed runs per step (median reported).")
@click.option("--threads", default=0, help="torch intra-op threads (0: leave as is).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the figures as JSON.")
def bench_detector(weights: tuple[str, ...], names: tuple[str, ...], image_path: str | None, size: str, repeats: int,
                   threads: int, json_path: str | None) -> None:
    """Stage-1 latency (batch 1, CPU, fp32): letterbox / forward / decode+NMS, total / forward and / backbone."""
    from pathlib import Path

    import torch

    from stackgrasp.benchmarks.detector import measure_detector_latency
    from stackgrasp.models.detection.yolo import build_yolo_model, load_yolo_model

    try:
        hw = tuple(int(v) for v in size.lower().split("x"))
        if len(hw) != 2 or min(hw) < 1:
            raise ValueError
    except ValueError:
        raise click.BadParameter(f"expected HxW such as 480x640, got {size!r}", param_hint="--size") from None
    image = None
    if image_path:
        from stackgrasp.data.detection import read_rgb

        image = read_rgb(image_path)
    if threads:
        torch.set_num_threads(threads)
    rows = [measure_detector_latency(build_yolo_model(n, num_classes=10), n, image, hw, repeats) for n in names]
    if not weights and Path("models/sim-detector.pt").is_file():
        weights = ("models/sim-detector.pt",)
    for w in weights:
        rows.append(measure_detector_latency(load_yolo_model(w), Path(w).name, image, hw, repeats))
    frame = image_path or f"random {hw[0]}x{hw[1]} frame"
    _report_latency(rows, repeats, json_path, image=frame)
