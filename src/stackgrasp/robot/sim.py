"""The simulated cell: a pile on a table, a bin beside it, an arm carrying a 2F-85-like gripper and an eye-in-hand D415.

DESIGN.md section 8, issue 13 item 3. Everything runs in the :class:`~stackgrasp.simulation.scene.PileWorld`'s
PyBullet client:

* **Arm** (:class:`SimArm`): the floating gripper of :mod:`stackgrasp.simulation.gripper`; its
  palm follows a force-limited fixed constraint (250 N), so it stops when it hits something.
  A ``move_to`` streams one set-point per physics step along a straight Cartesian line with
  slerped orientation and a trapezoidal speed profile (:mod:`stackgrasp.robot.motion`). It is
  stopped short (returns False) as soon as the constraint pushes harder than ``stop_force``
  or ``stop_torque`` (contact; UR's protective stop), and reports the
  target reached (True) when, after the last set-point and a wait until the tool has arrived
  (within 1 mm and 0.2 deg, palm slower than 1 cm/s; at most ``settle_steps``), the tool is
  within ``reach_tolerance`` and ``angle_tolerance_deg`` of it. A *transfer through free space*
  is not stepped (``SimCellConfig.kinematic_transfers``): when the box swept by the gripper
  along the move (its links' boxes at poses 1 cm / 5 deg apart, grown by the gap between them
  and a 3 cm margin) overlaps no other body's box, nothing can touch the gripper on the way, so
  the tool is put at the target at rest directly (:meth:`SimArm.move_to`); the rest of the world
  does not advance meanwhile (objects at rest stay at rest; the referee lets the world settle
  before judging). The moves that matter (the descent onto the pile, the lift and carry with an
  object, anything near a body) are always stepped. The tool frame is the package's (z = approach, y =
  closing direction, origin = TCP between the fingertips); :attr:`SimGripper.T_body_tool`
  maps it to the palm's own frame (approach along -z).
* **Gripper** (:class:`SimParallelGripper`): the two prismatic fingers. ``open(width)`` drives
  them apart until the opening is within 1 mm of ``width`` (or stops changing); ``close(force)`` drives
  them shut with ``force`` newtons per jaw (2F-85: 20..235 N) until the opening stops changing;
  ``holding()`` is the 2F-85's object-detected bit: the last command was a close, the opening
  is not changing and the jaws stopped more than ``holding_min_width`` apart. Nothing is glued: a held object is carried
  by the fingers' friction only (real masses, the 85 mm stroke).
* **Camera** (:class:`SimEyeInHandCamera`): renders with :class:`~stackgrasp.simulation.camera.SimCamera`
  from ``T_world_cam = arm.pose() @ T_hand_eye`` at capture time (D415-like 416x416
  intrinsics, the training data's renderer). The gripper is *hidden for the render*: its body
  is moved far away, the frame rendered and its base pose, velocities and finger joint
  states written back bit for bit before anything is stepped (the arm is still while a
  ``capture`` runs, since ``move_to`` blocks), so the image never shows the gripper, whatever
  the pose, and the physics is not disturbed. Light jitter and depth noise follow the
  :class:`~stackgrasp.simulation.dataset.RenderConfig` switches, drawn from the cell's seed.
* **Safety gate**: the cell's :attr:`SimCell.arm` is a :class:`~stackgrasp.robot.limits.LimitedArm`
  around the :class:`SimArm`.
* **Ground truth** for the referee and the benchmark (never for the learned perception):
  :meth:`SimCell.object_states`, :meth:`SimCell.frame_truth` (the labels of the last capture),
  touch recording in every physics step the cell takes (gripper links against object bodies,
  under the current phase name) and :meth:`SimCell.validated_grasps` (grasps tried by the
  simulated gripper, :func:`stackgrasp.simulation.grasps.label_grasps`). Cheaper views for the
  referee: :meth:`SimCell.frame_boxes` (the visible boxes of the last capture, without the
  alone renders of the top-layer test) and :meth:`SimCell.settle` (step until the objects rest).
* **A pile at rest sleeps** (``SimCellConfig.sleeping``): the objects use Bullet's
  deactivation: a body below its sleeping speeds for 2 s, or any body once :meth:`SimCell.settle`
  (and the cell's creation) finds the whole world at rest, sleeps and costs the solver nothing;
  contact with an awake body (the gripper, a falling object) wakes it and everything it
  touches. Only the creep of a pile that is already at rest is lost (sub-millimetre drift of
  the solver); a step of an untouched pile costs ~50 times less. An object the gripper disturbed
  and that came to rest again naps sooner (``SimCellConfig.nap_time``: at rest in every look for
  0.1 s), so the pile left behind sleeps while an object is carried away; one whose simulation
  island holds an awake body (the gripper, an object held or falling) is woken by Bullet in the
  same step. Three bench trials of 6, 7 and 8 objects took 16 % less CPU time (22.6 s, not 27.0).
* **Settled objects leave**: right before each capture, objects at rest in the bin or on the
  floor are removed from the physics world (``SimCellConfig.remove_settled``); they can no
  longer matter, yet resting bodies in contact cost solver time in every step.
  :meth:`SimCell.object_states` keeps reporting them as they were when they left (in the bin:
  placed). Nothing about the objects still in play changes: the solver settings (150
  iterations), the gripper and a held object's physics are the same.

The observation pose puts the camera exactly where the training data's camera was
(``top_down_pose(camera_height)``): ``T_base_hand = top_down_pose(h) @ inv(T_hand_eye)``, so
image x runs along world +x and image y along world -y.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from stackgrasp.errors import StackgraspError
from stackgrasp.robot.interfaces import Arm, Camera, CameraFrame, Gripper, RobotError
from stackgrasp.robot.limits import LimitedArm, MotionLimits
from stackgrasp.robot.motion import as_rigid_pose, pose_error, slerp, trapezoid_profile
from stackgrasp.simulation.bullet import import_pybullet
from stackgrasp.simulation.camera import CameraIntrinsics, LightSettings, SimCamera, add_depth_noise, top_down_pose
from stackgrasp.simulation.dataset import RenderConfig
from stackgrasp.simulation.grasps import GraspConfig, GraspLabel, label_grasps, sample_grasp_candidates
from stackgrasp.simulation.gripper import GripperConfig, SimGripper
from stackgrasp.simulation.labels import ObjectLabel, label_objects
from stackgrasp.simulation.meshes import matrix_to_quaternion, quaternion_to_matrix, rpy_to_matrix
from stackgrasp.simulation.objects import CATALOGUE
from stackgrasp.simulation.scene import PileWorld, SceneConfig, SceneObject, make_scene

__all__ = [
    "ArmTracking",
    "BinConfig",
    "HandEyeMount",
    "MotionConfig",
    "ObjectState",
    "SimArm",
    "SimCapture",
    "SimCell",
    "SimCellConfig",
    "SimEyeInHandCamera",
    "SimParallelGripper",
    "VisibleObject",
]

_HIDE_AT = (0.0, -20.0, 20.0)
"""Where the gripper waits while a frame is rendered (far outside every view)."""
_PARK_AT = (-20.0, 0.0, 20.0)
"""Where the cell's gripper waits while validated grasps are tried (away from the trial gripper)."""
_AT_REST = 0.005  # m/s: jaws whose opening changes slower than this have stopped
_AT_TARGET = 0.001  # m: an opening this close to the commanded one has reached it
_OFF_TABLE_Z = -0.3  # m: an object whose centre rests this far below the table top lies on the floor (0.75 m down)


