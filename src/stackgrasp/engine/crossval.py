"""k-fold cross-validation of stage 2: a training run per fold, each scored on its own test part.

The rule:

* Fold ``k`` of ``K`` holds out the ``k``-th of ``K`` seeded-random, disjoint parts of the
  images (image-wise, or object-wise with ``data.split=object``;
  :func:`~stackgrasp.data.cornell.kfold_split`), so every image is tested exactly once.
* Run ``k`` lives in ``OUT/fold-k`` and is an ordinary ``train grasp`` run with
  ``data.folds=K data.fold=k``: resumable, and a finished run is not trained again.
* A fold's score is the paper's GPSR of the run's **final** weights (the EMA when the run kept
  one) on its test part, computed again from ``OUT/fold-k/last.pt`` by
  :func:`~stackgrasp.models.grasp.evaluation.evaluate_grasp_model`, not read from the
  training log. The best epoch is never used: picking it would look at the test part.
* The summary: mean and sample standard deviation of the fold GPSRs (how the Cornell
  literature reports k-fold figures), their range, and the pooled share of correct images.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

from stackgrasp.errors import MissingFileError, StackgraspError

__all__ = ["FoldScore", "CrossValidation", "fold_dir", "train_folds", "evaluate_folds", "format_folds"]


def fold_dir(out_dir: str | PathLike[str], k: int) -> Path:
    """The run folder of fold ``k``."""
    return Path(out_dir) / f"fold-{k}"


def fold_overrides(folds: int, k: int) -> list[str]:
    """The config overrides that make a run fold ``k`` of ``folds``."""
    return [f"data.folds={folds}", f"data.fold={k}"]


def train_folds(
    config_path: str | PathLike[str] | None,
    overrides: Sequence[str],
    out_dir: str | PathLike[str],
    folds: int = 5,
    only: Sequence[int] | None = None,
    resume: bool = True,
    quiet: bool = False,
) -> list[dict[str, Any]]:
    """Train fold ``0 .. folds-1`` (or those in ``only``) one after the other; returns each run's result.

    ``overrides`` may not set ``data.folds`` / ``data.fold`` (this function does) nor
    ``data.inner_val`` (a cross-validation scores the test parts).
    """
    from stackgrasp.engine.grasp import train_grasp_run

    if folds < 2:
        raise StackgraspError(f"--folds must be >= 2, got {folds}")
    for o in overrides:
        key = o.split("=", 1)[0].strip()
        if key in ("data.folds", "data.fold", "data.inner_val"):
            raise StackgraspError(f"override {o!r}: the cross-validation sets the folds itself")
    ks = list(range(folds)) if only is None else sorted(set(int(k) for k in only))
    bad = [k for k in ks if not 0 <= k < folds]
    if bad:
        raise StackgraspError(f"fold {bad[0]} is not in 0..{folds - 1}")
    results = []
    for k in ks:
        out = fold_dir(out_dir, k)

        def announce(task, k=k, out=out):
            if not quiet:
                print(f"fold {k + 1}/{folds}: {len(task.train_samples)} training, {len(task.val_samples)} test images -> {out}", flush=True)

        results.append(train_grasp_run(config_path, [*overrides, *fold_overrides(folds, k)], out, resume, quiet, announce)[1])
    return results


@dataclass
class FoldScore:
    """One fold's figures."""

    fold: int
    train_images: int
    test_images: int
    correct: int
    gpsr: float  # in [0, 1]
    epochs: int
    weights_source: str  # 'ema' | 'model'


@dataclass
class CrossValidation:
    """The fold table and its summary (GPSR in ``[0, 1]``)."""

    run_dir: str
    folds: list[FoldScore] = field(default_factory=list)
    complete: bool = True  # every fold present and trained to its last epoch

    @property
    def mean(self) -> float:
        return sum(f.gpsr for f in self.folds) / len(self.folds)

    @property
    def std(self) -> float:
        """Sample standard deviation over folds (0 for one fold)."""
        n = len(self.folds)
        if n < 2:
            return 0.0
        m = self.mean
        return math.sqrt(sum((f.gpsr - m) ** 2 for f in self.folds) / (n - 1))

    @property
    def pooled(self) -> float:
        return sum(f.correct for f in self.folds) / sum(f.test_images for f in self.folds)

    def to_json(self) -> dict[str, Any]:
        return {
            "run_dir": self.run_dir, "complete": self.complete, "folds": [asdict(f) for f in self.folds],
            "mean_gpsr": self.mean, "std_gpsr": self.std, "min_gpsr": min(f.gpsr for f in self.folds),
            "max_gpsr": max(f.gpsr for f in self.folds), "pooled_gpsr": self.pooled,
            "images": sum(f.test_images for f in self.folds),
        }


