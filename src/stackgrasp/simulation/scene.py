"""Simulated table-top scenes: one object, several objects side by side, or a stacked pile.

A :class:`PileWorld` owns one PyBullet DIRECT client with a table (top face at world z = 0)
and the objects on it. Piles are made VGN-style: objects are dropped one by one into a
temporary square box on the table, the box is removed and the pile settles; objects that end
outside the workspace (the square the camera sees, with a margin) are replaced by other
instances and the pile settles again, so the object count is exact.

Every random choice comes from the ``numpy.random.Generator`` passed in, and each scene is
built in a fresh client, so a scene depends only on its generator's seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from stackgrasp.errors import StackgraspError
from stackgrasp.simulation.bullet import import_pybullet
from stackgrasp.simulation.meshes import matrix_to_quaternion, quaternion_to_matrix, rpy_to_matrix
from stackgrasp.simulation.objects import CATALOGUE, Appearance, BuiltObject, ObjectSpec, build_object, sample_appearance

__all__ = [
    "SCENE_KINDS",
    "PileWorld",
    "SceneConfig",
    "SceneGenerationError",
    "SceneKind",
    "make_scene",
    "random_quaternion",
]

SceneKind = Literal["single", "scattered", "stacked"]
SCENE_KINDS: tuple[str, ...] = ("single", "scattered", "stacked")
"""Scene kinds: one object; 2-8 objects not touching each other's tops; a stacked pile."""


class SceneGenerationError(StackgraspError, RuntimeError):
    """A scene could not be generated with the requested constraints."""


@dataclass(frozen=True)
class SceneConfig:
    """Physics and layout parameters (metres, seconds, degrees where named so).

    Attributes:
        time_step: physics step (s).
        solver_iterations: constraint-solver iterations per step (DESIGN.md 7: 150).
        workspace_half: half side of the square workspace centred at the world origin; every
            object's footprint must end inside it.
        table_half: half side of the table top (must exceed what the camera sees).
        min_objects, max_objects: object count range of ``scattered`` and ``stacked`` scenes.
        box_side: side range of the temporary drop box of a pile.
        box_wall_height: height of its walls.
        drop_clearance: gap between a dropped object's lowest point and the pile top.
        settle_time: the most simulated time to wait for rest at the end (s).
        drop_settle_time: the most simulated time to wait for rest after each drop (s).
        rest_speed: linear speed (m/s) under which an object counts as at rest (angular:
            ``rest_speed * 20`` rad/s).
        scale_jitter, color_jitter: per-scene appearance variation (see ``sample_appearance``).
        scatter_margin: gap between footprints of objects of a ``scattered`` scene.
        max_replacements: how many escaped objects may be replaced before the scene is retried.
        max_attempts: how many times a scene is rebuilt before giving up. A retry budget, not a
            setting of the scene: attempt ``k`` draws the same numbers whatever the budget, so a
            scene made within fewer attempts is the same with a larger one (a 2-object pile of
            seed 0 needed more than 12 on one machine: scene 1624). Physics is not bit-identical
            across CPUs, so the attempts a pile needs, and so its outcome, can differ between
            machines; on one machine a seed gives the same scenes.
    """

    time_step: float = 1.0 / 240.0
    solver_iterations: int = 150
    workspace_half: float = 0.19
    table_half: float = 0.6
    min_objects: int = 2
    max_objects: int = 8
    box_side: tuple[float, float] = (0.14, 0.22)
    box_wall_height: float = 0.25
    drop_clearance: float = 0.01
    settle_time: float = 1.5
    drop_settle_time: float = 0.6
    rest_speed: float = 0.01
    scale_jitter: float = 0.05
    color_jitter: float = 0.05
    scatter_margin: float = 0.01
    max_replacements: int = 16
    max_attempts: int = 40

    def __post_init__(self) -> None:
        if not (1 <= self.min_objects <= self.max_objects <= len(CATALOGUE)):
            raise ValueError(
                f"SceneConfig: need 1 <= min_objects <= max_objects <= {len(CATALOGUE)}, got {self.min_objects}, {self.max_objects}"
            )
        if self.workspace_half >= self.table_half:
            raise ValueError("SceneConfig: the workspace must lie inside the table")


