"""``stackgrasp run ...``: the pile-clearing loop on a cell, and re-scoring a run folder."""

from __future__ import annotations

import json

import click

from stackgrasp.cli.options import avoid_failed_option, pipeline_options


@click.group("run")
def run_group() -> None:
    """Run the sequential pile-clearing loop (simulated cell), or re-score a run folder from its rows."""


@run_group.command("sim")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Run folder (must not hold a run).")
@click.option("--objects", "n_objects", default=5, show_default=True, type=int, help="Objects in the pile.")
@click.option("--seed", default=0, show_default=True, type=int, help="Pile seed (SimCell.from_pile).")
@click.option("--perception", type=click.Choice(["models", "oracle-detection", "oracle"]), default="models", show_default=True,
              help="models: both learned stages; oracle-detection / oracle: the simulator's truth for stage 1 / both.")
@pipeline_options("on")
@click.option("--detector-weights", type=click.Path(dir_okay=False), help="Stage-1 checkpoint [default: models/sim-detector.pt].")
@click.option("--grasp-weights", type=click.Path(dir_okay=False),
              help="Stage-2 checkpoint [default: models/sim-grasp.pt; models/cornell-rgd.pt while it does not exist].")
@click.option("--max-attempts", type=click.IntRange(min=1), help="Attempt limit [default: 2 * objects + 2].")
@click.option("--max-failures", default=3, show_default=True, type=click.IntRange(min=1), help="Consecutive failed attempts that stop the loop.")
@avoid_failed_option
@click.option("--overlays/--no-overlays", default=True, show_default=True, help="Write an annotated frame per step.")
@click.option("--threads", default=1, show_default=True, type=int, help="torch intra-op threads (0: leave as is).")
def run_sim(out_dir: str, n_objects: int, seed: int, perception: str, collision_aware: str, depth_rule: str, clearance: float,
            tta: bool, backend: str, detector_weights: str | None, grasp_weights: str | None, max_attempts: int | None, max_failures: int,
            avoid_failed: bool, overlays: bool, threads: int) -> None:
    """Clear one simulated pile with the loop, a line per step; the run folder gets every row and the summary."""
    from stackgrasp.benchmarks.sim import SimBenchConfig, parse_sizes
    from stackgrasp.loop import LoopConfig, run_cell
    from stackgrasp.loop.demo import default_max_attempts, format_step
    from stackgrasp.loop.oracle import perception_for
    from stackgrasp.pipeline import load_pipeline
    from stackgrasp.robot.sim import SimCell

    if threads:
        import torch

        torch.set_num_threads(threads)
    parse_sizes(str(n_objects))
    cfg = SimBenchConfig(sizes=(n_objects,), trials=1, perception=perception, collision_aware=collision_aware, seed=seed,
                         detector_weights=detector_weights, grasp_weights=grasp_weights, depth_rule=depth_rule,
                         clearance=clearance, tta=tta, avoid_failed=avoid_failed, backend=None if backend == "auto" else backend).validate()
    for note in cfg.notes:
        click.echo(f"note: {note}", err=True)
    pipe = load_pipeline(cfg.detector_weights, cfg.grasp_weights, cfg.pipeline_config(), backend=cfg.backend)
    with SimCell.from_pile(n_objects, seed) as cell:
        perceive = perception_for(perception, pipe, cell)
        loop_cfg = LoopConfig.for_cell(cell.config.motion, max_attempts=max_attempts or default_max_attempts(n_objects),
                                       max_consecutive_failures=max_failures, save_overlays=overlays,
                                       avoid_failed_grasps=avoid_failed, avoid_failed_targets=avoid_failed)
        res = run_cell(cell, perceive, loop_cfg, run_dir=out_dir, n_objects=n_objects,
                       run_info={"command": "run sim", **cfg.to_json()}, on_step=lambda r: click.echo(format_step(r)))
    click.echo(json.dumps(res.summary, indent=1))