# --------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class HandEyeMount:
    """Where the eye-in-hand camera sits: ``T_hand_eye = Trans(offset) @ Rot(rpy_to_matrix((tilt, 0, yaw)))``.

    The default is a wrist-mounted D415: 11.5 cm behind the TCP (towards the flange), 6.5 cm
    to the side, its image turned 35 deg about the approach axis and tilted 6 deg about its own
    x axis. Angles in degrees, offsets in metres (hand frame).
    """

    yaw_deg: float = 35.0
    tilt_deg: float = 6.0
    offset: tuple[float, float, float] = (0.065, 0.0, -0.115)

    @property
    def T_hand_eye(self) -> np.ndarray:
        """The camera's optical frame in the hand (tool) frame, ``(4, 4)``."""
        T = np.eye(4)
        T[:3, :3] = rpy_to_matrix((math.radians(self.tilt_deg), 0.0, math.radians(self.yaw_deg)))
        T[:3, 3] = self.offset
        return T


@dataclass(frozen=True)
class ArmTracking:
    """How the simulated arm decides it reached, or was stopped.

    Attributes:
        reach_tolerance, angle_tolerance_deg: largest final position (m) / orientation (deg)
            error of a move that counts as reached.
        stop_force, stop_torque: a move stops (protective stop, like UR's force limit) as soon
            as the palm's constraint pushes harder than this (N / N m): something blocks it. In
            free motion it carries the gripper's weight and inertia (~10-20 N with an object,
            ~0.03 N m); blocked, it saturates at the gripper's ``move_force`` (250 N). Pushing
            a light object aside takes less, so the move goes on (an erroneous touch).
        rotation_radius: metres of path per radian of rotation (see :mod:`stackgrasp.robot.motion`):
            a pure rotation turns at ``speed / rotation_radius`` rad/s at most.
        settle_steps: most physics steps after the last set-point before the final check (and
            the steps a protective stop waits).
        settle_tolerance, settle_angle_deg, settle_speed: the wait after the last set-point ends
            early, after the first step in which the tool is within ``settle_tolerance`` metres
            and ``settle_angle_deg`` of the target and its palm moves slower than
            ``settle_speed`` m/s (it has arrived; waiting longer changes nothing but time).
    """

    reach_tolerance: float = 0.005
    angle_tolerance_deg: float = 2.0
    stop_force: float = 150.0
    stop_torque: float = 10.0
    rotation_radius: float = 0.25
    settle_steps: int = 12
    settle_tolerance: float = 0.001
    settle_angle_deg: float = 0.2
    settle_speed: float = 0.01


@dataclass(frozen=True)
class MotionConfig:
    """Speeds (m/s), accelerations (m/s^2) and heights (m) of the pick-and-place cycle, for the loop.

    The cell's real limits (UR5-like, :class:`~stackgrasp.robot.limits.MotionLimits`: 1 m/s,
    3 m/s^2) for free-space transfers; only the last ``slow_distance`` of the descent onto the
    grasp and the first ``slow_distance`` of the lift run at the slow approach speed and
    acceleration (0.1 m/s, 0.5 m/s^2: where the fingers meet the pile and lift the object off
    it, as gently as the whole descent and lift used to be).

    Attributes:
        speed, acceleration: empty transfers (observation pose, pre-grasp, the first part of the
            descent, retreat); ``speed`` also for the rest of the lift, the carry and the place move.
        approach_speed, approach_acceleration: the last ``slow_distance`` of the descent along
            the approach, and the first ``slow_distance`` of the lift.
        carry_acceleration: the moves with what the gripper closed on (the rest of the lift, the
            carry to the place pose), at ``speed``: a held object is not shaken harder than by the
            1.5 m/s^2 every transfer used before.
        slow_distance: how much of the descent (its end) and of the lift (its start) is slow.
        pre_grasp_height: the pre-grasp pose is this far back from the grasp along its approach axis.
        lift_height: straight up after closing, before the transfer (the loop lifts at least to ``carry_height``).
        carry_height: lowest TCP height (world z) of the transfer to the bin, and of the retreat
            before it heads back to the observation pose: 7 cm above the bin's 8 cm rim (the place
            pose, 0.20 m, is higher still, so the transfer rises towards the bin).
        release_wait: the most simulated time (s) the referee waits for the objects to come to
            rest after an attempt (:meth:`SimCell.settle`).
    """

    speed: float = 1.0
    acceleration: float = 3.0
    approach_speed: float = 0.1
    approach_acceleration: float = 0.5
    carry_acceleration: float = 1.5
    slow_distance: float = 0.03
    pre_grasp_height: float = 0.08
    lift_height: float = 0.10
    carry_height: float = 0.15
    release_wait: float = 1.0