def random_quaternion(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """Uniformly random rotation as a quaternion ``(x, y, z, w)``."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    return tuple(float(v) for v in q)


@dataclass
class SceneObject:
    """An object placed in a :class:`PileWorld`."""

    built: BuiltObject
    local_vertices: np.ndarray = field(repr=False)  # (n, 3) object-frame vertices (metres) for footprints

    @property
    def body(self) -> int:
        return self.built.body

    @property
    def spec(self) -> ObjectSpec:
        return self.built.spec


class PileWorld:
    """A PyBullet DIRECT client holding a table and objects. Use as a context manager.

    Args:
        config: physics/layout parameters.
        table_rgb: table colour (RGB in [0, 1]).
    """

    def __init__(self, config: SceneConfig | None = None, table_rgb: tuple[float, float, float] = (0.62, 0.6, 0.56)) -> None:
        pb = import_pybullet()

        self.config = config or SceneConfig()
        self.client = pb.connect(pb.DIRECT)
        if self.client < 0:
            raise SceneGenerationError("could not start a PyBullet DIRECT client")
        pb.setGravity(0.0, 0.0, -9.81, physicsClientId=self.client)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=self.config.time_step,
            numSolverIterations=self.config.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=self.client,
        )
        h = self.config.table_half
        thick = 0.05
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[h, h, thick / 2], physicsClientId=self.client)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[h, h, thick / 2], rgbaColor=[*table_rgb, 1.0], physicsClientId=self.client)
        self.table = pb.createMultiBody(0.0, col, vis, basePosition=[0.0, 0.0, -thick / 2], physicsClientId=self.client)
        pb.changeDynamics(self.table, -1, lateralFriction=0.6, restitution=0.05, physicsClientId=self.client)
        self.objects: list[SceneObject] = []
        self._walls: list[int] = []

    # -- lifetime --------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        pb = import_pybullet()

        if self.client is not None and self.client >= 0:
            try:
                pb.disconnect(physicsClientId=self.client)
            finally:
                self.client = -1

    def __enter__(self) -> "PileWorld":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- objects ----------------------------------------------------------------------
    def add_object(
        self,
        spec: ObjectSpec,
        position: tuple[float, float, float],
        orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
        appearance: Appearance | None = None,
    ) -> SceneObject:
        """Create ``spec`` with its object frame at ``position`` / ``orientation`` (world)."""
        built = build_object(self.client, spec, position, orientation, appearance)
        scale = built.appearance.scale
        verts = np.concatenate([p.scaled(scale).mesh()[0] for p in spec.parts]) - np.asarray(built.com_offset)
        obj = SceneObject(built, verts)
        self.objects.append(obj)
        return obj

    def remove_object(self, obj: SceneObject) -> None:
        """Delete an object from the world."""
        pb = import_pybullet()

        pb.removeBody(obj.body, physicsClientId=self.client)
        self.objects.remove(obj)

    def pose(self, obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
        """World position ``(3,)`` (metres) and quaternion ``(4,)`` ``(x, y, z, w)`` of the object frame."""
        pb = import_pybullet()

        p, q = pb.getBasePositionAndOrientation(obj.body, physicsClientId=self.client)
        return np.asarray(p), np.asarray(q)

    def world_vertices(self, obj: SceneObject, position: np.ndarray | None = None, orientation: tuple | None = None) -> np.ndarray:
        """The object's mesh vertices ``(n, 3)`` in the world at its current (or a given) pose."""
        if position is None or orientation is None:
            position, orientation = self.pose(obj)
        R = quaternion_to_matrix(tuple(orientation))
        return obj.local_vertices @ R.T + np.asarray(position)

    def aabb(self, obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds (min ``(3,)``, max ``(3,)``) of the object's geometry (metres)."""
        v = self.world_vertices(obj)
        return v.min(0), v.max(0)

    def in_workspace(self, obj: SceneObject) -> bool:
        """True if the object's footprint lies inside the workspace square and it is on/above the table."""
        lo, hi = self.aabb(obj)
        w = self.config.workspace_half
        return bool(lo[0] >= -w and lo[1] >= -w and hi[0] <= w and hi[1] <= w and lo[2] > -0.01)

    # -- physics ------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance the simulation by ``n`` steps."""
        pb = import_pybullet()

        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)

    def resting(self, body: int) -> bool:
        """True if ``body`` moves slower than the rest thresholds (``rest_speed`` m/s, ``20 * rest_speed`` rad/s)."""
        pb = import_pybullet()

        lin, ang = pb.getBaseVelocity(body, physicsClientId=self.client)
        return math.hypot(*lin) <= self.config.rest_speed and math.hypot(*ang) <= 20 * self.config.rest_speed

    def at_rest(self) -> bool:
        """True if every object moves slower than the rest thresholds (:meth:`resting`)."""
        return all(self.resting(obj.body) for obj in self.objects)

    def settle(self, max_time: float | None = None, check_every: int = 12) -> bool:
        """Step until all objects rest or ``max_time`` (s, default ``config.settle_time``) passes; True if at rest."""
        max_time = self.config.settle_time if max_time is None else max_time
        steps = int(round(max_time / self.config.time_step))
        done = 0
        while done < steps:
            self.step(check_every)
            done += check_every
            if self.at_rest():
                return True
        return False

    # -- the temporary drop box ------------------------------------------------------------
    def add_box(self, centre: tuple[float, float], side: float) -> None:
        """Four static walls around a square of ``side`` (metres) centred at ``centre`` on the table."""
        pb = import_pybullet()

        t = 0.01
        hgt = self.config.box_wall_height
        cx, cy = centre
        for dx, dy, hx, hy in (
            (side / 2 + t / 2, 0.0, t / 2, side / 2 + t),
            (-side / 2 - t / 2, 0.0, t / 2, side / 2 + t),
            (0.0, side / 2 + t / 2, side / 2 + t, t / 2),
            (0.0, -side / 2 - t / 2, side / 2 + t, t / 2),
        ):
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[hx, hy, hgt / 2], physicsClientId=self.client)
            self._walls.append(pb.createMultiBody(0.0, col, -1, basePosition=[cx + dx, cy + dy, hgt / 2], physicsClientId=self.client))

    def remove_box(self) -> None:
        """Remove the drop box's walls."""
        pb = import_pybullet()

        for w in self._walls:
            pb.removeBody(w, physicsClientId=self.client)
        self._walls = []

    def pile_top(self, centre: tuple[float, float] | None = None, radius: float = math.inf) -> float:
        """Highest object point (metres, world z) among objects whose centre lies within ``radius`` of ``centre``; 0 if none."""
        top = 0.0
        for obj in self.objects:
            p, _ = self.pose(obj)
            if centre is not None and math.hypot(p[0] - centre[0], p[1] - centre[1]) > radius:
                continue
            top = max(top, float(self.aabb(obj)[1][2]))
        return top

    # -- drops ------------------------------------------------------------------------------
    def drop_into_box(
        self,
        spec: ObjectSpec,
        appearance: Appearance,
        centre: tuple[float, float],
        side: float,
        rng: np.random.Generator,
        tilted_fraction: float = 0.3,
    ) -> SceneObject:
        """Place ``spec`` just above the pile inside the box at a random pose that fits in the box, and return it.

        With probability ``1 - tilted_fraction`` the object starts in its design rest pose
        (random yaw, up to 20 deg tilt), otherwise in a uniformly random orientation.
        """
        scale = appearance.scale
        verts = np.concatenate([p.scaled(scale).mesh()[0] for p in spec.parts])
        centroid_design = verts.mean(0)
        half_inner = side / 2 - 0.003
        for _ in range(200):
            if rng.random() < tilted_fraction:
                q = random_quaternion(rng)
            else:
                tilt = math.radians(20.0)
                R = rpy_to_matrix((rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(0, 2 * math.pi)))
                q = matrix_to_quaternion(R)
            R = quaternion_to_matrix(q)
            rv = (verts - centroid_design) @ R.T
            lo, hi = rv.min(0), rv.max(0)
            free_x = half_inner - (hi[0] - lo[0]) / 2
            free_y = half_inner - (hi[1] - lo[1]) / 2
            if free_x < 0 or free_y < 0:
                continue
            # position of the geometric centre; the object frame sits at com_offset from the design origin
            gx = centre[0] + rng.uniform(-free_x, free_x) - (hi[0] + lo[0]) / 2
            gy = centre[1] + rng.uniform(-free_y, free_y) - (hi[1] + lo[1]) / 2
            gz = self.pile_top(centre, side) + self.config.drop_clearance - lo[2]
            obj = self.add_object(spec, (0.0, 0.0, 0.0), q, appearance)
            # shift so that the geometric centre lands at (gx, gy, gz)
            offset = R @ (centroid_design - np.asarray(obj.built.com_offset))
            pos = np.array([gx, gy, gz]) - offset
            self._reset_pose(obj, pos, q)
            return obj
        raise SceneGenerationError(f"could not fit {spec.name!r} into a drop box of side {side:.3f} m")

    def place_flat(self, spec: ObjectSpec, appearance: Appearance, xy: tuple[float, float], yaw: float, lift: float = 0.002) -> SceneObject:
        """Place ``spec`` in its design rest pose turned by ``yaw`` (radians), its lowest point ``lift`` above the table."""
        q = matrix_to_quaternion(rpy_to_matrix((0.0, 0.0, yaw)))
        obj = self.add_object(spec, (0.0, 0.0, 0.0), q, appearance)
        v = self.world_vertices(obj, np.zeros(3), q)
        centre = (v.min(0) + v.max(0)) / 2
        pos = np.array([xy[0] - centre[0], xy[1] - centre[1], lift - v.min(0)[2]])
        self._reset_pose(obj, pos, q)
        return obj

    def footprint(self, obj: SceneObject, position: np.ndarray | None = None, orientation: tuple | None = None) -> np.ndarray:
        """Convex hull ``(k, 2)`` of the object's vertices projected on the table (metres)."""
        import cv2

        v = self.world_vertices(obj, position, orientation)[:, :2]
        return cv2.convexHull(v.astype(np.float32)).reshape(-1, 2).astype(np.float64)

    def _reset_pose(self, obj: SceneObject, pos: np.ndarray, q: tuple) -> None:
        pb = import_pybullet()

        pb.resetBasePositionAndOrientation(obj.body, list(map(float, pos)), list(q), physicsClientId=self.client)
        pb.resetBaseVelocity(obj.body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=self.client)

    # -- relations ---------------------------------------------------------------------------
    def supports(self, min_normal_z: float = 0.3) -> dict[int, set[int]]:
        """For each object body: the bodies it rests on (the table id included), from the last step's contacts.

        A contact between A and B whose normal (pointing from B to A) has a z component above
        ``min_normal_z`` and a positive normal force means A rests on B.
        """
        pb = import_pybullet()

        bodies = {o.body for o in self.objects}
        out: dict[int, set[int]] = {b: set() for b in bodies}
        for b in bodies:
            for c in pb.getContactPoints(bodyA=b, physicsClientId=self.client):
                if c[9] <= 0:
                    continue
                # the normal (on B) points from B towards A
                if c[1] == b:
                    other, nz = c[2], c[7][2]
                else:
                    other, nz = c[1], -c[7][2]
                if other == b:
                    continue
                if nz > min_normal_z:
                    out[b].add(other)
        return out


