"""The sequential loop on fakes: stops, the pose sequence, referee rules, run folder round trip."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stackgrasp.errors import StackgraspError
from stackgrasp.loop import AttemptRecord, LoopConfig, judge_attempt, read_attempts, rescore_run, run_cell, summarize
from stackgrasp.loop.motion import carry_waypoints, half_turned, lift_pose, object_frame, pick_poses, pre_grasp_pose, release_pose
from stackgrasp.loop.referee import Referee, detection_correct, erroneous_touches, match_target
from stackgrasp.loop.report import annotate_step, contact_sheet
from stackgrasp.pipeline import Grasp3D, PipelineResult
from stackgrasp.robot.interfaces import Arm, Camera, CameraFrame, Gripper, RobotError
from stackgrasp.robot.limits import LimitError
from stackgrasp.simulation.camera import CameraIntrinsics

DOWN = np.diag([1.0, -1.0, -1.0])  # a top-down tool: z (approach) = -z_base, y = -y_base
CLASSES = ["pen", "tape", "mouse"]


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


OBSERVE = pose(DOWN, [0.0, 0.0, 0.5])
PLACE = pose(DOWN, [0.4, 0.0, 0.3])
T_HAND_EYE = pose(np.eye(3), [0.0, 0.05, -0.1])


# -- fakes ---------------------------------------------------------------------------------
@dataclass
class Obj:
    body: int
    name: str
    category: str
    rbox: np.ndarray
    top_layer: bool = True
    in_workspace: bool = True
    in_bin: bool = False
    held: bool = False
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))


class FakeCell:
    """A pile whose physics is a script: one behaviour per attempt.

    ``success``: the target is held and placed; ``miss``: closes on nothing; ``slip_lift``:
    held after closing, lost in the lift; ``slip_carry``: lost on the way to the bin;
    ``wrong``: the next object comes up instead; ``knock``: closes on nothing and the last
    object falls off the table; ``no_grasp``: the pipeline finds no grasp on the target;
    ``block``: the pre-grasp pose is not reached; ``fault``: the arm raises a RobotError;
    ``refuse_centred``: a success whose carry the gate refuses unless it heads for the place point.
    """

    def __init__(self, n: int, script: list[str], grasp_T: np.ndarray | None = None, touches: list[dict] | None = None):
        self.objs = [Obj(10 + i, f"{CLASSES[i % 3]}_{i}", CLASSES[i % 3], np.array([100.0 + 60 * i, 200.0, 50.0, 20.0, 0.0])) for i in range(n)]
        self.script, self.scripted_touches = list(script), list(touches or [])
        self.grasp_T = grasp_T
        self.attempt = -1
        self.phase = "none"
        self.in_hand: Obj | None = None
        self.after_close: int | None = None
        self._touches: dict[str, set[int]] = {}
        self.moves: list[tuple[str, np.ndarray, float]] = []
        self.hand = OBSERVE.copy()
        self.T_hand_eye, self.observation_pose, self.place_pose = T_HAND_EYE, OBSERVE, PLACE
        self.camera, self.arm, self.gripper = _Cam(self), _Arm(self), _Grip(self)
        self.perceived_T: list[np.ndarray] = []

    def behaviour(self) -> str:
        return self.script[self.attempt] if 0 <= self.attempt < len(self.script) else "success"

    def remaining(self) -> list[Obj]:
        return [o for o in self.objs if o.in_workspace and not o.in_bin]

    # referee side
    def object_states(self):
        return [SimpleNamespace(**{k: getattr(o, k) for k in ("body", "name", "category", "in_workspace", "in_bin", "held", "position")}) for o in self.objs]

    def frame_truth(self):
        return [SimpleNamespace(body=o.body, name=o.name, category=o.category, top_layer=o.top_layer, rbox=o.rbox) for o in self.remaining()]

    def reset_touches(self):
        self._touches = {}
        if self.attempt < len(self.scripted_touches):  # called after the perception counted the attempt
            self._touches = {k: set(v) for k, v in self.scripted_touches[self.attempt].items()}

    def set_phase(self, name: str):
        self.phase = name

    def touches(self):
        return self._touches

    # the pipeline
    def __call__(self, rgb, depth, intrinsics, T_base_cam):
        self.perceived_T.append(T_base_cam)
        self.attempt += 1
        objs = self.remaining()
        det = {"boxes": np.array([o.rbox for o in objs]).reshape(-1, 5), "scores": np.linspace(0.9, 0.5, len(objs)),
               "labels": np.array([CLASSES.index(o.category) for o in objs], dtype=np.int64)}
        target = 0 if objs else None
        grasps = []
        if objs and self.behaviour() != "no_grasp":
            T = self.grasp_T if self.grasp_T is not None else pose(DOWN, [0.01 * objs[0].body, 0.0, 0.02])
            grasps = [Grasp3D(rect_px=objs[0].rbox.copy(), score=0.8, depth_m=0.4, depth_rule="corners", T_cam_grasp=np.linalg.inv(T_base_cam) @ T,
                              T_base_grasp=T, opening_m=0.05, too_wide=False, clearance_m=float("nan"), collision=False)]
        return PipelineResult(det, CLASSES, target, grasps, {"stage1": 10.0, "stage2": 5.0, "total": 20.0 + self.attempt})


class _Cam(Camera):
    def __init__(self, cell):
        self.cell = cell

    @property
    def intrinsics(self):
        return CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)

    def capture(self):
        return CameraFrame(np.full((48, 64, 3), 120, np.uint8), np.full((48, 64), 0.5, np.float32), self.intrinsics)


class _Arm(Arm):
    def __init__(self, cell):
        self.cell = cell

    def pose(self):
        return self.cell.hand.copy()

    def move_to(self, T, speed, acceleration):
        c = self.cell
        if c.behaviour() == "fault" and c.phase == "approach":
            raise RobotError("protective stop")
        if c.behaviour() == "refuse" and c.phase == "approach":
            raise LimitError("workspace", "TCP z = -0.0100 m is outside [0.000, 0.750] m")
        if c.behaviour() == "refuse_centred" and c.phase == "carry" and not np.allclose(T[:2, 3], PLACE[:2, 3]):
            raise LimitError("workspace", "TCP x = 0.9000 m is outside [-0.300, 0.560] m")
        c.moves.append((c.phase, np.array(T), speed, acceleration))
        phase = c.phase
        if c.after_close is not None:  # without a referee no phase is named: the two moves after closing
            phase = c.phase if c.phase != "none" else ("lift", "carry", "retreat")[min(c.after_close, 2)]
            c.after_close += 1
        if phase == "approach" and c.behaviour() == "block":
            return False
        c.hand = np.array(T)
        if phase == "lift" and c.in_hand is not None:
            if c.behaviour() == "slip_lift":
                c.in_hand = None
            else:
                c.in_hand.held = True
        if phase == "carry" and c.behaviour() == "slip_carry" and c.in_hand is not None:
            c.in_hand.held, c.in_hand = False, None
        return True


class _Grip(Gripper):
    def __init__(self, cell):
        self.cell, self.w = cell, 0.085

    @property
    def stroke(self):
        return 0.085

    def open(self, width=None):
        c = self.cell
        over_bin = np.linalg.norm(c.hand[:2, 3] - PLACE[:2, 3]) <= LoopConfig().max_place_offset + 1e-9 and np.isclose(c.hand[2, 3], PLACE[2, 3])
        if c.in_hand is not None and over_bin:  # at the place pose (either twin, off its point by at most the place offset)
            c.in_hand.in_bin, c.in_hand.in_workspace, c.in_hand.held = True, False, False
        elif c.in_hand is not None:
            c.in_hand.held = False
        c.in_hand, c.after_close = None, None
        self.w = 0.085 if width is None else width
        return self.w

    def close(self, force=None):
        c, objs = self.cell, self.cell.remaining()
        c.after_close = 0
        b = c.behaviour()
        if b in ("success", "slip_lift", "slip_carry", "creep", "refuse_centred"):
            c.in_hand = objs[0]
        elif b == "wrong":
            c.in_hand = objs[1]
        elif b == "knock":
            objs[-1].in_workspace = False
        self.w = 0.03 if c.in_hand is not None else 0.0
        return self.w

    def width(self):  # closed jaws stop on the object in hand, or shut
        return (0.03 if self.cell.in_hand is not None else 0.0) if self.cell.after_close is not None else self.w

    def holding(self):  # 'creep': the object bit drops while the object is still in the jaws
        return self.cell.in_hand is not None and self.cell.behaviour() != "creep"


def run(cell, tmp_path=None, referee="cell", **cfg):
    kw = {} if referee == "cell" else {"referee": referee}
    return run_cell(cell, cell, LoopConfig(**cfg), run_dir=tmp_path, **kw)


# -- stops ---------------------------------------------------------------------------------
def test_fake_cell_is_a_referee():
    assert isinstance(FakeCell(1, []), Referee)


def test_clears_a_pile_and_stops_when_nothing_is_detected(tmp_path):
    res = run(FakeCell(3, ["success"] * 3), tmp_path)
    assert [r.outcome for r in res.rows] == ["success", "success", "success", "cleared"]
    assert [r.attempt for r in res.rows] == [0, 1, 2, None]
    assert res.stop_reason == "cleared"
    s = res.summary
    assert (s["attempts"], s["successes"], s["placed"], s["n_objects"]) == (3, 3, 3, 3)
    assert s["declutter_rate"] == 1.0 and s["grasp_success_per_attempt"] == 1.0
    assert s["hgsr"] is True and s["detection_success"] is True
    assert s["perception_ms"] == 21.5  # median of 20, 21, 22, 23


def test_nothing_detected_with_objects_left_is_not_cleared():
    cell = FakeCell(0, [])
    res = run(cell)
    assert res.rows[0].outcome == "cleared"
    cell = FakeCell(2, [])
    blind = PipelineResult({"boxes": np.zeros((0, 5)), "scores": np.zeros(0), "labels": np.zeros(0, int)}, CLASSES, None, [], {"total": 5.0})
    res = run_cell(cell, lambda *a: blind, LoopConfig())
    assert len(res.rows) == 1 and res.rows[0].outcome == "nothing_detected" and res.rows[0].attempt is None
    assert "2 object(s) left" in res.rows[0].cause
    s = res.summary
    assert s["attempts"] == 0 and s["declutter_rate"] == 0.0 and s["grasp_success_per_attempt"] is None
    assert s["detection_success"] is False and s["hgsr"] is False and s["stop_reason"] == "nothing_detected"


def test_attempt_limit():
    res = run(FakeCell(3, ["success"] * 3), max_attempts=2)
    assert [r.outcome for r in res.rows] == ["success", "success"]
    assert res.stop_reason == "attempt_limit" and res.summary["declutter_rate"] == pytest.approx(2 / 3)


def test_consecutive_failure_limit_resets_on_success():
    res = run(FakeCell(3, ["miss", "success", "miss", "no_grasp"]), max_consecutive_failures=2)
    assert [r.outcome for r in res.rows] == ["missed", "success", "missed", "no_grasp"]
    assert res.stop_reason == "failure_limit"
    assert res.summary["grasp_success_per_attempt"] == 0.25
    assert res.summary["hgsr"] is False and res.summary["detection_success"] is True


def test_robot_error_stops_the_loop():
    res = run(FakeCell(2, ["success", "fault"]))
    assert [r.outcome for r in res.rows] == ["success", "robot_error"]
    assert res.rows[-1].cause == "protective stop" and res.stop_reason == "robot_error"


# -- the pose sequence -----------------------------------------------------------------------
def test_pose_sequence_sent_to_the_arm_by_hand():
    # a tilted approach: the tool's z axis is (0, 0.5, -sqrt(3)/2) (rotated 30 degrees about x from straight down)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    R = DOWN @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    np.testing.assert_allclose(R[:, 2], [0.0, 0.5, -0.8660254], atol=1e-7)
    T = pose(R, [0.1, 0.2, 0.05])
    cell = FakeCell(1, ["success"], grasp_T=T)
    run(cell, pre_grasp_height=0.1, lift_height=0.15, carry_height=0.35, speed=0.3, acceleration=1.0, approach_speed=0.05,
        approach_acceleration=0.2, carry_acceleration=0.6, slow_distance=0.02, place_object_centre=False)
    phases = [m[0] for m in cell.moves]
    assert phases == ["observe", "approach", "descend", "descend", "lift", "lift", "carry", "carry", "retreat", "retreat", "observe"]
    pos = [m[1][:3, 3] for m in cell.moves]
    np.testing.assert_allclose(pos[0], OBSERVE[:3, 3])
    np.testing.assert_allclose(pos[1], [0.1, 0.2 - 0.05, 0.05 + 0.0866025], atol=1e-6)  # pre-grasp: t - 0.1 * a
    np.testing.assert_allclose(pos[2], [0.1, 0.2 - 0.01, 0.05 + 0.0173205], atol=1e-6)  # fast down to t - 0.02 * a
    np.testing.assert_allclose(pos[3], [0.1, 0.2, 0.05])  # slowly onto the grasp
    np.testing.assert_allclose(pos[4], [0.1, 0.2, 0.07])  # lift: 2 cm slowly, straight up in the base frame
    np.testing.assert_allclose(pos[5], [0.1, 0.2, 0.35])  # then fast: 0.15 above the grasp is below the carry height, so up to it
    np.testing.assert_allclose(pos[6], [0.4, 0.0, 0.35])  # across, above the place pose
    np.testing.assert_allclose(pos[7], PLACE[:3, 3])  # down to the place pose
    np.testing.assert_allclose(pos[8], [0.4, 0.0, 0.35])  # retreat: straight up to the carry height
    np.testing.assert_allclose(pos[9], OBSERVE[:3, 3])
    for k in (1, 2, 3, 4, 5):
        np.testing.assert_allclose(cell.moves[k][1][:3, :3], R)  # the grasp orientation until the transfer
    # at the place pose the gripper's closing direction is the place pose's, or turned half a turn about z: the nearer
    turned = np.diag([-1.0, -1.0, 1.0]) @ PLACE[:3, :3]
    assert np.trace(R.T @ turned) < np.trace(R.T @ PLACE[:3, :3])  # here (30 vs 180 degrees) the place pose's own
    for k in (6, 7):
        np.testing.assert_allclose(cell.moves[k][1][:3, :3], PLACE[:3, :3])
    speeds = [m[2] for m in cell.moves]
    assert speeds[3] == speeds[4] == 0.05  # the end of the descent and the start of the lift slow
    assert speeds[1] == speeds[2] == speeds[5] == speeds[6] == speeds[7] == speeds[8] == 0.3  # the rest fast
    accelerations = [m[3] for m in cell.moves]
    assert accelerations[3] == accelerations[4] == 0.2
    assert accelerations[5] == accelerations[6] == accelerations[7] == 0.6  # what the gripper holds is carried gentler
    assert accelerations[1] == accelerations[2] == accelerations[8] == accelerations[9] == 1.0  # empty transfers
    # the perception got T_base_cam = arm.pose() @ T_hand_eye at the observation pose
    np.testing.assert_allclose(cell.perceived_T[0][:3, 3], [0.0, -0.05, 0.6])


def test_the_grasp_twin_that_turns_less_is_executed_and_the_release_opens_as_wide_as_the_grasp():
    rz170 = np.array([[np.cos(np.radians(170)), -np.sin(np.radians(170)), 0], [np.sin(np.radians(170)), np.cos(np.radians(170)), 0], [0, 0, 1]])
    T = pose(DOWN @ rz170, [0.1, 0.2, 0.05])  # 170 degrees from the observation pose; its twin 10
    cell = FakeCell(1, ["success"], grasp_T=T)
    row = run(cell).rows[0]
    twin = pose(DOWN @ rz170 @ np.diag([-1.0, -1.0, 1.0]), [0.1, 0.2, 0.05])
    executed = [m[1] for m in cell.moves if m[0] in ("approach", "descend")]
    assert executed and all(np.allclose(M[:3, :3], twin[:3, :3]) for M in executed)
    np.testing.assert_allclose(executed[-1], twin)  # the grasp point itself, the other way round
    assert row.grasp["half_turned"] is True and np.allclose(row.grasp["T_base_grasp"], T)  # the row keeps the pipeline's pose
    assert row.outcome == "success" and row.gripper["released_m"] == row.gripper["opened_m"] == 0.05


def test_a_slow_distance_beyond_the_pre_grasp_and_lift_heights_makes_those_moves_slow():
    T = pose(DOWN, [0.1, 0.2, 0.05])
    cell = FakeCell(1, ["success"], grasp_T=T)
    run(cell, pre_grasp_height=0.05, lift_height=0.05, slow_distance=0.05, carry_height=0.1, speed=0.3, approach_speed=0.05)
    assert [m[0] for m in cell.moves][:5] == ["observe", "approach", "descend", "lift", "carry"]
    assert [m[2] for m in cell.moves][1:4] == [0.3, 0.05, 0.05]
    # the place pose is above the carry height and the hand already above it after the release: straight back
    assert [m[0] for m in cell.moves][-3:] == ["carry", "retreat", "observe"]


def test_loop_config_for_cell_takes_the_motion_settings():
    motion = SimpleNamespace(speed=0.4, acceleration=1.2, approach_speed=0.07, approach_acceleration=0.3, slow_distance=0.02,
                             carry_acceleration=0.8, pre_grasp_height=0.09, lift_height=0.11, carry_height=0.3, release_wait=0.6)
    cfg = LoopConfig.for_cell(motion, max_attempts=5)
    assert (cfg.speed, cfg.approach_speed, cfg.pre_grasp_height, cfg.carry_height, cfg.max_attempts) == (0.4, 0.07, 0.09, 0.3, 5)
    assert cfg.slow_distance == 0.02 and cfg.carry_acceleration == 0.8
    pytest.importorskip("pybullet")
    from stackgrasp.robot.limits import MotionLimits
    from stackgrasp.robot.sim import MotionConfig

    m, lim = MotionConfig(), MotionLimits()
    assert (m.speed, m.acceleration) == (lim.max_speed, lim.max_acceleration)  # transfers at the cell's limits
    d = LoopConfig.for_cell(m)
    assert (d.speed, d.acceleration, d.slow_distance, d.carry_height) == (m.speed, m.acceleration, m.slow_distance, m.carry_height)
    assert (d.approach_speed, d.approach_acceleration, d.carry_acceleration) == (m.approach_speed, m.approach_acceleration, m.carry_acceleration)
    assert LoopConfig().carry_acceleration == m.carry_acceleration and LoopConfig().speed == m.speed  # the two defaults agree


def test_twins_are_the_same_grasp_and_the_one_that_turns_less_is_taken():
    from stackgrasp.loop.motion import half_turned, nearest_twin

    def rz(deg):
        c, s_ = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        return np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])

    c, s_ = np.cos(np.radians(20)), np.sin(np.radians(20))
    tilted = pose(DOWN @ np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]]), [0.1, 0.2, 0.05])
    twin = half_turned(tilted)
    np.testing.assert_allclose(twin[:3, 3], tilted[:3, 3])  # the same point
    np.testing.assert_allclose(twin[:3, 2], tilted[:3, 2])  # the same approach (also when tilted)
    np.testing.assert_allclose(twin[:3, 1], -tilted[:3, 1])  # the closing line, the other way round
    np.testing.assert_allclose(half_turned(twin), tilted, atol=1e-15)
    for yaw, turned in ((0.0, False), (80.0, False), (100.0, True), (180.0, True), (-100.0, True), (-80.0, False)):
        got, flag = nearest_twin(PLACE, pose(rz(yaw) @ PLACE[:3, :3], [0.1, 0.1, 0.2]))
        assert flag is turned
        np.testing.assert_allclose(got, half_turned(PLACE) if turned else PLACE, atol=1e-12)
    # two references: the smaller of the two largest turns (here 60 vs 120 degrees)
    got, flag = nearest_twin(PLACE, pose(rz(60.0) @ PLACE[:3, :3], [0, 0, 0]), pose(rz(120.0) @ PLACE[:3, :3], [0, 0, 0]))
    assert not flag
    got, flag = nearest_twin(PLACE, pose(rz(100.0) @ PLACE[:3, :3], [0, 0, 0]), pose(rz(150.0) @ PLACE[:3, :3], [0, 0, 0]))
    assert flag  # 150 vs 80 degrees


def rz(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@settings(max_examples=60, deadline=None)
@given(cam_yaw=st.floats(-180, 180), cam_tilt=st.floats(-25, 25), cam_xy=st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1)),
       centre=st.tuples(st.floats(-0.15, 0.15), st.floats(-0.15, 0.15), st.floats(0.004, 0.04)),
       long_yaw=st.floats(-180, 180), along=st.floats(-0.09, 0.09), grasp_yaw=st.floats(-180, 180), tall=st.booleans())
def test_release_pose_puts_the_held_objects_centre_on_the_place_point_with_its_long_side_along_x(
        cam_yaw, cam_tilt, cam_xy, centre, long_yaw, along, grasp_yaw, tall):
    # a camera 0.6 m above the table, tilted up to 25 degrees; an object whose centre and long side (base yaw) are
    # known, its image box made by projecting them; a top-down grasp at the object's centre height, `along` metres
    # down its long side
    intr = CameraIntrinsics(416, 416, 533.9, 533.9, 207.5, 207.5)
    ct, sn = np.cos(np.radians(cam_tilt)), np.sin(np.radians(cam_tilt))
    T_base_cam = pose(DOWN @ rz(cam_yaw) @ np.array([[1, 0, 0], [0, ct, -sn], [0, sn, ct]]), [cam_xy[0], cam_xy[1], 0.6])
    c = np.array(centre)
    axis = rz(long_yaw)[:, 0]
    to_cam = np.linalg.inv(T_base_cam)
    uv = []
    for p in (c, c + 0.05 * axis):
        q = to_cam[:3, :3] @ p + to_cam[:3, 3]
        uv.append([intr.fx * q[0] / q[2] + intr.cx, intr.fy * q[1] / q[2] + intr.cy])
    (u, v), (u2, v2) = uv
    theta = np.degrees(np.arctan2(-(v2 - v), u2 - u))  # image angles CCW with y down
    box = np.array([u, v, 20.0, 90.0, theta - 90.0]) if tall else np.array([u, v, 90.0, 20.0, theta])  # the same box twice
    Tg = pose(DOWN @ rz(grasp_yaw), c + along * axis)
    T_obj = object_frame(Tg, T_base_cam, box, intr)
    np.testing.assert_allclose(T_obj[:3, 3], c, atol=1e-6)
    assert abs(abs(T_obj[:3, 0] @ axis) - 1.0) < 1e-6 and np.allclose(T_obj[:3, 2], Tg[:3, 2])
    for lifted in (pose(DOWN, [0.0, 0.0, 0.3]), pose(DOWN @ rz(grasp_yaw), [0.0, 0.0, 0.3])):
        T, turned = release_pose(PLACE, Tg, T_obj, 1.0, lifted)
        M = T @ np.linalg.inv(Tg)  # the rigid motion the held object makes from the grasp to the release
        np.testing.assert_allclose(M[:3, :3] @ c + M[:3, 3], PLACE[:3, 3], atol=1e-6)  # its centre on the place point
        assert abs(abs((M[:3, :3] @ axis) @ PLACE[:3, 0]) - 1.0) < 1e-6  # its long side along the place pose's x
        np.testing.assert_allclose(T[:3, 2], PLACE[:3, 2], atol=1e-9)  # released with the place pose's approach
        other = (half_turned(PLACE) if not turned else PLACE) @ np.linalg.inv(T_obj) @ Tg  # the twin not taken turns more
        from stackgrasp.robot.motion import rotation_angle
        assert rotation_angle(lifted[:3, :3], T[:3, :3]) <= rotation_angle(lifted[:3, :3], other[:3, :3]) + 1e-9
        np.testing.assert_allclose(np.linalg.norm(T[:2, 3] - PLACE[:2, 3]), abs(along), atol=1e-6)  # the TCP off by the grasp's offset
    if abs(along) > 0.02:  # a cap on the offset moves the TCP towards the place point, down to the cap
        T, _ = release_pose(PLACE, Tg, T_obj, 0.02)
        np.testing.assert_allclose(np.linalg.norm(T[:2, 3] - PLACE[:2, 3]), 0.02, atol=1e-9)


def test_the_loop_releases_the_object_centred_over_the_place_point_unless_told_not_to():
    # the fake's object box centre (100, 200) px of its 64 x 48 image, seen at the grasp's depth, is metres from the
    # grasp: far beyond the cap, so the TCP stops max_place_offset (0.12 m) from the place point
    for centred, offset in ((True, 0.12), (False, 0.0)):
        cell = FakeCell(1, ["success"])
        row = run(cell, place_object_centre=centred).rows[0]
        place = [m[1] for m in cell.moves if m[0] == "carry"][-1]
        np.testing.assert_allclose(np.linalg.norm(place[:2, 3] - PLACE[:2, 3]), offset, atol=1e-9)
        assert place[2, 3] == PLACE[2, 3] and row.outcome == "success"
        assert row.grasp["place_offset_m"] == offset and row.grasp["place_centred"] is centred
    # an arm whose gate refuses the centred release: the carry goes on to the place pose itself, and the object in
    cell = FakeCell(1, ["refuse_centred"])
    row = run(cell).rows[0]
    carry = [m[1] for m in cell.moves if m[0] == "carry"]
    np.testing.assert_allclose(carry[-1][:3, 3], PLACE[:3, 3])
    assert row.outcome == "success" and row.grasp["place_centred"] is False and row.grasp["place_offset_m"] == 0.0
    assert row.grasp["place_refused"].startswith("place: refused move (workspace limit)")


def test_motion_helpers():
    T = pose(DOWN, [0.1, 0.2, 0.05])
    np.testing.assert_allclose(pre_grasp_pose(T, 0.1)[:3, 3], [0.1, 0.2, 0.15])
    np.testing.assert_allclose(lift_pose(T, 0.2)[:3, 3], [0.1, 0.2, 0.25])
    p = pick_poses(T, PLACE, 0.1, 0.2)
    np.testing.assert_allclose(p.place, PLACE)
    assert carry_waypoints(p.lift, PLACE, 0.2) == []  # lift at 0.25, place at 0.3: already high enough
    (up,) = carry_waypoints(p.lift, PLACE, 0.28)
    np.testing.assert_allclose(up[:3, 3], [0.1, 0.2, 0.28])
    with pytest.raises(StackgraspError, match="T_base_grasp"):
        pick_poses(np.diag([2.0, 1, 1, 1]), PLACE, 0.1, 0.1)


def test_blocked_pre_grasp_does_not_close():
    cell = FakeCell(1, ["block", "success"])
    res = run(cell)
    assert res.rows[0].outcome == "blocked" and "closed_m" not in res.rows[0].gripper
    assert res.rows[0].moves["pre_grasp"] is False
    assert res.rows[1].outcome == "success"


def test_pose_refused_by_the_safety_gate_is_a_blocked_attempt():
    res = run(FakeCell(1, ["refuse", "success"]))
    assert res.rows[0].outcome == "blocked" and "workspace limit" in res.rows[0].cause and "pre_grasp" in res.rows[0].refused
    assert res.rows[1].outcome == "success" and res.stop_reason == "cleared"


def test_jaws_stopped_open_count_as_holding_when_the_object_bit_drops():
    row = run(FakeCell(1, ["creep"]), max_attempts=1).rows[0]
    g = row.gripper
    assert g["sensor_after_lift"] is False and g["width_after_lift_m"] == 0.03 and g["holding_after_lift"] is True
    assert row.outcome == "success" and row.moves["place"] is True
    row = run(FakeCell(1, ["creep"]), max_attempts=1, held_width=0.05).rows[0]  # jaws narrower than the threshold
    assert row.outcome == "slipped" and "place" not in row.moves


def test_no_grasp_moves_nothing_but_the_observation():
    cell = FakeCell(1, ["no_grasp", "success"])
    res = run(cell)
    assert res.rows[0].outcome == "no_grasp" and res.rows[0].grasp is None
    assert [m[0] for m in cell.moves][:2] == ["observe", "observe"]


# -- outcomes ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "behaviour, outcome",
    [("success", "success"), ("miss", "missed"), ("slip_lift", "slipped"), ("slip_carry", "slipped"),
     ("wrong", "wrong_object"), ("knock", "knocked_out")],
)
def test_outcomes_with_referee_and_with_the_gripper_sensor_only(behaviour, outcome):
    res = run(FakeCell(3, [behaviour], touches=[]), max_attempts=1)
    assert res.rows[0].outcome == outcome
    sensor = run(FakeCell(3, [behaviour]), referee=None, max_attempts=1).rows[0]
    expected = {"success": "success", "miss": "missed", "slip_lift": "slipped", "slip_carry": "slipped",
                "wrong": "success", "knock": "missed"}[behaviour]  # the sensor cannot tell wrong objects or knocks
    assert sensor.outcome == expected and sensor.erroneous_touches is None and sensor.truth is None


def state(body, in_ws=True, in_bin=False, held=False):
    return SimpleNamespace(body=body, name=f"o{body}", category="pen", in_workspace=in_ws, in_bin=in_bin, held=held)


def test_judge_attempt_rules_on_hand_made_states():
    before = [state(1), state(2), state(3, in_ws=False, in_bin=True)]  # 3 was placed earlier
    # success, and the neighbour 2 knocked off the table
    j = judge_attempt(1, before, [state(1, held=True), state(2)], [state(1, False, True), state(2, False), state(3, False, True)], True)
    assert (j.outcome, j.placed, j.knocked_out, j.held_at_lift) == ("success", [1], [2], [1])
    assert "knocked out o2" in j.cause
    # another object came up
    j = judge_attempt(1, before, [state(1), state(2, held=True)], [state(1), state(2), state(3, False, True)], True)
    assert j.outcome == "wrong_object" and "o2" in j.cause
    # the other object was placed (not seen held at the lift)
    j = judge_attempt(1, before, [state(1), state(2)], [state(1), state(2, False, True), state(3, False, True)], False)
    assert j.outcome == "wrong_object" and j.placed == [2]
    # target held after lift, not in the bin
    j = judge_attempt(1, before, [state(1, held=True), state(2)], [state(1), state(2), state(3, False, True)], True)
    assert j.outcome == "slipped" and "dropped" in j.cause
    # sensor says held after closing, nothing held after lift
    j = judge_attempt(1, before, [state(1), state(2)], before, True)
    assert j.outcome == "slipped" and "lifting" in j.cause
    # nothing held, a neighbour left the workspace
    j = judge_attempt(1, before, [state(1), state(2)], [state(1), state(2, False), state(3, False, True)], False)
    assert j.outcome == "knocked_out" and j.knocked_out == [2]
    # nothing at all
    j = judge_attempt(1, before, [state(1), state(2)], before, False)
    assert j.outcome == "missed" and j.placed == [] and j.knocked_out == []
    # unknown target: whatever came up is the wrong object
    j = judge_attempt(None, before, [state(1, held=True), state(2)], [state(1, False, True), state(2)], True)
    assert j.outcome == "wrong_object"
    # 2 was placed earlier, read outside the bin (high on the heap) before this attempt and settled in
    # after it: placed once, not again
    high = [state(1), state(2, in_ws=False)]
    after = [state(1, False, True), state(2, False, True)]
    j = judge_attempt(1, high, [state(1, held=True), state(2)], after, True, already_placed={2})
    assert (j.outcome, j.placed) == ("success", [1]) and "also placed" not in j.cause
    assert judge_attempt(1, high, [state(1, held=True), state(2)], after, True).placed == [1, 2]


def test_erroneous_touches_rule():
    t = {"observe": {1}, "approach": {2}, "descend": {1, 3}, "close": {1, 4}, "lift": {5}}
    assert erroneous_touches(t, target=1) == {"approach": [2], "descend": [1, 3], "close": [4]}
    assert erroneous_touches(t, target=None) == {"approach": [2], "descend": [1, 3], "close": [1, 4]}
    assert erroneous_touches({}, 1) == {"approach": [], "descend": [], "close": []}


def test_touch_counts_in_the_rows():
    # attempt 0 (target body 10): touches 11 on approach, the target while descending and closing: 2 objects
    cell = FakeCell(2, ["success", "success"], touches=[{"approach": {11}, "descend": {10}, "close": {10}}, {"close": {11}}])
    res = run(cell)
    a, b = res.rows[0], res.rows[1]
    assert a.erroneous_touches["count"] == 2 and a.erroneous_touches["by_phase"] == {"approach": [11], "descend": [10], "close": []}
    assert [o["name"] for o in a.erroneous_touches["objects"]] == ["pen_0", "tape_1"]
    assert b.erroneous_touches["count"] == 0  # the target itself while closing
    assert res.summary["erroneous_touches"] == 2 and res.summary["erroneous_touches_per_attempt"] == 1.0


def test_match_target_and_detection_correct():
    truth = [SimpleNamespace(body=1, name="a", category="pen", top_layer=True, rbox=np.array([50.0, 50, 10, 10, 0])),
             SimpleNamespace(body=2, name="b", category="tape", top_layer=False, rbox=np.array([100.0, 50, 10, 10, 0])),
             SimpleNamespace(body=3, name="c", category="pen", top_layer=True, rbox=None)]
    m = match_target(np.array([55.0, 50, 10, 10, 0]), truth)  # overlap 5x10 = 50, union 150
    assert m.body == 1 and m.iou == pytest.approx(1 / 3)
    assert not detection_correct(m, "pen")  # IoU 1/3 <= 0.5
    m = match_target(np.array([51.0, 50, 10, 10, 0]), truth)  # 90 / 110
    assert m.iou == pytest.approx(90 / 110) and detection_correct(m, "pen") and not detection_correct(m, "tape")
    m = match_target(np.array([100.0, 50, 10, 10, 0]), truth)
    assert m.body == 2 and not detection_correct(m, "tape")  # occluded
    assert m.visible_ratio is None and m.to_json()["visible_ratio"] is None  # these labels carry no ratio
    truth[1].visible_ratio = 0.91
    m = match_target(np.array([100.0, 50, 10, 10, 0]), truth)
    assert m.visible_ratio == 0.91 and m.to_json()["visible_ratio"] == 0.91  # logged: how covered the wrong choice was
    assert match_target(np.array([300.0, 50, 10, 10, 0]), truth).body is None
    assert match_target(np.array([300.0, 50, 10, 10, 0]), []).iou == 0.0


class LazyCell(FakeCell):
    """A FakeCell that also offers the cheap boxes-only labels and a settle step, counting the calls."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.calls = {"frame_truth": 0, "frame_boxes": 0}
        self.settled_in: list[str] = []

    def frame_truth(self):
        self.calls["frame_truth"] += 1
        return super().frame_truth()

    def frame_boxes(self):
        self.calls["frame_boxes"] += 1
        return [SimpleNamespace(body=t.body, name=t.name, category=t.category, top_layer=None, rbox=t.rbox) for t in super().frame_truth()]

    def settle(self):
        self.settled_in.append(self.phase)
        return True