@dataclass(frozen=True)
class BinConfig:
    """The bin: an open static box standing on the table beside the workspace, outside the camera's view.

    ``centre`` (x, y) metres; ``inner_size`` (x, y) inside dimensions; walls ``wall_height``
    above the table and ``wall_thickness`` thick; a floor plate ``floor_thickness`` thick. The
    default, 0.34 x 0.26 m inside, holds the catalogue's longest object (the kitchen knife,
    0.263 m) lying along x with room to spare; its walls start at x = 0.32 m: beyond what the
    observation camera sees at the table (+-0.234 m) by more than the palm's reach (0.068 m from
    the TCP, 0.13 x 0.04 m), so no top-down grasp on anything in view brings the gripper against a
    wall (with the walls at 0.24 m, 58 of 129 grasps beyond x = 0.15 m in three Table 5 runs were
    stopped on their descent). An object is in the bin when its
    centre lies inside the inner footprint and its lowest point at least ``inside_depth`` below
    the rim: resting inside, standing or lying, and not bridging the walls.
    """

    centre: tuple[float, float] = (0.50, 0.0)
    inner_size: tuple[float, float] = (0.34, 0.26)
    wall_height: float = 0.08
    wall_thickness: float = 0.01
    floor_thickness: float = 0.005
    place_clearance: float = 0.12
    """TCP height above the rim at :attr:`SimCell.place_pose`."""
    inside_depth: float = 0.02
    """How far below the rim (m) an object's lowest point must be to count as in the bin."""

    def __post_init__(self) -> None:
        def number(v: object, name: str) -> float:
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(float(v)):
                raise StackgraspError(f"BinConfig.{name}: expected a finite number (metres), got {v!r}")
            return float(v)

        for name in ("centre", "inner_size"):
            v = getattr(self, name)
            if not isinstance(v, (tuple, list)) or len(v) != 2:
                raise StackgraspError(f"BinConfig.{name}: expected (x, y) metres, got {v!r}")
            for c in v:
                number(c, name)
        if not min(self.inner_size) > 0:
            raise StackgraspError(f"BinConfig.inner_size: both sides must be > 0 m, got {tuple(self.inner_size)}")
        for name in ("wall_height", "wall_thickness"):
            if not number(getattr(self, name), name) > 0:
                raise StackgraspError(f"BinConfig.{name}: must be > 0 m, got {getattr(self, name)}")
        for name in ("floor_thickness", "place_clearance", "inside_depth"):
            if not number(getattr(self, name), name) >= 0:
                raise StackgraspError(f"BinConfig.{name}: must be >= 0 m, got {getattr(self, name)}")
        if not self.floor_thickness < self.wall_height:
            raise StackgraspError(f"BinConfig.floor_thickness ({self.floor_thickness} m) must be below wall_height ({self.wall_height} m)")
        if not self.inside_depth <= self.wall_height - self.floor_thickness:
            raise StackgraspError(f"BinConfig.inside_depth ({self.inside_depth} m) must be at most the bin's depth inside, "
                                  f"wall_height - floor_thickness = {self.wall_height - self.floor_thickness:.3f} m")


@dataclass(frozen=True)
class SimCellConfig:
    """Everything about a simulated cell except the pile.

    Attributes:
        scene: pile generation and physics (``time_step``, solver iterations, workspace).
        render: the camera: image size, the observation height (``camera_height``: the
            training data's 0.60 m), light jitter and depth noise, labelling thresholds.
        gripper: the 2F-85-like gripper's geometry, forces and default grip force.
        motion: speeds and heights the loop uses.
        limits: the safety gate of :attr:`SimCell.arm`.
        tracking: reach / protective-stop tolerances of the arm.
        hand_eye: the camera mount (``T_hand_eye``).
        bin: the bin.
        oracle_grasps: how :meth:`SimCell.validated_grasps` samples and tries grasps (its
            ``gripper`` is replaced by ``gripper`` above). Default: tried in the pile
            (``alone=False``), so grasps whose fingers hit neighbours fail.
        holding_min_width: the gripper reports an object when its fingers stop wider than this (m).
        max_grip_force: highest ``close`` force accepted (N; 2F-85: 235).
        remove_settled: before each capture, objects at rest in the bin or on the floor (knocked
            off the table) leave the physics world (:meth:`SimCell.object_states` keeps reporting
            them as they were then): they can never matter again, and resting bodies in contact
            cost solver time in every step.
        kinematic_transfers: moves whose swept box is clear of every other body are made
            without stepping the physics (module docstring: the same outcome, a fraction of the
            time; ``False`` steps every move).
        sleeping: the objects may sleep (module docstring: Bullet's deactivation; a pile at
            rest costs almost nothing per step until something touches it).
        nap_time: with ``sleeping``, an object found at rest (the scene's ``rest_speed``) in every
            look for this many seconds (a look every 6 steps) is put to sleep, instead of after
            Bullet's own 2 s below its far looser speeds (``None``: Bullet's rule only). A pile the
            gripper has left then costs nothing while the loop carries an object away; what
            touches anything awake is woken at once (module docstring).
    """

    scene: SceneConfig = field(default_factory=SceneConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    limits: MotionLimits = field(default_factory=MotionLimits)
    tracking: ArmTracking = field(default_factory=ArmTracking)
    hand_eye: HandEyeMount = field(default_factory=HandEyeMount)
    bin: BinConfig = field(default_factory=BinConfig)
    oracle_grasps: GraspConfig = field(default_factory=lambda: GraspConfig(alone=False))
    holding_min_width: float = 0.002
    max_grip_force: float = 235.0
    remove_settled: bool = True
    kinematic_transfers: bool = True
    sleeping: bool = True
    nap_time: float | None = 0.1

    def __post_init__(self) -> None:
        if self.nap_time is not None and not (isinstance(self.nap_time, (int, float)) and math.isfinite(self.nap_time) and self.nap_time > 0):
            raise StackgraspError(f"SimCellConfig.nap_time: seconds > 0 or None, got {self.nap_time!r}")


@dataclass(frozen=True)
class ObjectState:
    """Ground truth of one object (referee only).

    ``position`` ``(3,)`` world metres of the object frame (its centre of mass);
    ``in_workspace``: :meth:`PileWorld.in_workspace`; ``in_bin``: its centre inside the bin's
    inner footprint and its lowest point ``BinConfig.inside_depth`` below the rim; ``held``: touched by both fingers and resting on
    nothing (no support contact with the table, the bin or another object).
    """

    body: int
    instance_id: int
    name: str
    category: str
    position: np.ndarray
    in_workspace: bool
    in_bin: bool
    held: bool


@dataclass(frozen=True)
class VisibleObject:
    """An object as the last capture shows it, without the top-layer test (referee only; :meth:`SimCell.frame_boxes`).

    ``rbox`` ``(5,)`` px: the minimum-area rectangle of its visible mask, exactly as
    :class:`~stackgrasp.simulation.labels.ObjectLabel` has it (``None`` under
    ``min_label_pixels``); ``top_layer`` is ``None``: unknown (it needs the alone renders of
    :meth:`SimCell.frame_truth`).
    """

    body: int
    name: str
    category: str
    visible_pixels: int
    rbox: np.ndarray | None
    top_layer: bool | None = None


@dataclass(frozen=True)
class SimCapture:
    """What the simulator knows about the last frame (ground truth; the loop sees only ``frame``).

    ``seg`` ``(H, W)`` int32 body ids (-1 = none); ``clean_depth`` ``(H, W)`` float32 metres
    before noise; ``T_base_cam`` the optical frame's pose at capture; ``camera`` the render
    camera at that pose; ``step`` the cell's physics-step count at capture; ``index`` the
    capture's number in this cell (0-based).
    """

    frame: CameraFrame
    seg: np.ndarray
    clean_depth: np.ndarray
    T_base_cam: np.ndarray
    camera: SimCamera
    step: int
    index: int


# --------------------------------------------------------------------------------------
# the one way time advances


class _CellPhysics:
    """Steps the cell's world and records, after every step, which objects any gripper link touches (per phase)."""

    NAP_CHECK_STEPS = 6
    """Steps between two looks at the objects' speeds for naps."""

    def __init__(self, world: PileWorld, gripper: SimGripper, nap_time: float | None = None) -> None:
        self.world = world
        self.gripper = gripper
        self.objects = frozenset(o.body for o in world.objects)
        self.phase = "idle"
        self.touches: dict[str, set[int]] = {self.phase: set()}
        self.steps = 0
        self.nap_checks = None if nap_time is None else max(1, int(math.ceil(nap_time / (self.dt * self.NAP_CHECK_STEPS))))
        self._calm: dict[int, int] = {}  # body -> consecutive checks found at rest

    @property
    def client(self) -> int:
        return self.world.client

    @property
    def dt(self) -> float:
        return self.world.config.time_step

    def step(self, n: int = 1) -> None:
        pb = import_pybullet()

        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)
            self.steps += 1
            for c in pb.getContactPoints(bodyA=self.gripper.body, physicsClientId=self.client):
                if c[2] in self.objects:
                    self.touches[self.phase].add(c[2])
            if self.nap_checks is not None and self.steps % self.NAP_CHECK_STEPS == 0:
                self._nap()

    def _nap(self) -> None:
        """Put to sleep each object found at rest (the scene's rest speeds) in ``nap_checks`` looks in a row
        (SimCellConfig.nap_time). Bullet wakes it again at once when its island holds an awake body."""
        pb = import_pybullet()

        calm = {}
        for o in self.world.objects:
            if self.world.resting(o.body):
                calm[o.body] = k = self._calm.get(o.body, 0) + 1
                if k == self.nap_checks:
                    pb.changeDynamics(o.body, -1, activationState=pb.ACTIVATION_STATE_SLEEP, physicsClientId=self.client)
                    calm[o.body] = 0
        self._calm = calm

    def set_phase(self, name: str) -> None:
        self.phase = str(name)
        self.touches.setdefault(self.phase, set())

    def reset_touches(self) -> None:
        self.touches = {self.phase: set()}


