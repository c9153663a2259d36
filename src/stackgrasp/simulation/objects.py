"""The object catalogue: the paper's 10 categories and 22 instances, built from generated geometry.

Each instance (Table 1 of the paper: wrench 2, brush 2, tape 2, plastic 3, sticks 2, mouse 2,
pen 3, pliers 2, knife 2, screwdriver 2) is an :class:`ObjectSpec`: a list of :class:`Part`
(boxes, cylinders, capsules, spheres, convex meshes and tape rings), a mass (kg), friction
coefficients and named colours. Sizes are those of real tools (metres); every object fits an
85 mm parallel gripper across its width when lying on the table.

Design frame of a spec: the object lying in its usual rest pose, z up, long axis along x.
:func:`build_object` turns a spec into a PyBullet multibody: all primitives form one link
(a compound shape), each mesh or ring part its own link joined by a fixed joint. The body
frame reported by PyBullet (``getBasePositionAndOrientation``) is the centre of mass of the
heaviest link with the design axes -- that is the *object frame* of the saved 6D poses.
Mass is spread over the parts by volume x relative density; each link's inertia is computed
exactly from the part meshes (products of inertia are dropped).
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from stackgrasp.simulation.bullet import import_pybullet
from stackgrasp.simulation import meshes as M

__all__ = [
    "CATEGORIES",
    "CATALOGUE",
    "GRIPPER_MAX_OPENING",
    "Appearance",
    "BuiltObject",
    "ObjectSpec",
    "Part",
    "build_object",
    "catalogue_digest",
    "get_spec",
    "instances_of",
    "sample_appearance",
]

CATEGORIES: tuple[str, ...] = (
    "wrench",
    "brush",
    "tape",
    "plastic",
    "sticks",
    "mouse",
    "pen",
    "pliers",
    "knife",
    "screwdriver",
)
"""Class names in the order of the paper's Table 1; the class id is the index."""

GRIPPER_MAX_OPENING = 0.085
"""Stroke of a Robotiq 2F-85 (metres)."""

PartKind = Literal["box", "cylinder", "capsule", "sphere", "mesh", "ring"]
_PRIMITIVES = ("box", "cylinder", "capsule", "sphere")
_HALF_PI = math.pi / 2


@dataclass(frozen=True)
class Part:
    """One rigid piece of an object, in the object's design frame.

    ``dims`` by ``kind``: box ``(sx, sy, sz)`` full extents; cylinder and capsule
    ``(radius, length)`` along the part's z (a capsule's length excludes its caps); sphere
    ``(radius,)``; ring ``(r_out, r_in, height)`` around z; mesh: ``vertices`` ``(n, 3)`` of a
    *convex* solid (its collision shape is their convex hull) with ``faces``.
    ``pos`` (metres) and ``rpy`` (radians) place the part; ``color`` names an entry of the
    spec's ``colors``; ``density`` is relative (only ratios between parts matter).
    """

    kind: PartKind
    dims: tuple[float, ...] = ()
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    color: str = "body"
    density: float = 1.0
    vertices: tuple[tuple[float, float, float], ...] | None = None
    faces: tuple[tuple[int, int, int], ...] | None = None

    def mesh(self) -> M.Mesh:
        """Closed triangle mesh of the part in the design frame (metres)."""
        d = self.dims
        if self.kind == "box":
            m = M.box_mesh(d)
        elif self.kind == "cylinder":
            m = M.cylinder_mesh(d[0], d[1])
        elif self.kind == "capsule":
            m = M.capsule_mesh(d[0], d[1])
        elif self.kind == "sphere":
            m = M.sphere_mesh(d[0])
        elif self.kind == "ring":
            m = M.annulus_mesh(d[0], d[1], d[2])
        elif self.kind == "mesh":
            if self.vertices is None or self.faces is None:
                raise ValueError("Part(kind='mesh') needs vertices and faces")
            m = (np.asarray(self.vertices, dtype=np.float64), np.asarray(self.faces, dtype=np.int64))
        else:
            raise ValueError(f"Part: unknown kind {self.kind!r}")
        return M.transform_mesh(m, self.pos, self.rpy)

    def scaled(self, s: float) -> "Part":
        """The part scaled uniformly by ``s`` about the design origin."""
        verts = None if self.vertices is None else tuple(tuple(float(c) * s for c in v) for v in self.vertices)
        return replace(self, dims=tuple(x * s for x in self.dims), pos=tuple(x * s for x in self.pos), vertices=verts)


