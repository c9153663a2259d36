"""A simulated parallel-jaw gripper (Robotiq 2F-85-like) and top-down grasp trials.

The gripper is a floating palm moved by a fixed constraint (force-limited, so it stops when
it hits something) with two fingers on prismatic joints; the opening runs along the
gripper's local y axis, the approach along its -z. Its tool centre point (TCP) lies between
the two fingertips at the level of their lowest point.

A trial (:meth:`SimGripper.try_grasp`) is: open, appear above the grasp, descend, close with
a force limit, lift, and check that the target came up held between both fingers. It records
whether the gripper touched other objects on the way (the paper's "erroneous touches") and how
far the target had moved when the gripper first touched it (a target that falls or slides
before contact is not being judged as it lay). Bodies passed as ``ignore`` are made
transparent to the gripper for the trial (PyBullet collision filtering): they keep supporting
the target, but the fingers pass through them, which is how a grasp is judged on one object
of a pile "alone". Scene state is saved once and restored before every trial, so trials are
independent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stackgrasp.simulation.bullet import import_pybullet
from stackgrasp.simulation.meshes import matrix_to_quaternion, rpy_to_matrix

__all__ = ["GraspOutcome", "GripperConfig", "SimGripper"]

_PARK = (0.0, 0.0, 5.0)


@dataclass(frozen=True)
class GripperConfig:
    """Gripper geometry (metres), forces (N) and motion (m/s, s).

    A trial starts ``approach_height`` above the grasp, or higher so that the fingertips are
    ``clearance`` above the highest object the gripper can touch.

    ``finger_width`` is the pad size across the closing direction (the grasp rectangle's
    ``h``); ``max_opening`` the stroke (2F-85: 85 mm).
    """

    max_opening: float = 0.085
    finger_width: float = 0.022
    finger_thickness: float = 0.008
    finger_length: float = 0.045
    palm_size: tuple[float, float, float] = (0.04, 0.13, 0.03)
    palm_mass: float = 0.9
    finger_mass: float = 0.05
    grip_force: float = 20.0
    finger_speed: float = 0.1
    finger_friction: float = 1.0
    finger_spinning_friction: float = 0.002
    move_force: float = 250.0
    approach_height: float = 0.06
    clearance: float = 0.01
    lift_height: float = 0.08
    speed: float = 0.35
    close_time: float = 0.3
    hold_time: float = 0.15
    reach_tolerance: float = 0.005


@dataclass(frozen=True)
class GraspOutcome:
    """Result of one grasp trial.

    ``outcome`` is one of ``"success"``, ``"collision"`` (gripper overlaps something where it
    appears), ``"blocked"`` (stopped before reaching the grasp depth), ``"empty"`` (the jaws
    closed on nothing) or ``"slipped"`` (the jaws stopped on something, but the target did not
    come up held between both fingers).
    """

    success: bool
    outcome: str
    touched_others: bool
    final_width: float
    lift: float
    target_shift: float = 0.0
    """How far (metres) the target's origin had moved when the gripper first touched it (at the
    end of the descent if it never did): ~0 when the target is judged as it lay."""


class SimGripper:
    """The gripper in a PyBullet client; create it *before* ``saveState`` so trials can restore state."""

    def __init__(self, client: int, config: GripperConfig | None = None) -> None:
        pb = import_pybullet()

        self.client = client
        self.config = cfg = config or GripperConfig()
        px, py, pz = (s / 2 for s in cfg.palm_size)
        palm_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[px, py, pz], physicsClientId=client)
        palm_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[px, py, pz], rgbaColor=[0.2, 0.2, 0.22, 1], physicsClientId=client)
        half = [cfg.finger_width / 2, cfg.finger_thickness / 2, cfg.finger_length / 2]
        fingers_col, fingers_vis = [], []
        for sign in (1.0, -1.0):
            frame = [0.0, sign * cfg.finger_thickness / 2, 0.0]
            fingers_col.append(pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, collisionFramePosition=frame, physicsClientId=client))
            fingers_vis.append(
                pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, visualFramePosition=frame, rgbaColor=[0.35, 0.35, 0.38, 1], physicsClientId=client)
            )
        # base frame = palm centre; the TCP is finger_length + palm half-height below it
        self._tcp_offset = cfg.finger_length + pz
        finger_z = -(pz + cfg.finger_length / 2)
        self.body = pb.createMultiBody(
            baseMass=cfg.palm_mass,
            baseCollisionShapeIndex=palm_col,
            baseVisualShapeIndex=palm_vis,
            basePosition=list(_PARK),
            linkMasses=[cfg.finger_mass, cfg.finger_mass],
            linkCollisionShapeIndices=fingers_col,
            linkVisualShapeIndices=fingers_vis,
            linkPositions=[[0.0, 0.0, finger_z], [0.0, 0.0, finger_z]],
            linkOrientations=[[0, 0, 0, 1], [0, 0, 0, 1]],
            linkInertialFramePositions=[[0.0, cfg.finger_thickness / 2, 0.0], [0.0, -cfg.finger_thickness / 2, 0.0]],
            linkInertialFrameOrientations=[[0, 0, 0, 1], [0, 0, 0, 1]],
            linkParentIndices=[0, 0],
            linkJointTypes=[pb.JOINT_PRISMATIC, pb.JOINT_PRISMATIC],
            linkJointAxis=[[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]],
            physicsClientId=client,
        )
        for j in (0, 1):
            pb.changeDynamics(
                self.body, j, lateralFriction=cfg.finger_friction, spinningFriction=cfg.finger_spinning_friction, frictionAnchor=1,
                jointLowerLimit=0.0, jointUpperLimit=cfg.max_opening / 2, physicsClientId=client,
            )
        self._constraint = pb.createConstraint(
            self.body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], list(_PARK), physicsClientId=client
        )
        self._orn = (0.0, 0.0, 0.0, 1.0)
        self.park()

    # -- poses ------------------------------------------------------------------------------
    def _base_pose(self, tcp: np.ndarray, yaw: float) -> tuple[list[float], tuple[float, float, float, float]]:
        """Palm pose for a TCP position and a closing direction at ``yaw`` (radians, world, about +z)."""
        q = matrix_to_quaternion(rpy_to_matrix((0.0, 0.0, yaw - math.pi / 2)))
        base = np.asarray(tcp, dtype=np.float64) + [0.0, 0.0, self._tcp_offset]
        return base.tolist(), q

    def tcp_position(self) -> np.ndarray:
        """Current TCP position (world, metres)."""
        pb = import_pybullet()

        p, _ = pb.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        return np.asarray(p) - [0.0, 0.0, self._tcp_offset]

    def width(self) -> float:
        """Current opening between the finger pads (metres)."""
        pb = import_pybullet()

        return float(sum(pb.getJointState(self.body, j, physicsClientId=self.client)[0] for j in (0, 1)))

    def teleport(self, tcp: np.ndarray, yaw: float, opening: float) -> None:
        """Put the gripper at a TCP pose with the fingers ``opening`` metres apart, at rest."""
        pb = import_pybullet()

        base, q = self._base_pose(tcp, yaw)
        self._orn = q
        pb.resetBasePositionAndOrientation(self.body, base, q, physicsClientId=self.client)
        pb.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        half = float(np.clip(opening / 2, 0.0, self.config.max_opening / 2))
        for j in (0, 1):
            pb.resetJointState(self.body, j, half, 0.0, physicsClientId=self.client)
        self._hold_fingers(half, self.config.grip_force * 4)
        pb.changeConstraint(self._constraint, base, jointChildFrameOrientation=q, maxForce=self.config.move_force, physicsClientId=self.client)

    def park(self) -> None:
        """Move the gripper out of the way (far above the table), open."""
        self.teleport(np.asarray(_PARK), 0.0, self.config.max_opening)

    def _hold_fingers(self, half: float, force: float) -> None:
        pb = import_pybullet()

        for j in (0, 1):
            pb.setJointMotorControl2(
                self.body, j, pb.POSITION_CONTROL, targetPosition=half, force=force,
                maxVelocity=self.config.finger_speed, physicsClientId=self.client,
            )

    # -- motion ---------------------------------------------------------------------------
    def _move_tcp(self, world, target: np.ndarray, yaw: float, others: set[int], on_step=None) -> bool:
        """Move the TCP in a straight line to ``target``; True if any body in ``others`` was touched.

        ``on_step``, if given, is called after every physics step (e.g. to watch for first contact).
        """
        pb = import_pybullet()

        start = self.tcp_position()
        dist = float(np.linalg.norm(target - start))
        steps = max(1, int(math.ceil(dist / self.config.speed / world.config.time_step)))
        touched = False
        for k in range(1, steps + 1):
            p = start + (target - start) * (k / steps)
            base, q = self._base_pose(p, yaw)
            pb.changeConstraint(self._constraint, base, jointChildFrameOrientation=q, maxForce=self.config.move_force, physicsClientId=self.client)
            pb.stepSimulation(physicsClientId=self.client)
            if on_step is not None:
                on_step()
            if not touched and k % 4 == 0:
                touched = self._touching(others)
        for _ in range(12):
            world.step(1)
            if on_step is not None:
                on_step()
        return touched or self._touching(others)

    def set_ignored(self, bodies: set[int] | list[int], ignored: bool = True) -> None:
        """Make the gripper pass through ``bodies`` (``ignored=True``) or collide with them again."""
        pb = import_pybullet()

        for b in bodies:
            for link in (-1, 0, 1):
                pb.setCollisionFilterPair(self.body, b, link, -1, int(not ignored), physicsClientId=self.client)

    def _touching(self, bodies: set[int]) -> bool:
        pb = import_pybullet()

        for c in pb.getContactPoints(bodyA=self.body, physicsClientId=self.client):
            if c[2] in bodies:
                return True
        return False

    def _finger_contacts(self, body: int) -> tuple[bool, bool]:
        pb = import_pybullet()

        pts = pb.getContactPoints(bodyA=self.body, bodyB=body, physicsClientId=self.client)
        return any(c[3] == 0 for c in pts), any(c[3] == 1 for c in pts)

    def _close(self, world) -> None:
        """Step until the fingers stop (or ``close_time`` passes)."""
        pb = import_pybullet()

        steps = int(self.config.close_time / world.config.time_step)
        done = 0
        while done < steps:
            world.step(6)
            done += 6
            if done >= 18 and all(abs(pb.getJointState(self.body, j, physicsClientId=self.client)[1]) < 0.005 for j in (0, 1)):
                break

    # -- a grasp trial -------------------------------------------------------------------
    def try_grasp(
        self, world, target: int, tcp: np.ndarray, yaw: float, opening: float, ignore: set[int] | None = None
    ) -> GraspOutcome:
        """Attempt a top-down grasp of body ``target`` with the TCP at ``tcp`` (world) and the closing direction at ``yaw``.

        ``ignore``: bodies the gripper passes through during this trial (they still collide with
        everything else, so a target resting on them keeps its support). Leaves the world in the
        state after the trial (collision filtering restored); restore the state before the next one.
        """
        ignore = set(ignore or ()) - {target}
        self.set_ignored(ignore)
        try:
            return self._trial(world, target, np.asarray(tcp, dtype=np.float64), yaw, opening, ignore)
        finally:
            self.set_ignored(ignore, False)

    def _trial(self, world, target: int, tcp: np.ndarray, yaw: float, opening: float, ignore: set[int]) -> GraspOutcome:
        pb = import_pybullet()

        cfg = self.config
        others = {o.body for o in world.objects if o.body != target} - ignore
        target_obj = next(o for o in world.objects if o.body == target)
        p_start = world.pose(target_obj)[0]
        # the pre-grasp pose: approach_height above the grasp, and the fingertips clear of every
        # object the gripper can hit (a tall object must not start inside the open jaws)
        top = max((float(world.aabb(o)[1][2]) for o in world.objects if o.body not in ignore), default=0.0)
        pre = np.array([tcp[0], tcp[1], max(tcp[2] + cfg.approach_height, top + cfg.clearance)])
        self.teleport(pre, yaw, opening)
        pb.performCollisionDetection(physicsClientId=self.client)
        contacts = [c for c in pb.getContactPoints(bodyA=self.body, physicsClientId=self.client) if c[2] not in ignore]
        if contacts or any(
            pb.getClosestPoints(self.body, o.body, 0.0, physicsClientId=self.client) for o in world.objects if o.body not in ignore
        ):
            return GraspOutcome(False, "collision", True, self.width(), 0.0)
        shift: list[float] = []

        def watch() -> None:  # the target's displacement at the first gripper contact with it
            if not shift and pb.getContactPoints(bodyA=self.body, bodyB=target, physicsClientId=self.client):
                shift.append(float(np.linalg.norm(world.pose(target_obj)[0] - p_start)))

        touched = self._move_tcp(world, tcp, yaw, others, on_step=watch)
        target_shift = shift[0] if shift else float(np.linalg.norm(world.pose(target_obj)[0] - p_start))
        if np.linalg.norm(self.tcp_position() - tcp) > cfg.reach_tolerance:
            return GraspOutcome(False, "blocked", touched, self.width(), 0.0, target_shift)
        self._hold_fingers(0.0, cfg.grip_force)
        self._close(world)
        closed_width = self.width()
        z0 = world.pose(target_obj)[0][2]
        touched |= self._move_tcp(world, tcp + [0.0, 0.0, cfg.lift_height], yaw, others)
        world.step(int(cfg.hold_time / world.config.time_step))
        width = self.width()
        z1 = world.pose(target_obj)[0][2]
        lift = float(z1 - z0)
        left, right = self._finger_contacts(target)
        if closed_width < 0.001:  # the jaws met: nothing between them when they closed
            return GraspOutcome(False, "empty", touched, width, lift, target_shift)
        if lift > 0.5 * cfg.lift_height and left and right:
            return GraspOutcome(True, "success", touched, width, lift, target_shift)
        return GraspOutcome(False, "slipped", touched, width, lift, target_shift)

    # -- arm-style motion (used by stackgrasp.robot.sim) ------------------------------------
    # The tool frame of stackgrasp.robot (DESIGN.md 8): origin at the TCP, z = approach (the
    # palm's -z), y = closing direction (the palm's y), x = y cross z (the palm's -x). So
    # T_body_tool is a half turn about the palm's y axis with the TCP tcp_offset below the
    # palm centre, and a top-down tool pose with closing direction at yaw is exactly the palm
    # pose that teleport(tcp, yaw, ...) sets.

    @property
    def T_body_tool(self) -> np.ndarray:
        """The tool frame in the palm (body) frame, ``(4, 4)``."""
        T = np.diag([-1.0, 1.0, -1.0, 1.0])
        T[2, 3] = -self._tcp_offset
        return T

    def _body_pose_for_tool(self, T_world_tool: np.ndarray) -> tuple[list[float], tuple[float, float, float, float]]:
        T_tool_body = getattr(self, "_T_tool_body", None)
        if T_tool_body is None:  # fixed: computed once (it is inverted for every set-point of a move)
            T_tool_body = self._T_tool_body = np.linalg.inv(self.T_body_tool)
        T = np.asarray(T_world_tool, dtype=np.float64) @ T_tool_body
        return T[:3, 3].tolist(), matrix_to_quaternion(T[:3, :3])

    def tool_pose(self) -> np.ndarray:
        """The current tool pose ``T_world_tool`` ``(4, 4)`` (from the palm's pose)."""
        from stackgrasp.simulation.meshes import quaternion_to_matrix

        pb = import_pybullet()

        p, q = pb.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix(q)
        T[:3, 3] = p
        return T @ self.T_body_tool

    def command_tool_pose(self, T_world_tool: np.ndarray) -> None:
        """Point the palm's force-limited constraint at the tool pose ``T_world_tool`` (nothing is stepped)."""
        pb = import_pybullet()

        base, q = self._body_pose_for_tool(T_world_tool)
        self._orn = q
        pb.changeConstraint(self._constraint, base, jointChildFrameOrientation=q, maxForce=self.config.move_force, physicsClientId=self.client)

    def teleport_tool(self, T_world_tool: np.ndarray, opening: float) -> None:
        """Put the tool at ``T_world_tool`` at rest, fingers ``opening`` metres apart; the constraint then holds it there."""
        pb = import_pybullet()

        base, q = self._body_pose_for_tool(T_world_tool)
        pb.resetBasePositionAndOrientation(self.body, base, q, physicsClientId=self.client)
        pb.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        half = float(np.clip(opening / 2, 0.0, self.config.max_opening / 2))
        for j in (0, 1):
            pb.resetJointState(self.body, j, half, 0.0, physicsClientId=self.client)
        self.drive_fingers(2 * half, self.config.grip_force * 4)
        self.command_tool_pose(T_world_tool)

    def place_tool(self, T_world_tool: np.ndarray) -> None:
        """Put the tool at ``T_world_tool`` at rest, the fingers as they are (joint states and drives
        untouched), the constraint pointed there: a transfer without physics (nothing is stepped)."""
        pb = import_pybullet()

        base, q = self._body_pose_for_tool(T_world_tool)
        pb.resetBasePositionAndOrientation(self.body, base, q, physicsClientId=self.client)
        pb.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        self.command_tool_pose(T_world_tool)

    def drive_fingers(self, opening: float, force: float) -> None:
        """Drive both fingers (position control at ``finger_speed``) towards ``opening`` metres apart, each with at most ``force`` N."""
        self._hold_fingers(float(np.clip(opening / 2, 0.0, self.config.max_opening / 2)), float(force))

    def opening_rate(self) -> float:
        """How fast the opening changes (m/s, positive = opening): the sum of the two finger joints' velocities.

        The fingers are independent joints, so a held object can slide sideways with both of
        them while the opening stays put; this rate ignores that drift.
        """
        pb = import_pybullet()

        return float(sum(pb.getJointState(self.body, j, physicsClientId=self.client)[1] for j in (0, 1)))

    def finger_contacts(self, body: int) -> tuple[bool, bool]:
        """Whether each finger (first, second) touches ``body`` in the last step's contacts."""
        return self._finger_contacts(body)

    def constraint_load(self) -> tuple[float, float]:
        """Force (N) and torque (N m) magnitudes the palm's constraint applied in the last step.

        About the gripper's weight plus its acceleration in free motion; at ``move_force`` when blocked.
        """
        pb = import_pybullet()

        f = np.asarray(pb.getConstraintState(self._constraint, physicsClientId=self.client), dtype=np.float64)
        return float(np.linalg.norm(f[:3])), float(np.linalg.norm(f[3:6]))