class _HiddenGripper:
    """Context: the gripper body is moved far away and then written back exactly (no step in between)."""

    def __init__(self, gripper: SimGripper, where: tuple[float, float, float] = _HIDE_AT) -> None:
        self.gripper = gripper
        self.where = where

    def __enter__(self) -> "_HiddenGripper":
        pb = import_pybullet()

        g = self.gripper
        self._pose = pb.getBasePositionAndOrientation(g.body, physicsClientId=g.client)
        self._vel = pb.getBaseVelocity(g.body, physicsClientId=g.client)
        self._joints = [pb.getJointState(g.body, j, physicsClientId=g.client)[:2] for j in (0, 1)]
        pb.resetBasePositionAndOrientation(g.body, list(self.where), self._pose[1], physicsClientId=g.client)
        return self

    def __exit__(self, *exc: object) -> None:
        pb = import_pybullet()

        g = self.gripper
        pb.resetBasePositionAndOrientation(g.body, self._pose[0], self._pose[1], physicsClientId=g.client)
        pb.resetBaseVelocity(g.body, self._vel[0], self._vel[1], physicsClientId=g.client)
        for j, (q, qd) in zip((0, 1), self._joints):
            pb.resetJointState(g.body, j, q, qd, physicsClientId=g.client)


# --------------------------------------------------------------------------------------
# devices


def _number(v: object, name: str) -> float:
    try:
        return float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise RobotError(f"{name}: expected a number, got {v!r}") from None


class SimArm(Arm):
    """The floating gripper as an arm: Cartesian moves of the tool frame (see the module docstring).

    No limits are checked here beyond a rigid target and positive speed and acceleration;
    wrap it in a :class:`~stackgrasp.robot.limits.LimitedArm` (the cell does).
    """

    FREE_MARGIN = 0.03
    """Metres between the swept box and any other body's box for a move to count as through free space."""

    def __init__(self, physics: _CellPhysics, tracking: ArmTracking | None = None, kinematic_transfers: bool = False) -> None:
        self._physics = physics
        self.tracking = tracking or ArmTracking()
        self.kinematic_transfers = bool(kinematic_transfers)
        self._target = physics.gripper.tool_pose()
        self.moves = 0
        self.kinematic_moves = 0
        self.last_move_steps = 0

    @property
    def commanded(self) -> np.ndarray:
        """The pose the palm's constraint is pulling the tool to (the last set-point), ``(4, 4)``."""
        return self._target.copy()

    def pose(self) -> np.ndarray:
        return self._physics.gripper.tool_pose()

    def _command(self, T: np.ndarray) -> None:
        self._target = T
        self._physics.gripper.command_tool_pose(T)

    def reassert(self) -> None:
        """Point the constraint at the last set-point again (after something else moved it)."""
        self._physics.gripper.command_tool_pose(self._target)

    def teleport(self, T_base_hand: np.ndarray, opening: float) -> None:
        """Put the tool at rest at ``T_base_hand`` (cell set-up only: this is no motion)."""
        T = as_rigid_pose(T_base_hand, "teleport target")
        self._physics.gripper.teleport_tool(T, opening)
        self._target = T

    def move_to(self, T_base_hand: np.ndarray, speed: float, acceleration: float) -> bool:
        T = as_rigid_pose(T_base_hand, "move_to target")
        speed, acceleration = _number(speed, "move_to speed"), _number(acceleration, "move_to acceleration")
        if not (speed > 0 and acceleration > 0 and math.isfinite(speed) and math.isfinite(acceleration)):
            raise RobotError(f"move_to: speed and acceleration must be positive and finite, got {speed}, {acceleration}")
        tr = self.tracking
        physics = self._physics
        start = self.pose()
        if self.kinematic_transfers and self.free_path(start, T):
            self.moves += 1
            self.kinematic_moves += 1
            self.last_move_steps = 0
            physics.gripper.place_tool(T)
            self._target = T
            return True
        dist, angle = pose_error(start, T)
        length = max(dist, angle * tr.rotation_radius)
        path = trapezoid_profile(length, speed, acceleration, physics.dt) / length if length > 1e-9 else np.ones(1)
        setpoint_at = _Interpolation(start, T)
        steps0 = physics.steps
        self.moves += 1
        try:
            for u in path:
                self._command(setpoint_at(float(u)))
                physics.step()
                force, torque = physics.gripper.constraint_load()
                if force > tr.stop_force or torque > tr.stop_torque:  # blocked: protective stop where it is
                    self._command(self.pose())
                    physics.step(tr.settle_steps)
                    return False
            self._settle(T)
            d, a = pose_error(self.pose(), T)
            return d <= tr.reach_tolerance and a <= math.radians(tr.angle_tolerance_deg)
        finally:
            self.last_move_steps = physics.steps - steps0

    def free_path(self, start: np.ndarray, T: np.ndarray, margin: float | None = None) -> bool:
        """Whether the straight move ``start -> T`` (tool poses ``(4, 4)``) sweeps a box clear of every
        other body's axis-aligned box by ``margin`` metres (default :attr:`FREE_MARGIN`); module docstring."""
        pb = import_pybullet()

        g, client = self._physics.gripper, self._physics.client
        margin = self.FREE_MARGIN if margin is None else float(margin)
        corners = []
        for link in range(-1, pb.getNumJoints(g.body, physicsClientId=client)):
            lo, hi = (np.asarray(v, dtype=np.float64) for v in pb.getAABB(g.body, link, physicsClientId=client))
            corners.append(np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3))
        P = np.concatenate(corners)
        start = np.asarray(start, dtype=np.float64)
        P_tool = (P - start[:3, 3]) @ start[:3, :3]  # the gripper's box corners in the tool frame
        dist, angle = pose_error(start, T)
        n = max(1, math.ceil(dist / 0.01), math.ceil(angle / math.radians(5.0)))
        reach = float(np.linalg.norm(P_tool, axis=1).max())
        grow = dist / n + reach * angle / n + margin
        at = _Interpolation(start, np.asarray(T, dtype=np.float64))
        pts = np.concatenate([P_tool @ Ti[:3, :3].T + Ti[:3, 3] for Ti in (at(i / n) for i in range(n + 1))])
        lo, hi = pts.min(0) - grow, pts.max(0) + grow
        for k in range(pb.getNumBodies(physicsClientId=client)):
            body = pb.getBodyUniqueId(k, physicsClientId=client)
            if body == g.body:
                continue
            for link in range(-1, pb.getNumJoints(body, physicsClientId=client)):
                blo, bhi = pb.getAABB(body, link, physicsClientId=client)
                if max(abs(v) for v in (*blo, *bhi)) >= 1e20:  # a plane (the floor): the half-space below its origin
                    top = pb.getBasePositionAndOrientation(body, physicsClientId=client)[0][2]
                    if lo[2] <= top:
                        return False
                elif all(blo[i] <= hi[i] and bhi[i] >= lo[i] for i in range(3)):
                    return False
        return True

    def _settle(self, T: np.ndarray) -> None:
        """Step after the last set-point until the tool has arrived (:class:`ArmTracking`), at most ``settle_steps``."""
        pb = import_pybullet()

        tr, physics = self.tracking, self._physics
        g = physics.gripper
        for _ in range(tr.settle_steps):
            physics.step()
            d, a = pose_error(self.pose(), T)
            if d <= tr.settle_tolerance and a <= math.radians(tr.settle_angle_deg):
                v = pb.getBaseVelocity(g.body, physicsClientId=g.client)[0]
                if math.sqrt(sum(c * c for c in v)) <= tr.settle_speed:
                    return


