"""``stackgrasp eval``: score saved predictions against ground truth (thin layer over metrics)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from stackgrasp.cli.options import backend_option
from stackgrasp.utils.io import write_json_atomic

T = TypeVar("T")


def _run_reporting_warnings(fn: Callable[[], T]) -> T:
    """Call ``fn``, echoing its ``UserWarning``s (e.g. ignored files) as ``warning: ...`` on stderr."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        result = fn()
    for w in caught:
        if issubclass(w.category, UserWarning):
            click.echo(f"warning: {w.message}", err=True)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return result


def _fmt(value: float | None, percent: bool = True) -> str:
    if value is None:
        return "n/a"
    return f"{100 * value:.1f}" if percent else f"{value:.4f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    """Plain aligned text table: first column left-aligned, others right-aligned."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        return "  ".join(
            str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(cells, widths))
        ).rstrip()

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), rule, *(line(r) for r in rows)])


def _path_option(name: str, help: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    return click.option(name, type=click.Path(path_type=Path), required=True, help=help)


_json_option = click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write the metrics as JSON to this file (written atomically).",
)


@click.group("eval")
def eval_group() -> None:
    """Score saved predictions against ground truth (GPSR for grasps, AP for detections)."""


@eval_group.command("grasps")
@_path_option("--pred", "Folder with one 'pcdNNNN.txt' per image: lines 'cx cy w h theta score'.")
@_path_option("--gt", "Cornell-layout folder (pcdNNNNr.png + pcdNNNNcpos.txt).")
@_json_option
@click.option("--angle-threshold", type=float, default=30.0, show_default=True,
              help="A correct grasp differs from a GT rectangle by less than this (degrees, mod 180).")
@click.option("--iou-threshold", type=float, default=0.25, show_default=True,
              help="... and overlaps it with IoU greater than this.")
@click.option("--per-image/--no-per-image", default=False, show_default=True,
              help="Also print one line per image.")
def grasps_cmd(
    pred: Path, gt: Path, json_path: Path | None, angle_threshold: float, iou_threshold: float,
    per_image: bool,
) -> None:
    """Grasp prediction success rate (GPSR) of top-1 grasps, Cornell rectangle criterion."""
    from stackgrasp.metrics.grasp import evaluate_grasp_dirs

    res = _run_reporting_warnings(
        lambda: evaluate_grasp_dirs(pred, gt, angle_threshold=angle_threshold, iou_threshold=iou_threshold)
    )
    if per_image:
        rows = [[r.id, "yes" if r.correct else "no", str(r.n_pred), str(r.n_gt)] for r in res.per_image]
        click.echo(_table(["image", "correct", "predictions", "gt"], rows))
        click.echo()
    rows = [
        ["GPSR (%)", _fmt(res.gpsr)],
        ["correct", str(res.correct)],
        ["images", str(res.images)],
        ["images without GT (left out)", str(len(res.images_without_gt))],
        ["prediction files ignored (no GT)", str(len(res.unmatched_predictions))],
        ["angle threshold (deg, <)", f"{res.angle_threshold:g}"],
        ["IoU threshold (>)", f"{res.iou_threshold:g}"],
    ]
    click.echo(_table(["metric", "value"], rows))
    if json_path is not None:
        write_json_atomic(json_path, res.to_json())
        click.echo(f"wrote {json_path}")


@eval_group.command("detections")
@_path_option("--pred", "Folder with DOTA task-1 files 'Task1_<class>.txt': 'image_id score x1 y1 ... x4 y4'.")
@_path_option("--gt", "Folder with DOTA label files '<image_id>.txt'.")
@_json_option
@click.option("--iou-threshold", type=float, default=0.5, show_default=True,
              help="A detection matches a GT box when their IoU is greater than this.")
@click.option("--score-threshold", type=float, default=0.5, show_default=True,
              help="Precision and recall count detections with score >= this.")
@click.option("--difficult", type=click.Choice(["ignore", "remove", "keep"]), default="ignore",
              show_default=True,
              help="Difficult (occluded) objects: ignore = DOTA rule (neither TP nor FP); "
                   "remove = not objects, detections on them are FP; keep = normal objects.")