@pytest.mark.parametrize("first_on_top", [True, False])
def test_lazy_truth_gives_the_eager_outcomes_and_detection_success(first_on_top):
    script = ["success", "miss", "wrong", "success", "success"]

    def make(cls):
        cell = cls(4, script, touches=[{"close": {10, 11}}, {"descend": {11}}, {}, {"approach": {13}}])
        cell.objs[0].top_layer = first_on_top
        cell.objs[2].top_layer = False
        return cell

    lazy_cell, eager_cell = make(LazyCell), make(LazyCell)
    lazy, eager = run(lazy_cell), run(eager_cell, truth_every_step=True)
    assert lazy_cell.calls["frame_truth"] == 1 and lazy_cell.calls["frame_boxes"] == len(lazy.rows) - 1
    assert eager_cell.calls["frame_boxes"] == 0 and eager_cell.calls["frame_truth"] == len(eager.rows)
    assert lazy.summary == eager.summary and lazy.summary["detection_success"] is first_on_top
    for a, b in zip(lazy.rows, eager.rows):
        assert (a.outcome, a.placed, a.erroneous_touches) == (b.outcome, b.placed, b.erroneous_touches)
        if a.truth is not None:
            assert {k: v for k, v in a.truth.items() if k not in ("top_layer", "detection_correct")} == \
                   {k: v for k, v in b.truth.items() if k not in ("top_layer", "detection_correct")}
    assert lazy.rows[0].truth == eager.rows[0].truth  # the first step is judged on the full truth
    assert all(r.truth["top_layer"] is None and r.truth["detection_correct"] is None for r in lazy.rows[1:] if r.truth)
    assert all(isinstance(r.truth["top_layer"], bool) for r in eager.rows if r.truth)  # the eager run knows every layer
    # the world was let come to rest before every verdict, in its own phase
    assert lazy_cell.settled_in == ["settle"] * lazy.summary["attempts"]