class _Interpolation:
    """:func:`~stackgrasp.robot.motion.interpolate_pose` from ``T0`` to ``T1`` with both quaternions computed once
    (the same numbers, without two matrix-to-quaternion conversions per physics step); ``u = 1`` gives ``T1`` itself."""

    def __init__(self, T0: np.ndarray, T1: np.ndarray) -> None:
        self.T0, self.T1 = T0, T1
        self.q0 = np.array(matrix_to_quaternion(T0[:3, :3]))
        self.q1 = np.array(matrix_to_quaternion(T1[:3, :3]))

    def __call__(self, u: float) -> np.ndarray:
        if u >= 1.0:
            return self.T1
        T = np.eye(4)
        T[:3, 3] = (1.0 - u) * self.T0[:3, 3] + u * self.T1[:3, 3]
        T[:3, :3] = quaternion_to_matrix(tuple(slerp(self.q0, self.q1, u)))
        return T


class SimParallelGripper(Gripper):
    """The simulated 2F-85: two prismatic fingers, force-limited (see the module docstring)."""

    def __init__(self, physics: _CellPhysics, holding_min_width: float = 0.002, max_force: float = 235.0) -> None:
        self._physics = physics
        self.holding_min_width = float(holding_min_width)
        self.max_force = float(max_force)
        cfg = physics.gripper.config
        self._open_force = 4.0 * cfg.grip_force
        self._closed = False
        self._drive = (physics.gripper.width(), self._open_force)

    @property
    def stroke(self) -> float:
        return self._physics.gripper.config.max_opening

    @property
    def default_force(self) -> float:
        """Force (N) of ``close()`` without an argument: the gripper config's ``grip_force``."""
        return self._physics.gripper.config.grip_force

    def width(self) -> float:
        return self._physics.gripper.width()

    def open(self, width: float | None = None) -> float:
        w = self.stroke if width is None else _number(width, "gripper open width")
        if not math.isfinite(w) or w < 0:
            raise RobotError(f"gripper open: width must be a finite number >= 0 metres, got {width!r}")
        self._closed = False
        self._set_drive(min(w, self.stroke), self._open_force)
        self._wait_for_fingers(target=min(w, self.stroke))
        return self.width()

    def close(self, force: float | None = None) -> float:
        f = self.default_force if force is None else _number(force, "gripper close force")
        if not (0.0 < f <= self.max_force):
            raise RobotError(f"gripper close: force must be in (0, {self.max_force:g}] N, got {force!r}")
        self._closed = True
        self._set_drive(0.0, f)
        self._wait_for_fingers()
        return self.width()

    def holding(self) -> bool:
        g = self._physics.gripper
        return self._closed and self.width() > self.holding_min_width and abs(g.opening_rate()) < _AT_REST

    def reassert(self) -> None:
        """Command the fingers as last commanded again (after something else drove them)."""
        self._physics.gripper.drive_fingers(*self._drive)

    def _set_drive(self, opening: float, force: float) -> None:
        self._drive = (opening, force)
        self._physics.gripper.drive_fingers(opening, force)

    def _wait_for_fingers(self, target: float | None = None) -> None:
        """Step until the opening stops changing (at least 18 steps), or the time a full stroke takes plus 0.2 s.

        With a ``target`` opening (``open``): also done, checked before stepping and then every
        6 steps, as soon as the opening is within ``_AT_TARGET`` of it (the 2F-85's position reached).
        """
        physics, g = self._physics, self._physics.gripper
        limit = int(math.ceil((self.stroke / (2 * g.config.finger_speed) + 0.2) / physics.dt))
        done = 0
        while done < limit:
            if target is not None and abs(g.width() - target) <= _AT_TARGET:
                break
            physics.step(6)
            done += 6
            if done >= 18 and abs(g.opening_rate()) < _AT_REST:
                break