@dataclass(frozen=True)
class ObjectSpec:
    """One physical object instance of the catalogue.

    Attributes:
        name: unique instance name, e.g. ``"wrench_combination_13mm"``.
        category: one of :data:`CATEGORIES`.
        parts: the rigid pieces (design frame, metres).
        mass: total mass (kg).
        colors: named RGB colours in [0, 1] used by the parts.
        friction: lateral (Coulomb) friction coefficient against the table and other objects.
        rolling_friction, spinning_friction: PyBullet's rolling/spinning friction (metres).
    """

    name: str
    category: str
    parts: tuple[Part, ...]
    mass: float
    colors: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    friction: float = 0.5
    rolling_friction: float = 0.0005
    spinning_friction: float = 0.001

    def __post_init__(self) -> None:
        if self.category not in CATEGORIES:
            raise ValueError(f"ObjectSpec {self.name!r}: unknown category {self.category!r}; expected one of {CATEGORIES}")
        missing = {p.color for p in self.parts} - set(self.colors)
        if missing:
            raise ValueError(f"ObjectSpec {self.name!r}: parts use undefined colours {sorted(missing)}")

    @property
    def class_id(self) -> int:
        """Index of :attr:`category` in :data:`CATEGORIES`."""
        return CATEGORIES.index(self.category)

    def vertices(self) -> np.ndarray:
        """All part-mesh vertices ``(n, 3)`` in the design frame (metres)."""
        return np.concatenate([p.mesh()[0] for p in self.parts], axis=0)

    def extents(self) -> np.ndarray:
        """Axis-aligned extents ``(3,)`` of the object in its design frame (metres)."""
        v = self.vertices()
        return v.max(0) - v.min(0)

    def grasp_width(self) -> float:
        """Smallest width across the object seen from above, lying in its design pose (metres).

        Computed over 180 rotations of the footprint's convex hull; a parallel gripper can
        grasp it top-down if this is below its opening.
        """
        xy = self.vertices()[:, :2]
        best = math.inf
        for t in np.linspace(0.0, math.pi, 180, endpoint=False):
            proj = xy @ np.array([math.cos(t), math.sin(t)])
            best = min(best, float(proj.max() - proj.min()))
        return best


# --------------------------------------------------------------------------------------
# per-scene appearance


@dataclass(frozen=True)
class Appearance:
    """Per-scene variation of an object: uniform ``scale`` and jittered RGBA ``colors``."""

    scale: float
    colors: dict[str, tuple[float, float, float, float]]


def _jitter_rgb(rgb: tuple[float, float, float], rng: np.random.Generator, amount: float) -> tuple[float, float, float, float]:
    h, s, v = colorsys.rgb_to_hsv(*rgb)
    h = (h + rng.uniform(-amount, amount) * 0.5) % 1.0
    s = float(np.clip(s * (1 + rng.uniform(-2 * amount, 2 * amount)), 0.0, 1.0))
    v = float(np.clip(v * (1 + rng.uniform(-2 * amount, 2 * amount)), 0.0, 1.0))
    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    return (float(r), float(g), float(b), 1.0)


def sample_appearance(spec: ObjectSpec, rng: np.random.Generator, scale_jitter: float = 0.05, color_jitter: float = 0.05) -> Appearance:
    """Scale uniform in ``[1 - scale_jitter, 1 + scale_jitter]``; hue/saturation/value jittered by ~``color_jitter``."""
    scale = float(rng.uniform(1 - scale_jitter, 1 + scale_jitter)) if scale_jitter > 0 else 1.0
    colors = {k: (_jitter_rgb(v, rng, color_jitter) if color_jitter > 0 else (*v, 1.0)) for k, v in sorted(spec.colors.items())}
    return Appearance(scale=scale, colors=colors)


def nominal_appearance(spec: ObjectSpec) -> Appearance:
    """Unit scale and the catalogue colours."""
    return Appearance(1.0, {k: (*v, 1.0) for k, v in spec.colors.items()})


# --------------------------------------------------------------------------------------
# building PyBullet bodies


@dataclass(frozen=True)
class BuiltObject:
    """A spec instantiated in a PyBullet client.

    ``com_offset`` is the design-frame position (metres, after scaling) of the object
    frame's origin, so a design-frame point ``p`` is at ``p - com_offset`` in the object frame.
    """

    body: int
    spec: ObjectSpec
    appearance: Appearance
    com_offset: tuple[float, float, float]
    link_count: int


def _ring_boxes(r_out: float, r_in: float, height: float, n: int = 16) -> list[tuple[tuple[float, float, float], tuple[float, float, float], float]]:
    """Collision boxes ``(half_extents, centre, yaw)`` approximating a ring around z."""
    r_mid = (r_out + r_in) / 2
    thick = r_out - r_in
    length = 2 * r_out * math.tan(math.pi / n)
    out = []
    for k in range(n):
        a = 2 * math.pi * k / n
        out.append(((thick / 2, length / 2, height / 2), (r_mid * math.cos(a), r_mid * math.sin(a), 0.0), a))
    return out