@run_group.command("robot")
@click.option("--cell", "cell_path", required=True, type=click.Path(dir_okay=False), help="cell.yaml of the real cell.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Run folder (must not hold a run).")
@click.option("--dry-run", is_flag=True,
              help="Move nothing: perception on live frames, every planned motion printed after the safety gate.")
@pipeline_options("on")
@click.option("--detector-weights", type=click.Path(dir_okay=False), help="Stage-1 checkpoint [default: models/sim-detector.pt].")
@click.option("--grasp-weights", type=click.Path(dir_okay=False), help="Stage-2 checkpoint [default: models/sim-grasp.pt].")
@click.option("--max-attempts", type=click.IntRange(min=1), help="Attempt limit [default: 20; a dry run: 1].")
@click.option("--max-failures", default=3, show_default=True, type=click.IntRange(min=1), help="Consecutive failed attempts that stop the loop.")
@avoid_failed_option
@click.option("--threads", default=0, show_default=True, type=int, help="torch intra-op threads (0: leave as is).")
def run_robot(cell_path: str, out_dir: str, dry_run: bool, collision_aware: str, depth_rule: str, clearance: float, tta: bool, backend: str,
              detector_weights: str | None, grasp_weights: str | None, max_attempts: int | None, max_failures: int,
              avoid_failed: bool, threads: int) -> None:
    """Clear a pile on the real cell of CELL (UR arm, Robotiq 2F-85, RealSense D415), a line per step; every
    command passes the cell's safety gate, and a refused one, a protective stop, a lost device or a camera
    timeout stops the loop with the run folder kept."""
    from stackgrasp.loop import LoopConfig, run_cell
    from stackgrasp.loop.demo import format_step, pipeline_config, resolve_models
    from stackgrasp.pipeline import load_pipeline
    from stackgrasp.robot.cell import load_cell_config
    from stackgrasp.robot.real import format_move, open_cell

    if threads:
        import torch

        torch.set_num_threads(threads)
    cell_cfg = load_cell_config(cell_path)
    det, grasp, notes = resolve_models(detector_weights, grasp_weights)
    for note in notes:
        click.echo(f"note: {note}", err=True)
    pipe_cfg = pipeline_config(collision_aware, depth_rule, clearance, tta)
    on_move = (lambda T, v, a, q: click.echo("  dry run: " + format_move(T, v, a, q))) if dry_run else None
    on_gripper = (lambda name, value: click.echo(f"  dry run: gripper {name}" + ("" if value is None else f" {value:.4g}"))) if dry_run else None
    with open_cell(cell_cfg, dry_run=dry_run, on_move=on_move, on_gripper=on_gripper) as cell:  # devices first: fail fast
        pipe = load_pipeline(det, grasp, pipe_cfg, backend=None if backend == "auto" else backend)
        loop_cfg = LoopConfig.for_cell(cell.motion, max_attempts=max_attempts or (1 if dry_run else 20),
                                       max_consecutive_failures=max_failures, avoid_failed_grasps=avoid_failed,
                                       avoid_failed_targets=avoid_failed)
        res = run_cell(cell, pipe, loop_cfg, run_dir=out_dir, referee=None, on_step=lambda r: click.echo(format_step(r)),
                       run_info={"command": "run robot", "cell": str(cell_path), "dry_run": dry_run, "detector": str(det),
                                 "grasp": str(grasp)})
    click.echo(json.dumps(res.summary, indent=1))


@run_group.command("rescore")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the summary as JSON.")
def run_rescore(run_dir: str, json_path: str | None) -> None:
    """The summary of a run folder from its attempts.jsonl alone (also of a run that was killed)."""
    from stackgrasp.loop import rescore_run
    from stackgrasp.utils.io import write_json_atomic

    summary = rescore_run(run_dir)
    click.echo(json.dumps(summary, indent=1))
    if json_path:
        write_json_atomic(json_path, summary)