# --------------------------------------------------------------------------------------
# scene recipes


def _choose_specs(rng: np.random.Generator, n: int) -> list[ObjectSpec]:
    idx = rng.choice(len(CATALOGUE), size=n, replace=False)
    return [CATALOGUE[int(i)] for i in idx]


def _unused_spec(rng: np.random.Generator, world: PileWorld) -> ObjectSpec:
    used = {o.spec.name for o in world.objects}
    free = [s for s in CATALOGUE if s.name not in used]
    return free[int(rng.integers(len(free)))] if free else CATALOGUE[int(rng.integers(len(CATALOGUE)))]


def _scatter(world: PileWorld, specs: list[ObjectSpec], rng: np.random.Generator) -> None:
    """Place objects flat (random yaw) at random non-overlapping positions in the workspace."""
    cfg = world.config
    for spec in specs:
        app = sample_appearance(spec, rng, cfg.scale_jitter, cfg.color_jitter)
        _scatter_one_more(world, spec, app, rng)


def _pile(world: PileWorld, specs: list[ObjectSpec], rng: np.random.Generator, attempt: int = 0) -> tuple[tuple[float, float], float]:
    """Drop objects one by one into a temporary box, remove it, and return the box (centre, side).

    Each retry (``attempt`` > 0) uses a box 20 % narrower than the last, so small piles that
    settled side by side get stacked (down to half the longest object).
    """
    cfg = world.config
    longest = max(float(np.max(s.extents())) for s in specs) * (1 + cfg.scale_jitter)
    lo = max(cfg.box_side[0], longest * 0.75)
    hi = max(lo, cfg.box_side[1])
    side = max(float(rng.uniform(lo, hi)) * 0.8**attempt, 0.5 * longest)
    room = max(cfg.workspace_half - side / 2 - 0.02, 0.0)
    centre = (float(rng.uniform(-room, room)), float(rng.uniform(-room, room)))
    world.add_box(centre, side)
    for spec in specs:
        app = sample_appearance(spec, rng, cfg.scale_jitter, cfg.color_jitter)
        world.drop_into_box(spec, app, centre, side, rng)
        world.settle(cfg.drop_settle_time)
    world.remove_box()
    world.settle()
    return centre, side