def _compose(R1: np.ndarray, yaw: float) -> np.ndarray:
    return R1 @ M.rpy_to_matrix((0.0, 0.0, yaw))


@dataclass
class _Link:
    parts: list[Part]
    mass: float = 0.0
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))
    second: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))


def _link_groups(parts: tuple[Part, ...]) -> list[list[Part]]:
    prims = [p for p in parts if p.kind in _PRIMITIVES]
    others = [[p] for p in parts if p.kind not in _PRIMITIVES]
    return ([prims] if prims else []) + others


def _mass_links(spec: ObjectSpec, scale: float) -> list[_Link]:
    parts = tuple(p.scaled(scale) for p in spec.parts)
    links = [_Link(g) for g in _link_groups(parts)]
    total = 0.0
    for link in links:
        for p in link.parts:
            vol, c, C = M.mass_properties(p.mesh())
            w = vol * p.density
            link.mass += w
            link.com = link.com + w * c
            link.second = link.second + p.density * C
        total += link.mass
    mass = spec.mass * scale**3
    for link in links:
        k = mass / total
        link.com = link.com / link.mass
        link.mass *= k
        link.second = link.second * k
    return links


def build_object(
    client: int,
    spec: ObjectSpec,
    position: tuple[float, float, float],
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
    appearance: Appearance | None = None,
) -> BuiltObject:
    """Create the multibody of ``spec`` in PyBullet client ``client``.

    Args:
        position: world position (metres) of the object frame (see module doc).
        orientation: world orientation quaternion ``(x, y, z, w)`` of the object frame.
        appearance: scale and colours; the catalogue's nominal look if ``None``.
    """
    pb = import_pybullet()

    app = appearance or nominal_appearance(spec)
    links = _mass_links(spec, app.scale)
    base_i = int(np.argmax([l.mass for l in links]))
    origin = links[base_i].com.copy()
    order = [base_i] + [i for i in range(len(links)) if i != base_i]

    def rgba(p: Part) -> list[float]:
        return list(app.colors[p.color])

    col_ids: list[int] = []
    vis_ids: list[int] = []
    for i in order:
        link = links[i]
        ps = link.parts
        if ps[0].kind in _PRIMITIVES:
            types, half, radii, lengths, poss, orns, colors = [], [], [], [], [], [], []
            for p in ps:
                R = M.rpy_to_matrix(p.rpy)
                q = M.matrix_to_quaternion(R)
                pos = list(np.asarray(p.pos) - origin)
                if p.kind == "box":
                    types.append(pb.GEOM_BOX)
                    half.append([d / 2 for d in p.dims])
                    radii.append(0.0)
                    lengths.append(0.0)
                elif p.kind in ("cylinder", "capsule"):
                    types.append(pb.GEOM_CYLINDER if p.kind == "cylinder" else pb.GEOM_CAPSULE)
                    half.append([0.0, 0.0, 0.0])
                    radii.append(p.dims[0])
                    lengths.append(p.dims[1])
                else:
                    types.append(pb.GEOM_SPHERE)
                    half.append([0.0, 0.0, 0.0])
                    radii.append(p.dims[0])
                    lengths.append(0.0)
                poss.append(pos)
                orns.append(list(q))
                colors.append(rgba(p))
            col = pb.createCollisionShapeArray(
                types, radii=radii, halfExtents=half, lengths=lengths,
                collisionFramePositions=poss, collisionFrameOrientations=orns, physicsClientId=client,
            )
            vis = pb.createVisualShapeArray(
                types, radii=radii, halfExtents=half, lengths=lengths,
                visualFramePositions=poss, visualFrameOrientations=orns, rgbaColors=colors, physicsClientId=client,
            )
        else:
            p = ps[0]
            V, F = p.mesh()
            V = V - origin
            vis = pb.createVisualShape(
                pb.GEOM_MESH, vertices=V.tolist(), indices=F.reshape(-1).tolist(), rgbaColor=rgba(p), physicsClientId=client
            )
            if p.kind == "ring":
                r_out, r_in, h = p.dims
                R = M.rpy_to_matrix(p.rpy)
                boxes = _ring_boxes(r_out, r_in, h)
                col = pb.createCollisionShapeArray(
                    [pb.GEOM_BOX] * len(boxes),
                    halfExtents=[list(b[0]) for b in boxes],
                    collisionFramePositions=[list(R @ np.asarray(b[1]) + np.asarray(p.pos) - origin) for b in boxes],
                    collisionFrameOrientations=[list(M.matrix_to_quaternion(_compose(R, b[2]))) for b in boxes],
                    physicsClientId=client,
                )
            else:
                col = pb.createCollisionShape(pb.GEOM_MESH, vertices=V.tolist(), physicsClientId=client)
        if col < 0 or vis < 0:
            raise RuntimeError(f"build_object: PyBullet could not create the shapes of {spec.name!r} (link {i})")
        col_ids.append(col)
        vis_ids.append(vis)

    n_children = len(order) - 1
    base = links[base_i]
    body = pb.createMultiBody(
        baseMass=base.mass,
        baseCollisionShapeIndex=col_ids[0],
        baseVisualShapeIndex=vis_ids[0],
        basePosition=list(position),
        baseOrientation=list(orientation),
        linkMasses=[links[i].mass for i in order[1:]],
        linkCollisionShapeIndices=col_ids[1:],
        linkVisualShapeIndices=vis_ids[1:],
        linkPositions=[[0.0, 0.0, 0.0]] * n_children,
        linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * n_children,
        linkInertialFramePositions=[list(links[i].com - origin) for i in order[1:]],
        linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * n_children,
        linkParentIndices=[0] * n_children,
        linkJointTypes=[pb.JOINT_FIXED] * n_children,
        linkJointAxis=[[0.0, 0.0, 1.0]] * n_children,
        physicsClientId=client,
    )
    if body < 0:
        raise RuntimeError(f"build_object: PyBullet could not create the body of {spec.name!r}")
    for li, i in zip([-1] + list(range(n_children)), order):
        link = links[i]
        C = link.second - link.mass * np.outer(link.com, link.com)
        inertia = np.trace(C) * np.eye(3) - C
        diag = np.maximum(np.diag(inertia), 1e-9)
        pb.changeDynamics(
            body, li,
            localInertiaDiagonal=diag.tolist(),
            lateralFriction=spec.friction,
            rollingFriction=spec.rolling_friction * app.scale,
            spinningFriction=spec.spinning_friction * app.scale,
            restitution=0.05,
            physicsClientId=client,
        )
    return BuiltObject(body=body, spec=spec, appearance=app, com_offset=tuple(float(x) for x in origin), link_count=n_children + 1)


