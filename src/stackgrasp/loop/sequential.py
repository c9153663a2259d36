"""The sequential pile-clearing loop: the paper's Algorithm 1 on the robot interfaces.

One step::

    move to the observation pose -> capture -> T_base_cam = arm.pose() @ T_hand_eye
    -> perception(rgb, depth, intrinsics, T_base_cam)
    -> no top object: stop
    -> the grasp of rank ``grasp_rank`` (0: the pipeline's best) on the target, skipping grasps
       that repeat one that failed since the last success (``avoid_failed_grasps``);
       none: a failed attempt (``no_grasp``), observe again
    -> pre-grasp pose (backed off along the approach), open to the grasp's opening (the pipeline's, clamped to the stroke)
    -> descend along the approach to the grasp pose (fast, the last ``slow_distance`` slow), close
    -> lift straight up (base z; the first ``slow_distance`` slow) by ``lift_height``, or to the
       carry height when that is higher -> carry (across at the carry height when the place pose
       is lower) to the place pose, with the held object's centre over its point and the
       object's long side along its x (``place_object_centre``) -> open (release) to the
       opening it came with
    -> back to the observation pose (first straight up to the carry height when below it);
       judge the attempt; log it

Failed grasps are not repeated. A pile that did not change gives the same frame and the same
ranked grasps, so a grasp that missed would be tried again and again until the failure limit.
With ``avoid_failed_grasps`` the loop remembers the base-frame pose of every executed grasp that
failed since the last success; a candidate *repeats* one when its TCP lies within
``failed_grasp_radius`` of it and its closing direction within ``failed_grasp_angle_deg``
(modulo half a turn: a parallel-jaw grasp and its twin are the same grasp). The executed grasp
is the first candidate from rank ``grasp_rank`` on that repeats none; when every candidate
repeats one, the best from ``grasp_rank`` on is executed anyway (the object may have moved less
than the radius). The row's ``grasp`` says ``skipped_repeats``. A success clears the memory.

Failed objects wait their turn (``avoid_failed_targets``). A second try on the object that just
failed rarely works (26 % in the simulated Table 5, against 80 % for another object), so the
target boxes of the failed attempts since the last success go to the perception as
``avoid_boxes``: the pipeline tries every other detection first
(:func:`~stackgrasp.pipeline.pipeline.target_order`) and comes back to them when nothing else
is left. A perception that does not take ``avoid_boxes`` is called without it.

Speeds: empty transfers at ``speed`` / ``acceleration`` (the cell's limits), the moves that
carry what the gripper closed on (the lift after its start, the carry) at ``speed`` /
``carry_acceleration``, the end of the descent and the start of the lift at ``approach_speed`` /
``approach_acceleration``. Each segment is
one ``move_to`` (rest to rest, a straight Cartesian line). A grasp pose and the place pose are
each executed as themselves or turned half a turn about their approach axis, the same for a
parallel-jaw gripper, whichever turns the tool less (:func:`~stackgrasp.loop.motion.nearest_twin`;
the row's ``grasp`` says ``half_turned``).

The loop sees only a :class:`~stackgrasp.robot.interfaces.Camera`, an
:class:`~stackgrasp.robot.interfaces.Arm`, a :class:`~stackgrasp.robot.interfaces.Gripper` and
a perception callable with the pipeline's call signature (the pipeline itself, or an oracle of
:mod:`stackgrasp.loop.oracle`). It stops when nothing is detected, after ``max_attempts``
attempts, after ``max_consecutive_failures`` failed attempts in a row, or on a
:class:`~stackgrasp.robot.interfaces.RobotError`.

Outcomes. With a :class:`~stackgrasp.loop.referee.Referee` (the simulated cell) the outcome
and the erroneous touches come from the simulator's truth (:mod:`stackgrasp.loop.referee`);
the loop names the phases (``observe``, ``approach``, ``descend``, ``close``, ``lift``,
``carry``, ``release``, ``retreat``, ``settle``) so contacts are attributed. Before judging,
a referee that can (``settle()``) lets the world come to rest. The target is identified on
the labels of its frame: the full truth (with the top-layer test, for Table 5's detection
figure) for the first step, the visible boxes only (``frame_boxes()``, when the referee has
it) for later ones, whose ``truth`` then has ``top_layer`` and ``detection_correct`` ``None``
(``truth_every_step`` asks for the full truth at every step). Without one (a real cell) the
gripper decides (its object bit, or jaws stopped wider than ``held_width``): not holding after closing = ``missed``; holding after closing
but not after the lift, or not at the place pose = ``slipped``; holding at the place pose =
``success``. When the gripper holds nothing after the lift, the carry is skipped.

Motion failures. Pre-grasp not reached: ``blocked`` (nothing closes; the arm retreats). Descent
stopped short by contact (its fast or its slow part): the gripper closes where it stopped (a
force-limited stop, as on the real cell) and the row says so in ``moves``. A pick pose the arm's safety gate refuses
(:class:`~stackgrasp.robot.limits.LimitError`: outside the workspace box, too tilted) is not
reached either: refused pre-grasp or grasp poses make the attempt ``blocked`` (the row's
``refused`` says which limit); refused lift or carry poses are skipped. A centred release
(``place_object_centre``) the gate refuses, or any move of the carry to it, is given up for the
place pose itself, from where the arm is (the row's ``grasp`` says ``place_refused``). Any other
:class:`~stackgrasp.robot.interfaces.RobotError`, or a refused observation or retreat pose,
stops the loop.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from os import PathLike
from typing import Any, Protocol

import numpy as np

from stackgrasp.loop import referee as R
from stackgrasp.loop.motion import carry_waypoints, lift_pose, nearest_twin, object_frame, pick_poses, pre_grasp_pose, release_pose
from stackgrasp.loop.records import AttemptRecord, summarize
from stackgrasp.loop.runlog import RunLog
from stackgrasp.pipeline.frames import check_rigid
from stackgrasp.robot.interfaces import Arm, Camera, CameraFrame, Gripper, RobotError
from stackgrasp.robot.limits import LimitError
from stackgrasp.simulation.camera import CameraIntrinsics

__all__ = ["LoopConfig", "LoopResult", "Perception", "choose_grasp", "repeats_failed", "run_cell", "run_loop"]


class Perception(Protocol):
    """The pipeline's call: ``(rgb, depth, intrinsics, T_base_cam) -> PipelineResult``.

    The result needs ``detections`` (``boxes``/``scores``/``labels``), ``class_names``,
    ``target`` (index or ``None``), ``grasps`` (best first, each with ``rect_px``, ``score``,
    ``T_base_grasp``, ``T_cam_grasp``, ``opening_m``, ``depth_m``, ``depth_rule``, ``too_wide``,
    ``collision``, ``clearance_m``) and ``timings_ms``. A perception may also take the keyword
    ``avoid_boxes`` (``(m, 5)`` image boxes of objects that just failed, to try last), as the
    pipeline and the oracles do; the loop passes it only to those that take it.
    """

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: CameraIntrinsics, T_base_cam: np.ndarray) -> Any: ...


RETREAT_TOLERANCE_M = 1e-3
"""A retreat starts with a lift to the carry height only from more than this below it (metres)."""

@dataclass(frozen=True)
class LoopConfig:
    """Limits, motion and logging of the loop (metres, m/s, m/s^2, newtons).

    Attributes:
        max_attempts: stop after this many attempts.
        max_consecutive_failures: stop after this many failed attempts in a row.
        pre_grasp_height: back-off of the pre-grasp pose along the approach.
        lift_height: lift above the grasp pose, base z (at least up to ``carry_height``).
        carry_height: lowest TCP height (base z) of the transfer to the place pose, and of the
            retreat before it heads back to the observation pose.
        close_force: gripper force (``None``: the gripper's default).
        speed, acceleration: empty transfers (observe, pre-grasp, the descent but its end,
            retreat); ``speed`` also for the lift but its start, the carry and the place move.
            Defaults: the cell's limits (UR5: 1 m/s, 3 m/s^2).
        approach_speed, approach_acceleration: the last ``slow_distance`` of the descent to the
            grasp pose and the first ``slow_distance`` of the lift.
        carry_acceleration: acceleration of the moves that carry what the gripper closed on (the
            lift after its slow start, the carry, the place move), at ``speed``: half the empty
            transfers', so a held object is not shaken harder than it used to be (before the
            transfers ran at the cell's limits, every transfer used 1.5 m/s^2).
        slow_distance: metres of the descent (its end) and of the lift (its start) run slowly;
            at least ``pre_grasp_height`` (or ``lift_height``) makes that whole move slow.
        held_width: the jaws count as holding something when the gripper's object bit says so
            *or* they stopped wider than this (metres). A bit that drops while an object creeps
            in the jaws (the simulated 2F-85 wants the fingers at rest) would otherwise make the
            loop skip the carry of an object it holds.
        grasp_rank: which of the pipeline's ranked grasps to execute (0 = best; when fewer
            exist, the last).
        avoid_failed_grasps: skip candidates that repeat a grasp that failed since the last
            success (module docstring).
        failed_grasp_radius: metres between TCPs within which a candidate repeats a failed grasp.
        failed_grasp_angle_deg: degrees between closing directions (modulo 180) within which it does.
        avoid_failed_targets: pass the target boxes of the failed attempts since the last success
            to the perception as ``avoid_boxes`` (module docstring).
        place_object_centre: release the held object centred over the place point, its long
            side along the place pose's x (:func:`~stackgrasp.loop.motion.release_pose`, from the
            target box and the grasp); ``False``: the TCP goes to the place pose itself.
        max_place_offset: the most the TCP may be off the place point for that (metres).
        match_iou: least IoU for the referee to identify the target object.
        detection_iou: IoU above which a target counts as correctly detected (Table 5: 0.5).
        truth_every_step: ask the referee for the full truth (top-layer test) at every step, not
            only the first (see the module docstring); the outcomes do not depend on it.
        save_frames: write each capture (colour + 16-bit depth) into the run folder.
        save_overlays: also write an annotated frame per step (detections, target, grasp).
    """

    max_attempts: int = 20
    max_consecutive_failures: int = 3
    pre_grasp_height: float = 0.08
    lift_height: float = 0.10
    carry_height: float = 0.15
    close_force: float | None = None
    speed: float = 1.0
    acceleration: float = 3.0
    approach_speed: float = 0.1
    approach_acceleration: float = 0.5
    carry_acceleration: float = 1.5
    slow_distance: float = 0.03
    held_width: float = 0.002
    grasp_rank: int = 0
    avoid_failed_grasps: bool = True
    failed_grasp_radius: float = 0.015
    failed_grasp_angle_deg: float = 20.0
    avoid_failed_targets: bool = True
    place_object_centre: bool = True
    max_place_offset: float = 0.12
    match_iou: float = 0.25
    detection_iou: float = 0.5
    truth_every_step: bool = False
    save_frames: bool = True
    save_overlays: bool = False

    def __post_init__(self) -> None:
        from stackgrasp.errors import StackgraspError

        if self.max_attempts < 1 or self.max_consecutive_failures < 1:
            raise StackgraspError(
                f"LoopConfig: max_attempts and max_consecutive_failures must be >= 1, got {self.max_attempts}, {self.max_consecutive_failures}"
            )
        for name in ("pre_grasp_height", "lift_height", "speed", "acceleration", "approach_speed", "approach_acceleration",
                     "carry_acceleration"):
            if not getattr(self, name) > 0:
                raise StackgraspError(f"LoopConfig.{name}: must be > 0, got {getattr(self, name)}")
        if not self.max_place_offset >= 0:
            raise StackgraspError(f"LoopConfig.max_place_offset: must be >= 0, got {self.max_place_offset}")
        if not self.slow_distance >= 0:
            raise StackgraspError(f"LoopConfig.slow_distance: must be >= 0, got {self.slow_distance}")
        if self.grasp_rank < 0:
            raise StackgraspError(f"LoopConfig.grasp_rank: must be >= 0, got {self.grasp_rank}")
        if not (self.failed_grasp_radius >= 0 and 0 <= self.failed_grasp_angle_deg <= 90):
            raise StackgraspError(
                f"LoopConfig: failed_grasp_radius must be >= 0 and failed_grasp_angle_deg in [0, 90], got "
                f"{self.failed_grasp_radius}, {self.failed_grasp_angle_deg}"
            )

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def for_cell(cls, motion: Any, **overrides: Any) -> "LoopConfig":
        """The config with a cell's motion settings (e.g. ``SimCellConfig.motion``: the fields of the same
        names: speeds, accelerations, the slow distance, pre-grasp, lift and carry heights), then ``overrides``."""
        names = ("speed", "acceleration", "approach_speed", "approach_acceleration", "carry_acceleration", "slow_distance",
                 "pre_grasp_height", "lift_height", "carry_height")
        return cls(**{**{n: getattr(motion, n) for n in names if hasattr(motion, n)}, **overrides})


@dataclass
class LoopResult:
    """Rows (one per step), the run's summary (:func:`stackgrasp.loop.records.summarize`) and where it was logged."""

    rows: list[AttemptRecord]
    summary: dict[str, Any]
    run_dir: str | None = None

    @property
    def stop_reason(self) -> str:
        return str(self.summary["stop_reason"])


