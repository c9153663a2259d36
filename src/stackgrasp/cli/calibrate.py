"""``stackgrasp calibrate ...``: eye-in-hand calibration (thin layer over stackgrasp.robot.handeye)."""

from __future__ import annotations

from pathlib import Path

import click

from stackgrasp.utils.io import write_json_atomic


@click.group("calibrate")
def calibrate_group() -> None:
    """Calibrate the cell (hand-eye)."""


@calibrate_group.command("handeye")
@click.option("--sim", is_flag=True, help="Calibrate in the simulator: a rendered ChArUco board and a known T_hand_eye.")
@click.option("--cell", "cell_path", type=click.Path(dir_okay=False, path_type=Path), help="cell.yaml of a real cell.")
@click.option("--views", default=25, show_default=True, type=click.IntRange(min=3), help="Board views to collect.")
@click.option("--seed", default=0, show_default=True, help="Seed of the simulated views and noise.")
@click.option("--noise/--no-noise", default=True, show_default=True,
              help="Simulator: random light, pixel noise and hand-pose noise (about a UR5's repeatability).")
@click.option("--out", "out_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write T_hand_eye (Park's) as YAML, the file a cell.yaml's hand_eye points to.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), help="Write the figures as JSON.")
def handeye_cmd(sim: bool, cell_path: Path | None, views: int, seed: int, noise: bool, out_path: Path | None,
                json_path: Path | None) -> None:
    """Eye-in-hand calibration from ChArUco views: Park's method, Tsai's as a cross-check, the board's spread
    in the base frame; with --sim also the errors against the simulator's true T_hand_eye."""
    from stackgrasp.errors import StackgraspError

    if sim == (cell_path is not None):
        raise StackgraspError("give either --sim or --cell cell.yaml")
    if cell_path is not None:
        from stackgrasp.robot.cell import load_cell_config

        load_cell_config(cell_path)
        raise StackgraspError("calibrate handeye --cell needs the UR and RealSense backends, which are not built yet: "
                              "use --sim to run the same calibration code in the simulator")
    from stackgrasp.robot.handeye import HandEyeResult, save_hand_eye
    from stackgrasp.robot.handeye_sim import simulate_handeye

    res = simulate_handeye(views, seed, noise)
    click.echo(f"{res['used']} of {res['views']} views used ({res['dropped']} without the board), median "
               f"{res['corners_median']:.0f} ChArUco corners; noise {'on' if noise else 'off'}")
    click.echo(f"{'method':<8} {'rotation error deg':>19} {'translation error mm':>21} {'board spread mm':>16} {'board spread deg':>17}")
    for m, v in res["methods"].items():
        click.echo(f"{m:<8} {v['rotation_error_deg']:>19.3f} {v['translation_error_mm']:>21.2f} {v['board_spread_mm']:>16.2f} "
                   f"{v['board_spread_deg']:>17.3f}")
    if out_path is not None:
        import numpy as np

        park = res["methods"]["park"]
        save_hand_eye(out_path, HandEyeResult(np.asarray(park["T_hand_eye"]), "park", park["samples"], park["board_spread_mm"],
                                              park["board_spread_deg"]), {"source": "simulator", "seed": seed})
        click.echo(f"wrote {out_path}")
    if json_path is not None:
        write_json_atomic(json_path, res)
        click.echo(f"wrote {json_path}")
