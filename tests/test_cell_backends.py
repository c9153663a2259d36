"""The cell without hardware: the real backends against protocol-level fakes, behind the safety gate open_cell builds.

* One full attempt on a simulated pile through the real backends: the RealSense camera over
  pyrealsense2's software_device fed with the simulator's D415 frame (tests/fake_realsense.py),
  the UR arm through ur_rtde on the fake UR controller (tests/fake_ur.py), the 2F-85 over the
  URCap socket on its fake (tests/fake_urcap.py), judged by the gripper's sensor alone.
* The gate's property: of 10,000 random targets sent through the gate to URArm on the fake UR,
  and of a hypothesis search against a recording backend, no command outside the cell's limits
  reaches the backend (read back from the fake's own log: box, tilt, speed, acceleration, the
  joints it moved), every refusal is a LimitError naming the limit an independent re-statement
  of the checks expects, and exactly the accepted commands reach it.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

pytest.importorskip("rtde_control")
pytest.importorskip("rtde_receive")

from fake_ur import FakeURProcess
from fake_urcap import FakeURCap

from stackgrasp.robot.cell import load_cell_config, pose_from_vector, pose_to_vector
from stackgrasp.robot.handeye import HandEyeResult, save_hand_eye
from stackgrasp.robot.interfaces import Arm, RobotError
from stackgrasp.robot.kinematics import URKinematics
from stackgrasp.robot.limits import LIMIT_NAMES, LimitError
from stackgrasp.robot.real import DRY_RUN_START_Q, DryRunGripper, open_cell
from stackgrasp.robot.robotiq import Robotiq2F85, Robotiq2F85Config
from stackgrasp.robot.ur import URArm, URArmConfig

# a hang inside ur_rtde's C++ never returns to Python, so only the thread method can end it
pytestmark = pytest.mark.timeout(180, method="thread")

CB3, E_SERIES = "3.15.7.106331", "5.11.1.108318"
TCP = [0.0, 0.0, 0.174, 0.0, 0.0, 0.0]  # the 2F-85's fingertips
LIMITS = {"workspace_min": [0.15, -0.55, 0.0], "workspace_max": [0.75, 0.30, 0.70], "max_speed": 0.5,
          "max_acceleration": 1.5, "max_tilt_deg": 30.0, "max_joint_step_deg": 120.0}
SHIFT = np.array([0.45, 0.0, 0.0])  # the simulated pile, seen from a UR base 45 cm away (as in test_real_cell)
ARM_CONFIG = URArmConfig(move_timeout_s=5.0, script_start_timeout_s=3.0)
GRIPPER_CONFIG = Robotiq2F85Config(move_timeout_s=2.0, activation_timeout_s=2.0, poll_s=0.002)
OBJECT_GAP = 53  # registers: an object 2 cm narrower than the opening (0.02 m * 227 / 0.085 m), the labels' margin
SPE, FOR = 157, 47  # the driver's default 0.10 m/s of 0.02..0.15 m/s and 60 N of 20..235 N as 0..255 registers


def _write_cell(tmp_path, host: str, model: str, observe: np.ndarray, gripper_port: int = 63352,
                T_hand_eye: np.ndarray | None = None) -> str:
    if T_hand_eye is not None:
        save_hand_eye(tmp_path / "handeye.yaml", HandEyeResult(T_hand_eye, "park", 20, 0.5, 0.05))
    doc = {
        "arm": {"host": host, "model": model, "tcp_offset": TCP},
        "gripper": {"protocol": "urcap", "host": "127.0.0.1", "port": gripper_port},
        "hand_eye": "handeye.yaml",
        "observation_pose": pose_to_vector(observe).tolist(),
        "bin_pose": [0.45, -0.40, 0.25, 0.0, math.pi, 0.0],
        "limits": LIMITS,
        "approach_height": 0.08,
        "retreat_height": 0.12,
    }
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def _start_joints(kin: URKinematics, T_base_tcp: np.ndarray) -> np.ndarray:
    """The joints (elbow up, wrist down) putting the TCP at ``T_base_tcp``: where the fake UR starts."""
    q = kin.closest_solution(T_base_tcp @ np.linalg.inv(pose_from_vector(TCP)), DRY_RUN_START_Q)
    assert q is not None
    return q


def _q0_arg(q: np.ndarray) -> str:
    return "--q0=" + ",".join(repr(float(x)) for x in q)  # "=": a first value "-0.3,..." is no option


def _tilt_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, max(-1.0, -float(R[2, 2])))))


def _assert_within_limits(moves: list[dict], q_end: list[float], kin: URKinematics) -> None:
    """Every command the fake UR received, read from its log: TCP in the box, tilt, speed, acceleration,
    and the joints it actually moved (from each move's start to the next one's) within the step."""
    lo, hi = np.asarray(LIMITS["workspace_min"]), np.asarray(LIMITS["workspace_max"])
    for i, m in enumerate(moves):
        assert m["cmd"] == "movel" and m["async"] and m["result"] == "reached", m
        T = pose_from_vector(m["target"])
        assert np.all(lo <= T[:3, 3]) and np.all(T[:3, 3] <= hi), m
        assert _tilt_deg(T[:3, :3]) <= LIMITS["max_tilt_deg"], m
        assert 0.0 < m["speed"] <= LIMITS["max_speed"] and 0.0 < m["acceleration"] <= LIMITS["max_acceleration"], m
        q0 = np.asarray(m["start_q"])
        q1 = np.asarray(moves[i + 1]["start_q"] if i + 1 < len(moves) else q_end)
        assert np.degrees(np.max(np.abs(q1 - q0))) <= LIMITS["max_joint_step_deg"], m
        np.testing.assert_allclose(kin.forward(q1) @ pose_from_vector(TCP), T, atol=1e-6)  # it got there


# --- one full attempt through the real backends ------------------------------------------------------------------


def _twin(T: np.ndarray) -> np.ndarray:
    return T @ np.diag([-1.0, -1.0, 1.0, 1.0])


def _with_position(T: np.ndarray, p) -> np.ndarray:
    out = T.copy()
    out[:3, 3] = p
    return out


@pytest.mark.usefixtures("one_torch_thread")
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_one_attempt_on_a_simulated_pile_through_the_real_backends(tmp_path):
    """Camera, arm and gripper are the real drivers over their wire protocols; the loop judges by the gripper only."""
    pytest.importorskip("pybullet")
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 (the robot extra) and libusb-1.0-0 are not installed")
    from fake_realsense import SoftwareD415

    from stackgrasp.loop import LoopConfig, run_cell
    from stackgrasp.loop.demo import pipeline_config
    from stackgrasp.pipeline import load_pipeline
    from stackgrasp.robot.realsense import RealSenseCamera
    from stackgrasp.robot.sim import SimCell

    with SimCell.from_pile(3, 0) as sim:  # the scene: the simulator's D415 frame from the observation pose
        sim.arm.move_to(sim.observation_pose, 1.0, 3.0)
        frame = sim.camera.capture()
        T_hand_eye = sim.T_hand_eye.copy()
        observe = sim.observation_pose.copy()
    observe[:3, 3] += SHIFT
    kin = URKinematics("ur5")
    urcap = FakeURCap(activation_s=0.01, travel_s=0.05, object_gap=OBJECT_GAP)
    fake = FakeURProcess("--version", CB3, "--model", "ur5", _q0_arg(_start_joints(kin, observe)))
    intr = frame.intrinsics
    d415 = SoftwareD415(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
    try:
        cfg = load_cell_config(_write_cell(tmp_path, fake.host, "ur5", observe, urcap.port, T_hand_eye))
        camera = RealSenseCamera.from_source(d415.syncer, d415.depth_scale, timeout_s=2.0)
        for _ in range(2):  # the syncer pairs colour and depth after the first set
            d415.push(frame.rgb, frame.depth)
        gripper = Robotiq2F85.from_cell(cfg.gripper, cfg.arm.host, GRIPPER_CONFIG)
        cell = open_cell(cfg, camera=camera, arm=URArm.from_cell(cfg, ARM_CONFIG), gripper=gripper)
        with cell:
            assert isinstance(cell.arm.backend, URArm) and cell.arm.limits == cfg.limits.motion_limits()
            pipe = load_pipeline(None, None, pipeline_config("on"), backend="torch")
            res = run_cell(cell, pipe, LoopConfig.for_cell(cell.motion, max_attempts=1), run_dir=tmp_path / "run",
                           referee=None)
            p_open = gripper.width_to_pos(min(gripper.stroke, res.rows[0].grasp["opening_m"]))
            widths = gripper.pos_to_width(p_open), gripper.pos_to_width(p_open + OBJECT_GAP)
        st_ur = fake.state()
    finally:
        d415.close()
        urcap.close()
        fake.close()

    (row,) = res.rows
    assert (row.outcome, row.stop) == ("success", "attempt_limit"), row.cause
    assert row.cause == "carried to the bin (object sensor; no referee)"
    np.testing.assert_allclose(row.T_base_cam, observe @ T_hand_eye, atol=1e-6)  # the pose read back from the fake UR
    G = np.asarray(row.grasp["T_base_grasp"])
    assert 0.0 <= G[2, 3] < 0.06 and 0.2 < G[0, 3] < 0.7  # on the table, in the shifted pile
    Gt = _twin(G) if row.grasp["half_turned"] else G
    z = Gt[:3, 2]
    m = cell.motion
    lift_z = max(G[2, 3] + m.lift_height, m.carry_height)
    fast, slow, carrying = (m.speed, m.acceleration), (m.approach_speed, m.approach_acceleration), (m.speed, m.carry_acceleration)
    T_bin = cfg.T_base_bin
    expected = [  # (name in the row, target, (speed, acceleration)), in the order the fake must have got them
        ("observe", observe, fast),
        ("pre_grasp", _with_position(Gt, Gt[:3, 3] - m.pre_grasp_height * z), fast),
        ("near_grasp", _with_position(Gt, Gt[:3, 3] - m.slow_distance * z), fast),
        ("grasp", Gt, slow),
        ("lift_start", _with_position(Gt, Gt[:3, 3] + [0.0, 0.0, m.slow_distance]), slow),
        ("lift", _with_position(Gt, [*Gt[:2, 3], lift_z]), carrying),
        ("place", None, carrying),  # the carry: straight to the release over the bin (it and the lift are at the carry height)
        ("retreat", observe, fast),
    ]
    assert list(row.moves) == [name for name, _, _ in expected] and all(row.moves.values())
    moves = st_ur["moves"]
    if len(moves) == len(expected) + 1:
        # the retreat's "straight up to the carry height first" when the pose read back after the place move is a
        # hair below it (the bin pose is at the carry height): a move of well under a micrometre, up to it
        up = moves.pop(len(expected) - 1)
        assert up["target"][2] == m.carry_height and (up["speed"], up["acceleration"]) == fast
        assert np.linalg.norm(np.subtract(up["target"][:3], up["start_pose"][:3])) < 1e-6
    assert len(moves) == len(expected)
    for (name, T, (v, a)), got in zip(expected, moves):
        sent = pose_from_vector(got["target"])
        if name == "place" and row.grasp["place_centred"]:  # the held object centred over the bin pose: the TCP at
            # its height, with its approach, off its point by the grasp's offset from the object's centre
            assert np.isclose(sent[2, 3], T_bin[2, 3], atol=1e-9) and np.allclose(sent[:3, 2], T_bin[:3, 2], atol=1e-9)
            assert np.isclose(np.linalg.norm(sent[:2, 3] - T_bin[:2, 3]), row.grasp["place_offset_m"], atol=1e-4)
        elif name == "place":  # the bin pose or its half-turned twin, whichever turns the tool less
            assert np.allclose(sent[:3, 3], T_bin[:3, 3], atol=1e-9) and np.allclose(sent[:3, 2], T_bin[:3, 2], atol=1e-9)
            assert abs(abs(sent[:3, 1] @ T_bin[:3, 1]) - 1.0) < 1e-9
        else:  # 2e-6: the row's grasp pose is rounded to 6 decimals
            np.testing.assert_allclose(sent, T, atol=2e-6, err_msg=name)
        assert (got["speed"], got["acceleration"]) == (v, a), name
    assert fast == (0.5, 1.5) and slow == (0.1, 0.5) and carrying == (0.5, 0.75)  # within the cell's 0.5 m/s, 1.5 m/s^2
    _assert_within_limits(moves, st_ur["q"], kin)
    assert st_ur["set_tcp"] == [TCP] and st_ur["stops"] == [] and st_ur["unsupported"] == []
    assert not st_ur["program_running"]  # closing the cell stopped the control script

    sets = [ln for ln in urcap.log if ln.startswith("SET")]
    assert sets == ["SET ACT 0", "SET ATR 0", "SET ACT 1",  # activation, then open to the grasp's opening, close, release
                    f"SET POS {p_open} SPE {SPE} FOR {FOR} GTO 1", f"SET POS 255 SPE {SPE} FOR {FOR} GTO 1",
                    f"SET POS {p_open} SPE {SPE} FOR {FOR} GTO 1"]
    g = row.gripper
    assert (g["opened_m"], g["closed_m"], g["released_m"]) == pytest.approx((widths[0], widths[1], widths[0]))
    assert g["opened_m"] - g["closed_m"] == pytest.approx(0.02, abs=0.0005)
    assert all(g[f"sensor_{w}"] and g[f"holding_{w}"] for w in ("after_close", "after_lift", "at_place"))

    rows = [json.loads(line) for line in (tmp_path / "run" / "attempts.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and json.dumps(rows[0], sort_keys=True) == json.dumps(row.to_json(), sort_keys=True)
    assert rows[0]["outcome"] == "success" and rows[0]["moves"] == row.moves and rows[0]["gripper"] == g
    assert rows[0]["grasp"]["T_base_grasp"] == row.grasp["T_base_grasp"]


def test_closing_the_cell_or_a_failed_open_disconnects_the_gripper_without_closing_its_jaws(tmp_path):
    """RealCell.close() and open_cell's clean-up release the 2F-85's link; Gripper.close() would close the jaws."""
    urcap = FakeURCap(activation_s=0.01, travel_s=0.05)
    try:
        observe = pose_from_vector([0.45, 0.0, 0.45, math.pi, 0.0, 0.0])
        cfg = load_cell_config(_write_cell(tmp_path, "127.77.0.1", "ur5", observe, urcap.port, np.eye(4)))
        with pytest.raises(RobotError, match="UR 127.77.0.1: cannot connect"):  # nothing listens there
            open_cell(cfg, camera=object())  # the gripper from cell.yaml (activated), then the arm fails
        gripper = Robotiq2F85.from_cell(cfg.gripper, cfg.arm.host, GRIPPER_CONFIG)
        gripper.open(0.05)
        with open_cell(cfg, camera=object(), arm=_RecordingArm(_start_joints(URKinematics("ur5"), observe)),
                       gripper=gripper):
            pass
        opened = f"SET POS {gripper.width_to_pos(0.05)} SPE {SPE} FOR {FOR} GTO 1"
        assert [ln for ln in urcap.log if ln.startswith("SET POS")] == [opened]  # no "SET POS 255": the jaws stayed open
        with pytest.raises(RobotError, match="Robotiq URCap at 127.0.0.1"):  # the link is closed
            gripper.width()
    finally:
        urcap.close()


# --- the gate's property: nothing out of limits reaches the arm --------------------------------------------------

MAX_V, MAX_A = LIMITS["max_speed"], LIMITS["max_acceleration"]
HOME = pose_from_vector([0.45, -0.10, 0.35, math.pi, 0.0, 0.0])  # tool down, in the middle of the box
T_TCP_FLANGE = np.linalg.inv(pose_from_vector(TCP))


def _rotvec(r) -> np.ndarray:
    return pose_from_vector([0.0, 0.0, 0.0, *r])[:3, :3]


def _expected_refusal(T, v, a, q_now, kin: URKinematics) -> str | None:
    """The limit the gate must name for ``move_to(T, v, a)`` from the joints ``q_now`` (None: it must pass),
    re-stated from the limits' definitions (DESIGN.md section 4) rather than taken from the gate's code."""
    try:
        M = np.array(T, dtype=np.float64)
    except (TypeError, ValueError):
        return "pose"
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        return "pose"
    R = M[:3, :3]
    with np.errstate(all="ignore"):
        rigid = (np.max(np.abs(M[3] - [0, 0, 0, 1])) <= 1e-6 and np.max(np.abs(R.T @ R - np.eye(3))) <= 1e-6
                 and abs(np.linalg.det(R) - 1.0) <= 1e-6)
    if not rigid:
        return "pose"
    if not all(lo <= x <= hi for lo, x, hi in zip(LIMITS["workspace_min"], M[:3, 3], LIMITS["workspace_max"])):
        return "workspace"
    if not _tilt_deg(R) <= LIMITS["max_tilt_deg"]:
        return "tilt"
    for name, x, top in (("speed", v, MAX_V), ("acceleration", a, MAX_A)):
        try:
            x = float(x)
        except (TypeError, ValueError):
            return name
        if not 0.0 < x <= top:
            return name
    # the joint step: the smallest, over the inverse-kinematics solutions and each joint's turns within +-2 pi,
    # of the largest joint change
    sols = kin.inverse(M @ T_TCP_FLANGE, q6_hint=float(q_now[5]))
    best = math.inf
    for s in sols:
        turns = s[:, None] + 2 * math.pi * np.arange(-2, 3)  # (6, 5)
        change = np.where(np.abs(turns) <= 2 * math.pi + 1e-12, np.abs(turns - np.asarray(q_now)[:, None]), np.inf)
        best = min(best, float(np.max(np.min(change, axis=1))))
    return None if math.degrees(best) <= LIMITS["max_joint_step_deg"] else "joint_step"


BAD_NUMBERS = [0.0, -0.0, -1e-12, -0.3, -math.inf, math.inf, math.nan, 1e300, 1.7976931348623157e308, "fast", None,
               [0.2], 1j, np.float64("nan"), np.inf]  # (True is 1.0 to float(), as to the gate: not bad for 1.5 m/s^2)


def _bad_number(rng: np.random.Generator, top: float):
    k = rng.integers(len(BAD_NUMBERS) + 3)
    if k == len(BAD_NUMBERS):
        return float(np.nextafter(top, math.inf))  # the least number above the limit
    if k == len(BAD_NUMBERS) + 1:
        return top * rng.uniform(1.0 + 1e-9, 100.0)
    if k == len(BAD_NUMBERS) + 2:
        return -top * rng.uniform(0.0, 100.0)
    return BAD_NUMBERS[k]


def _good_number(rng: np.random.Generator, top: float):
    u = rng.random()
    if u < 0.15:
        return top  # the bound itself is allowed
    x = top * rng.uniform(0.4, 1.0)
    return np.float32(x) if u < 0.25 else x


def _near(rng: np.random.Generator) -> np.ndarray:
    """A target the gate accepts from anywhere near HOME: within 1 cm of it, turned at most 8 deg."""
    T = HOME.copy()
    T[:3, 3] += rng.uniform(-0.01, 0.01, 3)
    axis = rng.normal(size=3)
    T[:3, :3] = HOME[:3, :3] @ _rotvec(axis / np.linalg.norm(axis) * math.radians(rng.uniform(0.0, 8.0)))
    return T


def _bad_pose(rng: np.random.Generator, T: np.ndarray):
    T = T.copy()
    k = rng.integers(13)
    i, j = rng.integers(4), rng.integers(4)
    if k == 0:
        T[i, j] = rng.choice([math.nan, math.inf, -math.inf])
    elif k == 1:  # huge, in the rotation block
        T[i % 3, j % 3] = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(1.0, 308.0)
    elif k == 2:  # scaled
        T[:3, :3] *= rng.choice([rng.uniform(1.001, 3.0), rng.uniform(0.0, 0.999)])
    elif k == 3:  # sheared
        T[:3, i % 3] += rng.uniform(0.01, 1.0) * T[:3, (i + 1) % 3]
    elif k == 4:  # a mirror (det -1)
        T[:3, i % 3] *= -1.0
    elif k == 5:  # not a homogeneous last row
        T[3, i] += rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-4.0, 3.0)
    elif k == 6:
        return [T[:3], T[:, :3], T.reshape(16), T[None], np.zeros(0), T[:3, :3]][rng.integers(6)]
    elif k == 7:
        return [None, "pose", object(), [[1.0, 2.0], [3.0]], {}, 1.0][rng.integers(6)]
    elif k == 8:
        return np.zeros((4, 4))
    elif k == 9:  # a rotation block of random numbers
        T[:3, :3] = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-3.0, 3.0)
    elif k == 10:  # all entries huge
        return rng.choice([-1.0, 1.0], size=(4, 4)) * 10.0 ** rng.uniform(150.0, 308.0, size=(4, 4))
    elif k == 11:  # a rotation a little off orthonormal (beyond the 1e-6 of rounding)
        T[:3, :3] += rng.normal(size=(3, 3)) * 1e-4
    else:
        T[:3, :3] = T[:3, :3].T @ np.diag([1.0, 1.0, -1.0])  # a flipped rotation: det -1
    return T


def _out_of_box(rng: np.random.Generator, T: np.ndarray) -> np.ndarray:
    T = T.copy()
    axis = rng.integers(3)
    over = 10.0 ** rng.uniform(-9.0, 2.0) if rng.random() < 0.8 else 10.0 ** rng.uniform(2.0, 308.0)
    lo, hi = LIMITS["workspace_min"][axis], LIMITS["workspace_max"][axis]
    T[axis, 3] = lo - over if rng.random() < 0.5 else hi + over
    if rng.random() < 0.1:  # the least step outside
        T[axis, 3] = np.nextafter(lo, -math.inf) if rng.random() < 0.5 else np.nextafter(hi, math.inf)
    return T


def _too_tilted(rng: np.random.Generator, T: np.ndarray) -> np.ndarray:
    T = T.copy()
    if rng.random() < 0.3:  # just past the limit: the approach axis max_tilt + a little from straight down
        th = math.radians(LIMITS["max_tilt_deg"] + 10.0 ** rng.uniform(-5.0, 1.0))
        az = rng.uniform(0, 2 * math.pi)
        R = HOME[:3, :3] @ _rotvec([th * math.cos(az), th * math.sin(az), 0.0])
        T[:3, :3] = R @ _rotvec([0.0, 0.0, rng.uniform(-math.pi, math.pi)])
        return T
    while True:  # any orientation more tilted (sideways, up, ...)
        R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R[:, 0] *= np.sign(np.linalg.det(R))  # a rotation, uniformly drawn
        if _tilt_deg(R) > LIMITS["max_tilt_deg"]:
            T[:3, :3] = R
            return T


def _needs_a_flip(rng: np.random.Generator, here: np.ndarray, kin: URKinematics) -> np.ndarray:
    """An upright enough target the arm reaches only with a big joint change (a wrist turn of 125..180 deg
    about the tool axis), or one in the box out of the arm's reach."""
    if rng.random() < 0.7:
        T = _near(rng)
        T[:3, :3] = here[:3, :3] @ _rotvec([0.0, 0.0, rng.choice([-1.0, 1.0]) * math.radians(rng.uniform(125.0, 180.0))])
        return T
    for _ in range(200):  # about a fifth of the box is out of a UR5e's reach with the tool down (high and far)
        T = HOME.copy()
        T[:3, 3] = rng.uniform(LIMITS["workspace_min"], LIMITS["workspace_max"])
        if len(kin.inverse(T @ T_TCP_FLANGE)) == 0:
            return T
    raise AssertionError("no unreachable target found in the box")