def _pose_json(T: np.ndarray) -> list:
    return np.asarray(T, dtype=np.float64).round(6).tolist()


def _grasp_json(g: Any, rank: int) -> dict[str, Any]:
    d = g.to_dict()
    return {"rank": rank, **d, "T_cam_grasp": _pose_json(g.T_cam_grasp), "T_base_grasp": _pose_json(g.T_base_grasp)}


def _timings_json(t: Mapping[str, float]) -> dict[str, float]:
    return {k: round(float(v), 3) for k, v in t.items()}


def _bodies_json(bodies: Sequence[int], names: Mapping[int, str]) -> list[dict[str, Any]]:
    return [{"body": int(b), "name": names.get(int(b), str(b))} for b in bodies]


@dataclass
class _Ctx:
    camera: Camera
    arm: Arm
    gripper: Gripper
    perceive: Perception
    T_hand_eye: np.ndarray
    observation_pose: np.ndarray
    place_pose: np.ndarray
    cfg: LoopConfig
    referee: R.Referee | None
    log: RunLog | None
    motion_s: float = 0.0
    last_rgb: np.ndarray | None = None
    failed: list[np.ndarray] = field(default_factory=list)  # T_base_grasp of failed grasps since the last success
    failed_boxes: list[np.ndarray] = field(default_factory=list)  # target boxes (image px) of failed attempts since then
    placed: set[int] = field(default_factory=set)  # bodies the referee saw placed so far in this run

    def phase(self, name: str) -> None:
        if self.referee is not None:
            self.referee.set_phase(name)

    def move(self, T: np.ndarray, slow: bool = False, holding: bool = False) -> bool:
        """``slow``: at the approach speed; ``holding``: at ``carry_acceleration``; else a transfer at the full settings."""
        t0 = time.perf_counter()
        cfg = self.cfg
        if slow:
            speed, acc = cfg.approach_speed, cfg.approach_acceleration
        else:
            speed, acc = cfg.speed, (cfg.carry_acceleration if holding else cfg.acceleration)
        try:
            return bool(self.arm.move_to(T, speed, acc))
        finally:
            self.motion_s += time.perf_counter() - t0

    def holding(self, grip: dict[str, Any], when: str) -> bool:
        """Whether the jaws hold something (the sensor's bit, or stopped wider than ``held_width``); logged in ``grip``."""
        bit, width = bool(self.gripper.holding()), float(self.gripper.width())
        held = bit or width > self.cfg.held_width
        grip[f"sensor_{when}"], grip[f"width_{when}_m"], grip[f"holding_{when}"] = bit, width, held
        return held

    def pick_move(self, T: np.ndarray, rec: AttemptRecord, name: str, slow: bool = False, holding: bool = False) -> bool:
        """A move of the pick itself: one the safety gate refuses counts as not reached (the row says why)."""
        try:
            rec.moves[name] = self.move(T, slow, holding)
        except LimitError as err:
            rec.moves[name] = False
            rec.refused = f"{name}: {err}"
        return rec.moves[name]

    def retreat(self, moves: dict[str, bool]) -> None:
        """Straight up to the carry height when the tool is more than 1 mm below it (a place pose at the carry
        height reads back a hair below it on any arm), then to the observation pose."""
        self.phase("retreat")
        here = self.arm.pose()
        if here[2, 3] < self.cfg.carry_height - RETREAT_TOLERANCE_M:
            self.move(lift_pose(here, self.cfg.carry_height - here[2, 3]))
        moves["retreat"] = self.move(self.observation_pose)


