"""Simulated camera: intrinsics, OpenGL matrices and metric depth agree with the pinhole model."""

from __future__ import annotations

import numpy as np
import pytest

from stackgrasp.simulation.camera import (
    CameraIntrinsics,
    add_depth_noise,
    d415_intrinsics,
    projection_matrix,
    top_down_pose,
    view_matrix,
    zbuffer_to_depth,
)


def test_d415_intrinsics_of_record():
    k = d415_intrinsics()
    assert (k.width, k.height) == (416, 416)
    assert k.fx == pytest.approx(616.0 * 416 / 480) and k.fy == k.fx
    assert (k.cx, k.cy) == (207.5, 207.5)
    assert CameraIntrinsics.from_dict(k.to_dict()) == k
    with pytest.raises(ValueError, match="missing key"):
        CameraIntrinsics.from_dict({"width": 4})


def test_project_backproject_round_trip():
    k = d415_intrinsics()
    pts = np.array([[0.01, -0.02, 0.5], [0.1, 0.05, 0.62]])
    uv = k.project(pts)
    assert np.allclose(k.backproject(uv, pts[:, 2]), pts)
    with pytest.raises(ValueError, match="in front of the camera"):
        k.project(np.array([0.0, 0.0, -1.0]))


def test_gl_matrices_reproduce_the_pinhole_model():
    k = d415_intrinsics()
    T = top_down_pose(0.6)
    near, far = 0.1, 2.0
    V = np.array(view_matrix(T)).reshape(4, 4, order="F")
    P = np.array(projection_matrix(k, near, far)).reshape(4, 4, order="F")
    world = np.array([[0.05, 0.03, 0.02], [-0.12, 0.08, 0.0], [0.0, 0.0, 0.1]])
    clip = (P @ V @ np.c_[world, np.ones(len(world))].T).T
    ndc = clip[:, :3] / clip[:, 3:]
    # NDC -> pixels the way TinyRenderer samples: column i at viewport x = i, row r at y = H - 1 - r
    u = (ndc[:, 0] + 1) / 2 * k.width
    v = (1 - ndc[:, 1]) / 2 * k.height - 1
    cam = (np.linalg.inv(T) @ np.c_[world, np.ones(len(world))].T).T[:, :3]
    assert np.allclose(np.c_[u, v], k.project(cam), atol=1e-9)
    zbuf = (ndc[:, 2] + 1) / 2
    assert np.allclose(zbuffer_to_depth(zbuf, near, far), cam[:, 2], atol=1e-5)
    P_gl = np.array(projection_matrix(k, near, far, sampling="gl")).reshape(4, 4, order="F")
    clip = (P_gl @ V @ np.c_[world, np.ones(len(world))].T).T
    ndc = clip[:, :3] / clip[:, 3:]
    assert np.allclose(np.c_[(ndc[:, 0] + 1) / 2 * k.width - 0.5, (1 - ndc[:, 1]) / 2 * k.height - 0.5], k.project(cam))
    with pytest.raises(ValueError, match="sampling"):
        projection_matrix(k, near, far, sampling="dx")


def test_top_down_pose_axes():
    T = top_down_pose(0.6)
    assert np.allclose(T[:3, 2], [0, 0, -1])  # optical axis looks down
    assert np.allclose(T[:3, 0], [1, 0, 0])  # image x = world x
    assert np.allclose(T[:3, 3], [0, 0, 0.6])


def test_render_matches_projection_and_depth():
    pb = pytest.importorskip("pybullet")
    from stackgrasp.simulation.camera import SimCamera

    cid = pb.connect(pb.DIRECT)
    try:
        k = d415_intrinsics()
        cam = SimCamera(cid, k, top_down_pose(0.6))
        half = [0.02, 0.012, 0.002]
        centre = np.array([0.0013, 0.0021, 0.05])  # near the optical axis: almost no side faces in view
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[1, 0, 0, 1], physicsClientId=cid)
        body = pb.createMultiBody(0, col, vis, basePosition=centre.tolist(), physicsClientId=cid)
        out = cam.render()
        assert out.rgb.shape == (416, 416, 3) and out.rgb.dtype == np.uint8
        assert out.depth.shape == (416, 416) and out.depth.dtype == np.float32
        mask = out.seg == body
        ys, xs = np.nonzero(mask)
        top = centre + [0, 0, half[2]]
        expected = cam.project_world(top)
        assert abs(xs.mean() - expected[0]) < 0.5 and abs(ys.mean() - expected[1]) < 0.5
        # the box's top face spans its projected corners (pixel centres inside, +-1 px of side faces)
        corners = cam.project_world(np.array([top - [half[0], half[1], 0], top + [half[0], half[1], 0]]))
        assert xs.min() == pytest.approx(corners[:, 0].min(), abs=1.0)
        assert xs.max() == pytest.approx(corners[:, 0].max(), abs=1.0)
        assert ys.min() == pytest.approx(corners[:, 1].min(), abs=1.0)
        assert ys.max() == pytest.approx(corners[:, 1].max(), abs=1.0)
        u, v = np.round(expected).astype(int)
        assert out.depth[v, u] == pytest.approx(0.6 - top[2], abs=0.002)
        # far off-axis, a thin box still lands where the pinhole model puts it
        pb.resetBasePositionAndOrientation(body, [-0.1, 0.12, 0.002], [0, 0, 0, 1], physicsClientId=cid)
        ys, xs = np.nonzero(cam.render().seg == body)
        expected = cam.project_world(np.array([-0.1, 0.12, 0.004]))
        assert abs(xs.mean() - expected[0]) < 1.0 and abs(ys.mean() - expected[1]) < 1.0
        assert not mask[0, 0] and out.depth[0, 0] == pytest.approx(cam.far, abs=1e-3)  # nothing there
    finally:
        pb.disconnect(cid)


def test_depth_noise_is_d415_like():
    rng = np.random.default_rng(0)
    depth = np.full((64, 64), 0.6, dtype=np.float32)
    depth[20:40, 20:40] = 0.55
    noisy = add_depth_noise(depth, rng, fx=533.9)
    valid = noisy > 0
    assert noisy.dtype == np.float32
    err = (noisy - depth)[valid]
    assert 0.0002 < err.std() < 0.003  # sub-millimetre to millimetres at 0.6 m
    assert valid[20, 30:32].sum() < 2 or valid[19:21, 30].sum() <= 2  # holes cluster at the step edges
    assert valid.mean() > 0.9
