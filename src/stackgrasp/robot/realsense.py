"""Intel RealSense D415 (or any D400) as the :class:`~stackgrasp.robot.interfaces.Camera`, through ``pyrealsense2``.

One capture: the next frameset from the device (``wait_for_frames`` with a timeout), the depth
aligned to the colour stream (:class:`rs.align`), the 16-bit depth times the depth sensor's
scale in metres (0 stays 0: no reading), the colour as RGB uint8, and the intrinsics of the
aligned stream, which are the colour stream's. :meth:`RealSenseCamera.open` starts a pipeline
with colour ``rgb8`` and depth ``z16`` streams at one size and rate and drops ``warmup_frames``
frames so that auto-exposure settles; :meth:`RealSenseCamera.from_source` takes any frame
source with ``wait_for_frames(timeout_ms)`` (a ``software_device``'s syncer in the tests).

``pyrealsense2`` is an optional extra (``pip install "stackgrasp[robot]"``, and on Linux the
``libusb-1.0-0`` system library); without it :func:`require_realsense` says so in one line.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from stackgrasp.robot.interfaces import Camera, CameraFrame, RobotError
from stackgrasp.simulation.camera import CameraIntrinsics

__all__ = ["RealSenseCamera", "require_realsense"]

_EXTRA = 'pip install "stackgrasp[robot]" (and the libusb-1.0-0 system library)'


def require_realsense() -> Any:
    """The ``pyrealsense2`` module, or a one-line :class:`RobotError` naming the extra."""
    try:
        import pyrealsense2 as rs
    except ImportError as err:
        raise RobotError(f"the RealSense camera needs pyrealsense2 ({err}): {_EXTRA}") from None
    return rs


class RealSenseCamera(Camera):
    """Colour + depth aligned to colour (module docstring).

    Args:
        source: has ``wait_for_frames(timeout_ms)`` returning a frameset (pipeline or syncer).
        depth_scale: metres per depth unit of the depth sensor.
        timeout_s: how long a capture waits for a frameset.
        stop: called by :meth:`close` (the pipeline's ``stop``).
    """

    def __init__(self, source: Any, depth_scale: float, timeout_s: float = 2.0, stop: Any = None):
        rs = require_realsense()
        if not depth_scale > 0:
            raise RobotError(f"RealSense: depth scale must be positive, got {depth_scale}")
        self._rs = rs
        self._source = source
        self._stop = stop
        self._align = rs.align(rs.stream.color)
        self.depth_scale = float(depth_scale)
        self.timeout_s = float(timeout_s)
        self._intrinsics: CameraIntrinsics | None = None

    @classmethod
    def open(cls, serial: str | None = None, width: int = 1280, height: int = 720, fps: int = 30, warmup_frames: int = 30,
             timeout_s: float = 2.0) -> RealSenseCamera:
        """Start a device (``serial``, or the only one connected) and drop ``warmup_frames`` frames."""
        rs = require_realsense()
        pipe, cfg = rs.pipeline(), rs.config()
        if serial:
            cfg.enable_device(str(serial))
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        try:
            profile = pipe.start(cfg)
        except RuntimeError as err:
            raise RobotError(f"RealSense{f' {serial}' if serial else ''}: cannot start {width}x{height} at {fps} fps ({err})") from None
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        cam = cls(pipe, scale, timeout_s, stop=pipe.stop)
        for _ in range(int(warmup_frames)):
            cam._frames()
        return cam

    @classmethod
    def from_source(cls, source: Any, depth_scale: float, timeout_s: float = 2.0) -> RealSenseCamera:
        return cls(source, depth_scale, timeout_s)

    def close(self) -> None:
        if self._stop is not None:
            self._stop()
            self._stop = None

    def _frames(self) -> Any:
        try:
            return self._source.wait_for_frames(int(1000 * self.timeout_s))
        except RuntimeError as err:
            raise RobotError(f"RealSense: no frames within {self.timeout_s:g} s ({err})") from None

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            self.capture()
        assert self._intrinsics is not None
        return self._intrinsics

    def capture(self) -> CameraFrame:
        aligned = self._align.process(self._frames())
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color or not depth:
            raise RobotError("RealSense: a frameset without both colour and depth")
        i = color.profile.as_video_stream_profile().intrinsics
        intr = CameraIntrinsics(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx), float(i.ppy))
        self._intrinsics = intr
        rgb = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
        if rgb.shape != (intr.height, intr.width, 3):
            raise RobotError(f"RealSense: expected an rgb8 colour stream {intr.width}x{intr.height}, got an array {rgb.shape}")
        z = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self.depth_scale)
        return CameraFrame(rgb=rgb, depth=z, intrinsics=intr)
