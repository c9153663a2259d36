"""Stage-1 detector commands, registered by ``stackgrasp.cli`` into its groups:

* ``stackgrasp train detector``  -> :data:`train_detector`
* ``stackgrasp eval detector``   -> :data:`eval_detector`
* ``stackgrasp predict detector`` -> :data:`predict_detector`
* ``stackgrasp data anchors``    -> :data:`anchors_cmd`

Thin: arguments in, library calls, results out.
"""

from __future__ import annotations

from pathlib import Path

import click

from stackgrasp.utils.io import write_json_atomic, write_text_atomic

__all__ = ["anchors_cmd", "eval_detector", "predict_detector", "train_detector"]


def _device(name: str, threads: int = 0):
    import torch

    from stackgrasp.errors import StackgraspError

    if threads < 0:
        raise StackgraspError(f"--threads must be >= 0, got {threads}")
    if threads:
        torch.set_num_threads(threads)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise StackgraspError("--device cuda but no CUDA device is available")
    return torch.device(name)


# ------------------------------------------------------------------------------ train


@click.command("detector")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="YAML config (see configs/detector/).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Run directory (checkpoints, results.json).")
@click.option("--pretrained", type=click.Path(dir_okay=False), help="Darknet weight file for the backbone (darknet53.conv.74).")
@click.option("--resume/--no-resume", default=True, show_default=True, help="Continue from OUT/last.pt when it exists.")
@click.option("--quiet", is_flag=True, help="No progress bar or per-epoch lines.")
@click.argument("overrides", nargs=-1)
def train_detector(config_path: str | None, out_dir: str, pretrained: str | None, resume: bool, quiet: bool,
                   overrides: tuple[str, ...]) -> None:
    """R-YOLOv3 / YOLOv3 top-layer object detector on a DOTA-layout dataset.

    OVERRIDES are key=value pairs on the config, e.g. data.root=DIR train.epochs=100
    name=r-yolov3-tiny model.width=0.5 model.input_size=256 data.labels=full;
    weights=runs/det/best.pt fine-tunes from a checkpoint (e.g. at another input size). The best
    epoch by validation AP50 (top-layer scoring by default) is saved as OUT/best.pt.
    Under torchrun each process trains on its share of every epoch (DDP).
    """
    from stackgrasp.utils.config import dump_yaml, load_config
    from stackgrasp.engine.detector import DetectorTrainConfig, DetectorTrainTask
    from stackgrasp.engine.trainer import Trainer

    extra = list(overrides) + ([f"pretrained={pretrained}"] if pretrained else [])
    cfg = load_config(DetectorTrainConfig, config_path, extra)
    if cfg.pretrained and not Path(cfg.pretrained).is_file():
        from stackgrasp.errors import MissingFileError

        raise MissingFileError(f"pretrained backbone weights not found: {cfg.pretrained} (no download is attempted)")
    task = DetectorTrainTask(cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.yaml", dump_yaml(cfg))
    if not quiet:
        mc = task.model_cfg
        click.echo(
            f"{cfg.name}: {mc.backbone} width {mc.width} at {mc.input_size} px, {'rotated' if mc.rotated else 'axis-aligned'}, "
            f"{mc.num_classes} classes; {len(task.train_dataset())} training samples "
            f"({task.train_dataset().num_images} images), {task.val_dataset.num_images} validation images; "
            f"labels {cfg.data.labels}, scored {cfg.eval_labels}"
        )
    result = Trainer(task, cfg.train, out, resume=resume, quiet=quiet).run()
    click.echo(f"best validation AP50 ({cfg.eval_labels} labels) {result['best_fitness']:.4f}; weights: {out / 'best.pt'}")


# ------------------------------------------------------------------------------ eval


@click.command("detector")
@click.option("--weights", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Object-detector checkpoint (.pt).")
@click.option("--data", "data_dir", required=True, type=click.Path(path_type=Path), help="DOTA-layout folder (images/, labelTxt/, splits/).")
@click.option("--split", default="test", show_default=True,
              help="splits/<SPLIT>.txt, or 'all'; 'test' falls back to splits/val.txt (the paper's 80/20 hold-out).")
@click.option("--labels", type=click.Choice(["top", "full"]), default="top", show_default=True,
              help="top: occluded objects are not objects (detections on them are FP); full: every object counts.")
@click.option("--pred-out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where Task1_<class>.txt and gt/ go [default: predictions/<weights stem>-<data name>-<split>].")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the metrics as JSON to this file.")
@click.option("--iou-threshold", type=float, default=0.5, show_default=True, help="A detection matches a GT box when IoU > this.")
@click.option("--score-threshold", type=float, default=0.5, show_default=True, help="Precision and recall at score >= this.")
@click.option("--conf-threshold", type=float, default=0.005, show_default=True,
              help="Decoding threshold while scoring (low: the whole precision-recall curve).")
@click.option("--batch-size", type=int, default=1, show_default=True, help="Images per forward pass (1 = per-image latency).")
@click.option("--timing-images", type=int, default=50, show_default=True,
              help="ms/image is measured on this many images at the model's own thresholds (0: skip).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--tta", is_flag=True, help="Test-time augmentation: fuse the detections of the 8 flips / quarter turns of the image (8x the time).")
@click.option("--threads", type=int, default=0, show_default=True, help="torch CPU threads (0: leave as is; 1 on a busy CPU).")
def eval_detector(weights: Path, data_dir: Path, split: str, labels: str, pred_out: Path | None, json_path: Path | None,
                  iou_threshold: float, score_threshold: float, conf_threshold: float, batch_size: int,
                  timing_images: int, tta: bool, device: str, threads: int) -> None:
    """Run an object detector on a DOTA-layout folder, write DOTA task-1 files, report AP50 and speed."""
    from stackgrasp.cli.eval import _fmt, _run_reporting_warnings, _table
    from stackgrasp.errors import StackgraspError
    from stackgrasp.models.detection.evaluation import evaluate_detector
    from stackgrasp.models.detection.tta import D4_VIEWS
    from stackgrasp.models.detection.yolo import load_yolo_model

    if batch_size < 1:
        raise StackgraspError(f"--batch-size must be >= 1, got {batch_size}")
    if timing_images < 0:
        raise StackgraspError(f"--timing-images must be >= 0, got {timing_images}")
    model = load_yolo_model(weights)
    dev = _device(device, threads)
    pred_out = pred_out or Path("predictions") / f"{weights.stem}-{data_dir.resolve().name}-{split}"
    ev = _run_reporting_warnings(lambda: evaluate_detector(
        model, data_dir, split, labels, pred_out, batch_size, dev, conf_threshold, iou_threshold, score_threshold,
        progress=True, timing_images=timing_images, tta=D4_VIEWS if tta else None,
    ))
    res = ev.metrics
    rows = [
        [name, str(c.gt), str(c.detections), str(c.tp), str(c.fp), _fmt(c.precision), _fmt(c.recall), _fmt(c.ap), _fmt(c.ap_voc07)]
        for name, c in res.classes.items()
    ]
    rows.append(["mean", str(sum(c.gt for c in res.classes.values())), str(sum(c.detections for c in res.classes.values())),
                 str(sum(c.tp for c in res.classes.values())), str(sum(c.fp for c in res.classes.values())),
                 _fmt(res.precision), _fmt(res.recall), _fmt(res.map), _fmt(res.map_voc07)])
    click.echo(_table(["class", "gt", "dets", "tp", "fp", "P (%)", "R (%)", "AP (%)", "AP07 (%)"], rows))
    click.echo(
        f"images: {res.images} ({split}{', ' + ev.split_file if ev.split_file else ''})  labels: {labels}  "
        f"IoU > {res.iou_threshold:g}  P/R at score >= {res.score_threshold:g}  {'TTA x8  ' if tta else ''}"
        + (f"{ev.ms_per_image:.1f} ms/image (batch {batch_size}, {dev.type}, {ev.timing_images} images)"
           if ev.ms_per_image is not None else "ms/image not measured")
    )
    click.echo(f"predictions: {ev.pred_dir}  (re-score: stackgrasp eval detections --pred {ev.pred_dir} "
               f"--gt {ev.gt_dir} --difficult {'remove' if labels == 'top' else 'keep'})")
    if json_path is not None:
        out = ev.to_json()
        out["weights"] = str(weights)
        out["device"] = dev.type
        write_json_atomic(json_path, out)
        click.echo(f"wrote {json_path}")


# ------------------------------------------------------------------------------ predict


@click.command("detector")
@click.argument("image", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--weights", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Object-detector checkpoint.")
@click.option("--out", "out_png", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Overlay PNG to write.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), help="Detections as JSON [default: OUT with .json].")
@click.option("--conf-threshold", type=float, default=None, help="Score threshold [default: the model's].")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--tta", is_flag=True, help="Test-time augmentation: fuse the detections of the 8 flips / quarter turns of the image (8x the time).")
@click.option("--threads", type=int, default=0, show_default=True, help="torch CPU threads (0: leave as is).")
def predict_detector(image: Path, weights: Path, out_png: Path, json_path: Path | None, conf_threshold: float | None,
                     tta: bool, device: str, threads: int) -> None:
    """Top-layer objects on IMAGE (source pixels, degrees CCW on screen); the top object (highest
    score, grasped first) is drawn thick and yellow."""
    import numpy as np

    from stackgrasp.data.detection import read_rgb
    from stackgrasp.geometry import rbox_to_corners
    from stackgrasp.models.detection.inference import draw_detections, predict_objects
    from stackgrasp.models.detection.tta import D4_VIEWS
    from stackgrasp.models.detection.yolo import load_yolo_model
    from stackgrasp.visualize import save_rgb

    model = load_yolo_model(weights)
    dev = _device(device, threads)
    model.to(dev)
    rgb = read_rgb(image)
    (det,) = predict_objects(model, [rgb], 1, dev, conf_threshold, tta=D4_VIEWS if tta else None)
    names = model.class_names
    save_rgb(out_png, draw_detections(rgb, det, names))
    objects = [
        {
            "class": names[int(lab)], "label": int(lab), "score": float(s),
            "cx": b[0], "cy": b[1], "w": b[2], "h": b[3], "theta": b[4],
            "corners": rbox_to_corners(np.asarray(b)).tolist(),
        }
        for b, s, lab in zip(np.asarray(det["boxes"], dtype=float).tolist(), det["scores"], det["labels"])
    ]
    json_path = json_path or out_png.with_suffix(".json")
    write_json_atomic(json_path, {
        "image": str(image), "weights": str(weights), "rotated": bool(model.config.rotated),
        "conf_threshold": float(model.postprocess.conf_threshold if conf_threshold is None else conf_threshold),
        "tta": list(D4_VIEWS) if tta else None, "objects": objects, "top": 0 if objects else None,
    })
    if objects:
        o = objects[0]
        click.echo(f"top object: {o['class']} score {o['score']:.3f} at cx {o['cx']:.1f} cy {o['cy']:.1f} "
                   f"w {o['w']:.1f} h {o['h']:.1f} theta {o['theta']:.1f} deg ({len(objects)} objects)")
    else:
        click.echo("no top-layer object found")
    click.echo(f"wrote {out_png} and {json_path}")


# ------------------------------------------------------------------------------ data anchors


@click.command("anchors")
@click.argument("data_dir", type=click.Path(path_type=Path))
@click.option("--k", "k", type=int, default=9, show_default=True, help="Number of anchors (9 for YOLOv3, 6 for tiny).")
@click.option("--input-size", type=int, default=416, show_default=True, help="Network input side the anchors are for.")
@click.option("--split", default="all", show_default=True, help="splits/<SPLIT>.txt or 'all' (use the training split).")
@click.option("--labels", type=click.Choice(["top", "full"]), default="top", show_default=True,
              help="top: only unoccluded objects (the targets of top-layer training).")
@click.option("--axis-aligned", is_flag=True, help="Sizes of axis-aligned hulls (plain YOLOv3) instead of rotated boxes (w >= h).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None)
def anchors_cmd(data_dir: Path, k: int, input_size: int, split: str, labels: str, axis_aligned: bool, seed: int,
                json_path: Path | None) -> None:
    """k-means anchors (1 - IoU distance) of the boxes of a DOTA-layout dataset, with their mean best IoU."""
    from stackgrasp.data.detection import box_sizes
    from stackgrasp.errors import StackgraspError
    from stackgrasp.models.detection.anchors import (
        YOLOV3_ANCHORS,
        YOLOV3_TINY_ANCHORS,
        kmeans_anchors,
        mean_best_iou,
        scale_anchors,
    )

    if k < 1:
        raise StackgraspError(f"--k must be >= 1, got {k}")
    if input_size <= 0 or input_size % 32:
        raise StackgraspError(f"--input-size must be a positive multiple of 32, got {input_size}")
    wh = box_sizes(data_dir, split, input_size, labels, axis_aligned)
    if len(wh) == 0:
        raise StackgraspError(f"{data_dir}: no {'unoccluded ' if labels == 'top' else ''}objects in split {split!r}")
    anchors = kmeans_anchors(wh, k, seed=seed)
    fit = mean_best_iou(wh, anchors)
    out = {"k": k, "input_size": input_size, "split": split, "labels": labels, "axis_aligned": axis_aligned,
           "boxes": len(wh), "anchors": anchors, "mean_best_iou": fit}
    default = {9: YOLOV3_ANCHORS, 6: YOLOV3_TINY_ANCHORS}.get(k)
    if default is not None:
        ref = scale_anchors(default, 416, input_size)
        if not axis_aligned:  # the rotated model uses each anchor as (long, short)
            ref = [[max(w, h), min(w, h)] for w, h in ref]
        out["default_mean_best_iou"] = mean_best_iou(wh, ref)
    click.echo(f"{len(wh)} boxes of {data_dir} ({split}, {labels} labels, {'axis-aligned' if axis_aligned else 'rotated w >= h'}) "
               f"at {input_size} px")
    click.echo("anchors (w, h), smallest first: " + ", ".join(f"{w:g}x{h:g}" for w, h in anchors))
    click.echo(f"mean best IoU: {fit:.4f}" + (f"  (default {k} anchors: {out['default_mean_best_iou']:.4f})" if default else ""))
    click.echo("override: model.anchors=" + str([[float(w), float(h)] for w, h in anchors]).replace(" ", ""))
    if json_path is not None:
        write_json_atomic(json_path, out)
        click.echo(f"wrote {json_path}")
