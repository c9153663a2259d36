"""``stackgrasp predict ...``: run a trained model on one image, write an overlay PNG and JSON."""

from __future__ import annotations

from pathlib import Path

import click

from stackgrasp.cli.options import backend_option, collision_aware_option
from stackgrasp.utils.io import write_json_atomic


@click.group("predict")
def predict_group() -> None:
    """Run a trained model on an image."""


@predict_group.command("grasp")
@click.argument("image", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--weights", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Grasp-detector checkpoint.")
@click.option("--out", "out_png", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Overlay PNG to write.")
@click.option("--depth", type=click.Path(dir_okay=False, path_type=Path), help="Depth tiff for rgd/rgbd models whose png holds no depth.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), help="Grasps as JSON [default: OUT with .json].")
@click.option("--top-k", default=5, show_default=True, help="Grasps to draw (best first).")
@backend_option
def predict_grasp(image: Path, weights: Path, out_png: Path, depth: Path | None, json_path: Path | None, top_k: int,
                  backend: str) -> None:
    """Best grasps on IMAGE (source pixels, degrees CCW on screen)."""
    import numpy as np

    from stackgrasp.data.cornell import load_cornell_input
    from stackgrasp.data.formats import CornellSample, read_cornell_image
    from stackgrasp.models.grasp.detector import load_grasp_model
    from stackgrasp.models.grasp.inference import predict_grasps
    from stackgrasp.visualize import draw_grasps, save_rgb

    from stackgrasp.models.onnx import on_backend

    model = on_backend(load_grasp_model(weights), weights, None if backend == "auto" else backend)
    sample = CornellSample(id=image.stem, image=image, depth=depth, cpos=image, cneg=None)
    x = load_cornell_input(sample, model.config.channels, model.config.depth_in_blue)
    (grasps, scores), = predict_grasps(model, [x])
    rgb = read_cornell_image(image)
    save_rgb(out_png, draw_grasps(rgb, grasps, scores, top_k))
    json_path = json_path or out_png.with_suffix(".json")
    write_json_atomic(json_path, {
        "image": str(image),
        "weights": str(weights),
        "grasps": [
            {"cx": g[0], "cy": g[1], "w": g[2], "h": g[3], "theta": g[4], "score": float(s)}
            for g, s in zip(np.asarray(grasps, dtype=float).tolist(), scores)
        ],
    })
    if len(grasps):
        g = grasps[0]
        click.echo(f"best grasp: cx {g[0]:.1f} cy {g[1]:.1f} w {g[2]:.1f} h {g[3]:.1f} theta {g[4]:.1f} deg  score {scores[0]:.3f}")
    else:
        click.echo("no grasp found")
    click.echo(f"wrote {out_png} and {json_path}")


@predict_group.command("scene")
@click.argument("rgb", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--depth", "depth_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Aligned depth: 16-bit PNG in millimetres or float32 TIFF in metres.")
@click.option("--intrinsics", "intrinsics_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="JSON with fx, fy, cx, cy in pixels (width/height optional; a simulated dataset.json works).")
@click.option("--pose", "pose_path", type=click.Path(dir_okay=False, path_type=Path),
              help="T_base_cam as a 4x4 text matrix [default: identity, grasps in the camera frame].")
@click.option("--out", "out_png", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Overlay PNG to write.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), help="Result JSON [default: OUT with .json].")
@click.option("--detector-weights", type=click.Path(dir_okay=False, path_type=Path),
              help="Stage-1 checkpoint [default: models/sim-detector.pt].")
@click.option("--grasp-weights", type=click.Path(dir_okay=False, path_type=Path),
              help="Stage-2 checkpoint [default: models/sim-grasp.pt].")
@click.option("--depth-rule", type=click.Choice(["corners", "centre", "top"]), default="corners", show_default=True,
              help="How the grasp depth is read: the paper's rectangle corners, the centre, or the object's top.")
@collision_aware_option("on")
@backend_option
@click.option("--top-k", default=5, show_default=True, type=click.IntRange(min=1), help="Grasps to draw (best first).")
@click.option("--threads", default=0, type=click.IntRange(min=0), help="torch intra-op threads (0: leave as is).")
def predict_scene(rgb: Path, depth_path: Path, intrinsics_path: Path, pose_path: Path | None, out_png: Path,
                  json_path: Path | None, detector_weights: Path | None, grasp_weights: Path | None, depth_rule: str,
                  collision_aware: str, backend: str, top_k: int, threads: int) -> None:
    """The two-stage pipeline on one RGB-D frame: top-layer objects, the target (highest score),
    ranked grasps on it in pixels and as 3D poses (camera and base frames), with the opening."""
    import torch

    from stackgrasp.pipeline import PipelineConfig, load_pipeline
    from stackgrasp.pipeline.io import read_frame
    from stackgrasp.pipeline.overlay import draw_result
    from stackgrasp.visualize import save_rgb

    if threads:
        torch.set_num_threads(threads)
    frame = read_frame(rgb, depth_path, intrinsics_path, pose_path)
    from stackgrasp.loop.demo import COLLISION_CHOICES

    grasps_mode, target_choice = COLLISION_CHOICES[collision_aware]
    cfg = PipelineConfig(depth_rule=depth_rule, collision_aware=grasps_mode, target_choice=target_choice, max_grasps=max(top_k, 10))
    pipe = load_pipeline(detector_weights, grasp_weights, cfg, backend=None if backend == "auto" else backend)
    res = pipe(frame.rgb, frame.depth, frame.intrinsics, frame.T_base_cam)
    save_rgb(out_png, draw_result(frame.rgb, res, frame.intrinsics, cfg, top_k))
    json_path = json_path or out_png.with_suffix(".json")
    write_json_atomic(json_path, {"image": str(rgb), "depth": str(depth_path), "config": cfg.to_dict(), **res.to_dict()})
    n = len(res.detections["scores"])
    if res.target is None:
        click.echo("no top-layer object detected")
    else:
        d = res.to_dict()
        click.echo(f"{n} top-layer object(s); target: {d['target_class']} score {float(res.detections['scores'][0]):.2f}")
        if res.grasps:
            g = res.grasps[0]
            x, y, z = g.T_base_grasp[:3, 3]
            click.echo(f"best grasp: cx {g.rect_px[0]:.1f} cy {g.rect_px[1]:.1f} theta {g.rect_px[4]:.1f} deg score {g.score:.3f}; "
                       f"Z {g.depth_m:.3f} m ({g.depth_rule}); opening {1e3 * g.opening_m:.0f} mm"
                       f"{' (too wide)' if g.too_wide else ''}; base xyz {x:.3f} {y:.3f} {z:.3f} m; "
                       f"clearance {1e3 * g.clearance_m:.0f} mm{' COLLISION' if g.collision else ''}")
        else:
            click.echo(f"no grasp on the target ({res.counts['candidates']} candidates, {res.counts['off_target']} off the "
                       f"target, {res.counts['no_depth']} without depth, {res.counts['rejected']} rejected)")
    t = res.timings_ms
    click.echo("ms: " + ", ".join(f"{k} {t[k]:.1f}" for k in ("stage1", "crop", "stage2", "depth_3d", "total")))
    click.echo(f"wrote {out_png} and {json_path}")