# --------------------------------------------------------------------------------------
# the catalogue

_RX90 = (_HALF_PI, 0.0, 0.0)  # a cylinder's z axis turned onto -y: an axle along y
_RY90 = (0.0, _HALF_PI, 0.0)  # a cylinder's z axis turned onto x


def _convex(mesh: M.Mesh, color: str, density: float = 1.0) -> Part:
    V, F = mesh
    return Part(
        "mesh", color=color, density=density,
        vertices=tuple(tuple(float(c) for c in v) for v in V), faces=tuple(tuple(int(i) for i in f) for f in F),
    )


def _xcyl(radius: float, length: float, x0: float, color: str, y: float = 0.0, z: float = 0.0, density: float = 1.0, kind: str = "cylinder") -> Part:
    """Cylinder (or capsule) along x from ``x0`` to ``x0 + length``."""
    return Part(kind, (radius, length), (x0 + length / 2, y, z), _RY90, color, density)


def _wrench(name: str, length: float, jaw: float, thick: float, colors: dict, mass: float) -> ObjectSpec:
    """Combination spanner: open jaw at +x (head turned 15 deg), ring end with a hole at -x."""
    shank_w = 0.8 * jaw + 0.006
    r_in = 0.58 * jaw
    r_out = r_in + 0.35 * jaw + 0.003
    ring_x = -length / 2 + r_out
    head_len = 1.25 * jaw
    head_x = length / 2 - head_len / 2
    shank_len = (head_x - head_len * 0.35) - (ring_x + r_out * 0.7)
    shank_x = (ring_x + r_out * 0.7) + shank_len / 2
    prong_w = 0.42 * jaw + 0.002
    tilt = math.radians(15.0)
    c, s = math.cos(tilt), math.sin(tilt)

    def head(dx: float, dy: float) -> tuple[float, float, float]:
        return (head_x + c * dx - s * dy, s * dx + c * dy, 0.0)

    parts = (
        Part("box", (shank_len, shank_w, thick), (shank_x, 0.0, 0.0), color="metal"),
        Part("ring", (r_out, r_in, thick * 1.25), (ring_x, 0.0, 0.0), color="metal"),
        # head: back plate across the jaw and two prongs
        Part("box", (0.35 * jaw + 0.003, jaw + 2 * prong_w, thick * 1.1), head(-head_len / 2 + 0.175 * jaw, 0.0), (0.0, 0.0, tilt), "metal"),
        Part("box", (head_len * 0.8, prong_w, thick * 1.1), head(0.1 * head_len, (jaw + prong_w) / 2), (0.0, 0.0, tilt), "metal"),
        Part("box", (head_len * 0.8, prong_w, thick * 1.1), head(0.1 * head_len, -(jaw + prong_w) / 2), (0.0, 0.0, tilt), "metal"),
    )
    return ObjectSpec(name, "wrench", parts, mass, colors, friction=0.4)