class SimEyeInHandCamera(Camera):
    """A D415-like camera on the hand: renders from ``arm.pose() @ T_hand_eye`` with the gripper hidden."""

    def __init__(
        self,
        physics: _CellPhysics,
        arm: Arm,
        T_hand_eye: np.ndarray,
        render: RenderConfig,
        rng: np.random.Generator,
        on_capture: Callable[[SimCapture], None] | None = None,
        before_capture: Callable[[], None] | None = None,
    ) -> None:
        self._physics = physics
        self._on_capture = on_capture
        self._before_capture = before_capture
        self._arm = arm
        self.T_hand_eye = as_rigid_pose(T_hand_eye, "T_hand_eye")
        self.render_config = render
        self._intrinsics = render.intrinsics
        self._rng = rng
        self.last: SimCapture | None = None
        self.captures = 0

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    def capture(self) -> CameraFrame:
        if self._before_capture is not None:
            self._before_capture()
        physics = self._physics
        rcfg = self.render_config
        T_base_cam = self._arm.pose() @ self.T_hand_eye
        cam = SimCamera(physics.client, self._intrinsics, T_base_cam)
        light = LightSettings.random(self._rng) if rcfg.light_jitter else LightSettings()
        with _HiddenGripper(physics.gripper):
            out = cam.render(light)
        depth = add_depth_noise(out.depth, self._rng, self._intrinsics.fx) if rcfg.depth_noise else out.depth
        frame = CameraFrame(rgb=out.rgb, depth=depth, intrinsics=self._intrinsics)
        self.last = SimCapture(frame, out.seg, out.depth, T_base_cam, cam, physics.steps, self.captures)
        self.captures += 1
        if self._on_capture is not None:
            self._on_capture(self.last)
        return frame


# --------------------------------------------------------------------------------------
# the cell


class _WorldAtCapture:
    """The world as label_objects must see it for a past capture: the contacts (support graph) of that moment."""

    def __init__(self, world: PileWorld, supports: dict[int, set[int]]) -> None:
        self._world = world
        self._supports = supports

    def supports(self, min_normal_z: float = 0.3) -> dict[int, set[int]]:
        return {k: set(v) for k, v in self._supports.items()}

    def __getattr__(self, name: str):
        return getattr(self._world, name)


