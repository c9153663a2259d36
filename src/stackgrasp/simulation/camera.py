"""A simulated top-down RGB-D camera with RealSense-D415-like intrinsics.

Conventions (DESIGN.md section 2): pixels with x right, y down, pixel *centres* at integer
coordinates (pixel ``(u, v)`` covers ``[u-0.5, u+0.5] x [v-0.5, v+0.5]``); the camera optical
frame has x right, y down, z forward; ``T_a_b`` maps points in frame b to frame a; depth is
float32 metres along the optical axis (z, not the ray length), 0 or NaN = missing.

Intrinsics of record (:func:`d415_intrinsics`): a D415 colour stream at 640x480 has
fx = fy ~= 616 px and the principal point at the image centre (the 1920x1080 sensor,
HFOV 69.4 deg, centre-cropped to 4:3 and scaled by 4/9). The 416x416 image is the centre
480x480 square of that stream resized by 416/480, so at 416x416:
``fx = fy = 616 * 416 / 480 = 533.87 px``, ``cx = cy = 207.5 px`` (field of view 42.6 deg).

Rendering uses PyBullet's CPU ``ER_TINY_RENDERER`` (works in DIRECT mode, no display). The
OpenGL projection matrix is built from the intrinsics so that a point projects to exactly
the pixel the pinhole model predicts, and the z-buffer is converted to metric depth with the
near/far planes of that matrix.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from stackgrasp.simulation.bullet import import_pybullet

__all__ = [
    "CameraIntrinsics",
    "LightSettings",
    "RenderOutput",
    "SimCamera",
    "add_depth_noise",
    "d415_intrinsics",
    "look_at_pose",
    "projection_matrix",
    "top_down_pose",
    "view_matrix",
    "zbuffer_to_depth",
]

D415_COLOR_FX_640 = 616.0
"""Focal length (px) of a D415 colour stream at 640x480."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels; ``cx, cy`` with pixel centres at integer coordinates."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraIntrinsics: image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"CameraIntrinsics: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` in the optical frame (metres) -> pixels ``(..., 2)`` (x, y)."""
        pts = np.asarray(points_cam, dtype=np.float64)
        if pts.shape[-1] != 3:
            raise ValueError(f"project: expected points of shape (..., 3), got {pts.shape}")
        z = pts[..., 2]
        if np.any(z <= 0):
            raise ValueError("project: every point must lie in front of the camera (z > 0)")
        return np.stack([self.fx * pts[..., 0] / z + self.cx, self.fy * pts[..., 1] / z + self.cy], axis=-1)

    def backproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` with depths ``(...)`` (metres, along z) -> points ``(..., 3)`` in the optical frame."""
        uv = np.asarray(pixels, dtype=np.float64)
        z = np.asarray(depth, dtype=np.float64)
        if uv.shape[-1] != 2:
            raise ValueError(f"backproject: expected pixels of shape (..., 2), got {uv.shape}")
        x = (uv[..., 0] - self.cx) / self.fx * z
        y = (uv[..., 1] - self.cy) / self.fy * z
        return np.stack([x, y, np.broadcast_to(z, x.shape)], axis=-1)

    def to_dict(self) -> dict:
        """JSON-ready dict with ``width, height, fx, fy, cx, cy`` and the matrix ``K``."""
        d = asdict(self)
        d["K"] = self.K.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CameraIntrinsics":
        """Inverse of :meth:`to_dict` (``K`` is ignored if present)."""
        try:
            return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]))
        except KeyError as err:
            raise ValueError(f"CameraIntrinsics.from_dict: missing key {err.args[0]!r}") from None


def d415_intrinsics(size: int = 416) -> CameraIntrinsics:
    """D415-like intrinsics of a ``size x size`` image: the centre 480x480 of the 640x480 colour stream, resized.

    ``fx = fy = 616 * size / 480``, principal point at the image centre ``(size - 1) / 2``.
    """
    if size <= 0:
        raise ValueError(f"d415_intrinsics: size must be positive, got {size}")
    f = D415_COLOR_FX_640 * size / 480.0
    c = (size - 1) / 2.0
    return CameraIntrinsics(size, size, f, f, c, c)


# --------------------------------------------------------------------------------------
# poses and OpenGL matrices

_GL_FROM_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])


def look_at_pose(eye: np.ndarray, target: np.ndarray, down: np.ndarray) -> np.ndarray:
    """``T_world_cam`` (4x4) of an optical frame at ``eye`` looking at ``target``; image y along ``down``.

    ``down`` is projected orthogonal to the viewing direction; it must not be parallel to it.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye  # viewing direction
    n = np.linalg.norm(z)
    if n == 0:
        raise ValueError("look_at_pose: eye and target coincide")
    z = z / n
    y = np.asarray(down, dtype=np.float64)
    y = y - z * float(y @ z)
    ny = np.linalg.norm(y)
    if ny < 1e-9:
        raise ValueError("look_at_pose: 'down' is parallel to the viewing direction")
    y = y / ny
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def top_down_pose(height: float, target: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """``T_world_cam`` of a camera ``height`` metres above ``target`` looking straight down.

    Image x runs along world +x and image y along world -y (so the image is the table seen
    from above with world y pointing up on screen).
    """
    if height <= 0:
        raise ValueError(f"top_down_pose: height must be positive, got {height}")
    t = np.asarray(target, dtype=np.float64)
    return look_at_pose(t + np.array([0.0, 0.0, height]), t, np.array([0.0, -1.0, 0.0]))


def view_matrix(T_world_cam: np.ndarray) -> list[float]:
    """PyBullet view matrix (16 floats, column-major) of a camera with optical-frame pose ``T_world_cam``."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"view_matrix: expected a 4x4 pose, got shape {T.shape}")
    V = _GL_FROM_OPTICAL @ np.linalg.inv(T)
    return V.flatten(order="F").tolist()


def projection_matrix(intr: CameraIntrinsics, near: float, far: float, sampling: str = "tiny") -> list[float]:
    """PyBullet/OpenGL projection matrix (16 floats, column-major) that reproduces ``intr`` exactly.

    A point ``(X, Y, Z)`` in the optical frame lands at pixel ``(fx X/Z + cx, fy Y/Z + cy)``
    with pixel centres at integer coordinates, rows top to bottom as PyBullet returns them.

    ``sampling`` names the renderer's rasterisation rule: ``"tiny"`` (PyBullet's
    TinyRenderer samples column ``i`` at viewport x = ``i`` and returned row ``r`` at viewport
    y = ``H - 1 - r``, measured from the bottom) or ``"gl"`` (OpenGL: pixel centres at
    ``i + 0.5``). Measured, not assumed: ``tests/test_simulation_camera.py`` renders a box and
    checks its pixels against the pinhole projection.
    """
    if not (0 < near < far):
        raise ValueError(f"projection_matrix: need 0 < near < far, got near={near}, far={far}")
    if sampling == "tiny":
        ox, oy = 0.0, 1.0
    elif sampling == "gl":
        ox, oy = 0.5, 0.5
    else:
        raise ValueError(f"projection_matrix: sampling must be 'tiny' or 'gl', got {sampling!r}")
    W, H = intr.width, intr.height
    P = np.zeros((4, 4))
    # x_ndc = 2 (u + ox) / W - 1 and y_ndc = 1 - 2 (v + oy) / H, with u = fx X/Z + cx, v = fy Y/Z + cy
    P[0, 0] = 2.0 * intr.fx / W
    P[0, 2] = 1.0 - 2.0 * (intr.cx + ox) / W
    P[1, 1] = 2.0 * intr.fy / H
    P[1, 2] = 2.0 * (intr.cy + oy) / H - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P.flatten(order="F").tolist()


def zbuffer_to_depth(zbuf: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL z-buffer values in [0, 1] -> metric depth along the optical axis (float32 metres)."""
    z = np.asarray(zbuf, dtype=np.float64)
    return (far * near / (far - (far - near) * z)).astype(np.float32)


# --------------------------------------------------------------------------------------
# rendering


@dataclass(frozen=True)
class LightSettings:
    """TinyRenderer lighting: ``direction`` (world, towards the light), colour, coefficients, shadows."""

    direction: tuple[float, float, float] = (0.3, 0.4, 1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    distance: float = 2.0
    ambient: float = 0.55
    diffuse: float = 0.45
    specular: float = 0.05
    shadow: bool = True

    @classmethod
    def random(cls, rng: np.random.Generator) -> "LightSettings":
        """Jittered lighting: light from a random direction within ~40 deg of vertical, varied intensity."""
        az = rng.uniform(0.0, 2 * math.pi)
        tilt = rng.uniform(0.0, math.radians(40.0))
        d = (math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt))
        warm = rng.uniform(-0.05, 0.05)
        color = (1.0, 1.0 - abs(warm) * 0.5, 1.0 - warm - abs(warm) * 0.5)
        return cls(
            direction=d,
            color=tuple(float(c) for c in np.clip(color, 0.0, 1.0)),
            ambient=float(rng.uniform(0.45, 0.65)),
            diffuse=float(rng.uniform(0.3, 0.5)),
            specular=float(rng.uniform(0.0, 0.15)),
            shadow=bool(rng.random() < 0.8),
        )


@dataclass
class RenderOutput:
    """One camera frame.

    Attributes:
        rgb: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` float32 metres along the optical axis.
        seg: ``(H, W)`` int32 PyBullet body ids, -1 where no body; ``None`` if not rendered.
    """

    rgb: np.ndarray
    depth: np.ndarray
    seg: np.ndarray | None = field(default=None)


class SimCamera:
    """A camera in a PyBullet client: fixed intrinsics and pose, renders RGB, metric depth and body ids.

    Args:
        client: PyBullet physics client id.
        intrinsics: pinhole intrinsics (pixels).
        T_world_cam: 4x4 pose of the optical frame in the world (metres).
        near, far: clipping planes (metres); depth beyond ``far`` reads ``far``.
    """

    def __init__(
        self,
        client: int,
        intrinsics: CameraIntrinsics,
        T_world_cam: np.ndarray,
        near: float = 0.1,
        far: float = 2.0,
    ) -> None:
        self.client = client
        self.intrinsics = intrinsics
        self.T_world_cam = np.asarray(T_world_cam, dtype=np.float64).copy()
        self.near = float(near)
        self.far = float(far)
        self._view = view_matrix(self.T_world_cam)
        self._proj = projection_matrix(intrinsics, self.near, self.far)

    @property
    def T_cam_world(self) -> np.ndarray:
        """Inverse of :attr:`T_world_cam`."""
        return np.linalg.inv(self.T_world_cam)

    def project_world(self, points_world: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` (metres) -> pixels ``(..., 2)``."""
        pts = np.asarray(points_world, dtype=np.float64)
        T = self.T_cam_world
        cam = pts @ T[:3, :3].T + T[:3, 3]
        return self.intrinsics.project(cam)

    def render(self, light: LightSettings | None = None, segmentation: bool = True) -> RenderOutput:
        """Render the current scene with the CPU TinyRenderer."""
        pb = import_pybullet()

        light = light or LightSettings()
        intr = self.intrinsics
        flags = 0 if segmentation else pb.ER_NO_SEGMENTATION_MASK
        _, _, rgba, zbuf, seg = pb.getCameraImage(
            intr.width,
            intr.height,
            viewMatrix=self._view,
            projectionMatrix=self._proj,
            lightDirection=list(light.direction),
            lightColor=list(light.color),
            lightDistance=light.distance,
            shadow=int(light.shadow),
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular,
            renderer=pb.ER_TINY_RENDERER,
            flags=flags,
            physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(intr.height, intr.width, 4)[..., :3].copy()
        depth = zbuffer_to_depth(np.asarray(zbuf, dtype=np.float64).reshape(intr.height, intr.width), self.near, self.far)
        seg_arr = np.asarray(seg, dtype=np.int32).reshape(intr.height, intr.width).copy() if segmentation else None
        return RenderOutput(rgb=rgb, depth=depth, seg=seg_arr)


def add_depth_noise(
    depth: np.ndarray,
    rng: np.random.Generator,
    fx: float,
    baseline: float = 0.055,
    subpixel: float = 0.08,
    edge_threshold: float = 0.01,
    edge_dropout: float = 0.4,
    random_dropout: float = 0.002,
) -> np.ndarray:
    """D415-like depth noise: axial noise growing with z^2, holes at depth edges and random holes.

    The axial standard deviation of an active-stereo camera is ``z^2 * subpixel / (fx * baseline)``
    (D415: baseline 55 mm, ~0.08 px sub-pixel disparity error), plus a little spatially
    correlated (2x2-block) noise. Pixels at depth discontinuities larger than
    ``edge_threshold`` metres drop out (set to 0) with probability ``edge_dropout``; any pixel
    drops with probability ``random_dropout``.

    Args:
        depth: ``(H, W)`` float metres (0 / NaN kept missing).
        rng: source of randomness.
        fx: focal length of the depth image (pixels).

    Returns:
        ``(H, W)`` float32 metres, 0 = missing.
    """
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0)
    if d.ndim != 2:
        raise ValueError(f"add_depth_noise: expected a (H, W) depth image, got shape {d.shape}")
    H, W = d.shape
    sigma = d**2 * subpixel / (fx * baseline)
    white = rng.standard_normal((H, W))
    block = rng.standard_normal(((H + 1) // 2, (W + 1) // 2)).repeat(2, 0).repeat(2, 1)[:H, :W]
    noisy = d + sigma * (0.7 * white + 0.7 * block)
    gy = np.zeros_like(d)
    gx = np.zeros_like(d)
    gy[1:-1] = np.abs(d[2:] - d[:-2])
    gx[:, 1:-1] = np.abs(d[:, 2:] - d[:, :-2])
    edges = np.maximum(gx, gy) > edge_threshold
    drop = (edges & (rng.random((H, W)) < edge_dropout)) | (rng.random((H, W)) < random_dropout) | (d <= 0)
    noisy[drop] = 0.0
    return noisy.astype(np.float32)