@dataclass
class _Observation:
    frame: CameraFrame
    T_base_cam: np.ndarray
    result: Any
    truth: Sequence[Any] = field(default_factory=list)
    before: Sequence[Any] = field(default_factory=list)
    capture_ms: float = 0.0


def _frame_labels(ctx: _Ctx, index: int) -> list[Any]:
    """The referee's labels of the frame just captured: the full truth on the first step (or every step
    with ``truth_every_step``, or when the referee has no ``frame_boxes``), else the visible boxes only."""
    ref = ctx.referee
    if ref is None:
        return []
    boxes = getattr(ref, "frame_boxes", None)
    if index == 0 or ctx.cfg.truth_every_step or not callable(boxes):
        return list(ref.frame_truth())
    return list(boxes())


def _takes_avoid_boxes(perceive: Any) -> bool:
    import inspect

    try:
        params = inspect.signature(perceive).parameters
    except (TypeError, ValueError):
        return False
    return "avoid_boxes" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def _observe(ctx: _Ctx, moves: dict[str, bool], index: int) -> _Observation:
    ctx.phase("observe")
    moves["observe"] = ctx.move(ctx.observation_pose)
    t0 = time.perf_counter()
    frame = ctx.camera.capture()
    ctx.last_rgb = frame.rgb
    capture_ms = (time.perf_counter() - t0) * 1e3
    T_base_cam = ctx.arm.pose() @ ctx.T_hand_eye
    truth = _frame_labels(ctx, index)
    before = list(ctx.referee.object_states()) if ctx.referee is not None else []
    if ctx.cfg.avoid_failed_targets and ctx.failed_boxes and _takes_avoid_boxes(ctx.perceive):
        result = ctx.perceive(frame.rgb, frame.depth, frame.intrinsics, T_base_cam, avoid_boxes=np.stack(ctx.failed_boxes))
    else:
        result = ctx.perceive(frame.rgb, frame.depth, frame.intrinsics, T_base_cam)
    return _Observation(frame, T_base_cam, result, truth, before, capture_ms)


