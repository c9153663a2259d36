"""The RealSense backend read through pyrealsense2's software_device, fed with simulated frames."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pyrealsense2", reason="pyrealsense2 (the robot extra) and libusb-1.0-0 are not installed")
pytest.importorskip("pybullet")

from fake_realsense import SoftwareD415  # noqa: E402
from stackgrasp.robot.interfaces import RobotError  # noqa: E402
from stackgrasp.robot.realsense import RealSenseCamera  # noqa: E402


@pytest.fixture(scope="module")
def frame():
    from stackgrasp.simulation import simulate_scene

    scene = simulate_scene(2, seed=3, kind="stacked", n_objects=3)
    return scene


def test_a_simulated_frame_comes_back_as_rgb_metres_and_intrinsics(frame):
    from stackgrasp.simulation.camera import CameraIntrinsics

    intr = CameraIntrinsics.from_dict(frame.record["camera"]["intrinsics"])
    dev = SoftwareD415(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
    try:
        cam = RealSenseCamera.from_source(dev.syncer, dev.depth_scale, timeout_s=1.0)
        depth = frame.depth.copy()
        depth[:5, :5] = 0.0  # holes stay holes
        for _ in range(2):  # the syncer pairs colour and depth after the first set
            dev.push(frame.rgb, depth)
        out = cam.capture()
        np.testing.assert_array_equal(out.rgb, frame.rgb)
        assert out.depth.dtype == np.float32 and np.all(out.depth[:5, :5] == 0)
        # away from depth edges (where rs.align's re-projection keeps the nearer surface) the depth is the
        # pushed one to the millimetre steps of z16, or a hole (0) where align's rounding skips a pixel
        import cv2

        flat = (cv2.dilate(depth, np.ones((3, 3))) - cv2.erode(depth, np.ones((3, 3))) < 0.001) & (depth > 0)
        assert flat.mean() > 0.8
        seen = flat & (out.depth > 0)
        assert seen.sum() > 0.9 * flat.sum()
        assert np.max(np.abs(out.depth[seen] - depth[seen])) <= 0.0005 + 1e-6
        got = cam.intrinsics
        assert (got.width, got.height) == (intr.width, intr.height)
        np.testing.assert_allclose([got.fx, got.fy, got.cx, got.cy], [intr.fx, intr.fy, intr.cx, intr.cy], rtol=1e-6)
    finally:
        dev.close()


def test_no_frames_is_a_camera_timeout():
    dev = SoftwareD415(64, 48, 60.0, 60.0, 31.5, 23.5)
    try:
        cam = RealSenseCamera.from_source(dev.syncer, dev.depth_scale, timeout_s=0.2)
        with pytest.raises(RobotError, match=r"no frames within 0.2 s"):
            cam.capture()
    finally:
        dev.close()


def test_a_bad_depth_scale_is_refused():
    with pytest.raises(RobotError, match="depth scale must be positive"):
        RealSenseCamera.from_source(object(), 0.0)
