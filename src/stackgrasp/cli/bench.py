"""``stackgrasp bench ...``: benchmarks that print figures (never unit tests)."""

from __future__ import annotations

import click

from stackgrasp.cli.options import avoid_failed_option, backend_option, executor_options, pipeline_options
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
    """rbox_iou and rbox_nms: exact (shapely) vs fast (NumPy clipping with exact fallback) path."""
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


@bench_group.command("pipeline")
@click.option("--frames", "n_frames", default=6, show_default=True, type=click.IntRange(min=1), help="Frames to run on.")
@click.option("--repeats", default=3, show_default=True, type=click.IntRange(min=1), help="Timed runs per frame.")
@click.option("--data", "data_dir", type=click.Path(file_okay=False),
              help="A simulated dataset folder to take the frames from [default: stacked piles simulated in-process].")
@click.option("--seed", default=0, show_default=True, help="Seed of the in-process piles.")
@click.option("--detector-weights", type=click.Path(dir_okay=False), help="Stage-1 checkpoint [default: models/sim-detector.pt].")
@click.option("--grasp-weights", type=click.Path(dir_okay=False),
              help="Stage-2 checkpoint [default: models/sim-grasp.pt, else models/cornell-rgd.pt].")
@click.option("--stage2-top-k", type=click.IntRange(min=1),
              help="Stage-2 candidates passed to NMS [default: the grasp model's pre_nms_top_k].")
@backend_option
@click.option("--threads", default=0, type=click.IntRange(min=0), help="torch intra-op threads (0: leave as is).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the figures as JSON.")
def bench_pipeline(n_frames: int, repeats: int, data_dir: str | None, seed: int, detector_weights: str | None,
                   grasp_weights: str | None, stage2_top_k: int | None, backend: str, threads: int, json_path: str | None) -> None:
    """Two-stage pipeline per frame (CPU, fp32): stage 1 / crop / stage 2 / depth+3D / total, and
    total / (stage-1 forward + stage-2 forward) from the same run."""
    import torch

    from stackgrasp.benchmarks.pipeline import bench_grasp_weights, dataset_frames, run_pipeline_benchmark, simulated_frames
    from stackgrasp.pipeline import PipelineConfig, load_pipeline

    if threads:
        torch.set_num_threads(threads)
    grasp_path, note = bench_grasp_weights(grasp_weights)
    pipe = load_pipeline(detector_weights, grasp_path, PipelineConfig(stage2_pre_nms_top_k=stage2_top_k),
                         backend=None if backend == "auto" else backend)
    frames = dataset_frames(data_dir, n_frames) if data_dir else simulated_frames(n_frames, seed)
    result = run_pipeline_benchmark(pipe, frames, repeats)
    if note:
        result.notes.append(note)
    top_k = stage2_top_k or pipe.grasp_model.config.pre_nms_top_k
    result.notes.append(f"models: {detector_weights or 'models/sim-detector.pt'} + {grasp_path.name} "
                        f"(stage-2 NMS over the best {top_k}) on {pipe.backend}; frames: "
                        + (data_dir if data_dir else f"{n_frames} simulated stacked piles, seed {seed}"))
    click.echo(result.table())
    if json_path:
        write_json_atomic(json_path, result.to_json())


@bench_group.command("backends")
@click.option("--frames", "n_frames", default=6, show_default=True, type=click.IntRange(min=1), help="Simulated piles to run on.")
@click.option("--repeats", default=3, show_default=True, type=click.IntRange(min=1), help="Timed runs per frame and backend.")
@click.option("--seed", default=0, show_default=True, help="Seed of the in-process piles.")
@click.option("--detector-weights", type=click.Path(dir_okay=False), help="Stage-1 checkpoint [default: models/sim-detector.pt].")
@click.option("--grasp-weights", type=click.Path(dir_okay=False),
              help="Stage-2 checkpoint [default: models/sim-grasp.pt, else models/cornell-rgd.pt].")
@click.option("--cornell", "cornell_dir", type=click.Path(file_okay=False),
              help="Also compare stage 2 on the validation images of this Cornell-layout folder.")