def test_wrong_class_or_occluded_first_target_is_a_failed_detection():
    cell = FakeCell(2, ["success", "success"])
    cell.objs[0].top_layer = False
    res = run(cell)
    assert res.rows[0].truth["detection_correct"] is False and res.rows[0].outcome == "success"
    assert res.summary["detection_success"] is False and res.summary["hgsr"] is False


# -- run folder --------------------------------------------------------------------------
def test_run_folder_round_trip_and_rescore(tmp_path):
    cell = FakeCell(3, ["miss", "success", "wrong", "success"], touches=[{"descend": {10}}, {}, {"close": {10}}])
    res = run(cell, tmp_path / "run", save_overlays=True)
    folder = tmp_path / "run"
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["n_objects"] == 3 and cfg["refereed"] is True and cfg["loop"]["max_attempts"] == 20
    rows = read_attempts(folder)
    assert [r.to_json() for r in rows] == [json.loads(json.dumps(r.to_json())) for r in res.rows]
    assert rescore_run(folder) == res.summary == json.loads((folder / "summary.json").read_text())
    r0 = rows[0]
    assert (folder / r0.frame["rgb"]).is_file() and (folder / r0.frame["overlay"]).is_file()
    from stackgrasp.data.formats import read_depth_png

    np.testing.assert_allclose(read_depth_png(folder / r0.frame["depth"]), 0.5)
    assert len(r0.grasp["T_base_grasp"]) == 4 and r0.grasp["opening_m"] == 0.05 and r0.grasp["depth_rule"] == "corners"
    assert r0.target["name"] == "pen" and r0.detections["classes"] == ["pen", "tape", "mouse"]
    # wrong object (attempt 2) placed the mouse instead of the tape: placed counts it
    assert [r.outcome for r in rows] == ["missed", "success", "wrong_object", "success", "cleared"]
    assert res.summary["placed"] == 3 and res.summary["successes"] == 2
    assert res.summary["outcomes"] == {"cleared": 1, "missed": 1, "success": 2, "wrong_object": 1}