def _draw(rng: np.random.Generator, p_ok: float, here: np.ndarray, kin: URKinematics):
    """One random command ``(T, speed, acceleration)``; a share ``p_ok`` are short moves within every limit."""
    T, v, a = _near(rng), _good_number(rng, MAX_V), _good_number(rng, MAX_A)
    if rng.random() < p_ok:
        u = rng.random()
        return (T.tolist() if u < 0.1 else T.astype(np.float32) if u < 0.2 else T), v, a  # any 4x4 numeric form
    kind = rng.integers(7)
    if kind == 6:  # several things wrong at once: the first in the gate's order is named
        kinds = rng.choice(6, size=rng.integers(2, 4), replace=False)
    else:
        kinds = [kind]
    for k in sorted(kinds, reverse=True):
        if k == 0:
            T = _bad_pose(rng, T) if isinstance(T, np.ndarray) and T.shape == (4, 4) else T
        elif k == 1:
            T = _out_of_box(rng, T)
        elif k == 2:
            T = _too_tilted(rng, T)
        elif k == 3:
            v = _bad_number(rng, MAX_V)
            a = a if rng.random() < 0.5 else _bad_number(rng, MAX_A)
        elif k == 4:
            a = _bad_number(rng, MAX_A)
        else:
            T = _needs_a_flip(rng, here, kin)
    return T, v, a


