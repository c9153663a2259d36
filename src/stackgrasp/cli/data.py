"""``stackgrasp data ...``: make, augment, inspect and export datasets (thin layer over simulation).

Commands:

* ``simulate`` -- PyBullet stacked-pile scenes in DOTA layout, then splits and the dataset card.
* ``augment`` -- the paper's simulated scattered-stacking augmentation of any DOTA folder.
* ``show`` -- one image with its labels drawn (top layer green, occluded red dashed).
* ``export-grasps`` -- the stage-2 grasp set (Cornell layout) from simulated grasp trials.
* ``card`` -- print a simulated dataset's statistics again (optionally as JSON).

Scene kinds of ``simulate``: ``--scenes N`` makes scenes ``0 .. N-1`` whose kinds cycle in the
paper's 1:1:4 ratio (single : scattered : stacked; any prefix keeps the ratio, so 1200 scenes
are exactly 200/200/800); ``--kinds S,C,K`` asks for exact counts per kind instead (total
S+C+K, kinds interleaved in the reduced ratio S:C:K). The kind of scene ``i`` depends only on
that ratio, and its content only on ``(seed, i)``: re-running a command resumes it,
``--scenes`` larger than before extends the dataset, and the number of workers never changes
the output.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import click

from stackgrasp.cli.options import executor_options
from stackgrasp.errors import MissingFileError, StackgraspError
from stackgrasp.utils.io import write_json_atomic

__all__ = ["data_group"]

_KIND_NAMES = ("single", "scattered", "stacked")


# --------------------------------------------------------------------------------------
# argument checks (each raises one clear StackgraspError)


def _existing_dir(path: Path, what: str) -> Path:
    if not path.exists():
        raise MissingFileError(f"{path}: no such directory ({what})")
    if not path.is_dir():
        raise StackgraspError(f"{path}: not a directory ({what})")
    return path


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise StackgraspError(message)


def _parse_kinds(text: str) -> tuple[int, int, int]:
    parts = [p.strip() for p in text.split(",")]
    try:
        counts = tuple(int(p) for p in parts)
    except ValueError:
        counts = ()
    _check(
        len(counts) == 3 and all(c >= 0 for c in counts) and sum(counts) > 0,
        f"--kinds: expected three counts 'single,scattered,stacked' (non-negative, not all 0), e.g. 200,200,800; got {text!r}",
    )
    return counts  # type: ignore[return-value]


def _canonical_mix(counts: tuple[int, int, int]) -> tuple[int, int, int]:
    """The kind mix stored in ``dataset.json``: the reduced ratio, spelled as the library default when equal to it.

    Mixes with the same ratio give the same scene sequence, so ``--kinds 4,4,16`` and
    ``--scenes 24`` make (and may resume) the same dataset.
    """
    from stackgrasp.simulation.dataset import DEFAULT_KIND_MIX

    def reduced(c: tuple[int, ...]) -> tuple[int, ...]:
        g = math.gcd(*c)
        return tuple(v // g for v in c)

    r = reduced(counts)
    return DEFAULT_KIND_MIX if r == reduced(DEFAULT_KIND_MIX) else r  # type: ignore[return-value]


def _label_stems(root: Path) -> list[str]:
    label_dir = root / "labelTxt"
    if not label_dir.is_dir():
        raise MissingFileError(f"{root}: no labelTxt/ folder (expected a DOTA-layout dataset: images/, labelTxt/)")
    stems = sorted(p.stem for p in label_dir.glob("*.txt") if not p.name.startswith("."))
    if not stems:
        raise MissingFileError(f"{label_dir}: no label files (*.txt)")
    return stems


def _label_counts(label_dir: Path, stems: list[str]) -> tuple[int, int]:
    """(objects, occluded) over the DOTA files of ``stems``."""
    from stackgrasp.data.formats import read_dota_labels

    n = occluded = 0
    for s in stems:
        lab = read_dota_labels(label_dir / f"{s}.txt")
        n += len(lab)
        occluded += int(sum(bool(d) for d in lab.difficult))
    return n, occluded


# --------------------------------------------------------------------------------------


@click.group("data")
def data_group() -> None:
    """Make, augment, inspect and export datasets (simulated stacked piles, DOTA and Cornell layouts)."""


@data_group.command("simulate")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Dataset folder (created; an existing one made with the same settings is resumed).")
@click.option("--scenes", type=int, default=None,
              help="Number of scenes, kinds in the paper's 1:1:4 ratio (single:scattered:stacked)  [default: 1200, or the sum of --kinds]")
@click.option("--kinds", "kinds_text", default=None, metavar="S,C,K",
              help="Exact scene counts per kind 'single,scattered,stacked', e.g. 200,200,800 (then --scenes may be left out).")
@click.option("--seed", type=int, default=0, show_default=True, help="Dataset seed (scene i depends only on seed and i).")
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes (the output does not depend on it).")
@click.option("--first-scene", type=int, default=0, show_default=True,
              help="Index of the first scene: --first-scene 1200 --scenes 1200 makes the scenes 1200-2399 of the "
                   "same seed (ids 01200...), a second training folder whose ids do not collide with the first. "
                   "Resume such a folder with the same --first-scene.")
@click.option("--min-objects", type=int, default=2, show_default=True, help="Fewest objects in a scattered or stacked scene.")
@click.option("--max-objects", type=int, default=8, show_default=True, help="Most objects in a scattered or stacked scene.")
@click.option("--top-layer-threshold", type=float, default=0.97, show_default=True,
              help="Occlusion test: an object is top layer (difficult 0) when visible pixels / pixels when alone >= this.")
@click.option("--depth-noise/--no-depth-noise", default=False, show_default=True, help="Add D415-like depth noise.")
@click.option("--light-jitter/--no-light-jitter", default=True, show_default=True, help="Random light direction and intensity per scene.")
@click.option("--float-depth/--no-float-depth", default=False, show_default=True,
              help="Also write float32 depth in metres (depth/<id>.tiff) beside the 16-bit PNGs.")
@click.option("--grasps/--no-grasps", default=False, show_default=True,
              help="Try grasps on the top-layer objects with the simulated gripper (needed by export-grasps; ~0.15 s per trial).")
@click.option("--grasp-trials", type=int, default=None, help="Grasp trials per top-layer object (with --grasps).  [default: 12]")
@click.option("--grasp-mode", type=click.Choice(["alone", "pile"]), default="alone", show_default=True,
              help="Try each grasp on the object alone (validity) or in the pile (neighbours can block the fingers).")
@click.option("--val-fraction", type=float, default=0.2, show_default=True,
              help="Share of scenes (per kind) in splits/val.txt; the split is seeded with --seed.")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Show a progress bar (stderr).")
@executor_options
def simulate_cmd(
    out_dir: Path, scenes: int | None, kinds_text: str | None, seed: int, workers: int, first_scene: int, min_objects: int,
    max_objects: int, top_layer_threshold: float, depth_noise: bool, light_jitter: bool, float_depth: bool,
    grasps: bool, grasp_trials: int | None, grasp_mode: str, val_fraction: float, progress: bool, executor: str, address: str | None,
) -> None:
    """Simulate stacked-pile scenes into OUT (images, depth, masks, DOTA labels, scene records).

    Finished scenes are kept: the same command resumes an interrupted run, a larger --scenes
    extends the dataset. Afterwards splits/train.txt and splits/val.txt (80/20, stratified by
    kind), README.md (the dataset card) and card.json (its statistics) are written and the
    statistics printed.
    """
    from stackgrasp.simulation.card import (
        dataset_statistics,
        format_statistics,
        write_dataset_card,
        write_splits,
    )
    from stackgrasp.simulation.dataset import (
        DEFAULT_KIND_MIX,
        RenderConfig,
        simulate_dataset,
    )
    from stackgrasp.simulation.grasps import GraspConfig
    from stackgrasp.simulation.objects import CATALOGUE
    from stackgrasp.simulation.scene import SceneConfig

    if kinds_text is not None:
        counts = _parse_kinds(kinds_text)
        _check(scenes is None or scenes == sum(counts),
               f"--scenes {scenes} contradicts --kinds {kinds_text} ({sum(counts)} scenes); give one of them")
        scenes = sum(counts)
        kind_mix = _canonical_mix(counts)
    else:
        kind_mix = DEFAULT_KIND_MIX
        scenes = sum(DEFAULT_KIND_MIX) if scenes is None else scenes
    _check(scenes >= 1, f"--scenes must be at least 1, got {scenes}")
    _check(workers >= 1, f"--workers must be at least 1, got {workers}")
    _check(seed >= 0, f"--seed must be non-negative, got {seed}")
    _check(first_scene >= 0, f"--first-scene must be non-negative, got {first_scene}")
    _check(1 <= min_objects <= max_objects <= len(CATALOGUE),
           f"--min-objects/--max-objects: need 1 <= min <= max <= {len(CATALOGUE)}, got {min_objects}, {max_objects}")
    _check(0.0 < top_layer_threshold <= 1.0, f"--top-layer-threshold must be in (0, 1], got {top_layer_threshold}")
    _check(0.0 <= val_fraction < 1.0, f"--val-fraction must be in [0, 1), got {val_fraction}")
    if grasp_trials is not None:
        _check(grasps, "--grasp-trials needs --grasps")
        _check(grasp_trials >= 1, f"--grasp-trials must be at least 1, got {grasp_trials}")
    if out_dir.exists() and not out_dir.is_dir():
        raise StackgraspError(f"{out_dir}: exists and is not a directory")

    scene_config = SceneConfig(min_objects=min_objects, max_objects=max_objects)
    render_config = RenderConfig(
        depth_noise=depth_noise, light_jitter=light_jitter, top_layer_threshold=top_layer_threshold,
        save_float_depth=float_depth,
    )
    grasp_config = GraspConfig(trials_per_object=grasp_trials or 12, alone=grasp_mode == "alone") if grasps else None

    t0 = time.perf_counter()
    summary = simulate_dataset(
        out_dir, scenes=scenes, workers=workers, seed=seed, kind_mix=kind_mix, scene_config=scene_config,
        render_config=render_config, grasp_config=grasp_config, progress=progress, first=first_scene,
        executor=executor, address=address,
    )
    seconds = time.perf_counter() - t0
    generated = summary["generated"]
    per_kind = ", ".join(f"{summary[k]} {k}" for k in _KIND_NAMES if summary.get(k))
    click.echo(
        f"{scenes} scenes in {out_dir}: {generated} generated"
        + (f" ({per_kind}; {summary['objects']} objects, {summary['top_layer']} top layer)" if generated else "")
        + f", {summary['skipped']} skipped (already finished)"
    )
    if generated:
        click.echo(f"time: {seconds:.1f} s, {seconds / generated:.2f} s per generated scene with {workers} worker(s)"
                   + (" on Ray" if executor == "ray" else ""))

    splits = write_splits(out_dir, val_fraction=val_fraction, seed=seed)
    card = write_dataset_card(out_dir)
    stats = dataset_statistics(out_dir)
    write_json_atomic(out_dir / "card.json", stats)
    click.echo(f"wrote {out_dir / 'splits'}/{{train,val}}.txt ({len(splits['train'])} / {len(splits['val'])}), "
               f"{card}, {out_dir / 'card.json'}")
    click.echo()
    click.echo(format_statistics(stats), nl=False)


@data_group.command("augment")
@click.argument("src", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder: images/<id>_aug<k>.png and labelTxt/<id>_aug<k>.txt.")
@click.option("--per-image", type=int, default=5, show_default=True, help="Augmented images per input image.")
@click.option("--seed", type=int, default=0, show_default=True, help="The output depends only on it and the inputs.")
@click.option("--iou-threshold", type=float, default=0.2, show_default=True,
              help="When two objects' boxes overlap with IoU above this, the earlier one becomes occluded (difficult 1).")
@click.option("--min-objects", type=int, default=1, show_default=True, help="Fewest objects pasted into an image.")
@click.option("--max-objects", type=int, default=4, show_default=True, help="Most objects pasted into an image.")
@click.option("--masks/--no-masks", default=True, show_default=True,
              help="Cut objects along their instance masks where SRC has them (simulated sets), else along their boxes.")
@click.option("--rotate/--no-rotate", default=False, show_default=True, help="Rotate pasted objects at random (the paper only moves them).")
@click.option("--split", "split_name", default=None,
              help="Only augment the images listed in SRC/splits/NAME.txt (e.g. train); objects are cut from those images only (no validation pixels leak in).")
@click.option("--kind", "kind", type=click.Choice(["single", "scattered", "stacked"]), default=None,
              help="Only use scenes of this kind as canvases (the paper: stacked; 800 x 5 = 4000). Needs SRC/scenes/*.json.")
def augment_cmd(
    src: Path, out_dir: Path, per_image: int, seed: int, iou_threshold: float, min_objects: int, max_objects: int,
    masks: bool, rotate: bool, split_name: str | None, kind: str | None,
) -> None:
    """Simulated scattered-stacking augmentation (paper 3.2) of the DOTA-layout folder SRC.

    For each image, PER_IMAGE new ones are made by pasting 1..MAX_OBJECTS top-layer objects
    cut from the set at random positions; earlier objects overlapped with IoU > IOU_THRESHOLD
    are marked occluded. Augment training images only.
    """
    from stackgrasp.data.augment import AugmentConfig, augment_scattered_stacking

    _existing_dir(src, "the dataset to augment")
    _check(per_image >= 1, f"--per-image must be at least 1, got {per_image}")
    _check(seed >= 0, f"--seed must be non-negative, got {seed}")
    _check(0.0 <= iou_threshold <= 1.0, f"--iou-threshold must be in [0, 1], got {iou_threshold}")
    _check(1 <= min_objects <= max_objects, f"--min-objects/--max-objects: need 1 <= min <= max, got {min_objects}, {max_objects}")
    _check(out_dir.resolve() != src.resolve(), f"--out {out_dir} is SRC itself; write the augmented images to another folder")
    if out_dir.exists() and not out_dir.is_dir():
        raise StackgraspError(f"{out_dir}: exists and is not a directory")
    all_stems = _label_stems(src)
    stems = None
    if split_name is not None:
        split_file = src / "splits" / f"{split_name}.txt"
        if not split_file.is_file():
            raise MissingFileError(f"{split_file}: no such split file (--split {split_name})")
        stems = split_file.read_text().split()
        known = set(all_stems)
        missing = [s for s in stems if s not in known]
        _check(not missing, f"{split_file}: {len(missing)} listed images have no label file in {src / 'labelTxt'}, e.g. {missing[:3]}")
    cut_from = stems
    if kind is not None:
        def scene_kind(stem: str) -> str | None:
            rec = src / "scenes" / f"{stem}.json"
            return json.loads(rec.read_text()).get("kind") if rec.is_file() else None

        stems = [s for s in (stems if stems is not None else all_stems) if scene_kind(s) == kind]
        _check(bool(stems), f"--kind {kind}: no {kind} scenes among the images to augment (scene kinds come from {src / 'scenes'})")
    config = AugmentConfig(per_image=per_image, min_paste=min_objects, max_paste=max_objects,
                           iou_threshold=iou_threshold, use_masks=masks, rotate=rotate)
    t0 = time.perf_counter()
    made = augment_scattered_stacking(src, out_dir, seed=seed, config=config, stems=stems, cut_from=cut_from)
    seconds = time.perf_counter() - t0
    n, occluded = _label_counts(out_dir / "labelTxt", made)
    n_in = len(stems) if stems is not None else len(all_stems)
    click.echo(
        f"augmented {n_in} images x {per_image} -> {len(made)} images in {out_dir} "
        f"({n} objects: {n - occluded} top layer, {occluded} occluded) in {seconds:.1f} s"
    )


@data_group.command("show")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--index", type=int, default=None, help="Which image: position in the sorted label files (= scene index of a complete simulated set).")
@click.option("--id", "stem", default=None, help="Which image, by file stem instead (e.g. 00012 or 00012_aug3).")
@click.option("--out", "out_png", required=True, type=click.Path(path_type=Path), help="PNG to write.")
@click.option("--mask/--no-mask", default=False, show_default=True, help="Blend in the instance mask (simulated sets).")
@click.option("--occluded/--no-occluded", default=True, show_default=True, help="Draw occluded (difficult) objects too.")
@click.option("--scale", type=int, default=2, show_default=True, help="Upscale factor of the picture.")
def show_cmd(dataset: Path, index: int | None, stem: str | None, out_png: Path, mask: bool, occluded: bool, scale: int) -> None:
    """Draw the labels of one image of DATASET (DOTA layout): top layer green, occluded red dashed."""
    from stackgrasp.data.formats import read_dota_labels
    from stackgrasp.simulation.preview import render_preview

    _existing_dir(dataset, "the dataset to show")
    _check((index is None) != (stem is None), "give exactly one of --index and --id")
    _check(1 <= scale <= 8, f"--scale must be in 1..8, got {scale}")
    _check(not out_png.is_dir(), f"--out {out_png} is a directory; give the PNG file to write")
    stems = _label_stems(dataset)
    if index is not None:
        _check(0 <= index < len(stems), f"--index {index} is out of range: {dataset} has {len(stems)} labelled images (0..{len(stems) - 1})")
        stem = stems[index]
    elif stem not in stems:
        raise MissingFileError(f"{dataset / 'labelTxt'}: no label file {stem}.txt (--id {stem})")
    assert stem is not None
    out = render_preview(dataset, stem, out_png, with_mask=mask, show_occluded=occluded, scale=scale)
    lab = read_dota_labels(dataset / "labelTxt" / f"{stem}.txt")
    n_occ = int(sum(bool(d) for d in lab.difficult))
    click.echo(f"wrote {out} (image {stem}: {len(lab) - n_occ} top layer, {n_occ} occluded"
               + ("" if occluded else ", occluded not drawn") + ")")


from stackgrasp.data.crop import DEFAULT_MARGIN as DEFAULT_CROP_MARGIN  # noqa: E402 - export-grasps defaults
from stackgrasp.data.crop import DEFAULT_MIN_SIDE as DEFAULT_CROP_MIN_SIDE  # noqa: E402


@data_group.command("export-grasps")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Cornell-layout output folder.")
@click.option("--crop-size", type=int, default=224, show_default=True,
              help="Side of the written crops in pixels (the stage-2 model's input size).")
@click.option("--margin", type=float, default=DEFAULT_CROP_MARGIN, show_default=True,
              help="Crop square beyond the object's axis-aligned bounds, as a fraction of their larger side.")
@click.option("--min-side", type=float, default=DEFAULT_CROP_MIN_SIDE, show_default=True,
              help="Smallest crop square in image pixels (small objects).")
@click.option("--min-positive", type=int, default=1, show_default=True, help="Leave out objects with fewer successful grasps.")
@click.option("--skip-touching/--keep-touching", default=False, show_default=True,
              help="Count successful grasps whose fingers touched other objects as negatives.")
def export_grasps_cmd(dataset: Path, out_dir: Path, crop_size: int, margin: float, min_side: float, min_positive: int,
                      skip_touching: bool) -> None:
    """Stage-2 set in Cornell layout (pcdNNNNr.png, d.tiff, cpos/cneg.txt, index.json) from DATASET's grasp trials.

    Each top-layer object is cropped as the pipeline crops it (stackgrasp.data.crop): the square
    around its box plus --margin, resized to --crop-size. DATASET must have been simulated with --grasps.
    """
    from stackgrasp.simulation.export import export_cornell

    _existing_dir(dataset, "a simulated dataset")
    _check(crop_size >= 1, f"--crop-size must be positive, got {crop_size}")
    _check(margin >= 0, f"--margin must be >= 0, got {margin}")
    _check(min_side > 0, f"--min-side must be positive, got {min_side}")
    _check(min_positive >= 0, f"--min-positive must be non-negative, got {min_positive}")
    if out_dir.exists() and not out_dir.is_dir():
        raise StackgraspError(f"{out_dir}: exists and is not a directory")
    n = export_cornell(dataset, out_dir, crop_size=crop_size, min_positive=min_positive, skip_touching=skip_touching,
                       margin=margin, min_side=min_side)
    click.echo(f"wrote {n} samples to {out_dir} (Cornell layout, {crop_size}x{crop_size} object crops, margin {margin}; "
               "index.json maps them to scenes)")


@data_group.command("render-views")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Cornell-layout output folder (R,G,D pngs).")
@click.option("--views", type=int, default=12, show_default=True, help="Random views per top-layer object.")
@click.option("--size", type=int, default=224, show_default=True, help="Side of the written images in pixels.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the randomisation.")
@click.option("--workers", type=int, default=1, show_default=True, help="Local worker processes.")
@click.option("--scenes", type=int, default=None, help="Only the first N scenes of DATASET.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def render_views_cmd(dataset: Path, out_dir: Path, views: int, size: int, seed: int, workers: int, scenes: int | None,
                     progress: bool) -> None:
    """Stage-2 pretraining set: domain-randomised views of DATASET's grasp-labelled objects, in Cornell's R,G,D layout.

    Every top-layer object with a successful trial is rendered again from --views random cameras
    (height, tilt, roll, offset), lights, colours and depth noise; its validated grasps are
    carried into each view through 3D, and depth goes into the blue channel as in the real
    cornell-rgd-224 set. Resumes when run again with the same settings.
    """
    from stackgrasp.simulation.views import ViewConfig, render_pretraining_views

    _existing_dir(dataset, "a simulated dataset")
    _check(workers >= 1, f"--workers must be >= 1, got {workers}")
    n = render_pretraining_views(dataset, out_dir, ViewConfig(views_per_object=views, image_size=size), seed=seed,
                                 workers=workers, scenes=scenes, progress=progress)
    click.echo(f"{n} samples in {out_dir} (Cornell layout, {size}x{size} R,G,D; objects.txt for an object-wise split)")


@data_group.command("card")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--json", "json_path", type=click.Path(path_type=Path), default=None,
              help="Also write the statistics as JSON to this file.")
def card_cmd(dataset: Path, json_path: Path | None) -> None:
    """Print the statistics of the simulated dataset DATASET (scenes per kind and pile size, objects per class, ...)."""
    from stackgrasp.simulation.card import dataset_statistics, format_statistics

    _existing_dir(dataset, "a simulated dataset")
    _check(json_path is None or not json_path.is_dir(), f"--json {json_path} is a directory; give the file to write")
    stats = dataset_statistics(dataset)
    click.echo(f"dataset {dataset}")
    click.echo(format_statistics(stats), nl=False)
    if json_path is not None:
        write_json_atomic(json_path, stats)
        click.echo(f"wrote {json_path}")