def test_killed_run_is_rescored_from_its_rows(tmp_path):
    folder = tmp_path / "run"
    run(FakeCell(3, ["success"] * 3), folder)
    lines = (folder / "attempts.jsonl").read_text().splitlines()
    (folder / "attempts.jsonl").write_text("\n".join(lines[:2]) + "\n" + lines[2][:40])  # killed while writing row 2
    (folder / "summary.json").unlink()
    s = rescore_run(folder)
    assert s["attempts"] == 2 and s["placed"] == 2 and s["stop_reason"] == "interrupted"
    assert s["declutter_rate"] == pytest.approx(2 / 3)
    (folder / "attempts.jsonl").write_text("{bad\n" + lines[1] + "\n")
    with pytest.raises(StackgraspError, match="line 1"):
        rescore_run(folder)


def test_run_folder_is_not_silently_reused(tmp_path):
    run(FakeCell(1, []), tmp_path)
    with pytest.raises(StackgraspError, match="already holds a run"):
        run(FakeCell(1, []), tmp_path)
    cell = FakeCell(2, ["success"] * 2)
    assert run_cell(cell, cell, run_dir=tmp_path, overwrite=True).summary["placed"] == 2
    assert rescore_run(tmp_path)["placed"] == 2


def test_summarize_by_hand():
    rows = [AttemptRecord(0, 0, "success", "", truth={"detection_correct": True}, placed=[{"body": 1}, {"body": 2}],
                          erroneous_touches={"count": 3}, timings_ms={"perception": {"total": 10.0}}),
            AttemptRecord(1, 1, "missed", "", erroneous_touches={"count": 1}, timings_ms={"perception": {"total": 30.0}}),
            AttemptRecord(2, None, "nothing_detected", "", stop="nothing_detected", timings_ms={"perception": {"total": 20.0}})]
    s = summarize(rows, 4, refereed=True)
    assert (s["attempts"], s["successes"], s["placed"], s["erroneous_touches"]) == (2, 1, 2, 4)
    assert s["declutter_rate"] == 0.5 and s["grasp_success_per_attempt"] == 0.5 and s["erroneous_touches_per_attempt"] == 2.0
    assert s["hgsr"] is True and s["perception_ms"] == 20.0 and s["stop_reason"] == "nothing_detected"
    # a run folder logged before the referee placed each object once: body 2 counted again later
    again = rows[:2] + [AttemptRecord(3, 2, "success", "", placed=[{"body": 3}, {"body": 2}])] + rows[2:]
    assert summarize(again, 4, refereed=True)["placed"] == 3
    s = summarize(rows, None, refereed=False)
    assert s["placed"] == 1 and s["declutter_rate"] is None and s["hgsr"] is None and s["erroneous_touches_per_attempt"] is None