@click.option("--images", "n_images", default=50, show_default=True, type=click.IntRange(min=1), help="Cornell images to compare.")
@click.option("--threads", default=0, type=click.IntRange(min=0), help="Intra-op threads of both backends (0: leave torch's as is).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the figures as JSON.")
def bench_backends(n_frames: int, repeats: int, seed: int, detector_weights: str | None, grasp_weights: str | None,
                   cornell_dir: str | None, n_images: int, threads: int, json_path: str | None) -> None:
    """Eager PyTorch against ONNX Runtime in the same run (CPU, fp32): each stage's network and the whole
    pipeline, the ratios, and whether the decoded top-1 results agree."""
    import torch

    from stackgrasp.benchmarks.backends import cornell_inputs, run_backends_benchmark
    from stackgrasp.benchmarks.pipeline import bench_grasp_weights, simulated_frames
    from stackgrasp.pipeline import PipelineConfig, load_pipeline

    if threads:
        torch.set_num_threads(threads)
    grasp_path, note = bench_grasp_weights(grasp_weights)
    cfg = PipelineConfig(collision_aware="rank")
    eager = load_pipeline(detector_weights, grasp_path, cfg, backend="torch")
    ort = load_pipeline(detector_weights, grasp_path, cfg, backend="onnxruntime")
    frames = simulated_frames(n_frames, seed)
    cornell = cornell_inputs(cornell_dir, eager.grasp_model, n_images) if cornell_dir else None
    result = run_backends_benchmark(eager, ort, frames, repeats, cornell)
    if note:
        result.notes.append(note)
    result.notes.append(f"models: {detector_weights or 'models/sim-detector.pt'} + {grasp_path.name}; frames: "
                        f"{n_frames} simulated stacked piles, seed {seed}")
    click.echo(result.table())
    if json_path:
        write_json_atomic(json_path, result.to_json())


@bench_group.command("sim")
@click.option("--objects", "objects", default="2-8", show_default=True, help="Pile sizes: a range 2-8, a list 2,4,8 or one size.")
@click.option("--trials", default=40, show_default=True, type=int, help="Trials (fresh piles) per pile size.")
@click.option("--workers", default=2, show_default=True, type=int, help="Worker processes (the figures do not depend on it).")
@click.option("--perception", type=click.Choice(["models", "oracle-detection", "oracle"]), default="models", show_default=True,
              help="models: both learned stages; oracle-detection: true top objects + learned grasps; oracle: also validated grasps.")
@pipeline_options("off")
@click.option("--seed", default=0, show_default=True, type=int, help="Benchmark seed (trial piles derive from it).")
@avoid_failed_option
@click.option("--detector-weights", type=click.Path(dir_okay=False), help="Stage-1 checkpoint [default: models/sim-detector.pt].")
@click.option("--grasp-weights", type=click.Path(dir_okay=False),
              help="Stage-2 checkpoint [default: models/sim-grasp.pt; models/cornell-rgd.pt while it does not exist].")
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Folder of trial results and run logs; a rerun resumes it [default: runs/bench-sim/PERCEPTION-collision-CA-seedS].")
@click.option("--save-frames", is_flag=True, help="Keep every capture (colour + depth PNG) in the run logs.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the figures as JSON.")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False), help="Draw the bar plot beside the paper's (PNG).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@executor_options
def bench_sim(objects: str, trials: int, workers: int, perception: str, collision_aware: str, depth_rule: str, clearance: float,
              tta: bool, backend: str, executor: str, address: str | None, seed: int, avoid_failed: bool, detector_weights: str | None, grasp_weights: str | None, out_dir: str | None, save_frames: bool,
              json_path: str | None, plot_path: str | None, quiet: bool) -> None:
    """The simulated Table 5: fresh stacked piles cleared by the loop; per pile size top-object detection,
    HGSR, declutter rate, grasp success and erroneous touches per attempt, perception time."""
    from stackgrasp.benchmarks.sim import SimBenchConfig, markdown_table, parse_sizes, plot_report, run_sim_benchmark
    from stackgrasp.errors import StackgraspError

    if workers < 1:
        raise StackgraspError(f"--workers: expected at least 1, got {workers}")
    cfg = SimBenchConfig(sizes=parse_sizes(objects), trials=trials, perception=perception, collision_aware=collision_aware,
                         seed=seed, detector_weights=detector_weights, grasp_weights=grasp_weights, depth_rule=depth_rule,
                         clearance=clearance, tta=tta, avoid_failed=avoid_failed, save_frames=save_frames,
                         backend=None if backend == "auto" else backend).validate()
    for note in cfg.notes:
        click.echo(f"note: {note}", err=True)
    out = out_dir or f"runs/bench-sim/{perception}-collision-{collision_aware}-seed{seed}"
    report = run_sim_benchmark(cfg, out, workers=workers, progress=not quiet, executor=executor, address=address)
    click.echo(markdown_table(report))
    c = report["config"]
    click.echo(f"perception {perception}{' (stage 1 with TTA x8)' if tta else ''}, collision-aware {collision_aware}, "
               f"depth rule {depth_rule} (clearance {clearance:g} m), "
               f"networks on {cfg.backend}, {'failures not repeated' if avoid_failed else 'failures repeated'}, seed {seed}; "
               f"{c['trials_run']} trials run, {c['trials_resumed']} resumed, {c['wall_s']:.0f} s on {workers} worker(s)"
               f"{' (Ray)' if executor == 'ray' else ''}; results in {out}")
    if json_path:
        write_json_atomic(json_path, report)
    if plot_path:
        plot_report(report, plot_path)
