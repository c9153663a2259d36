"""``stackgrasp train ...``: train the stage-2 grasp detector (and, later, the stage-1 detector)."""

from __future__ import annotations

import click

from stackgrasp.utils.io import write_text_atomic


@click.group("train")
def train_group() -> None:
    """Train a model from a config file plus key=value overrides (re-running resumes)."""


@train_group.command("grasp", context_settings={"ignore_unknown_options": False})
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="YAML config (see configs/grasp/).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Run directory (checkpoints, results.json).")
@click.option("--pretrained", type=click.Path(dir_okay=False), help="Local torchvision state dict for the backbone.")
@click.option("--resume/--no-resume", default=True, show_default=True, help="Continue from OUT/last.pt when it exists.")
@click.option("--quiet", is_flag=True, help="No progress bar or per-epoch lines.")
@click.argument("overrides", nargs=-1)
def train_grasp(config_path: str | None, out_dir: str, pretrained: str | None, resume: bool, quiet: bool, overrides: tuple[str, ...]) -> None:
    """G-ResNet grasp detector on a Cornell-layout dataset.

    OVERRIDES are key=value pairs on the config, e.g. train.epochs=50 data.root=DIR
    model.backbone=resnet34 name=g-mobilenet-v3. Under torchrun each process trains on its
    share of every epoch (DDP).
    """
    from pathlib import Path

    from stackgrasp.utils.config import dump_yaml, load_config
    from stackgrasp.engine.grasp import GraspTrainConfig, GraspTrainTask
    from stackgrasp.engine.trainer import Trainer

    extra = list(overrides) + ([f"pretrained={pretrained}"] if pretrained else [])
    cfg = load_config(GraspTrainConfig, config_path, extra)
    task = GraspTrainTask(cfg)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    write_text_atomic(Path(out_dir) / "config.yaml", dump_yaml(cfg))
    result = Trainer(task, cfg.train, out_dir, resume=resume, quiet=quiet).run()
    click.echo(f"best validation GPSR {result['best_fitness']:.4f}; weights: {Path(out_dir) / 'best.pt'}")