def test_loop_config_validation():
    with pytest.raises(StackgraspError, match="max_attempts"):
        LoopConfig(max_attempts=0)
    with pytest.raises(StackgraspError, match="lift_height"):
        LoopConfig(lift_height=0)
    for bad in (-0.01, float("nan")):
        with pytest.raises(StackgraspError, match=r"LoopConfig.max_place_offset: must be >= 0"):
            LoopConfig(max_place_offset=bad)


def test_annotate_and_contact_sheet():
    rec = AttemptRecord(3, 2, "success", "", detections={"boxes": [[30.0, 20, 20, 8, 10]], "scores": [0.9], "labels": [0], "classes": ["pen"]},
                        target={"name": "pen", "score": 0.9}, grasp={"rect_px": [30.0, 20, 12, 6, 100], "score": 0.7})
    img = annotate_step(np.zeros((48, 64, 3), np.uint8), rec)
    assert img.shape == (48 + 18, 64, 3) and img[18:].any()
    sheet = contact_sheet([img] * 5, cols=2, tile_width=32, gap=2)
    th = round(66 * 32 / 64)
    assert sheet.shape == (3 * th + 4 * 2, 2 * 32 + 3 * 2, 3)
    assert (sheet[-2:, :] == 255).all()  # bottom gap


# -- the real thing --------------------------------------------------------------------------
def test_smoke_real_loop_on_a_two_object_pile(tmp_path):
    """The learned pipeline on the simulated cell: the rows are consistent with the cell's truth."""
    pytest.importorskip("pybullet")
    from stackgrasp.loop.demo import resolve_models
    from stackgrasp.loop.referee import OUTCOMES
    from stackgrasp.pipeline import load_pipeline
    from stackgrasp.robot.sim import SimCell

    try:
        det, grasp, _ = resolve_models(None, None)
    except StackgraspError as err:
        pytest.skip(f"models: {err}")
    pipe = load_pipeline(det, grasp)
    with SimCell.from_pile(2, 0) as cell:
        cfg = LoopConfig.for_cell(cell.config.motion, max_attempts=3)
        res = run_cell(cell, pipe, cfg, run_dir=tmp_path)
        in_bin = sum(s.in_bin for s in cell.object_states())
        np.testing.assert_allclose(np.array(res.rows[0].T_base_cam), cell.observation_pose @ cell.T_hand_eye, atol=2e-3)
    assert res.rows and all(r.outcome in OUTCOMES for r in res.rows)
    assert res.summary["placed"] == in_bin and res.summary["n_objects"] == 2
    assert rescore_run(tmp_path) == res.summary
    for r in res.rows:
        if r.attempt is not None and r.grasp is not None:
            assert r.truth["body"] is not None  # the target box lies on a labelled object
            gone = {o["body"] for o in r.placed} | {o["body"] for o in r.knocked_out}
            assert r.objects_before - r.objects_after == len(gone)
            assert set(r.erroneous_touches["by_phase"]) == {"approach", "descend", "close"}


