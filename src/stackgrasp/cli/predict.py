"""``stackgrasp predict ...``: run a trained model on one image, write an overlay PNG and JSON."""

from __future__ import annotations

from pathlib import Path

import click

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
def predict_grasp(image: Path, weights: Path, out_png: Path, depth: Path | None, json_path: Path | None, top_k: int) -> None:
    """Best grasps on IMAGE (source pixels, degrees CCW on screen)."""
    import numpy as np

    from stackgrasp.data.cornell import load_cornell_input
    from stackgrasp.data.formats import CornellSample, read_cornell_image
    from stackgrasp.models.grasp.detector import load_grasp_model
    from stackgrasp.models.grasp.inference import predict_grasps
    from stackgrasp.visualize import draw_grasps, save_rgb

    model = load_grasp_model(weights)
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