def _pliers(name: str, handle_len: float, jaw_len: float, jaw_w0: float, jaw_w1: float, grip: tuple, mass: float, spread_deg: float = 4.5) -> ObjectSpec:
    """Pliers lying flat: tapered closed jaws at +x, pivot at the origin, two diverging handles at -x."""
    t = 0.010
    jaws = M.prism_mesh(np.array([[0.0, -jaw_w0 / 2], [jaw_len, -jaw_w1 / 2], [jaw_len, jaw_w1 / 2], [0.0, jaw_w0 / 2]]), t)
    parts: list[Part] = [
        _convex(jaws, "metal", density=1.0),
        Part("cylinder", (0.011, t * 1.25), (0.0, 0.0, 0.0), color="metal"),
    ]
    a = math.radians(spread_deg)
    neck = 0.03
    for sgn in (1.0, -1.0):
        # metal neck, then the plastic grip, each along a direction at +-spread from -x
        d = np.array([-math.cos(a), sgn * math.sin(a)])
        y0 = sgn * 0.003
        c_neck = d * (neck / 2) + np.array([0.0, y0])
        parts.append(Part("box", (neck, 0.010, t * 0.9), (float(c_neck[0]), float(c_neck[1]), 0.0), (0.0, 0.0, math.atan2(d[1], d[0])), "metal"))
        c_grip = d * (neck + handle_len / 2) + np.array([0.0, y0])
        parts.append(Part("capsule", (0.0075, handle_len), (float(c_grip[0]), float(c_grip[1]), 0.0), (0.0, _HALF_PI, math.atan2(d[1], d[0])), "grip", density=0.4))
    return ObjectSpec(name, "pliers", tuple(parts), mass, {"metal": (0.62, 0.63, 0.66), "grip": grip}, friction=0.6)


def _screwdriver(name: str, handle_r: float, handle_len: float, shaft_r: float, shaft_len: float, tip: str, colors: dict, mass: float) -> ObjectSpec:
    x0 = -(handle_len + shaft_len) / 2
    parts = [
        _xcyl(handle_r, handle_len * 0.82, x0, "handle", density=0.3),
        _xcyl(handle_r * 0.8, handle_len * 0.18, x0 + handle_len * 0.82, "handle", density=0.3),  # tapered collar
        Part("sphere", (handle_r * 0.85,), (x0 + 0.25 * handle_r, 0.0, 0.0), color="handle", density=0.3),  # rounded end
        _xcyl(shaft_r, shaft_len, x0 + handle_len, "metal", density=2.0),
    ]
    tip_x = x0 + handle_len + shaft_len
    if tip == "flat":
        parts.append(Part("box", (0.008, shaft_r * 2.2, shaft_r * 0.8), (tip_x, 0.0, 0.0), color="metal", density=2.0))
    else:
        parts.append(_xcyl(shaft_r * 0.7, 0.006, tip_x - 0.002, "metal", density=2.0))
    # flats on the handle (real handles have ridges) keep it from rolling forever
    for ang in (0.0, 2 * math.pi / 3, 4 * math.pi / 3):
        parts.append(
            Part("box", (handle_len * 0.6, 0.004, 0.003), (x0 + handle_len * 0.42, handle_r * math.sin(ang), handle_r * math.cos(ang)), (ang, 0.0, 0.0), "ridge", density=0.3)
        )
    return ObjectSpec(name, "screwdriver", tuple(parts), mass, colors, friction=0.5, rolling_friction=0.002)


def _pen_ballpoint() -> ObjectSpec:
    L, r = 0.14, 0.0052
    x0 = -L / 2
    parts = (
        _xcyl(r, 0.095, x0 + 0.01, "body", density=0.6),
        _xcyl(r * 1.1, 0.045, x0 + 0.095, "cap", density=0.6),
        Part("box", (0.035, 0.0025, 0.0015), (x0 + 0.11, 0.0, r * 1.1 + 0.0007), color="cap", density=0.6),  # clip
        _xcyl(r * 0.55, 0.01, x0, "metal", density=2.0, kind="cylinder"),  # tip cone approximation
        _xcyl(r * 0.9, 0.004, x0 + L - 0.001, "cap", density=0.6),  # end plug
    )
    return ObjectSpec("pen_ballpoint_blue", "pen", parts, 0.010, {"body": (0.72, 0.78, 0.88), "cap": (0.08, 0.15, 0.55), "metal": (0.75, 0.75, 0.7)}, friction=0.45, rolling_friction=0.002)