# -- oracle grasps -------------------------------------------------------------------------
class _OraclePipe:
    """The pipeline's face for the oracle: class names, config, and a lift that drops rectangles at negative x."""

    class_names = CLASSES

    def __init__(self, collision_aware="off"):
        self.config = SimpleNamespace(collision_aware=collision_aware, avoid_iou=0.5)

    def lift_grasps(self, rects, scores, depth, intrinsics, T_base_cam, box):
        return [SimpleNamespace(rect_px=r.copy(), score=float(s)) for r, s in zip(rects, scores) if r[0] >= 0]


class _OracleCell:
    def __init__(self, full):
        self.full, self.calls = np.asarray(full, float).reshape(-1, 5), []

    def frame_truth(self):
        return [SimpleNamespace(body=7, name="pen_0", category="pen", top_layer=True, rbox=np.array([50.0, 50, 30, 10, 0]),
                                visible_pixels=300)]

    def validated_grasps(self, body, max_clean=None):
        self.calls.append((body, max_clean))
        return self.full[:1] if max_clean == 1 else self.full  # the full run's first (clean) row, or all


@pytest.mark.parametrize("first_x, collision, calls, best_x", [
    (50.0, "off", [(7, 1)], 50.0),  # stops at the first clean success: the full run's best
    (-1.0, "off", [(7, 1), (7, None)], 60.0),  # the pipeline drops that one: the full list after all
    (50.0, "rank", [(7, None)], 50.0),  # collision-aware: every candidate
])
def test_oracle_grasps_stop_early_only_where_the_best_grasp_stays_the_same(first_x, collision, calls, best_x):
    from stackgrasp.loop.oracle import OracleGrasps

    cell = _OracleCell([[first_x, 50, 20, 8, 90], [60.0, 50, 20, 8, 80], [55.0, 52, 20, 8, 85]])
    res = OracleGrasps(_OraclePipe(collision), cell)(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32), None, np.eye(4))
    assert cell.calls == calls and res.target == 0
    assert res.grasps[0].rect_px[0] == best_x
    assert set(res.timings_ms) >= {"stage2", "depth_3d", "total"}