class SimCell:
    """A simulated cell around ``world`` (which it owns and closes). Usually made by :meth:`from_pile`.

    Args:
        world: a settled scene (its objects are the pile; bodies added later are not objects).
        config: the cell's settings.
        seed: seeds the camera's light/noise draws and the validated grasps' sampling.
    """

    def __init__(self, world: PileWorld, config: SimCellConfig | None = None, seed: int = 0) -> None:
        self.config = cfg = config or SimCellConfig()
        self.world = world
        self.seed = int(seed)
        self.T_hand_eye = cfg.hand_eye.T_hand_eye
        self.observation_pose = top_down_pose(cfg.render.camera_height) @ np.linalg.inv(self.T_hand_eye)
        self.bin_body, self.floor_body = _add_bin(world, cfg.bin), _add_floor(world)
        b = cfg.bin
        self.place_pose = np.diag([-1.0, 1.0, -1.0, 1.0])  # approach straight down, closing along world y
        self.place_pose[:3, 3] = (b.centre[0], b.centre[1], b.wall_height + b.place_clearance)
        for name, T in (("observation_pose", self.observation_pose), ("place_pose", self.place_pose)):
            if not cfg.limits.contains(T):
                raise StackgraspError(f"SimCellConfig: the {name} (TCP at {np.round(T[:3, 3], 3).tolist()}) is outside the arm's limits")
        gripper = SimGripper(world.client, cfg.gripper)
        self._physics = _CellPhysics(world, gripper, cfg.nap_time if cfg.sleeping else None)
        self.raw_arm = SimArm(self._physics, cfg.tracking, cfg.kinematic_transfers)
        self.raw_arm.teleport(self.observation_pose, cfg.gripper.max_opening)
        self.arm = LimitedArm(self.raw_arm, cfg.limits)
        self.gripper = SimParallelGripper(self._physics, cfg.holding_min_width, cfg.max_grip_force)
        cam_rng = np.random.default_rng(np.random.SeedSequence(entropy=self.seed, spawn_key=(1,)))
        self._objects = list(world.objects)  # every object of the pile, in instance-id order, removed ones included
        self._removed: dict[int, ObjectState] = {}  # body -> its state when it left the physics world
        self._truth: list[ObjectLabel] | None = None  # labels of the last capture, once asked for
        self._boxes: list[VisibleObject] | None = None  # visible boxes of the last capture, once asked for
        self._capture_state: int | None = None  # PyBullet state id of the world at the last capture
        self._capture_supports: dict[int, set[int]] = {}  # and its support graph
        if cfg.sleeping:
            self._allow_sleep()
        self.camera = SimEyeInHandCamera(
            self._physics, self.arm, self.T_hand_eye, cfg.render, cam_rng, on_capture=self._keep_capture_state,
            before_capture=self._remove_settled if cfg.remove_settled else None,
        )

    @classmethod
    def from_pile(cls, n_objects: int, seed: int, config: SimCellConfig | None = None) -> "SimCell":
        """A cell with a fresh settled pile of ``n_objects`` (1: a single object), the same for the same ``seed``.

        The pile is ``make_scene('stacked', rng, n_objects=n)`` (``'single'`` for 1) with
        ``rng = default_rng(SeedSequence(seed, spawn_key=(0,)))``. Raises
        :class:`StackgraspError` for a pile size the simulator cannot build.
        """
        cfg = config or SimCellConfig()
        if isinstance(n_objects, bool) or not isinstance(n_objects, (int, np.integer)) or not (1 <= n_objects <= len(CATALOGUE)):
            raise StackgraspError(f"pile size: expected a whole number of objects in 1..{len(CATALOGUE)}, got {n_objects!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise StackgraspError(f"seed: expected a whole number >= 0, got {seed!r}")
        rng = np.random.default_rng(np.random.SeedSequence(entropy=int(seed), spawn_key=(0,)))
        n = int(n_objects)
        world = make_scene("single" if n == 1 else "stacked", rng, cfg.scene, n_objects=n)
        try:
            return cls(world, cfg, seed=int(seed))
        except BaseException:
            world.close()
            raise

    @property
    def sim_gripper(self) -> SimGripper:
        """The simulated gripper body behind :attr:`arm` and :attr:`gripper` (ground truth: its body id, link states)."""
        return self._physics.gripper

    # -- lifetime ------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        self.world.close()

    def __enter__(self) -> "SimCell":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- time ------------------------------------------------------------------------------
    @property
    def steps(self) -> int:
        """Physics steps the cell has taken (each records touches)."""
        return self._physics.steps

    def wait(self, seconds: float) -> None:
        """Let ``seconds`` of simulated time pass (touches recorded), e.g. for a released object to land."""
        self._physics.step(max(0, int(round(seconds / self._physics.dt))))

    def settle(self, max_time: float | None = None, check_every: int = 6) -> bool:
        """Step until every object in the physics world is at rest, at most ``max_time`` seconds of simulated time.

        At rest: linear speed at most the scene's ``rest_speed`` (0.01 m/s) and angular speed at
        most ``20 * rest_speed`` rad/s (:meth:`PileWorld.at_rest`), checked before stepping and
        then every ``check_every`` steps. ``max_time`` defaults to ``config.motion.release_wait``.
        Touches are recorded under the current phase. Returns whether everything came to rest.
        """
        limit = self.config.motion.release_wait if max_time is None else float(max_time)
        steps = max(0, int(round(limit / self._physics.dt)))
        done = 0
        while not self.world.at_rest():
            if done >= steps:
                return False
            n = min(check_every, steps - done)
            self._physics.step(n)
            done += n
        if self.config.sleeping:
            self._sleep_now()
        return True

    def _allow_sleep(self) -> None:
        """Let every object sleep (Bullet's deactivation) and, the pile being settled, put it to sleep now."""
        pb = import_pybullet()

        for o in self.world.objects:
            pb.changeDynamics(o.body, -1, activationState=pb.ACTIVATION_STATE_ENABLE_SLEEPING, physicsClientId=self.world.client)
        self._sleep_now()

    def _sleep_now(self) -> None:
        pb = import_pybullet()

        for o in self.world.objects:
            pb.changeDynamics(o.body, -1, activationState=pb.ACTIVATION_STATE_SLEEP, physicsClientId=self.world.client)

    @property
    def removed(self) -> dict[int, ObjectState]:
        """Objects taken out of the physics world (``remove_settled``): body -> their state then."""
        return dict(self._removed)

    # -- touches ---------------------------------------------------------------------------
    def set_phase(self, name: str) -> None:
        """Name the phase under which the following steps record gripper-object contacts."""
        self._physics.set_phase(name)

    def reset_touches(self) -> None:
        """Forget the recorded touches (the current phase stays)."""
        self._physics.reset_touches()

    def touches(self) -> dict[str, set[int]]:
        """Object bodies any gripper link touched in some step since :meth:`reset_touches`, per phase
        (every phase set since then is a key, possibly with an empty set). Table, bin and floor
        contacts are not recorded."""
        return {k: set(v) for k, v in self._physics.touches.items()}

    # -- ground truth --------------------------------------------------------------------------
    def object_states(self) -> list[ObjectState]:
        """Ground truth of every object of the pile, in instance-id order (1..n): those still in the
        physics world as they are now, those removed (``remove_settled``) as they were then."""
        supports = self.world.supports()
        return [self._removed.get(o.body) or self._state(k, o, supports) for k, o in enumerate(self._objects)]

    def _state(self, k: int, o: SceneObject, supports: dict[int, set[int]]) -> ObjectState:
        """The :class:`ObjectState` of object ``o`` (instance id ``k + 1``) now, with the support graph ``supports``."""
        world, g = self.world, self._physics.gripper
        b = self.config.bin
        p = world.pose(o)[0]
        lowest = float(world.aabb(o)[0][2])
        in_bin = bool(np.all(np.abs(p[:2] - b.centre) <= np.asarray(b.inner_size) / 2) and lowest < b.wall_height - b.inside_depth)
        left, right = g.finger_contacts(o.body)
        held = bool(left and right and not (supports.get(o.body, set()) - {g.body}))
        return ObjectState(o.body, k + 1, o.spec.name, o.spec.category, p, bool(world.in_workspace(o)), in_bin, held)

    def _remove_settled(self) -> None:
        """Camera hook, before a render: objects at rest in the bin or on the floor leave the physics world.

        Their state is kept for :meth:`object_states`. Only here, right before a capture, so no
        saved state that is restored later (the capture's, for :meth:`frame_truth`) predates a removal.
        """
        world = self.world
        supports = None
        for k, o in enumerate(self._objects):
            if o.body in self._removed or not world.resting(o.body):
                continue
            if supports is None:
                supports = world.supports()
            st = self._state(k, o, supports)
            on_floor = st.position[2] < _OFF_TABLE_Z
            if (st.in_bin or on_floor) and not st.held and not any(self._physics.gripper.finger_contacts(o.body)):
                self._removed[o.body] = st
                world.remove_object(o)

    @property
    def last_capture(self) -> SimCapture | None:
        """The simulator's record of the last frame (ground truth), ``None`` before the first capture."""
        return self.camera.last

    def frame_truth(self) -> list[ObjectLabel]:
        """Labels (:func:`~stackgrasp.simulation.labels.label_objects`) of the last capture, as the world was then.

        The world's state and support graph are kept at every capture (cheap); the labels
        (which render each object alone) are computed on first request and cached. When the
        world has stepped since the capture, its state then is restored for the labelling and
        the present state put back afterwards (body states exact; the solver's contact cache
        may differ in the last bits, so later physics can differ by ~1e-7 m).
        """
        pb = import_pybullet()

        cap = self._require_capture("frame_truth")
        if self._truth is not None:
            return self._truth
        rcfg = self.config.render
        cid = self.world.client
        now = None
        if cap.step != self._physics.steps:
            now = pb.saveState(physicsClientId=cid)
            pb.restoreState(stateId=self._capture_state, physicsClientId=cid)
        try:
            world = _WorldAtCapture(self.world, self._capture_supports)
            with _HiddenGripper(self._physics.gripper):
                labels = label_objects(
                    world, cap.camera, cap.seg, rcfg.top_layer_threshold, rcfg.min_label_pixels  # type: ignore[arg-type]
                )
        finally:
            if now is not None:
                pb.restoreState(stateId=now, physicsClientId=cid)
                pb.removeState(now, physicsClientId=cid)
        self._truth = labels
        return labels

    def frame_boxes(self) -> list[VisibleObject]:
        """The objects of the last capture with their visible boxes only (:class:`VisibleObject`; ``top_layer`` unknown).

        The boxes are those of :meth:`frame_truth` (the same mask, the same fit), without its
        alone renders: enough to tell which object a detected box lies on. Cached per capture.
        """
        from stackgrasp.geometry import fit_rbox

        cap = self._require_capture("frame_boxes")
        if self._boxes is None:
            min_px = self.config.render.min_label_pixels
            out = []
            for o in self.world.objects:  # the objects at capture: removals happen only right before one
                mask = cap.seg == o.body
                n = int(np.count_nonzero(mask))
                rbox = np.asarray(fit_rbox(mask), dtype=np.float64) if n >= min_px else None
                out.append(VisibleObject(o.body, o.spec.name, o.spec.category, n, rbox))
            self._boxes = out
        return list(self._boxes)

    def validated_grasps(self, body: int, *, rng: np.random.Generator | None = None, max_clean: int | None = None) -> np.ndarray:
        """Grasp rectangles ``(k, 5)`` (px of the last capture) on object ``body`` that the simulated gripper lifted.

        Candidates are drawn on the object's visible mask of the last capture (any object with
        a box in :meth:`frame_truth`, top layer or not; none: ``(0, 5)``) and tried in the
        current state by :func:`~stackgrasp.simulation.grasps.label_grasps` with
        ``config.oracle_grasps`` (its own trial gripper; the cell's gripper is parked out of
        the way meanwhile). Of the successful ones, those that touched no other object come
        first, then the rest, each group in the order tried. Afterwards every body's state, the arm's
        set-point and the finger drive are exactly as before; no touches are recorded.
        ``rng`` defaults to one derived from the cell's seed, the capture index and ``body``.

        ``max_clean``: stop trying once this many successful grasps touched no other object
        (in-pile trials, ``oracle_grasps.alone = False``, only; ignored otherwise). The
        candidates are drawn before any is tried, so the ones tried are the first ones of the
        full run, with the same outcomes: the first ``max_clean`` rows are exactly the full
        run's first ``max_clean`` rows (with ``max_clean = 1``, its best grasp).
        """
        pb = import_pybullet()

        cap = self._require_capture("validated_grasps")
        label = next((lab for lab in self.frame_truth() if lab.body == body), None)
        if label is None:
            raise StackgraspError(f"validated_grasps: body {body} is not one of the cell's objects")
        if label.rbox is None:
            return np.zeros((0, 5))
        gcfg = replace(self.config.oracle_grasps, gripper=self.config.gripper)
        if max_clean is not None and (isinstance(max_clean, bool) or int(max_clean) < 1):
            raise StackgraspError(f"validated_grasps: max_clean must be a whole number >= 1 (or None), got {max_clean!r}")
        if rng is None:
            rng = np.random.default_rng(np.random.SeedSequence(entropy=self.seed, spawn_key=(2, cap.index, int(body))))
        cid = self.world.client
        g = self._physics.gripper
        saved = pb.saveState(physicsClientId=cid)
        try:
            park = np.eye(4)
            park[:3, 3] = _PARK_AT
            g.teleport_tool(park, g.width())
            if max_clean is None or gcfg.alone:
                results = label_grasps(self.world, cap.camera, cap.seg, cap.clean_depth, [replace(label, top_layer=True)], rng, gcfg)
            else:
                results = _grasps_in_pile(self.world, cap, body, rng, gcfg, int(max_clean))
        finally:
            pb.restoreState(stateId=saved, physicsClientId=cid)
            pb.removeState(saved, physicsClientId=cid)
            self.raw_arm.reassert()
            self.gripper.reassert()
        good = [r for r in results if r.success]
        good.sort(key=lambda r: r.touched_others)  # stable: clean ones first, then in the order tried
        return np.array([r.rect for r in good], dtype=np.float64).reshape(-1, 5)

    def _require_capture(self, what: str) -> SimCapture:
        cap = self.camera.last
        if cap is None:
            raise RobotError(f"{what}: no frame captured yet (call cell.camera.capture() first)")
        return cap

    def _keep_capture_state(self, cap: SimCapture) -> None:
        """Camera callback, right after a render and before any step: keep the world's state and supports."""
        pb = import_pybullet()

        cid = self.world.client
        if self._capture_state is not None:
            pb.removeState(self._capture_state, physicsClientId=cid)
        self._capture_state = pb.saveState(physicsClientId=cid)
        self._capture_supports = self.world.supports()
        self._truth = None
        self._boxes = None


def _grasps_in_pile(world: PileWorld, cap: SimCapture, body: int, rng: np.random.Generator, gcfg: GraspConfig, max_clean: int) -> list:
    """:func:`~stackgrasp.simulation.grasps.label_grasps` for one object in the pile (``alone = False``), step by step
    the same (candidates drawn first, the state restored before each trial), stopping after ``max_clean`` clean successes.

    Returns :class:`~stackgrasp.simulation.grasps.GraspLabel` rows in the order tried; the world is
    left in the saved state it started from.
    """
    pb = import_pybullet()

    cid = world.client
    gripper = SimGripper(cid, gcfg.gripper)
    state = pb.saveState(physicsClientId=cid)
    instance = next(k + 1 for k, o in enumerate(world.objects) if o.body == body)
    results: list[GraspLabel] = []
    world.step(1)  # as label_grasps does (its support graph), undone at once: the trials start from the same solver state
    pb.restoreState(stateId=state, physicsClientId=cid)
    try:
        pb.restoreState(stateId=state, physicsClientId=cid)
        cands = sample_grasp_candidates(cap.seg == body, cap.clean_depth, cap.camera, rng, gcfg.trials_per_object, gcfg)
        clean = 0
        for cand in cands:
            pb.restoreState(stateId=state, physicsClientId=cid)
            res = gripper.try_grasp(world, body, cand.tcp, cand.yaw, cand.opening, ignore=None)
            results.append(GraspLabel(instance, cand.rect, res.success, res.outcome, res.touched_others, res.target_shift))
            clean += res.success and not res.touched_others
            if clean >= max_clean:
                break
    finally:
        pb.restoreState(stateId=state, physicsClientId=cid)
        gripper.park()
        pb.removeState(state, physicsClientId=cid)
        pb.removeBody(gripper.body, physicsClientId=cid)
    return results


# --------------------------------------------------------------------------------------
# static furniture


def _add_bin(world: PileWorld, b: BinConfig) -> int:
    """One static body: a floor plate and four walls around ``inner_size`` at ``centre``; returns its id."""
    pb = import_pybullet()

    cx, cy = b.centre
    ix, iy = (s / 2 for s in b.inner_size)
    t, h, f = b.wall_thickness, b.wall_height, b.floor_thickness
    boxes = [  # (half extents, centre offset)
        ((ix + t, iy + t, f / 2), (0.0, 0.0, f / 2)),
        ((t / 2, iy + t, h / 2), (ix + t / 2, 0.0, h / 2)),
        ((t / 2, iy + t, h / 2), (-ix - t / 2, 0.0, h / 2)),
        ((ix + t, t / 2, h / 2), (0.0, iy + t / 2, h / 2)),
        ((ix + t, t / 2, h / 2), (0.0, -iy - t / 2, h / 2)),
    ]
    cid = world.client
    col = pb.createCollisionShapeArray(
        [pb.GEOM_BOX] * len(boxes), halfExtents=[list(e) for e, _ in boxes], collisionFramePositions=[list(p) for _, p in boxes],
        physicsClientId=cid,
    )
    vis = pb.createVisualShapeArray(
        [pb.GEOM_BOX] * len(boxes), halfExtents=[list(e) for e, _ in boxes], visualFramePositions=[list(p) for _, p in boxes],
        rgbaColors=[[0.2, 0.35, 0.6, 1.0]] * len(boxes), physicsClientId=cid,
    )
    body = pb.createMultiBody(0.0, col, vis, basePosition=[cx, cy, 0.0], physicsClientId=cid)
    pb.changeDynamics(body, -1, lateralFriction=0.6, restitution=0.05, physicsClientId=cid)
    return body


def _add_floor(world: PileWorld) -> int:
    """A static floor plane 0.75 m below the table top, so an object knocked off the table comes to rest."""
    pb = import_pybullet()

    col = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=world.client)
    return pb.createMultiBody(0.0, col, -1, basePosition=[0.0, 0.0, -0.75], physicsClientId=world.client)
