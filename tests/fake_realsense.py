"""A D415 stand-in built on pyrealsense2's software_device: colour rgb8 and depth z16 sensors whose
frames the test pushes (e.g. renders of the simulator), read back through a syncer."""

from __future__ import annotations

import numpy as np


class SoftwareD415:
    def __init__(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float, depth_units: float = 0.001):
        import pyrealsense2 as rs

        self.rs, self.w, self.h, self.depth_units = rs, width, height, depth_units
        self.dev = rs.software_device()
        self.depth_sensor, self.color_sensor = self.dev.add_sensor("Depth"), self.dev.add_sensor("Color")
        intr = rs.intrinsics()
        intr.width, intr.height, intr.ppx, intr.ppy, intr.fx, intr.fy = width, height, cx, cy, fx, fy
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        self.profiles = {}
        for uid, (sensor, stream, fmt, bpp) in enumerate(((self.depth_sensor, rs.stream.depth, rs.format.z16, 2),
                                                          (self.color_sensor, rs.stream.color, rs.format.rgb8, 3))):
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = stream, 0, uid, width, height, 30, bpp, fmt
            vs.intrinsics = intr
            self.profiles[stream] = (sensor, sensor.add_video_stream(vs), bpp)
        self.depth_sensor.add_read_only_option(rs.option.depth_units, depth_units)
        ext = rs.extrinsics()
        ext.rotation, ext.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]  # depth already in colour's place
        self.profiles[rs.stream.depth][1].register_extrinsics_to(self.profiles[rs.stream.color][1], ext)
        self.dev.create_matcher(rs.matchers.default)
        self.syncer = rs.syncer()
        for sensor, prof, _ in self.profiles.values():
            sensor.open(prof)
            sensor.start(self.syncer)
        self.n = 0

    def push(self, rgb: np.ndarray, depth_m: np.ndarray) -> None:
        rs = self.rs
        z = np.round(np.nan_to_num(depth_m, nan=0.0) / self.depth_units).astype(np.uint16)
        for stream, arr in ((rs.stream.depth, z), (rs.stream.color, np.ascontiguousarray(rgb, dtype=np.uint8))):
            sensor, prof, bpp = self.profiles[stream]
            f = rs.software_video_frame()
            f.pixels, f.stride, f.bpp, f.timestamp = arr, self.w * bpp, bpp, self.n * 33.3
            f.domain, f.frame_number, f.profile = rs.timestamp_domain.hardware_clock, self.n, prof.as_video_stream_profile()
            sensor.on_video_frame(f)
        self.n += 1

    @property
    def depth_scale(self) -> float:
        return float(self.depth_sensor.get_option(self.rs.option.depth_units))

    def close(self) -> None:
        for sensor, _, _ in self.profiles.values():
            sensor.stop()
            sensor.close()