@pytest.fixture
def gated_ur(tmp_path):
    """A UR5e fake controller at HOME, URArm through ur_rtde, the gate from open_cell with the cell's limits."""
    kin = URKinematics("ur5e")
    fake = FakeURProcess("--version", E_SERIES, "--model", "ur5e", "--max-rate", "500", _q0_arg(_start_joints(kin, HOME)))
    try:
        cfg = load_cell_config(_write_cell(tmp_path, fake.host, "ur5e", HOME))
        cell = open_cell(cfg, camera=object(), arm=URArm.from_cell(cfg, ARM_CONFIG), gripper=DryRunGripper(),
                         hand_eye_required=False)
        with cell:
            yield cell.arm, fake, kin
    finally:
        fake.close()


def _fuzz_the_gate(gate, fake: FakeURProcess, kin: URKinematics, n: int, p_ok: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    assert gate.limits.max_joint_step_deg == LIMITS["max_joint_step_deg"] and gate.kinematics.name == "ur5e"
    accepted, refused, wrong = [], {name: 0 for name in LIMIT_NAMES}, []
    for i in range(n):
        here, q_now = gate.pose(), gate.joint_positions()
        T, v, a = _draw(rng, p_ok, here, kin)
        expect = _expected_refusal(T, v, a, q_now, kin)
        try:
            ok = gate.move_to(T, v, a)
        except LimitError as err:
            refused[err.limit] += 1
            if err.limit != expect or f"({err.limit} limit)" not in str(err):
                wrong.append((i, expect, str(err)))
        else:
            accepted.append((np.array(T, dtype=np.float64), float(v), float(a)))
            if not (ok is True and expect is None):
                wrong.append((i, expect, f"accepted, returned {ok}"))
    assert not wrong, f"{len(wrong)} of {n} not as expected, e.g. {wrong[:5]}"
    st_ur = fake.state()
    moves = st_ur["moves"]
    assert len(moves) == len(accepted) == n - sum(refused.values())  # exactly the accepted commands reached it
    for (T, v, a), got in zip(accepted, moves):
        np.testing.assert_allclose(got["target"], pose_to_vector(T), rtol=0, atol=1e-12)
        assert (got["speed"], got["acceleration"]) == (v, a)
    _assert_within_limits(moves, st_ur["q"], kin)
    assert all(refused[name] >= n // 100 for name in LIMIT_NAMES), refused  # every limit was exercised
    assert len(accepted) >= max(5, int(0.5 * p_ok * n)), len(accepted)


def test_ten_thousand_random_targets_only_the_ones_within_limits_reach_the_fake_ur(gated_ur):
    """About 20 s: 99.5 % refused (about a millisecond each, the arm's state read included), ~50 short moves
    (within 1 cm and 8 deg of HOME) that the fake runs in real time."""
    gate, fake, kin = gated_ur
    _fuzz_the_gate(gate, fake, kin, n=10_000, p_ok=0.005, seed=2)


# --- the same property by hypothesis, against a recording backend -------------------------------------------


class _RecordingArm(Arm):
    """Records each move; stays at HOME with fixed joints, so every example starts from the same state."""

    def __init__(self, q: np.ndarray) -> None:
        self.q, self.moves = q, []

    def pose(self) -> np.ndarray:
        return HOME.copy()

    def joint_positions(self) -> np.ndarray:
        return self.q.copy()

    def move_to(self, T_base_hand: np.ndarray, speed: float, acceleration: float) -> bool:
        self.moves.append((np.array(T_base_hand, dtype=np.float64), speed, acceleration))
        return True


_any_float = st.floats(allow_nan=True, allow_infinity=True)


@st.composite
def _targets(draw):
    kind = draw(st.sampled_from([0, 1, 2, 2, 2, 3]))
    if kind == 0:  # any 16 numbers
        return draw(arrays(np.float64, (4, 4), elements=_any_float))
    T = np.eye(4)
    if kind == 1:  # any rigid pose
        T[:3, :3] = _rotvec(draw(st.lists(st.floats(-4.0, 4.0), min_size=3, max_size=3)))
        T[:3, 3] = draw(st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3))
    else:  # near HOME: position, tilt and a yaw about the tool axis (joint steps both sides of the limit)
        T[:3, 3] = HOME[:3, 3] + draw(st.lists(st.floats(-0.35, 0.35), min_size=3, max_size=3))
        tilt = draw(st.lists(st.floats(-0.5, 0.5), min_size=2, max_size=2))
        T[:3, :3] = HOME[:3, :3] @ _rotvec([*tilt, 0.0]) @ _rotvec([0.0, 0.0, draw(st.floats(-math.pi, math.pi))])
    if kind == 3:  # one entry replaced by anything
        T[draw(st.integers(0, 3)), draw(st.integers(0, 3))] = draw(_any_float)
    return T


_numbers = st.one_of(st.floats(1e-9, min(MAX_V, MAX_A)), st.floats(0.0, 2.0),
                     st.sampled_from([0.0, MAX_V, MAX_A, None, "x", True]), _any_float)


def test_the_gate_by_hypothesis_passes_only_commands_within_limits(tmp_path):
    kin = URKinematics("ur5e")
    q_home = _start_joints(kin, HOME)
    cfg = load_cell_config(_write_cell(tmp_path, "127.0.0.1", "ur5e", HOME))
    backend = _RecordingArm(q_home)
    gate = open_cell(cfg, camera=object(), arm=backend, gripper=DryRunGripper(), hand_eye_required=False).arm
    assert gate.backend is backend

    huge = HOME.copy()
    huge[0, 0] = 1.34078079e154  # R^T R overflows: a RuntimeWarning (an error in these tests) before the fix
    @settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(T=_targets(), v=_numbers, a=_numbers)
    @example(T=huge, v=0.1, a=0.5)
    @example(T=HOME, v=0.0, a=None)  # the speed is named first (the acceleration was, being converted first)
    def check(T, v, a):
        backend.moves.clear()
        expect = _expected_refusal(T, v, a, q_home, kin)
        try:
            gate.move_to(T, v, a)
        except LimitError as err:
            assert err.limit == expect and f"({err.limit} limit)" in str(err), (expect, str(err))
            assert backend.moves == []
            event(f"refused: {err.limit}")
            return
        event("accepted")
        assert expect is None
        (sent, sv, sa), = backend.moves
        np.testing.assert_array_equal(sent, T)
        _assert_command_within_limits(sent, sv, sa, q_home, kin)

    check()


def _assert_command_within_limits(T: np.ndarray, v, a, q_now: np.ndarray, kin: URKinematics) -> None:
    assert np.all(np.asarray(LIMITS["workspace_min"]) <= T[:3, 3]) and np.all(T[:3, 3] <= np.asarray(LIMITS["workspace_max"]))
    assert _tilt_deg(T[:3, :3]) <= LIMITS["max_tilt_deg"]
    assert isinstance(v, float) and isinstance(a, float) and 0.0 < v <= MAX_V and 0.0 < a <= MAX_A
    q = kin.closest_solution(T @ T_TCP_FLANGE, q_now)
    assert q is not None and np.degrees(np.max(np.abs(q - q_now))) <= LIMITS["max_joint_step_deg"]
