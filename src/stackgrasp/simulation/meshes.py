"""Small closed triangle meshes generated in code (no asset files) and their mass properties.

All meshes are ``(V, F)``: vertices ``(n, 3)`` float64 metres and faces ``(m, 3)`` int64
vertex indices, counter-clockwise seen from outside (outward normals), closed.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "Mesh",
    "annulus_mesh",
    "box_mesh",
    "capsule_mesh",
    "cylinder_mesh",
    "ellipse",
    "loft_mesh",
    "mass_properties",
    "prism_mesh",
    "quaternion_to_matrix",
    "rpy_to_matrix",
    "matrix_to_quaternion",
    "sphere_mesh",
    "transform_mesh",
]

Mesh = tuple[np.ndarray, np.ndarray]


def rpy_to_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    """Rotation matrix of roll-pitch-yaw (radians, PyBullet's convention ``Rz(yaw) Ry(pitch) Rx(roll)``)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def matrix_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """Rotation matrix (3, 3) -> unit quaternion ``(x, y, z, w)`` (PyBullet order)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return tuple(float(v) for v in q)

def quaternion_to_matrix(q: tuple[float, float, float, float]) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` -> rotation matrix (3, 3)."""
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def transform_mesh(mesh: Mesh, pos: tuple[float, float, float], rpy: tuple[float, float, float]) -> Mesh:
    """Mesh rotated by ``rpy`` (radians) then translated by ``pos`` (metres)."""
    V, F = mesh
    return V @ rpy_to_matrix(rpy).T + np.asarray(pos, dtype=np.float64), F


def ellipse(a: float, b: float, n: int = 24, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    """Counter-clockwise polygon ``(n, 2)`` approximating an ellipse with semi-axes ``a`` (x), ``b`` (y)."""
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    return np.stack([cx + a * np.cos(t), cy + b * np.sin(t)], axis=1)


def loft_mesh(rings: list[np.ndarray]) -> Mesh:
    """Closed mesh through rings of points ``(k, 3)`` (each counter-clockwise seen from +z, stacked bottom to top).

    Consecutive rings are joined by quads, the first and last ring are closed by fans. A ring
    of coincident points makes a cone tip. Suitable for convex solids of revolution/extrusion.
    """
    if len(rings) < 2:
        raise ValueError("loft_mesh: need at least two rings")
    k = len(rings[0])
    if any(len(r) != k for r in rings) or k < 3:
        raise ValueError("loft_mesh: all rings need the same number (>= 3) of points")
    V = np.concatenate([np.asarray(r, dtype=np.float64) for r in rings], axis=0)
    faces = []
    for j in range(len(rings) - 1):
        for i in range(k):
            a, b = j * k + i, j * k + (i + 1) % k
            c, d = (j + 1) * k + (i + 1) % k, (j + 1) * k + i
            faces += [(a, b, c), (a, c, d)]
    top = (len(rings) - 1) * k
    for i in range(1, k - 1):
        faces.append((0, i + 1, i))
        faces.append((top, top + i, top + i + 1))
    return V, np.asarray(faces, dtype=np.int64)


def prism_mesh(polygon: np.ndarray, thickness: float) -> Mesh:
    """Extrusion of a convex CCW polygon ``(k, 2)`` (metres) along z, centred on z = 0."""
    poly = np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2:
        raise ValueError(f"prism_mesh: polygon must be (k, 2), got {poly.shape}")
    area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    if area2 < 0:
        poly = poly[::-1]
    h = thickness / 2
    lo = np.column_stack([poly, np.full(len(poly), -h)])
    hi = np.column_stack([poly, np.full(len(poly), h)])
    return loft_mesh([lo, hi])


def box_mesh(size: tuple[float, float, float]) -> Mesh:
    """Box with full extents ``size`` (metres), centred at the origin."""
    sx, sy, sz = (s / 2 for s in size)
    return prism_mesh(np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]), 2 * sz)


def cylinder_mesh(radius: float, length: float, n: int = 24) -> Mesh:
    """Cylinder along z, centred at the origin."""
    return prism_mesh(ellipse(radius, radius, n), length)


def sphere_mesh(radius: float, n: int = 16) -> Mesh:
    """UV sphere centred at the origin."""
    return capsule_mesh(radius, 0.0, n)


def capsule_mesh(radius: float, length: float, n: int = 16) -> Mesh:
    """Capsule along z: a cylinder of ``length`` (metres) with hemispherical caps of ``radius``."""
    m = max(3, n // 4 + 1)
    lower = [(-length / 2, phi) for phi in np.linspace(-math.pi / 2, 0.0, m)]
    upper = [(length / 2, phi) for phi in np.linspace(0.0, math.pi / 2, m)]
    if length <= 0:
        upper = upper[1:]
    rings = []
    for z0, phi in lower + upper:
        r = radius * math.cos(phi)
        rings.append(np.column_stack([ellipse(r, r, n), np.full(n, z0 + radius * math.sin(phi))]))
    return loft_mesh(rings)


def annulus_mesh(r_out: float, r_in: float, height: float, n: int = 48) -> Mesh:
    """Ring (tape roll) around z: outer radius, inner radius, height (metres), centred at the origin."""
    if not (0 < r_in < r_out):
        raise ValueError(f"annulus_mesh: need 0 < r_in < r_out, got r_in={r_in}, r_out={r_out}")
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    h = height / 2
    # vertex blocks: outer-bottom, outer-top, inner-bottom, inner-top
    V = np.concatenate(
        [np.column_stack([r * c, r * s, np.full(n, z)]) for r, z in ((r_out, -h), (r_out, h), (r_in, -h), (r_in, h))]
    )
    ob, ot, ib, it = 0, n, 2 * n, 3 * n
    F = []
    for i in range(n):
        j = (i + 1) % n
        F += [(ob + i, ob + j, ot + j), (ob + i, ot + j, ot + i)]  # outer wall, normal outwards
        F += [(ib + i, it + j, ib + j), (ib + i, it + i, it + j)]  # inner wall, normal towards the axis
        F += [(ot + i, ot + j, it + j), (ot + i, it + j, it + i)]  # top
        F += [(ob + i, ib + j, ob + j), (ob + i, ib + i, ib + j)]  # bottom
    return V, np.asarray(F, dtype=np.int64)


def mass_properties(mesh: Mesh) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume (m^3), centroid ``(3,)`` and second moment ``integral x x^T dV`` ``(3, 3)`` about the origin.

    Exact for a closed, outward-oriented triangle mesh (sum over tetrahedra with the origin).
    """
    V, F = mesh
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))  # 6 x signed tetra volumes
    vols = vol6 / 6.0
    volume = float(vols.sum())
    if volume <= 0:
        raise ValueError(f"mass_properties: mesh has non-positive volume {volume:.3g} (faces inward or not closed)")
    centroid = (vols[:, None] * (a + b + c) / 4.0).sum(0) / volume
    s = a + b + c
    # integral over tetra (0, a, b, c) of x x^T = V/20 * (a a^T + b b^T + c c^T + s s^T)
    outer = (
        np.einsum("i,ij,ik->jk", vols, a, a)
        + np.einsum("i,ij,ik->jk", vols, b, b)
        + np.einsum("i,ij,ik->jk", vols, c, c)
        + np.einsum("i,ij,ik->jk", vols, s, s)
    ) / 20.0
    return volume, centroid, outer
