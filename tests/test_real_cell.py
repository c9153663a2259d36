"""The real cell's assembly (robot.real): cell.yaml -> gated arm, gripper, camera; the dry run of `run robot`."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import yaml

from stackgrasp.errors import StackgraspError
from stackgrasp.robot.cell import load_cell_config, pose_from_vector, pose_to_vector
from stackgrasp.robot.handeye import HandEyeResult, save_hand_eye
from stackgrasp.robot.interfaces import RobotError
from stackgrasp.robot.kinematics import URKinematics
from stackgrasp.robot.limits import LimitError
from stackgrasp.robot.real import DryRunArm, DryRunGripper, cell_motion, format_move, open_cell

SHIFT = np.array([0.45, 0.0, 0.0])  # the simulated pile, seen from a UR5 base 45 cm away


def _cell_yaml(tmp_path, T_hand_eye: np.ndarray, observe: np.ndarray, **limits) -> str:
    save_hand_eye(tmp_path / "handeye.yaml", HandEyeResult(T_hand_eye, "park", 20, 0.5, 0.05))
    doc = {
        "arm": {"host": "127.0.0.1", "model": "ur5", "tcp_offset": [0, 0, 0.174, 0, 0, 0]},
        "hand_eye": "handeye.yaml",
        "observation_pose": pose_to_vector(observe).tolist(),
        "bin_pose": [0.45, -0.40, 0.25, 0.0, math.pi, 0.0],
        "limits": {"workspace_min": [0.15, -0.55, 0.0], "workspace_max": [0.75, 0.30, 0.70], "max_speed": 0.5,
                   "max_acceleration": 1.5, "max_tilt_deg": 30, "max_joint_step_deg": 120, **limits},
        "approach_height": 0.08,
        "retreat_height": 0.12,
    }
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def test_cell_motion_stays_inside_the_cells_limits(tmp_path):
    cfg = load_cell_config(_cell_yaml(tmp_path, np.eye(4), pose_from_vector([0.4, 0, 0.5, math.pi, 0, 0])))
    m = cell_motion(cfg)
    assert (m.speed, m.acceleration, m.approach_speed, m.approach_acceleration, m.carry_acceleration) == (0.5, 1.5, 0.1, 0.5, 0.75)
    assert (m.pre_grasp_height, m.lift_height, m.carry_height) == (0.08, 0.12, 0.25)


def test_an_unknown_arm_model_names_the_field(tmp_path):
    path = _cell_yaml(tmp_path, np.eye(4), pose_from_vector([0.4, 0, 0.5, math.pi, 0, 0]))
    doc = yaml.safe_load(open(path))
    doc["arm"]["model"] = "ur7"
    open(path, "w").write(yaml.safe_dump(doc))
    with pytest.raises(StackgraspError, match=r"arm\.model: expected one of .*ur5.*got 'ur7'"):
        load_cell_config(path)


def test_dry_run_arm_follows_the_closest_joints_and_the_gate_checks_it():
    kin = URKinematics("ur5")
    start = pose_from_vector([0.40, 0.0, 0.40, math.pi, 0.0, 0.0])
    seen = []
    arm = DryRunArm(start, kin, on_move=lambda T, v, a, q: seen.append((T, v, a, q)))
    q0 = arm.joint_positions()
    assert np.allclose(kin.forward(q0), start, atol=1e-9)
    target = pose_from_vector([0.40, 0.10, 0.30, math.pi, 0.0, 0.0])
    assert arm.move_to(target, 0.2, 0.5) and np.allclose(arm.pose(), target)
    (T, v, a, q), = seen
    assert np.allclose(T, target) and (v, a) == (0.2, 0.5) and np.allclose(kin.forward(q), target, atol=1e-9)
    assert np.abs(q - q0).max() < math.radians(45)  # a short move: the same branch
    with pytest.raises(RobotError, match="no joint solution"):
        arm.move_to(pose_from_vector([2.0, 0.0, 0.3, math.pi, 0, 0]), 0.2, 0.5)
    line = format_move(target, 0.2, 0.5, q)
    assert line.startswith("moveL to x   400.0 y   100.0 z   300.0 mm") and "0.2 m/s" in line and "deg)" in line


def test_dry_run_gripper_commands_and_pretends_to_hold_what_it_closes_on():
    cmds = []
    g = DryRunGripper(on_command=lambda n, v: cmds.append((n, v)))
    assert g.open(0.05) == 0.05 and g.open(0.2) == g.stroke == 0.085 and not g.holding()
    g.open(0.03)
    assert g.close(40.0) == 0.03 == g.width() and g.holding()
    assert g.open() == 0.085 and not g.holding()
    assert cmds == [("open", 0.05), ("open", 0.085), ("open", 0.03), ("close", 40.0), ("open", 0.085)]


def test_open_cell_gates_every_backend_and_refuses_outside_the_box(tmp_path):
    observe = pose_from_vector([0.40, 0.0, 0.50, math.pi, 0.0, 0.0])
    cfg = load_cell_config(_cell_yaml(tmp_path, np.eye(4), observe))
    sent = []
    cell = open_cell(cfg, dry_run=True, camera=object(), on_move=lambda *m: sent.append(m))
    assert cell.arm.limits.max_joint_step_deg == 120 and isinstance(cell.arm.backend, DryRunArm)
    assert np.allclose(cell.observation_pose, observe) and np.allclose(cell.place_pose, cfg.T_base_bin)
    with pytest.raises(LimitError, match="workspace"):
        cell.arm.move_to(pose_from_vector([0.40, 0.0, -0.01, math.pi, 0, 0]), 0.1, 0.5)
    with pytest.raises(LimitError, match="speed"):
        cell.arm.move_to(observe, 0.6, 0.5)
    assert sent == []  # nothing refused reached the backend
    with pytest.raises(StackgraspError, match="hand-eye file not found"):
        (tmp_path / "handeye.yaml").unlink()
        open_cell(cfg, dry_run=True, camera=object())


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_dry_run_of_one_attempt_on_a_simulated_frame(tmp_path):
    """`run robot --dry-run`'s path: live frames (here the simulated D415 over a pile), the pipeline, every
    planned move through the gate to the dry-run arm, nothing held; the run folder logged."""
    pytest.importorskip("pybullet")
    from stackgrasp.loop import LoopConfig, run_cell
    from stackgrasp.pipeline import load_pipeline
    from stackgrasp.loop.demo import pipeline_config
    from stackgrasp.robot.sim import SimCell

    with SimCell.from_pile(3, 0) as sim:
        sim.arm.move_to(sim.observation_pose, 1.0, 3.0)
        observe = sim.observation_pose.copy()
        observe[:3, 3] += SHIFT
        cfg = load_cell_config(_cell_yaml(tmp_path, sim.T_hand_eye, observe))
        moves = []
        cell = open_cell(cfg, dry_run=True, camera=sim.camera, on_move=lambda T, v, a, q: moves.append((T, v, a)))
        pipe = load_pipeline(None, None, pipeline_config("on"), backend="torch")
        loop_cfg = LoopConfig.for_cell(cell.motion, max_attempts=1)
        res = run_cell(cell, pipe, loop_cfg, run_dir=tmp_path / "run", referee=None)
    (row,) = res.rows
    assert row.outcome == "success" and row.stop == "attempt_limit"  # by the dry-run gripper's pretended sensor
    lim = cfg.limits.motion_limits()
    # the carry to the bin is planned and gated too. Centring the held object over the bin pose turns the wrist too
    # far for this cell's joint-step limit, so the gate refuses it and the TCP goes to the bin pose itself (or its twin)
    assert row.grasp["place_centred"] is False and row.grasp["place_offset_m"] == 0.0
    assert re.match(r"(carry_\d|place): refused move \(joint_step limit\)", row.grasp["place_refused"])
    assert any(np.allclose(T[:3, 3], cfg.T_base_bin[:3, 3]) and np.allclose(T[:3, 2], cfg.T_base_bin[:3, 2]) for T, _, _ in moves)
    assert row.moves["place"] is True
    assert np.allclose(moves[-1][0], observe)  # and back to observe
    assert len(moves) >= 6 and all(lim.contains(T) and v <= lim.max_speed and a <= lim.max_acceleration for T, v, a in moves)
    grasp = np.asarray(row.grasp["T_base_grasp"])
    # the arm was sent to the pipeline's grasp (or its twin turned half about the approach: the same grasp)
    assert any(np.allclose(T[:3, 3], grasp[:3, 3], atol=1e-5) and np.allclose(T[:3, 2], grasp[:3, 2], atol=1e-6)
               and abs(abs(T[:3, 1] @ grasp[:3, 1]) - 1) < 1e-6 for T, _, _ in moves)
    assert 0.0 <= grasp[2, 3] < 0.06 and 0.2 < grasp[0, 3] < 0.7  # on the table, in the shifted pile
    rows = [json.loads(line) for line in open(tmp_path / "run" / "attempts.jsonl")]
    assert rows[0]["outcome"] == "success" and rows[0]["grasp"]["T_base_grasp"] == row.grasp["T_base_grasp"]


def test_run_robot_cli_fails_in_one_line_without_a_camera_or_with_a_bad_cell_file(tmp_path):
    from click.testing import CliRunner

    from stackgrasp.cli import main

    path = _cell_yaml(tmp_path, np.eye(4), pose_from_vector([0.40, 0.0, 0.50, math.pi, 0.0, 0.0]))
    bad = tmp_path / "bad.yaml"
    bad.write_text(open(path).read().replace("max_speed: 0.5", "max_speed: -1"))
    res = CliRunner().invoke(main, ["run", "robot", "--cell", str(bad), "--dry-run", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "limits" in res.output and "Traceback" not in res.output
    pytest.importorskip("pyrealsense2")
    res = CliRunner().invoke(main, ["run", "robot", "--cell", path, "--dry-run", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "RealSense" in res.output and len(res.output.strip().splitlines()) == 1