def _replace_escaped(world: PileWorld, rng: np.random.Generator, centre: tuple[float, float], side: float, stacked: bool) -> int:
    """Replace objects outside the workspace by unused instances; returns how many were replaced."""
    cfg = world.config
    replaced = 0
    while True:
        out = [o for o in world.objects if not world.in_workspace(o)]
        if not out:
            return replaced
        for o in out:
            world.remove_object(o)
            replaced += 1
            if replaced > cfg.max_replacements:
                raise SceneGenerationError("too many objects left the workspace")
            spec = _unused_spec(rng, world)
            app = sample_appearance(spec, rng, cfg.scale_jitter, cfg.color_jitter)
            if stacked:
                world.add_box(centre, side)
                world.drop_into_box(spec, app, centre, side, rng)
                world.settle(cfg.drop_settle_time)
                world.remove_box()
            else:
                _scatter_one_more(world, spec, app, rng)
        world.settle()


def _scatter_one_more(world: PileWorld, spec: ObjectSpec, app: Appearance, rng: np.random.Generator) -> None:
    from shapely.geometry import Polygon

    cfg = world.config
    others = [Polygon(world.footprint(o)).buffer(cfg.scatter_margin) for o in world.objects]
    for _ in range(300):
        obj = world.place_flat(spec, app, (0.0, 0.0), float(rng.uniform(0.0, 2 * math.pi)))
        fp = world.footprint(obj)
        lo, hi = fp.min(0), fp.max(0)
        w = cfg.workspace_half - 0.005
        if (hi - lo).max() < 2 * w:
            x = rng.uniform(-w - lo[0], w - hi[0])
            y = rng.uniform(-w - lo[1], w - hi[1])
            if not any(Polygon(fp + [x, y]).intersects(q) for q in others):
                p, q = world.pose(obj)
                world._reset_pose(obj, p + [x, y, 0.0], tuple(q))
                return
        world.remove_object(obj)
    raise SceneGenerationError(f"no free place for {spec.name!r} in a scattered scene")