def detections_cmd(
    pred: Path, gt: Path, json_path: Path | None, iou_threshold: float, score_threshold: float,
    difficult: str,
) -> None:
    """Per-class AP (all-point and VOC07 11-point), precision and recall of rotated detections."""
    from stackgrasp.metrics.detection import evaluate_detection_dirs

    res = _run_reporting_warnings(
        lambda: evaluate_detection_dirs(
            pred, gt, iou_threshold=iou_threshold, score_threshold=score_threshold,
            difficult=difficult,  # type: ignore[arg-type]
        )
    )
    rows = [
        [name, str(c.gt), str(c.detections), str(c.tp), str(c.fp), _fmt(c.precision), _fmt(c.recall),
         _fmt(c.ap), _fmt(c.ap_voc07)]
        for name, c in res.classes.items()
    ]
    rows.append(["mean", str(sum(c.gt for c in res.classes.values())),
                 str(sum(c.detections for c in res.classes.values())),
                 str(sum(c.tp for c in res.classes.values())), str(sum(c.fp for c in res.classes.values())),
                 _fmt(res.precision), _fmt(res.recall), _fmt(res.map), _fmt(res.map_voc07)])
    click.echo(_table(["class", "gt", "dets", "tp", "fp", "P (%)", "R (%)", "AP (%)", "AP07 (%)"], rows))
    click.echo(
        f"images: {res.images}  IoU > {res.iou_threshold:g}  P/R at score >= {res.score_threshold:g}  "
        f"difficult: {res.difficult}  (mean row: mAP over classes with GT, P/R pooled)"
    )
    if json_path is not None:
        write_json_atomic(json_path, res.to_json())
        click.echo(f"wrote {json_path}")


@eval_group.command("grasp-model")
@click.option("--weights", type=click.Path(dir_okay=False, path_type=Path), help="Grasp-detector checkpoint (.pt).")
@click.option("--data", type=click.Path(path_type=Path), help="Cornell-layout folder to run on and score against "
              "[with --folds: default the one the runs were trained on].")
@click.option("--folds", "folds_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Instead of --weights: a cross-validation folder (train grasp --folds); scores each fold's "
              "final weights on its test part and prints the fold table.")
@click.option("--partial", is_flag=True, help="With --folds: also score unfinished or missing folds (marked PARTIAL).")
@click.option("--finished", is_flag=True, help="With --folds: score only the folds that finished their epochs, "
              "leaving the others out (marked PARTIAL when any is): the figures so far of runs under way.")
@click.option("--split", type=click.Choice(["all", "val"]), default="all", show_default=True,
              help="all images of --data, or only the validation ids stored in the checkpoint.")
@click.option("--pred-out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the prediction files go [default: predictions/<weights stem>-<data name>].")
@_json_option
@click.option("--angle-threshold", type=float, default=30.0, show_default=True)
@click.option("--iou-threshold", type=float, default=0.25, show_default=True)
@backend_option
def grasp_model_cmd(weights: Path | None, data: Path | None, folds_dir: Path | None, partial: bool, finished: bool, split: str,
                    pred_out: Path | None, json_path: Path | None, angle_threshold: float, iou_threshold: float,
                    backend: str) -> None:
    """Run a grasp detector on a Cornell-layout folder, write its predictions, report GPSR.

    With --folds RUN_DIR: the k-fold figures of a cross-validation (mean and spread of GPSR).
    """
    import time

    if folds_dir is not None:
        if weights is not None:
            raise click.UsageError("give --weights or --folds, not both")
        if partial and finished:
            raise click.UsageError("--partial scores unfinished folds, --finished leaves them out: give one of them")
        from stackgrasp.engine.crossval import evaluate_folds, format_folds

        cv = _run_reporting_warnings(lambda: evaluate_folds(folds_dir, data, allow_partial=partial, finished_only=finished,
                                                            angle_threshold=angle_threshold, iou_threshold=iou_threshold))
        click.echo(format_folds(cv))
        if json_path is not None:
            write_json_atomic(json_path, cv.to_json())
            click.echo(f"wrote {json_path}")
        return
    if weights is None or data is None:
        raise click.UsageError("--weights and --data are required (or --folds RUN_DIR)")

    import torch

    from stackgrasp.errors import StackgraspError
    from stackgrasp.models.grasp.detector import load_grasp_model
    from stackgrasp.models.grasp.evaluation import evaluate_grasp_model, in_sample

    from stackgrasp.models.onnx import on_backend

    model = on_backend(load_grasp_model(weights), weights, None if backend == "auto" else backend)
    ids = None
    ckpt_split = torch.load(weights, map_location="cpu", weights_only=True).get("split") or {}
    if split == "val":
        ids = ckpt_split.get("val_ids")
        if not ids:
            raise StackgraspError(f"{weights}: the checkpoint stores no validation ids (it trained on every image of its "
                                  "folder, or the file predates them); use --split all")
    pred_out = pred_out or Path("predictions") / f"{weights.stem}-{data.resolve().name}"
    t0 = time.perf_counter()
    res = _run_reporting_warnings(
        lambda: evaluate_grasp_model(model, data, pred_out, ids, angle_threshold, iou_threshold)
    )
    seconds = time.perf_counter() - t0
    rows = [
        ["GPSR (%)", _fmt(res.gpsr)],
        ["correct", str(res.correct)],
        ["images", str(res.images)],
        ["images without GT (left out)", str(len(res.images_without_gt))],
        ["ms per image (load+predict+write)", f"{1e3 * seconds / max(res.images + len(res.images_without_gt), 1):.1f}"],
    ]
    click.echo(_table(["metric", "value"], rows))
    click.echo(f"predictions: {pred_out}")
    scored = [r.id for r in res.per_image] + list(res.images_without_gt)  # every image predicted on
    trained_here = in_sample(ckpt_split, scored)
    if trained_here:
        click.echo(f"note: {weights.name} was trained on exactly these {len(scored)} images: an in-sample figure, not a test score "
                   "(eval grasp-model --folds gives the cross-validated one)")
    if json_path is not None:
        out = res.to_json(per_image=False)
        out["split"] = split
        out["in_sample"] = trained_here
        out["weights"] = str(weights)
        write_json_atomic(json_path, out)
        click.echo(f"wrote {json_path}")