def _pen_marker() -> ObjectSpec:
    L, r = 0.135, 0.0088
    x0 = -L / 2
    parts = (
        _xcyl(r, 0.095, x0, "body", density=0.6),
        _xcyl(r * 1.08, 0.045, x0 + 0.09, "cap", density=0.6),
        Part("box", (0.03, 0.004, 0.002), (x0 + 0.11, 0.0, r * 1.08 + 0.0009), color="cap", density=0.6),
        _xcyl(r * 0.8, 0.004, x0 - 0.002, "cap", density=0.6),
    )
    return ObjectSpec("pen_marker_red", "pen", parts, 0.018, {"body": (0.93, 0.93, 0.9), "cap": (0.8, 0.1, 0.1)}, friction=0.45, rolling_friction=0.002)


def _pen_pencil() -> ObjectSpec:
    L, af = 0.165, 0.0072  # length, across flats
    R = af / math.sqrt(3)  # hexagon circumradius
    # turned by 30 deg so that, lying, the pencil rests on a flat face
    hexagon = M.ellipse(R, R, 6) @ np.array([[math.cos(math.pi / 6), math.sin(math.pi / 6)], [-math.sin(math.pi / 6), math.cos(math.pi / 6)]])
    body_len = L - 0.018 - 0.014
    x0 = -L / 2 + 0.014
    # hexagonal prism along x: extrude along z then turn z onto x
    hex_prism = M.transform_mesh(M.prism_mesh(hexagon, body_len), (x0 + body_len / 2, 0.0, 0.0), (0.0, _HALF_PI, 0.0))
    cone_rings = [
        np.column_stack([hexagon, np.zeros(6)]),
        np.column_stack([hexagon * 0.25, np.full(6, 0.016)]),
        np.column_stack([hexagon * 0.05, np.full(6, 0.018)]),
    ]
    tip = M.transform_mesh(M.loft_mesh(cone_rings), (x0 + body_len, 0.0, 0.0), (0.0, _HALF_PI, 0.0))
    parts = (
        Part("mesh", color="body", density=0.6, vertices=tuple(map(tuple, hex_prism[0])), faces=tuple(map(tuple, hex_prism[1]))),
        Part("mesh", color="wood", density=0.6, vertices=tuple(map(tuple, tip[0])), faces=tuple(map(tuple, tip[1]))),
        _xcyl(0.0036, 0.007, x0 - 0.007, "metal", density=1.5),
        _xcyl(0.0034, 0.007, x0 - 0.014, "eraser", density=1.0),
    )
    return ObjectSpec(
        "pen_pencil_hb", "pen", parts, 0.006,
        {"body": (0.95, 0.75, 0.1), "wood": (0.85, 0.7, 0.5), "metal": (0.7, 0.7, 0.65), "eraser": (0.95, 0.55, 0.6)}, friction=0.5,
    )


def _tape(name: str, r_out: float, r_in: float, width: float, colors: dict, mass: float) -> ObjectSpec:
    core = 0.003 if r_in > 0.025 else 0.0
    parts = [Part("ring", (r_out, r_in + core, width), color="tape")]
    if core:
        parts.append(Part("ring", (r_in + core, r_in, width * 1.01), color="core", density=0.5))
    return ObjectSpec(name, "tape", tuple(parts), mass, colors, friction=0.7, rolling_friction=0.002)


def _mouse(name: str, L: float, W: float, H: float, colors: dict, mass: float) -> ObjectSpec:
    """Computer mouse: a convex dome (higher towards the back) with a scroll wheel on top."""
    n = 28
    rings = []
    hump = -0.12 * L  # the highest point lies behind the centre
    zs = np.linspace(0.0, 1.0, 7)
    for u in zs:
        shrink = math.sqrt(max(1.0 - u**2, 0.0))
        shrink = max(shrink, 0.08)
        ring = M.ellipse(L / 2 * shrink, W / 2 * shrink * (0.95 + 0.05 * (1 - u)), n, cx=hump * u)
        rings.append(np.column_stack([ring, np.full(n, H * u)]))
    body = M.loft_mesh(rings)
    # height of the dome surface at the wheel (front third, on the centre line)
    xw = 0.22 * L
    zw = H * math.sqrt(max(1.0 - ((xw - hump * 0.6) / (L / 2)) ** 2, 0.0))
    parts = (
        _convex(body, "body"),
        Part("cylinder", (0.0065, 0.006), (xw, 0.0, zw - 0.0035), _RX90, "wheel", density=1.2),
    )
    return ObjectSpec(name, "mouse", parts, mass, colors, friction=0.5)