def evaluate_folds(
    run_dir: str | PathLike[str],
    data_root: str | PathLike[str] | None = None,
    allow_partial: bool = False,
    finished_only: bool = False,
    angle_threshold: float = 30.0,
    iou_threshold: float = 0.25,
    progress: bool = False,
) -> CrossValidation:
    """Score every ``run_dir/fold-k/last.pt`` on its fold's test part (module docstring).

    Args:
        run_dir: the folder :func:`train_folds` wrote.
        data_root: the Cornell folder (default: the one each run was trained on).
        allow_partial: score unfinished runs and missing folds too (``complete`` is then false);
            otherwise they are an error.
        finished_only: leave unfinished runs out instead of scoring them (``complete`` is then
            false; missing folds allowed): the figures so far of a cross-validation under way.

    Raises:
        MissingFileError: no ``fold-k/last.pt`` under ``run_dir``.
        StackgraspError: a fold unfinished or missing (without ``allow_partial`` or
            ``finished_only``), no finished fold (with ``finished_only``), test parts that overlap,
            or runs of different fold counts.
    """
    from stackgrasp.data.formats import find_cornell_samples
    from stackgrasp.models.checkpoint import read_checkpoint, training_weights
    from stackgrasp.models.grasp.detector import CHECKPOINT_KIND, load_grasp_model
    from stackgrasp.models.grasp.evaluation import evaluate_grasp_model

    root = Path(run_dir)
    paths = sorted(root.glob("fold-*/last.pt"), key=lambda p: int(p.parent.name.split("-")[1]))
    if not paths:
        raise MissingFileError(f"{root}: no fold-K/last.pt (train the folds with `stackgrasp train grasp --folds K`)")
    result = CrossValidation(str(root))
    seen: dict[str, int] = {}
    n_folds = None
    for path in paths:
        ckpt = read_checkpoint(path, CHECKPOINT_KIND, "grasp detector training")
        state = ckpt.get("train_state") or {}
        data = (ckpt.get("task_config") or {}).get("data") or {}
        k, folds = int(data.get("fold", -1)), int(data.get("folds", 0))
        if folds < 2 or k != int(path.parent.name.split("-")[1]):
            raise StackgraspError(f"{path}: not a fold run (data.folds={folds}, data.fold={k})")
        if data.get("inner_val"):
            raise StackgraspError(f"{path}: trained with data.inner_val: its validation is not the fold's test part")
        if n_folds is not None and folds != n_folds:
            raise StackgraspError(f"{path}: data.folds={folds}, but other runs in {root} have {n_folds}")
        n_folds = folds
        epochs_done = int(state.get("epoch", 0))
        epochs_total = int((state.get("train_config") or {}).get("epochs", epochs_done))
        if epochs_done < epochs_total:
            if finished_only:
                result.complete = False
                continue
            if not allow_partial:
                raise StackgraspError(f"{path}: fold {k} has run {epochs_done} of {epochs_total} epochs (resume it, or allow partial results)")
            result.complete = False
        ids = list((ckpt.get("split") or {}).get("val_ids") or [])
        if not ids:
            raise StackgraspError(f"{path}: stores no test ids")
        for i in ids:
            if i in seen:
                raise StackgraspError(f"{path}: test image {i} is also in fold {seen[i]}'s test part")
            seen[i] = k
        model = load_grasp_model(path)
        root_data = Path(data_root) if data_root is not None else Path(data.get("root", ""))
        ev = evaluate_grasp_model(model, root_data, path.parent / "test-predictions", ids, angle_threshold, iou_threshold,
                                  progress=progress)
        n_train = int((ckpt.get("split") or {}).get("train_images", 0)) or len(find_cornell_samples(root_data)) - len(ids)
        result.folds.append(FoldScore(
            fold=k, train_images=n_train, test_images=int(ev.images), correct=int(ev.correct),
            gpsr=float(ev.gpsr or 0.0), epochs=epochs_done, weights_source=training_weights(ckpt)[1],
        ))
    if finished_only and not result.folds:
        raise StackgraspError(f"{root}: no fold has finished its epochs yet")
    if n_folds is not None and len(result.folds) < n_folds:
        if not (allow_partial or finished_only):
            have = sorted(f.fold for f in result.folds)
            raise StackgraspError(f"{root}: {len(result.folds)} of {n_folds} folds trained (have {have})")
        result.complete = False
    return result


def format_folds(cv: CrossValidation) -> str:
    """The fold table in markdown, then the summary line."""
    lines = ["| fold | test images | correct | GPSR % | epochs | weights |", "|---|---|---|---|---|---|"]
    for f in cv.folds:
        lines.append(f"| {f.fold} | {f.test_images} | {f.correct} | {100 * f.gpsr:.1f} | {f.epochs} | {f.weights_source} |")
    j = cv.to_json()
    lines.append("")
    lines.append(
        f"GPSR over {len(cv.folds)} folds: mean {100 * j['mean_gpsr']:.1f} %, std {100 * j['std_gpsr']:.1f}, "
        f"range {100 * j['min_gpsr']:.1f}-{100 * j['max_gpsr']:.1f}; pooled {100 * j['pooled_gpsr']:.1f} % "
        f"({sum(f.correct for f in cv.folds)} / {j['images']})" + ("" if cv.complete else "  [PARTIAL: not every fold finished]")
    )
    return "\n".join(lines)
