"""cell.yaml: defaults, the pose vectors, and one-line errors that name the file and field."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from stackgrasp.errors import StackgraspError
from stackgrasp.robot.cell import load_cell_config, pose_from_vector, pose_to_vector

GOOD = """
arm:
  host: 192.168.1.10
hand_eye: handeye.yaml
observation_pose: [0.40, 0.0, 0.55, 3.14159265, 0, 0]
limits:
  max_speed: 0.3
"""


def _write(tmp_path, text):
    p = tmp_path / "cell.yaml"
    p.write_text(text)
    return p


def test_a_good_file_loads_with_defaults_and_resolves_the_hand_eye_file(tmp_path):
    cfg = load_cell_config(_write(tmp_path, GOOD))
    assert cfg.arm.host == "192.168.1.10" and cfg.gripper.protocol == "urcap" and cfg.limits.max_speed == 0.3
    assert cfg.hand_eye_path() == tmp_path / "handeye.yaml"
    T = cfg.T_base_observe
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-6)  # rotation vector (pi, 0, 0): the tool looks down
    np.testing.assert_allclose(T[:3, 3], [0.40, 0.0, 0.55])
    assert cfg.limits.motion_limits().max_speed == 0.3
    np.testing.assert_allclose(cfg.T_flange_tcp[:3, 3], [0, 0, 0.174])


@pytest.mark.parametrize("text, match", [
    (GOOD.replace("host: 192.168.1.10", "host: ''"), "arm.host: the UR controller's address is required"),
    (GOOD + "gripper:\n  protocol: usb\n", "gripper.protocol: expected one of urcap, modbus"),
    (GOOD + "camera:\n  fps: 0\n", "camera.fps: must be positive"),
    (GOOD.replace("hand_eye: handeye.yaml", "hand_eye: ''"), "hand_eye: the T_hand_eye file"),
    (GOOD.replace("[0.40, 0.0, 0.55, 3.14159265, 0, 0]", "[0.40, 0.0, 0.55]"), "observation_pose: expected [x, y, z, rx, ry, rz]"),
    (GOOD.replace("[0.40, 0.0, 0.55, 3.14159265, 0, 0]", "[0.40, 0.0, 0.95, 3.14159265, 0, 0]"), "observation_pose: position"),
    (GOOD.replace("[0.40, 0.0, 0.55, 3.14159265, 0, 0]", "[0.40, 0.0, 0.55, 0, 0, 0]"), "observation_pose: the tool points 180 deg"),
    (GOOD + "approach_height: 2.0\n", "approach_height: expected metres"),
    (GOOD.replace("  max_speed: 0.3", "  max_speed: -1"), "limits: max_speed and max_acceleration must be positive"),
    (GOOD.replace("  max_speed: 0.3", "  workspace_min: [0.9, 0, 0]"), "limits: workspace_min must be below"),
    (GOOD.replace("  max_speed: 0.3", "  max_speed: fast"), "limits.max_speed: expected a number"),
    (GOOD + "arms: {}\n", "unknown key(s) arms"),
])
def test_bad_fields_are_named(tmp_path, text, match):
    p = _write(tmp_path, text)
    with pytest.raises(StackgraspError, match=re.escape(match)) as err:
        load_cell_config(p)
    assert str(p) in str(err.value) and "\n" not in str(err.value)


def test_a_missing_or_broken_file(tmp_path):
    with pytest.raises(StackgraspError, match="not found"):
        load_cell_config(tmp_path / "none.yaml")
    with pytest.raises(StackgraspError, match="not valid YAML"):
        load_cell_config(_write(tmp_path, "arm: [1, 2\n"))


@given(xyz=st.lists(st.floats(-1, 1), min_size=3, max_size=3), axis=st.lists(st.floats(-1, 1), min_size=3, max_size=3),
       angle=st.floats(0.01, math.pi - 0.01))
def test_pose_vectors_round_trip(xyz, axis, angle):
    a = np.asarray(axis)
    if np.linalg.norm(a) < 1e-3:
        return
    v = np.concatenate([xyz, a / np.linalg.norm(a) * angle])
    T = pose_from_vector(v)
    np.testing.assert_allclose(pose_to_vector(T), v, atol=1e-6)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
