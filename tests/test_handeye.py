"""Eye-in-hand calibration: the AX = XB solve on exact data, the files, and the simulated calibration's goal."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from stackgrasp.errors import StackgraspError
from stackgrasp.robot.cell import pose_from_vector
from stackgrasp.robot.handeye import load_hand_eye, rotation_angle_deg, save_hand_eye, solve_hand_eye

X = pose_from_vector([0.065, 0.01, -0.115, 0.1, -0.05, 0.6])  # a hand-eye transform
BOARD = pose_from_vector([0.45, -0.05, 0.0, np.pi, 0.0, 0.2])


def _samples(n: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    hands = [pose_from_vector(np.r_[rng.uniform([0.3, -0.2, 0.3], [0.6, 0.2, 0.5]), np.pi + rng.normal(0, 0.3), rng.normal(0, 0.3, 2)])
             for _ in range(n)]
    boards = [np.linalg.inv(X) @ np.linalg.inv(T) @ BOARD for T in hands]
    return hands, boards


@pytest.mark.parametrize("method", ["park", "tsai"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_samples_give_back_the_transform_and_no_spread(method, seed):
    res = solve_hand_eye(*_samples(8, seed), method=method)
    assert rotation_angle_deg(res.T_hand_eye[:3, :3].T @ X[:3, :3]) < 1e-4
    np.testing.assert_allclose(res.T_hand_eye[:3, 3], X[:3, 3], atol=1e-6)
    assert res.board_spread_mm < 1e-3 and res.board_spread_deg < 1e-4
    np.testing.assert_allclose(res.T_base_board, BOARD, atol=1e-6)


def test_bad_samples_are_refused():
    hands, boards = _samples(4, 0)
    with pytest.raises(StackgraspError, match="at least 3 views"):
        solve_hand_eye(hands[:2], boards[:2])
    with pytest.raises(StackgraspError, match="4 hand poses but 3 board poses"):
        solve_hand_eye(hands, boards[:3])
    with pytest.raises(StackgraspError, match="method must be one of park, tsai"):
        solve_hand_eye(hands, boards, "daniilidis")


def test_the_file_round_trips_and_bad_files_are_named(tmp_path):
    res = solve_hand_eye(*_samples(6, 3))
    save_hand_eye(tmp_path / "he.yaml", res, {"source": "test"})
    np.testing.assert_allclose(load_hand_eye(tmp_path / "he.yaml"), res.T_hand_eye, atol=1e-8)
    with pytest.raises(StackgraspError, match="hand-eye file not found"):
        load_hand_eye(tmp_path / "none.yaml")
    (tmp_path / "bad.yaml").write_text("T_hand_eye: [[1, 0], [0, 1]]\n")
    with pytest.raises(StackgraspError, match="bad.yaml: T_hand_eye must be 4x4"):
        load_hand_eye(tmp_path / "bad.yaml")
    (tmp_path / "skew.yaml").write_text("T_hand_eye: [[1, 0.2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    with pytest.raises(StackgraspError, match="skew.yaml: T_hand_eye"):
        load_hand_eye(tmp_path / "skew.yaml")
    (tmp_path / "none.txt").write_text("hello\n")
    with pytest.raises(StackgraspError, match="expected a mapping with T_hand_eye"):
        load_hand_eye(tmp_path / "none.txt")


def test_the_simulated_calibration_meets_its_goal_with_noise(tmp_path):
    pytest.importorskip("pybullet")
    from stackgrasp.cli import main

    result = CliRunner().invoke(main, ["calibrate", "handeye", "--sim", "--views", "15", "--seed", "3",
                                       "--json", str(tmp_path / "he.json"), "--out", str(tmp_path / "he.yaml")])
    assert result.exit_code == 0, result.output
    res = json.loads((tmp_path / "he.json").read_text())
    assert res["used"] >= 12 and res["noise"]
    for m in ("park", "tsai"):
        assert res["methods"][m]["rotation_error_deg"] < 0.5 and res["methods"][m]["translation_error_mm"] < 2.0
    from stackgrasp.robot.sim import HandEyeMount

    T = load_hand_eye(tmp_path / "he.yaml")
    assert rotation_angle_deg(T[:3, :3].T @ HandEyeMount().T_hand_eye[:3, :3]) < 0.5
    assert CliRunner().invoke(main, ["calibrate", "handeye"]).exit_code == 2
