"""Grasp labels validated in simulation: image-space candidates, tried with the simulated gripper.

For each top-layer object, candidate grasp rectangles ``(cx, cy, w, h, theta)`` are drawn on
its visible mask (centres along the object's long axis, closing directions mostly across
it, some at random), the opening ``w`` from the mask's extent along the closing line plus a
margin, ``h`` the finger width, both converted to pixels at the object's depth. Each
candidate becomes a 3D top-down grasp through the camera intrinsics and pose (TCP a little
below the object's top surface, never below the table) and is tried by
:class:`~stackgrasp.simulation.gripper.SimGripper`; successful trials are positive labels,
failed ones negative (Cornell's cpos / cneg).

Rectangles follow DESIGN.md section 2: ``theta`` in [0, 180) degrees CCW on screen is the
closing direction, ``w`` the opening along it, ``h`` the jaw size.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from stackgrasp.simulation.bullet import import_pybullet
from stackgrasp.simulation.camera import SimCamera
from stackgrasp.simulation.gripper import GripperConfig, SimGripper
from stackgrasp.simulation.labels import ObjectLabel
from stackgrasp.simulation.scene import PileWorld

__all__ = ["GraspCandidate", "GraspConfig", "GraspLabel", "holding_chain", "label_grasps", "move_out_of_scene", "sample_grasp_candidates"]


@dataclass(frozen=True)
class GraspConfig:
    """Grasp sampling parameters.

    Attributes:
        trials_per_object: candidates tried per top-layer object.
        across_fraction: share of candidates whose closing direction is near the object's
            short axis (the rest have a random direction).
        angle_jitter_deg: standard deviation of the closing direction around the short axis.
        opening_margin: opening beyond the object's width (metres).
        grasp_depth, depth_fraction: the TCP goes ``max(grasp_depth, depth_fraction * h)``
            below the object's top, ``h`` being the top's height above what the depth image
            shows under the finger pads (so tall objects are held below their equator), but
            not below that surface.
        min_tcp_height: lowest TCP height above the table top (metres).
        min_bite: the fingertips go at least this far below the object's top, even when the
            depth image shows neighbours that high under the pads (they are then pushed).
        palm_clearance: the fingertips go at most ``finger_length - palm_clearance`` below the
            object's top, so the palm does not land on a tall object.
        gripper: gripper geometry and motion.
        alone: judge each grasp on the object as it lies, alone: what holds it where it lies
            (the objects it touches or rests on, and what those rest on, down to the table)
            stays in place, so a target lying on others keeps its support, but the gripper
            passes through those (collision filtering); every other object plays no part and
            is moved out of the scene for the trial. The fingertips' height comes from the
            object itself (no lower than its underside along the closing line, found by
            upward rays with the others out of the way) and the table: the Jacquard-style
            validity of a grasp on that object. ``False`` tries it in the pile, so that
            grasps whose fingers hit neighbours fail (collision-aware labels).
    """

    trials_per_object: int = 12
    across_fraction: float = 0.75
    angle_jitter_deg: float = 10.0
    opening_margin: float = 0.02
    grasp_depth: float = 0.02
    depth_fraction: float = 0.6
    min_tcp_height: float = 0.0015
    min_bite: float = 0.008
    palm_clearance: float = 0.005
    gripper: GripperConfig = field(default_factory=GripperConfig)
    alone: bool = True


@dataclass(frozen=True)
class GraspCandidate:
    """A grasp in the image and in the world.

    ``rect`` ``(5,)``: ``(cx, cy, w, h, theta)`` pixels/degrees; ``tcp`` ``(3,)`` world metres;
    ``yaw`` closing direction in the world (radians about +z); ``opening`` metres.
    """

    rect: np.ndarray
    tcp: np.ndarray
    yaw: float
    opening: float


@dataclass(frozen=True)
class GraspLabel:
    """A tried candidate: ``success``, the trial ``outcome``, whether other objects were touched and
    how far the target had moved before the gripper first touched it."""

    instance_id: int
    rect: np.ndarray
    success: bool
    outcome: str
    touched_others: bool
    target_shift: float = 0.0  # metres the target had moved when the gripper first touched it

    def to_dict(self) -> dict:
        return {
            "rect": [float(v) for v in self.rect],
            "success": self.success,
            "outcome": self.outcome,
            "touched_others": self.touched_others,
            "target_shift": round(float(self.target_shift), 6),
        }


def _run_length(mask: np.ndarray, c: np.ndarray, d: np.ndarray, max_len: float) -> tuple[float, float]:
    """Extent (pixels) of the mask run through ``c`` along unit direction ``d``: (negative side, positive side)."""
    H, W = mask.shape
    ext = []
    for sgn in (-1.0, 1.0):
        t, gap, last = 0.0, 0, 0.0
        while t < max_len:
            t += 0.5
            x, y = c + sgn * t * d
            xi, yi = int(round(x)), int(round(y))
            inside = 0 <= xi < W and 0 <= yi < H and mask[yi, xi]
            if inside:
                last, gap = t, 0
            else:
                gap += 1
                if gap > 4:  # 2 px of background ends the run
                    break
        ext.append(last)
    return ext[0], ext[1]


def _highest_under_fingers(
    depth: np.ndarray, camera: SimCamera, centre: np.ndarray, d: np.ndarray, perp: np.ndarray,
    opening_px: float, thick_px: float, width_px: float,
) -> float:
    """Highest world z (metres) the depth image shows under the two finger pads of a candidate."""
    H, W = depth.shape
    T = camera.T_world_cam
    best = -math.inf
    for sgn in (-1.0, 1.0):
        along = np.linspace(opening_px / 2, opening_px / 2 + max(thick_px, 1.0), 3)
        across = np.linspace(-width_px / 2, width_px / 2, 5)
        pts = centre + sgn * along[:, None, None] * d + across[None, :, None] * perp
        pts = pts.reshape(-1, 2)
        ij = np.round(pts).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
        if not ok.any():
            continue
        z = depth[ij[ok, 1], ij[ok, 0]].astype(np.float64)
        valid = np.isfinite(z) & (z > 0)
        if not valid.any():
            continue
        p_cam = camera.intrinsics.backproject(pts[ok][valid], z[valid])
        best = max(best, float((p_cam @ T[:3, :3].T + T[:3, 3])[:, 2].max()))
    return best


def sample_grasp_candidates(
    mask: np.ndarray,
    depth: np.ndarray,
    camera: SimCamera,
    rng: np.random.Generator,
    n: int,
    config: GraspConfig | None = None,
    floor: Callable[[np.ndarray], float] | None = None,
) -> list[GraspCandidate]:
    """Up to ``n`` candidates on one object's visible mask ``(H, W)`` bool, with the scene depth ``(H, W)`` metres.

    ``floor``, if given, maps world points ``(k, 3)`` on a candidate's closing segment to the
    lowest point (world z, metres) of the object above them (``-inf`` if none): the fingertips
    then stay at least 2 mm above it, so they close on the object rather than under it when
    nothing in the depth image stops them there (alone mode, where the fingers pass through
    the object's supports).
    """
    from stackgrasp.geometry import fit_rbox

    cfg = config or GraspConfig()
    gcfg = cfg.gripper
    if mask.shape != depth.shape:
        raise ValueError(f"sample_grasp_candidates: mask {mask.shape} and depth {depth.shape} differ")
    if not mask.any():
        return []
    intr = camera.intrinsics
    T = camera.T_world_cam
    cx, cy, L, Wd, theta = (float(v) for v in fit_rbox(mask))
    long_dir = np.array([math.cos(math.radians(theta)), -math.sin(math.radians(theta))])
    short_dir = np.array([-long_dir[1], long_dir[0]])
    ys, xs = np.nonzero(mask)
    z_obj = float(np.median(depth[ys, xs]))
    px_per_m = intr.fx / z_obj
    out: list[GraspCandidate] = []
    tries = 0
    while len(out) < n and tries < 20 * n:
        tries += 1
        c = np.array([cx, cy]) + long_dir * rng.uniform(-0.42, 0.42) * L + short_dir * rng.uniform(-0.2, 0.2) * Wd
        ci = np.round(c).astype(int)
        if not (0 <= ci[0] < mask.shape[1] and 0 <= ci[1] < mask.shape[0]) or not mask[ci[1], ci[0]]:
            continue
        if rng.random() < cfg.across_fraction:
            ang = theta + 90.0 + rng.normal(0.0, cfg.angle_jitter_deg)
        else:
            ang = rng.uniform(0.0, 180.0)
        ang %= 180.0
        d = np.array([math.cos(math.radians(ang)), -math.sin(math.radians(ang))])
        perp = np.array([-d[1], d[0]])
        half_h_px = gcfg.finger_width * px_per_m / 2
        lo = hi = 0.0
        for off in (-half_h_px * 0.8, 0.0, half_h_px * 0.8):
            a, b = _run_length(mask, c + perp * off, d, gcfg.max_opening * px_per_m)
            lo, hi = max(lo, a), max(hi, b)
        centre = c + d * (hi - lo) / 2  # centre the jaws on the object's run
        width_m = (lo + hi) / px_per_m
        opening = min(width_m + cfg.opening_margin, gcfg.max_opening)
        # the object's top near the grasp centre, as the camera sees it
        r = max(2, int(half_h_px / 2))
        u0, v0 = np.round(centre).astype(int)
        win = (slice(max(v0 - r, 0), v0 + r + 1), slice(max(u0 - r, 0), u0 + r + 1))
        wd = depth[win][mask[win]]
        if wd.size == 0:
            continue
        z_top_cam = float(np.min(wd))
        p_cam = intr.backproject(centre, z_top_cam)
        p_world = T[:3, :3] @ p_cam + T[:3, 3]
        # fingers stop above whatever the depth image shows under their pads (collision-aware depth)
        under = _highest_under_fingers(depth, camera, centre, d, perp, opening * px_per_m, gcfg.finger_thickness * px_per_m, 2 * half_h_px)
        if floor is not None:
            along = np.linspace(-0.5, 0.5, 9)[:, None, None] * (opening * px_per_m) * d
            across = np.linspace(-half_h_px, half_h_px, 3)[None, :, None] * perp
            line_px = (centre + along + across).reshape(-1, 2)
            line_world = intr.backproject(line_px, np.full(len(line_px), z_top_cam)) @ T[:3, :3].T + T[:3, 3]
            under = max(under, float(floor(line_world)))
        tcp = p_world.copy()
        z_top = p_world[2]
        bite = max(cfg.grasp_depth, cfg.depth_fraction * (z_top - under))  # below the equator of tall objects
        bite = min(bite, gcfg.finger_length - cfg.palm_clearance)  # no deeper than the fingers reach: the palm stays above the top
        tcp[2] = min(max(cfg.min_tcp_height, z_top - bite, under + 0.002), z_top - cfg.min_bite)
        tcp[2] = max(tcp[2], cfg.min_tcp_height)
        d_world = T[:3, :3] @ np.array([d[0], d[1], 0.0])
        yaw = math.atan2(d_world[1], d_world[0])
        rect = np.array([centre[0], centre[1], opening * intr.fx / z_top_cam, gcfg.finger_width * intr.fx / z_top_cam, ang])
        out.append(GraspCandidate(rect=rect, tcp=tcp, yaw=yaw, opening=opening))
    return out


def label_grasps(
    world: PileWorld,
    camera: SimCamera,
    seg: np.ndarray,
    depth: np.ndarray,
    labels: list[ObjectLabel],
    rng: np.random.Generator,
    config: GraspConfig | None = None,
) -> list[GraspLabel]:
    """Try candidates on every top-layer object; the world is restored to its current state afterwards.

    Args:
        seg: ``(H, W)`` body ids of the scene render; depth: ``(H, W)`` clean depth (metres).
        labels: the scene's object labels (only top-layer ones get grasps).
    """
    pb = import_pybullet()

    cfg = config or GraspConfig()
    gripper = SimGripper(world.client, cfg.gripper)
    state = pb.saveState(physicsClientId=world.client)
    results: list[GraspLabel] = []
    table = seg == world.table
    table_depth = float(np.median(depth[table])) if table.any() else float(np.nanmax(depth))
    # who holds whom, from the contacts (with forces) of one step taken from this state and undone:
    # the contacts of the last step are not part of a saved state, and may be from before a restore
    world.step(1)
    support = world.supports()
    contacts = world.supports(min_normal_z=-2.0)  # every contact, whatever its direction
    pb.restoreState(stateId=state, physicsClientId=world.client)
    try:
        for lab in labels:
            if not lab.top_layer:
                continue
            mask = seg == lab.body
            others = {o.body for o in world.objects if o.body != lab.body}
            pb.restoreState(stateId=state, physicsClientId=world.client)  # the scene as rendered, not as the last trial left it
            if cfg.alone:
                seen = np.where(mask, depth, table_depth).astype(depth.dtype)
                move_out_of_scene(world, others)  # for the underside rays only; restored below
                cands = sample_grasp_candidates(
                    mask, seen, camera, rng, cfg.trials_per_object, cfg, floor=lambda pts, b=lab.body: _underside(world, b, pts)
                )
            else:
                cands = sample_grasp_candidates(mask, depth, camera, rng, cfg.trials_per_object, cfg)
            # alone: the gripper passes through what holds the target (what it touches or rests on,
            # and what those rest on ...); objects outside that chain play no part in the trial and
            # are moved away, which makes each physics step several times cheaper
            chain = holding_chain(support, lab.body, contacts.get(lab.body, set())) if cfg.alone else set()
            for cand in cands:
                pb.restoreState(stateId=state, physicsClientId=world.client)
                if cfg.alone:
                    move_out_of_scene(world, others - chain)
                res = gripper.try_grasp(world, lab.body, cand.tcp, cand.yaw, cand.opening, ignore=chain if cfg.alone else None)
                results.append(GraspLabel(lab.instance_id, cand.rect, res.success, res.outcome, res.touched_others, res.target_shift))
    finally:
        pb.restoreState(stateId=state, physicsClientId=world.client)
        gripper.park()
        pb.removeState(state, physicsClientId=world.client)
        pb.removeBody(gripper.body, physicsClientId=world.client)
    return results


def holding_chain(support: dict[int, set[int]], body: int, touching: set[int] = frozenset()) -> set[int]:
    """The objects that hold ``body`` where it lies: those it touches (``touching``: any contact,
    e.g. a neighbour it leans on) and those it or they rest on, directly or through others (the
    table excluded)."""
    chain: set[int] = {b for b in touching if b in support and b != body}
    todo = [body, *chain]
    while todo:
        for b in support.get(todo.pop(), set()):
            if b in support and b not in chain and b != body:  # objects only: the table is not a key
                chain.add(b)
                todo.append(b)
    return chain


def move_out_of_scene(world: PileWorld, bodies: set[int]) -> None:
    """Put ``bodies`` far away below the table (out of every ray's and camera's reach)."""
    pb = import_pybullet()

    for k, b in enumerate(sorted(bodies)):
        pb.resetBasePositionAndOrientation(b, [100.0 + 2.0 * k, 100.0, -50.0], [0, 0, 0, 1], physicsClientId=world.client)


def _underside(world: PileWorld, body: int, points: np.ndarray) -> float:
    """Lowest world z (metres) where vertical rays up through ``points`` ``(k, 3)`` (from just above the
    table top) first hit ``body``; ``-inf`` if none does. Other objects must be out of the way."""
    pb = import_pybullet()

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    start = np.c_[pts[:, :2], np.full(len(pts), 0.0005)]
    end = np.c_[pts[:, :2], np.full(len(pts), 1.0)]
    hits = pb.rayTestBatch(start.tolist(), end.tolist(), physicsClientId=world.client)
    z = [h[3][2] for h in hits if h[0] == body]
    return float(min(z)) if z else -math.inf