def _describe_target(ctx: _Ctx, obs: _Observation, rec: AttemptRecord) -> R.TargetMatch | None:
    res = obs.result
    det, names = res.detections, list(res.class_names)
    k = int(res.target)
    label = int(np.asarray(det["labels"]).reshape(-1)[k])
    name = names[label] if 0 <= label < len(names) else str(label)
    box = np.asarray(det["boxes"], dtype=np.float64).reshape(-1, 5)[k]
    rec.target = {"index": k, "box": box.round(3).tolist(), "score": float(np.asarray(det["scores"]).reshape(-1)[k]), "label": label, "name": name}
    if ctx.referee is None:
        return None
    match = R.match_target(box, obs.truth, ctx.cfg.match_iou)
    correct = None if match.body is not None and match.top_layer is None else R.detection_correct(match, name, ctx.cfg.detection_iou)
    rec.truth = {**match.to_json(), "detection_correct": correct}
    return match


def _release(ctx: _Ctx, obs: _Observation, T_grasp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The place move's targets: ``(centred, plain)``. ``plain`` is the place pose itself (the nearer twin);
    ``centred`` puts the held object's centre over the place point (:func:`~stackgrasp.loop.motion.release_pose`),
    or is ``plain`` without ``LoopConfig.place_object_centre`` or a target box, or when the arm's safety gate
    (its ``limits.contains``, when it has one) would refuse it or the carry above it."""
    refs = (ctx.arm.pose(), ctx.observation_pose)
    plain = nearest_twin(ctx.place_pose, *refs)[0]
    box = obs.result.target_box if ctx.cfg.place_object_centre else None
    if box is None:
        return plain, plain
    T_obj = object_frame(T_grasp, obs.T_base_cam, box, obs.frame.intrinsics)
    T, _ = release_pose(ctx.place_pose, T_grasp, T_obj, ctx.cfg.max_place_offset, *refs)
    contains = getattr(getattr(ctx.arm, "limits", None), "contains", None)
    above = lift_pose(T, max(0.0, ctx.cfg.carry_height - T[2, 3]))  # where the carry arrives over it
    if callable(contains) and not (contains(T) and contains(above)):
        return plain, plain
    return T, plain


def _carry_centred(ctx: _Ctx, start: np.ndarray, place: np.ndarray, rec: AttemptRecord) -> str | None:
    """The carry from ``start`` to a centred release; stops at the first move the safety gate refuses and returns
    why (``None``: all sent)."""
    moves = [*carry_waypoints(start, place, ctx.cfg.carry_height), place]
    for k, T in enumerate(moves):
        name = "place" if k == len(moves) - 1 else f"carry_{k}"
        try:
            rec.moves[name] = ctx.move(T, holding=True)
        except LimitError as err:
            rec.moves[name] = False
            return f"{name}: {err}"
    return None


def _execute(ctx: _Ctx, obs: _Observation, grasp: Any, rec: AttemptRecord) -> tuple[Sequence[Any] | None, bool]:
    """The pick's motions; returns (states after the lift or None, holding after closing)."""
    cfg = ctx.cfg
    T_grasp, rec.grasp["half_turned"] = nearest_twin(grasp.T_base_grasp, ctx.arm.pose())
    poses = pick_poses(T_grasp, ctx.place_pose, cfg.pre_grasp_height, cfg.lift_height)
    moves, grip = rec.moves, rec.gripper
    ctx.phase("approach")
    if not ctx.pick_move(poses.pre_grasp, rec, "pre_grasp"):
        ctx.retreat(moves)
        return None, False
    grip["opened_m"] = float(ctx.gripper.open(min(ctx.gripper.stroke, float(grasp.opening_m))))
    ctx.phase("descend")
    reached = True
    if cfg.slow_distance < cfg.pre_grasp_height:  # fast down to slow_distance before the grasp pose
        reached = ctx.pick_move(pre_grasp_pose(poses.grasp, cfg.slow_distance), rec, "near_grasp")
        if rec.refused:
            ctx.retreat(moves)
            return None, False
    if reached and not ctx.pick_move(poses.grasp, rec, "grasp", slow=True) and rec.refused:
        ctx.retreat(moves)
        return None, False
    ctx.phase("close")
    grip["closed_m"] = float(ctx.gripper.close(cfg.close_force))
    holding_close = ctx.holding(grip, "after_close")
    ctx.phase("lift")
    lift = poses.lift.copy()  # lift_height above the grasp, or up to the carry height when that is higher
    lift[2, 3] = max(lift[2, 3], cfg.carry_height)
    if cfg.slow_distance < lift[2, 3] - poses.grasp[2, 3]:  # slowly off the support, then fast
        start = poses.grasp.copy()  # the grasp's orientation, from where the descent ended
        start[:3, 3] = ctx.arm.pose()[:3, 3] + [0.0, 0.0, cfg.slow_distance]
        ctx.pick_move(start, rec, "lift_start", slow=True)
        ctx.pick_move(lift, rec, "lift", holding=True)
    else:
        ctx.pick_move(lift, rec, "lift", slow=True)
    lifted = list(ctx.referee.object_states()) if ctx.referee is not None else None
    if ctx.holding(grip, "after_lift"):
        ctx.phase("carry")
        place, plain = _release(ctx, obs, poses.grasp)
        refused = _carry_centred(ctx, lift, place, rec) if place is not plain else None
        if place is plain or refused is not None:  # the place pose itself (refused moves skipped)
            start = lift if refused is None else ctx.arm.pose()  # from where the centred carry stopped
            if refused is not None:
                rec.grasp["place_refused"] = refused
            place = plain
            for k, T in enumerate(carry_waypoints(start, place, cfg.carry_height)):
                ctx.pick_move(T, rec, f"carry_{k}", holding=True)
            ctx.pick_move(place, rec, "place", holding=True)
        rec.grasp["place_centred"] = place is not plain
        rec.grasp["place_offset_m"] = round(float(np.linalg.norm((place[:3, 3] - ctx.place_pose[:3, 3])[:2])), 4)
        ctx.holding(grip, "at_place")
    ctx.phase("release")
    grip["released_m"] = float(ctx.gripper.open(grip["opened_m"]))  # as wide as it came: the object is free
    ctx.retreat(moves)
    return lifted, holding_close


def _sensor_outcome(rec: AttemptRecord) -> tuple[str, str]:
    g = rec.gripper
    if not g.get("holding_after_close"):
        return "missed", "the gripper closed on nothing (object sensor)"
    if not g.get("holding_after_lift"):
        return "slipped", "held after closing, lost while lifting (object sensor)"
    if not g.get("holding_at_place"):
        return "slipped", "dropped on the way to the bin (object sensor)"
    return "success", "carried to the bin (object sensor; no referee)"


def _referee_verdict(ctx: _Ctx, rec: AttemptRecord, obs: _Observation, target: int | None, lifted, holding_close: bool, executed: bool) -> None:
    ref = ctx.referee
    assert ref is not None
    settle = getattr(ref, "settle", None)
    if callable(settle):  # a released or pushed object comes to rest before it is judged
        ctx.phase("settle")
        settle()
    after = list(ref.object_states())
    verdict = R.judge_attempt(target, obs.before, lifted, after, holding_close, already_placed=ctx.placed)
    ctx.placed.update(verdict.placed)
    if executed:
        rec.outcome, rec.cause = verdict.outcome, verdict.cause
    rec.placed = _bodies_json(verdict.placed, verdict.names)
    rec.knocked_out = _bodies_json(verdict.knocked_out, verdict.names)
    rec.held_at_lift = _bodies_json(verdict.held_at_lift, verdict.names)
    rec.objects_after = R.count_in_workspace(after)
    touches = {k: sorted(int(b) for b in v) for k, v in ref.touches().items()}
    by_phase = R.erroneous_touches(touches, target)
    wrong = sorted({b for bodies in by_phase.values() for b in bodies})
    rec.touches = touches
    rec.erroneous_touches = {"count": len(wrong), "objects": _bodies_json(wrong, verdict.names), "by_phase": by_phase}


def repeats_failed(T_base_grasp: np.ndarray, failed: Sequence[np.ndarray], radius: float, angle_deg: float) -> bool:
    """Whether a grasp ``(4, 4)`` repeats one of ``failed``: TCPs within ``radius`` metres and closing
    directions (grasp y, in the base frame) within ``angle_deg`` degrees, modulo half a turn."""
    T = np.asarray(T_base_grasp, dtype=np.float64)
    cos_min = np.cos(np.radians(angle_deg))
    for F in failed:
        if np.linalg.norm(T[:3, 3] - F[:3, 3]) <= radius and abs(float(T[:3, 1] @ F[:3, 1])) >= cos_min - 1e-12:
            return True
    return False


def choose_grasp(grasps: Sequence[Any], rank: int, failed: Sequence[np.ndarray], radius: float, angle_deg: float) -> tuple[int, int]:
    """``(index, skipped)``: the first of ``grasps`` from ``rank`` on (the last when fewer) that repeats none of
    ``failed`` (:func:`repeats_failed`), and how many it passed over; when all repeat one, the one at ``rank``."""
    start = min(rank, len(grasps) - 1)
    for k in range(start, len(grasps)):
        if not repeats_failed(grasps[k].T_base_grasp, failed, radius, angle_deg):
            return k, k - start
    return start, len(grasps) - start


def _step(ctx: _Ctx, index: int, attempt: int) -> AttemptRecord:
    """One observation and (when something is detected) one attempt; the row without ``stop``."""
    t_step = time.perf_counter()
    ctx.motion_s = 0.0
    rec = AttemptRecord(index=index, attempt=None, outcome="nothing_detected", cause="no top object detected")
    obs = _observe(ctx, rec.moves, index)
    res = obs.result
    rec.T_base_cam = _pose_json(obs.T_base_cam)
    rec.detections = res.to_dict()["detections"]
    rec.n_grasps = len(res.grasps)
    if ctx.log is not None and ctx.cfg.save_frames:
        rec.frame = ctx.log.save_frame(index, obs.frame.rgb, obs.frame.depth)
    if ctx.referee is not None:
        rec.objects_before = R.count_in_workspace(obs.before)
    if res.target is None:
        if ctx.referee is not None and rec.objects_before == 0:
            rec.outcome, rec.cause = "cleared", "no top object detected and none left in the workspace"
        elif ctx.referee is not None:
            rec.cause = f"no top object detected, {rec.objects_before} object(s) left in the workspace"
        rec.timings_ms = {"capture": round(obs.capture_ms, 3), "perception": _timings_json(res.timings_ms)}
        return rec
    rec.attempt = attempt
    match = _describe_target(ctx, obs, rec)
    target = match.body if match is not None else None
    if ctx.referee is not None:
        ctx.referee.reset_touches()
    lifted, holding_close, executed = None, False, False
    if not res.grasps:
        rec.outcome, rec.cause = "no_grasp", f"no grasp on the target {rec.target['name']}"
    else:
        failed = ctx.failed if ctx.cfg.avoid_failed_grasps else []
        rank, skipped = choose_grasp(res.grasps, ctx.cfg.grasp_rank, failed, ctx.cfg.failed_grasp_radius,
                                     ctx.cfg.failed_grasp_angle_deg)
        grasp = res.grasps[rank]
        rec.grasp = {**_grasp_json(grasp, rank), "skipped_repeats": skipped}
        lifted, holding_close = _execute(ctx, obs, grasp, rec)
        executed = "closed_m" in rec.gripper
        if not executed:
            why = f"refused by the safety gate ({rec.refused})" if rec.refused else "the pre-grasp pose could not be reached"
            rec.outcome, rec.cause = "blocked", why
        else:
            rec.outcome, rec.cause = _sensor_outcome(rec)
    if ctx.referee is not None:
        _referee_verdict(ctx, rec, obs, target, lifted, holding_close, executed)
    if rec.outcome == "success":
        ctx.failed.clear()
        ctx.failed_boxes.clear()
    else:
        if rec.grasp is not None:
            ctx.failed.append(np.asarray(grasp.T_base_grasp, dtype=np.float64))
        ctx.failed_boxes.append(np.asarray(rec.target["box"], dtype=np.float64))
    rec.timings_ms = {
        "capture": round(obs.capture_ms, 3),
        "perception": _timings_json(res.timings_ms),
        "motion": round(ctx.motion_s * 1e3, 3),
        "step": round((time.perf_counter() - t_step) * 1e3, 3),
    }
    return rec


def _overlay(ctx: _Ctx, rec: AttemptRecord, obs_rgb: np.ndarray) -> None:
    from stackgrasp.loop.report import annotate_step

    rec.frame["overlay"] = ctx.log.save_image(f"frames/{rec.index:03d}_overlay.png", annotate_step(obs_rgb, rec))


def run_loop(
    camera: Camera,
    arm: Arm,
    gripper: Gripper,
    perceive: Perception,
    *,
    T_hand_eye: np.ndarray,
    observation_pose: np.ndarray,
    place_pose: np.ndarray,
    config: LoopConfig | None = None,
    referee: R.Referee | None = None,
    run_dir: str | PathLike[str] | None = None,
    run_info: Mapping[str, Any] | None = None,
    n_objects: int | None = None,
    on_step: Callable[[AttemptRecord], None] | None = None,
    overwrite: bool = False,
) -> LoopResult:
    """Clear a pile (module docstring); every step is logged to ``run_dir`` when given.

    Args:
        T_hand_eye: ``(4, 4)`` camera pose in the hand frame.
        observation_pose, place_pose: ``(4, 4)`` ``T_base_hand`` targets.
        referee: the simulator's truth (the simulated cell); ``None`` on a real cell.
        run_info: extra entries for ``config.json`` (models, cell, seed ...).
        n_objects: objects in the pile, for the declutter rate; with a referee, counted at
            the first capture when not given.
        on_step: called with each row once it is logged (progress lines).
        overwrite: replace a run already in ``run_dir``.
    """
    cfg = config or LoopConfig()
    ctx = _Ctx(
        camera, arm, gripper, perceive, check_rigid(T_hand_eye, "T_hand_eye"), check_rigid(observation_pose, "observation_pose"),
        check_rigid(place_pose, "place_pose"), cfg, referee, RunLog(run_dir, overwrite) if run_dir is not None else None,
    )
    if n_objects is None and referee is not None:
        n_objects = R.count_in_workspace(referee.object_states())
    if ctx.log is not None:
        ctx.log.write_config({"loop": cfg.to_json(), "n_objects": n_objects, "refereed": referee is not None,
                              "T_hand_eye": _pose_json(ctx.T_hand_eye), **dict(run_info or {})})
    rows: list[AttemptRecord] = []
    attempts = failures = 0
    while True:
        ctx.last_rgb = None
        try:
            rec = _step(ctx, len(rows), attempts)
        except RobotError as err:
            rec = AttemptRecord(index=len(rows), attempt=attempts, outcome="robot_error", cause=str(err).splitlines()[0] if str(err) else type(err).__name__)
            rec.stop = "robot_error"
        if rec.stop is None:
            if rec.attempt is None:
                rec.stop = rec.outcome  # "cleared" or "nothing_detected"
            else:
                attempts += 1
                failures = 0 if rec.outcome == "success" else failures + 1
                if attempts >= cfg.max_attempts:
                    rec.stop = "attempt_limit"
                elif failures >= cfg.max_consecutive_failures:
                    rec.stop = "failure_limit"
        if ctx.log is not None:
            if cfg.save_overlays and ctx.last_rgb is not None and rec.detections:
                _overlay(ctx, rec, ctx.last_rgb)
            ctx.log.append(rec)
        rows.append(rec)
        if on_step is not None:
            on_step(rec)
        if rec.stop is not None:
            break
    summary = summarize(rows, n_objects, referee is not None)
    if ctx.log is not None:
        ctx.log.write_summary(summary)
    return LoopResult(rows, summary, str(ctx.log.dir) if ctx.log is not None else None)


def run_cell(cell: Any, perceive: Perception, config: LoopConfig | None = None, **kwargs: Any) -> LoopResult:
    """:func:`run_loop` on a cell object that carries ``camera``, ``arm``, ``gripper``, ``T_hand_eye``,
    ``observation_pose`` and ``place_pose``; the cell is the referee when it implements the protocol
    (pass ``referee=None`` explicitly to judge by the gripper sensor only)."""
    kwargs.setdefault("referee", cell if isinstance(cell, R.Referee) else None)
    return run_loop(
        cell.camera, cell.arm, cell.gripper, perceive, T_hand_eye=cell.T_hand_eye, observation_pose=cell.observation_pose,
        place_pose=cell.place_pose, config=config, **kwargs,
    )