def make_scene(
    kind: SceneKind,
    rng: np.random.Generator,
    config: SceneConfig | None = None,
    n_objects: int | None = None,
) -> PileWorld:
    """Build and settle one scene; the caller owns (and must close) the returned world.

    Args:
        kind: ``"single"`` (1 object), ``"scattered"`` (several objects, none resting on
            another) or ``"stacked"`` (a pile where at least one object rests on another).
        rng: the scene's random generator.
        n_objects: object count; drawn uniformly from ``[min_objects, max_objects]`` if
            ``None`` (always 1 for ``single``).

    Raises:
        SceneGenerationError: if the constraints cannot be met in ``config.max_attempts`` tries.
    """
    cfg = config or SceneConfig()
    if kind not in SCENE_KINDS:
        raise ValueError(f"make_scene: unknown kind {kind!r}; expected one of {SCENE_KINDS}")
    if kind == "single":
        if n_objects not in (None, 1):
            raise ValueError("make_scene: a 'single' scene has exactly 1 object")
        n = 1
    else:
        n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1)) if n_objects is None else int(n_objects)
        if not (1 <= n <= len(CATALOGUE)):
            raise ValueError(f"make_scene: n_objects must be in 1..{len(CATALOGUE)}, got {n}")
    table_rgb = tuple(float(c) for c in np.clip(np.array([0.62, 0.6, 0.56]) * rng.uniform(0.85, 1.15) + rng.uniform(-0.025, 0.025, 3), 0, 1))
    last_error: Exception | None = None
    for attempt in range(cfg.max_attempts):
        world = PileWorld(cfg, table_rgb)
        try:
            specs = _choose_specs(rng, n)
            if kind == "stacked":
                centre, side = _pile(world, specs, rng, attempt)
                _replace_escaped(world, rng, centre, side, stacked=True)
                sup = world.supports()
                bodies = {o.body for o in world.objects}
                if n > 1 and not any(s & bodies for s in sup.values()):
                    raise SceneGenerationError("the pile settled without any object on another")
            else:
                _scatter(world, specs, rng)
                world.settle()
                _replace_escaped(world, rng, (0.0, 0.0), 0.0, stacked=False)
                sup = world.supports()
                bodies = {o.body for o in world.objects}
                if any(s & bodies for s in sup.values()):
                    raise SceneGenerationError("objects of a scattered scene ended on each other")
            if len(world.objects) != n:
                raise SceneGenerationError(f"scene has {len(world.objects)} objects, expected {n}")
            return world
        except SceneGenerationError as err:
            last_error = err
            world.close()
    raise SceneGenerationError(f"could not build a {kind!r} scene with {n} objects in {cfg.max_attempts} attempts: {last_error}")
