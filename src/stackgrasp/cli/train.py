"""``stackgrasp train ...``: train the stage-2 grasp detector (and, later, the stage-1 detector)."""

from __future__ import annotations

import click


@click.group("train")
def train_group() -> None:
    """Train a model from a config file plus key=value overrides (re-running resumes)."""


@train_group.command("grasp", context_settings={"ignore_unknown_options": False})
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="YAML config (see configs/grasp/).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Run directory (checkpoints, results.json).")
@click.option("--pretrained", type=click.Path(dir_okay=False), help="Local torchvision state dict for the backbone.")
@click.option("--resume/--no-resume", default=True, show_default=True, help="Continue from OUT/last.pt when it exists.")
@click.option("--quiet", is_flag=True, help="No progress bar or per-epoch lines.")
@click.option("--folds", type=click.IntRange(min=2), default=None,
              help="k-fold cross-validation: a run per fold in OUT/fold-K, then the fold table (OUT/crossval.json).")
@click.option("--fold", "only_folds", type=int, multiple=True, help="With --folds: train only these folds (repeatable).")
@click.argument("overrides", nargs=-1)
def train_grasp(config_path: str | None, out_dir: str, pretrained: str | None, resume: bool, quiet: bool,
                folds: int | None, only_folds: tuple[int, ...], overrides: tuple[str, ...]) -> None:
    """G-ResNet grasp detector on a Cornell-layout dataset.

    OVERRIDES are key=value pairs on the config, e.g. train.epochs=50 data.root=DIR
    model.backbone=resnet34 name=g-mobilenet-v3. Under torchrun each process trains on its
    share of every epoch (DDP). With --folds K, K runs (one per held-out fold) one after the
    other; each fold is scored on its test part with its final weights.
    """
    from pathlib import Path

    from stackgrasp.engine.grasp import train_grasp_run

    extra = list(overrides) + ([f"pretrained={pretrained}"] if pretrained else [])
    if folds is not None:
        from stackgrasp.engine.crossval import evaluate_folds, format_folds, train_folds
        from stackgrasp.utils.io import write_json_atomic

        train_folds(config_path, extra, out_dir, folds, only=only_folds or None, resume=resume, quiet=quiet)
        cv = evaluate_folds(out_dir, allow_partial=True)
        click.echo(format_folds(cv))
        if cv.complete:
            write_json_atomic(Path(out_dir) / "crossval.json", cv.to_json())
            click.echo(f"wrote {Path(out_dir) / 'crossval.json'}")
        return
    if only_folds:
        raise click.UsageError("--fold needs --folds")
    cfg, result = train_grasp_run(config_path, extra, out_dir, resume, quiet)
    if cfg.train.val_every == 0:
        click.echo(f"trained without validation (train.val_every=0); weights: {Path(out_dir) / 'last.pt'}")
    else:
        click.echo(f"best validation GPSR {result['best_fitness']:.4f}; weights: {Path(out_dir) / 'best.pt'}")