def _build_catalogue() -> tuple[ObjectSpec, ...]:
    metal = (0.76, 0.77, 0.8)
    specs: list[ObjectSpec] = [
        # --- wrench (2): combination spanners 13 mm / 17 mm, 150 / 200 mm long
        _wrench("wrench_combination_13mm", 0.150, 0.013, 0.0055, {"metal": metal}, 0.075),
        _wrench("wrench_combination_17mm", 0.200, 0.017, 0.0065, {"metal": (0.58, 0.6, 0.63)}, 0.14),
        # --- brush (2)
        ObjectSpec(
            "brush_paint_25mm", "brush",
            (
                _xcyl(0.0065, 0.125, -0.105, "wood", density=0.6, kind="capsule"),
                Part("box", (0.028, 0.025, 0.009), (0.034, 0.0, 0.0), color="metal", density=2.0),
                Part("box", (0.034, 0.024, 0.007), (0.064, 0.0, 0.0), color="bristle", density=0.3),
            ),
            0.035, {"wood": (0.75, 0.45, 0.2), "metal": (0.8, 0.8, 0.78), "bristle": (0.2, 0.15, 0.1)}, friction=0.6,
        ),
        ObjectSpec(
            "brush_scrub", "brush",
            (
                Part("box", (0.15, 0.05, 0.022), (0.0, 0.0, 0.018), color="block", density=0.7),
                Part("box", (0.13, 0.04, 0.016), (0.0, 0.0, -0.001), color="bristle", density=0.3),
                Part("cylinder", (0.024, 0.004), (0.0, 0.0, 0.0305), color="block", density=0.7),
            ),
            0.09, {"block": (0.55, 0.3, 0.12), "bristle": (0.9, 0.85, 0.6)}, friction=0.7,
        ),
        # --- tape (2): a roll of masking tape and one of electrical tape (holes through)
        _tape("tape_masking", 0.041, 0.028, 0.024, {"tape": (0.9, 0.82, 0.6), "core": (0.6, 0.45, 0.3)}, 0.06),
        _tape("tape_electrical", 0.028, 0.0185, 0.019, {"tape": (0.08, 0.12, 0.45)}, 0.03),
        # --- plastic (3): a small water bottle, a toy brick, a food container. The paper's objects are
        # chosen graspable by the parallel gripper (its section 3.2); the container's 70 mm lid leaves
        # 7.5 mm on each side in the 85 mm stroke (a 120 x 80 mm lid, 2.5 mm, was lifted alone only
        # from within 2 mm of its middle, and in half of the loop's attempts on it).
        ObjectSpec(
            "plastic_bottle", "plastic",
            (
                _xcyl(0.031, 0.13, -0.09, "body", density=0.3),
                _xcyl(0.022, 0.02, 0.04, "body", density=0.3),
                _xcyl(0.014, 0.01, 0.06, "body", density=0.3),
                _xcyl(0.0155, 0.013, 0.07, "cap", density=0.8),
            ),
            0.035, {"body": (0.7, 0.85, 0.95), "cap": (0.1, 0.35, 0.85)}, friction=0.45, rolling_friction=0.003,
        ),
        ObjectSpec(
            "plastic_brick_2x4", "plastic",
            (Part("box", (0.0635, 0.0317, 0.0192), color="body"),)
            + tuple(
                Part("cylinder", (0.0047, 0.0045), ((i - 1.5) * 0.0159, (j - 0.5) * 0.0159, 0.0192 / 2 + 0.00225), color="body")
                for i in range(4)
                for j in range(2)
            ),
            0.025, {"body": (0.85, 0.12, 0.1)}, friction=0.5,
        ),
        ObjectSpec(
            "plastic_container", "plastic",
            (
                Part("box", (0.105, 0.065, 0.036), (0.0, 0.0, 0.0), color="body", density=0.3),
                Part("box", (0.11, 0.07, 0.007), (0.0, 0.0, 0.0215), color="lid", density=0.6),
            ),
            0.06, {"body": (0.92, 0.93, 0.95), "lid": (0.15, 0.65, 0.35)}, friction=0.5,
        ),
        # --- sticks (2): a glue stick and a wooden stick
        ObjectSpec(
            "sticks_glue", "sticks",
            (
                _xcyl(0.0125, 0.07, -0.045, "body", density=0.8),
                _xcyl(0.013, 0.028, 0.025, "cap", density=0.5),
                _xcyl(0.0105, 0.006, -0.05, "cap", density=0.5),
            ),
            0.035, {"body": (0.95, 0.95, 0.9), "cap": (0.2, 0.3, 0.75)}, friction=0.5, rolling_friction=0.003,
        ),
        ObjectSpec(
            "sticks_wooden",
            "sticks",
            (_convex(M.transform_mesh(M.loft_mesh([
                np.column_stack([np.array([[-0.0045, -0.0045], [0.0045, -0.0045], [0.0045, 0.0045], [-0.0045, 0.0045]]), np.zeros(4)]),
                np.column_stack([np.array([[-0.003, -0.003], [0.003, -0.003], [0.003, 0.003], [-0.003, 0.003]]), np.full(4, 0.235)]),
            ]), (-0.1175, 0.0, 0.0), (0.0, _HALF_PI, 0.0)), "wood"),),
            # 12 g: a hardwood stick of this size (13 cm^3 at 0.9 g/cm^3). At 8 g (pine) the simulated
            # fingers lost it, lying flat, in 6 of 11 grasps across it (they close to ~0 mm with the
            # stick squeezed out: Bullet's contact solver and the 6:1 finger-to-object mass ratio);
            # at 12 g in none (tests/test_simulation_grasps.py).
            0.012, {"wood": (0.82, 0.64, 0.4)}, friction=0.55,
        ),
        # --- mouse (2)
        _mouse("mouse_wired_black", 0.115, 0.062, 0.038, {"body": (0.1, 0.1, 0.11), "wheel": (0.35, 0.35, 0.38)}, 0.09),
        _mouse("mouse_wireless_white", 0.098, 0.057, 0.034, {"body": (0.88, 0.88, 0.9), "wheel": (0.2, 0.2, 0.22)}, 0.065),
        # --- pen (3)
        _pen_ballpoint(),
        _pen_marker(),
        _pen_pencil(),
        # --- pliers (2): combination and long-nose
        _pliers("pliers_combination", 0.11, 0.045, 0.024, 0.014, (0.8, 0.1, 0.1), 0.24),
        _pliers("pliers_long_nose", 0.10, 0.058, 0.018, 0.005, (0.1, 0.3, 0.8), 0.17, spread_deg=4.0),
        # --- knife (2): kitchen knife and utility knife
        ObjectSpec(
            "knife_kitchen", "knife",
            (
                Part("box", (0.105, 0.022, 0.015), (-0.07, 0.0, 0.0), color="handle", density=0.5),
                _convex(M.prism_mesh(np.array([[-0.0175, -0.012], [0.09, -0.011], [0.135, 0.006], [0.14, 0.010], [-0.0175, 0.013]]), 0.003), "blade", 2.5),
            ),
            0.11, {"handle": (0.12, 0.1, 0.09), "blade": (0.82, 0.83, 0.85)}, friction=0.45,
        ),
        ObjectSpec(
            "knife_utility", "knife",
            (
                Part("box", (0.13, 0.024, 0.016), (0.0, 0.0, 0.0), color="body", density=0.7),
                Part("box", (0.03, 0.008, 0.004), (0.0, 0.0, 0.01), color="slider", density=0.7),
                _convex(M.prism_mesh(np.array([[0.065, -0.004], [0.083, -0.004], [0.072, 0.004], [0.065, 0.004]]), 0.003), "blade", 2.5),
            ),
            0.075, {"body": (0.95, 0.8, 0.05), "slider": (0.15, 0.15, 0.15), "blade": (0.8, 0.8, 0.82)}, friction=0.5,
        ),
        # --- screwdriver (2)
        _screwdriver("screwdriver_flat_6mm", 0.015, 0.095, 0.003, 0.10, "flat", {"handle": (0.85, 0.15, 0.1), "ridge": (0.15, 0.15, 0.15), "metal": metal}, 0.075),
        _screwdriver("screwdriver_phillips_ph1", 0.0125, 0.08, 0.0025, 0.08, "phillips", {"handle": (0.95, 0.8, 0.1), "ridge": (0.1, 0.1, 0.1), "metal": metal}, 0.05),
    ]
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise RuntimeError("object catalogue: duplicate instance names")
    return tuple(specs)


CATALOGUE: tuple[ObjectSpec, ...] = _build_catalogue()
"""The 22 object instances (ordered by category as in :data:`CATEGORIES`)."""

_BY_NAME = {s.name: s for s in CATALOGUE}


def get_spec(name: str) -> ObjectSpec:
    """The catalogue instance called ``name``."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown object instance {name!r}; known: {', '.join(sorted(_BY_NAME))}") from None


def instances_of(category: str) -> list[ObjectSpec]:
    """All catalogue instances of a category."""
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; expected one of {CATEGORIES}")
    return [s for s in CATALOGUE if s.category == category]


def catalogue_digest() -> str:
    """A short fingerprint of every physical property of :data:`CATALOGUE` (parts, masses,
    frictions): results simulated with another catalogue are not mixed with this one's."""
    import hashlib
    import json
    from dataclasses import asdict

    text = json.dumps([asdict(s) for s in CATALOGUE], sort_keys=True, default=float)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