# -- failed grasps are not repeated -------------------------------------------------------------
def _yaw_pose(yaw_deg: float, t) -> np.ndarray:
    a = np.radians(yaw_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return pose(Rz @ DOWN, t)


def test_repeats_failed_by_distance_and_closing_direction_modulo_half_a_turn():
    from stackgrasp.loop.sequential import repeats_failed

    F = [_yaw_pose(0.0, [0.1, 0.0, 0.02])]
    assert repeats_failed(_yaw_pose(0.0, [0.1, 0.0, 0.02]), F, 0.015, 20.0)
    assert repeats_failed(_yaw_pose(19.0, [0.11, 0.0, 0.02]), F, 0.015, 20.0)
    assert repeats_failed(_yaw_pose(175.0, [0.1, 0.01, 0.02]), F, 0.015, 20.0)  # the twin: the same grasp
    assert not repeats_failed(_yaw_pose(25.0, [0.1, 0.0, 0.02]), F, 0.015, 20.0)
    assert not repeats_failed(_yaw_pose(90.0, [0.1, 0.0, 0.02]), F, 0.015, 20.0)
    assert not repeats_failed(_yaw_pose(0.0, [0.1, 0.016, 0.02]), F, 0.015, 20.0)
    assert not repeats_failed(_yaw_pose(0.0, [0.1, 0.0, 0.02]), [], 0.015, 20.0)


def test_choose_grasp_passes_over_repeats_and_falls_back_to_the_rank():
    from stackgrasp.loop.sequential import choose_grasp

    g = [SimpleNamespace(T_base_grasp=_yaw_pose(a, [x, 0.0, 0.02])) for a, x in ((0, 0.1), (5, 0.105), (90, 0.1), (0, 0.2))]
    failed = [g[0].T_base_grasp]
    assert choose_grasp(g, 0, [], 0.015, 20.0) == (0, 0)
    assert choose_grasp(g, 0, failed, 0.015, 20.0) == (2, 2)
    assert choose_grasp(g, 3, failed, 0.015, 20.0) == (3, 0)
    assert choose_grasp(g, 9, failed, 0.015, 20.0) == (3, 0)  # rank beyond the list: the last
    everything = [x.T_base_grasp for x in g]
    assert choose_grasp(g, 1, everything, 0.015, 20.0) == (1, 3)  # all repeat: the one at the rank


class TwoGraspCell(FakeCell):
    """Each observation offers the same two grasps on the target: rank 0 at x, rank 1 turned 90 degrees."""

    def __call__(self, rgb, depth, intrinsics, T_base_cam):
        res = super().__call__(rgb, depth, intrinsics, T_base_cam)
        if res.grasps:
            g0 = res.grasps[0]
            T1 = _yaw_pose(90.0, g0.T_base_grasp[:3, 3])
            g1 = Grasp3D(rect_px=g0.rect_px, score=0.5, depth_m=0.4, depth_rule="corners", T_cam_grasp=np.linalg.inv(T_base_cam) @ T1,
                         T_base_grasp=T1, opening_m=0.05, too_wide=False, clearance_m=float("nan"), collision=False)
            res.grasps.append(g1)
        return res


@pytest.mark.parametrize("avoid", [True, False])
def test_a_failed_grasp_is_not_repeated_until_a_success_clears_the_memory(avoid):
    res = run(TwoGraspCell(2, ["miss", "miss", "success", "success"]), avoid_failed_grasps=avoid)
    ranks = [r.grasp["rank"] for r in res.rows if r.grasp]
    skipped = [r.grasp["skipped_repeats"] for r in res.rows if r.grasp]
    if avoid:
        # miss with rank 0 -> rank 1 (passes rank 0 over) -> both failed: rank 0 again -> success clears: rank 0
        assert ranks == [0, 1, 0, 0] and skipped == [0, 1, 2, 0]
    else:
        assert ranks == [0, 0, 0, 0] and skipped == [0, 0, 0, 0]
    assert [r.outcome for r in res.rows][:4] == ["missed", "missed", "success", "success"]


def test_failed_grasp_memory_config_is_validated():
    with pytest.raises(StackgraspError, match="failed_grasp_angle_deg"):
        LoopConfig(failed_grasp_angle_deg=120.0)
    with pytest.raises(StackgraspError, match="failed_grasp_radius"):
        LoopConfig(failed_grasp_radius=-0.01)


class AvoidingCell(FakeCell):
    """A fake whose perception takes ``avoid_boxes``: it records them and puts avoided objects last."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.avoided: list[np.ndarray | None] = []

    def __call__(self, rgb, depth, intrinsics, T_base_cam, avoid_boxes=None):
        self.avoided.append(None if avoid_boxes is None else np.asarray(avoid_boxes))
        if avoid_boxes is not None:  # the pipeline's rule, on the fake's objects
            from stackgrasp.pipeline import target_order

            objs = self.remaining()
            order = target_order(np.array([o.rbox for o in objs]), avoid_boxes)
            moved = [objs[k] for k in order]
            rest = [o for o in self.objs if o not in objs]
            self.objs = moved + rest
        return super().__call__(rgb, depth, intrinsics, T_base_cam)


@pytest.mark.parametrize("avoid", [True, False])
def test_the_object_that_just_failed_is_tried_last_until_a_success(avoid):
    cell = AvoidingCell(3, ["miss", "miss", "success", "success", "success"])
    res = run(cell, avoid_failed_targets=avoid)
    names = [r.target["name"] for r in res.rows if r.target]
    if avoid:
        assert cell.avoided[0] is None
        np.testing.assert_allclose(cell.avoided[1], [res.rows[0].target["box"]])
        np.testing.assert_allclose(cell.avoided[2], [res.rows[0].target["box"], res.rows[1].target["box"]])
        assert cell.avoided[3] is None  # the success cleared them
        assert names[0] != names[1] and names[2] not in names[:2]  # each failure moved on to another object
    else:
        assert all(a is None for a in cell.avoided) and names[0] == names[1] == names[2]
    assert res.summary["declutter_rate"] == 1.0


def test_target_order_puts_overlapping_boxes_last_keeping_the_order():
    from stackgrasp.pipeline import target_order

    boxes = np.array([[10.0, 10, 20, 10, 0], [50.0, 50, 20, 10, 0], [90.0, 90, 20, 10, 0]])
    assert target_order(boxes, None) == [0, 1, 2]
    assert target_order(boxes, np.zeros((0, 5))) == [0, 1, 2]
    assert target_order(boxes, boxes[:1]) == [1, 2, 0]
    assert target_order(boxes, np.array([[50.0, 51, 20, 10, 2], [11.0, 10, 20, 10, 0]])) == [2, 0, 1]
    assert target_order(boxes, np.array([[50.0, 50, 20, 10, 90]])) == [0, 1, 2]  # IoU 1/3: not the same object
    assert target_order(boxes, boxes) == [0, 1, 2]  # all avoided: the score order