@eval_group.command("sim-grasps")
@click.option("--weights", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Grasp-detector checkpoint (.pt).")
@click.option("--scenes", type=int, default=100, show_default=True, help="Held-out scenes to rebuild and grasp in.")
@click.option("--seed", type=int, default=1, show_default=True, help="Their dataset seed (data simulate --seed; 0 made the training scenes).")
@click.option("--first", type=int, default=0, show_default=True, help="First scene index.")
@click.option("--mode", type=click.Choice(["pile", "alone"]), default="pile", show_default=True,
              help="Execute each grasp in the pile as it lies, or as the labels judge grasps (alone).")
@click.option("--depth-rule", type=click.Choice(["corners", "centre", "top"]), default="corners", show_default=True,
              help="How the pipeline sets the grasp depth.")
@click.option("--clearance", type=float, default=0.005, show_default=True,
              help="Metres the TCP stops above the surface the corners rule finds (surface_clearance_m).")
@click.option("--grasp-depth", type=float, default=0.02, show_default=True,
              help="centre / top rules: metres below the surface the TCP goes (grasp_depth_m).")
@click.option("--collision-aware", type=click.Choice(["off", "rank", "reject"]), default="off", show_default=True,
              help="Rank down or reject grasps whose finger landing zones hold something higher.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), help="Write per-object results and figures here.")
@click.option("--progress/--no-progress", default=True, show_default=True)
@backend_option
def sim_grasps_cmd(weights: Path, scenes: int, seed: int, first: int, mode: str, depth_rule: str, clearance: float,
                   grasp_depth: float, collision_aware: str, json_path: Path | None, progress: bool, backend: str) -> None:
    """Top-1 grasps of WEIGHTS on every top-layer object of held-out simulated scenes, executed by the simulated gripper.

    Each object's true visible box stands in for stage 1; crop, stage 2, depth and 3D are the
    pipeline's. Prints the share of top-1 grasps that lift the object, by what it rests on.
    """
    from stackgrasp.benchmarks.grasp_sim import evaluate_sim_grasps, format_sim_grasps
    from stackgrasp.pipeline import PipelineConfig
    from stackgrasp.utils.io import write_json_atomic

    res = evaluate_sim_grasps(weights, scenes=scenes, seed=seed, first=first, mode=mode,
                              pipeline_config=PipelineConfig(depth_rule=depth_rule, surface_clearance_m=clearance,
                                                             grasp_depth_m=grasp_depth, collision_aware=collision_aware).validate(),
                              progress=progress, backend=None if backend == "auto" else backend)
    click.echo(format_sim_grasps(res))
    if json_path is not None:
        write_json_atomic(json_path, res)
        click.echo(f"wrote {json_path}")
