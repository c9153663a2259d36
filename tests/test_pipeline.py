"""The two-stage pipeline: depth rules, frames, collision zones, the target filter, the whole call.

Scenes here are synthetic depth images with numbers chosen so every expected value is worked
out by hand; stage 2 is a stub that returns fixed rectangles in crop pixels (the models' own
behaviour is tested with the models; the end-to-end run with the committed models is in
test_cli_predict_scene.py).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from stackgrasp.data.crop import crop_matrix, crop_object
from stackgrasp.data.transforms import transform_grasps
from stackgrasp.errors import StackgraspError
from stackgrasp.models.grasp.detector import GraspModelConfig
from stackgrasp.pipeline import GraspPipeline, PipelineConfig, check_rigid
from stackgrasp.pipeline.collision import collision_order, finger_zones, raised_depths, zone_clearance
from stackgrasp.pipeline.depth import grasp_depths, points_in_rbox
from stackgrasp.pipeline.frames import grasp_poses, metres_per_pixel
from stackgrasp.simulation.camera import CameraIntrinsics

RECT = np.array([[50.0, 50.0, 20.0, 10.0, 0.0]])  # corners (40,55) (60,55) (60,45) (40,45)
CORNERS = [(55, 40), (55, 60), (45, 60), (45, 40)]  # (row, col)
T_TOP_DOWN = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.6], [0, 0, 0, 1]])  # camera 0.6 m above, looking down


def _table(value: float = 0.6, size: int = 100) -> np.ndarray:
    return np.full((size, size), value, np.float32)


# --------------------------------------------------------------------------------------
# depth rules


def test_corners_rule_is_the_mean_of_the_four_corners_minus_the_clearance():
    d = _table()
    for (r, c), v in zip(CORNERS, (0.61, 0.62, 0.63, 0.64)):
        d[r, c] = v
    est = grasp_depths(d, RECT, "corners", clearance_m=0.005)
    assert est.rule == ["corners"]
    assert est.surface[0] == pytest.approx(0.625)
    assert est.z[0] == pytest.approx(0.620)


@pytest.mark.parametrize("hole", [0.0, np.nan])
def test_a_corner_hole_takes_the_median_of_its_window(hole):
    d = _table()
    for (r, c), v in zip(CORNERS, (0.61, 0.62, 0.63, 0.64)):
        d[r, c] = v
    d[55, 40] = hole  # its 5x5 window holds 24 readings of 0.6
    est = grasp_depths(d, RECT, "corners", radius=2, clearance_m=0.0)
    assert est.rule == ["corners-window"]
    assert est.z[0] == pytest.approx((0.6 + 0.62 + 0.63 + 0.64) / 4)


def test_fallback_order_corners_then_windows_then_interior_then_dropped():
    d = np.zeros((100, 100), np.float32)
    d[48:53, 48:53] = 0.58  # only the middle of the rectangle has depth: every corner window is a hole
    est = grasp_depths(d, RECT, "corners", radius=2, clearance_m=0.005)
    assert est.rule == ["interior"] and est.z[0] == pytest.approx(0.575)
    d[...] = np.nan
    est = grasp_depths(d, RECT, "corners")
    assert est.rule == ["none"] and np.isnan(est.z[0])
    # one corner left with a reading, the others' windows empty: the mean of what is there
    d[55, 40] = 0.61
    est = grasp_depths(d, RECT, "corners", clearance_m=0.0)
    assert est.rule == ["corners-window"] and est.z[0] == pytest.approx(0.61)


def test_centre_rule_window_median_plus_grasp_depth_capped_at_the_corners():
    d = _table()
    d[48:53, 48:53] = 0.55
    est = grasp_depths(d, RECT, "centre", radius=2, grasp_depth_m=0.02, clearance_m=0.005)
    assert est.rule == ["centre"] and est.z[0] == pytest.approx(0.57)
    est = grasp_depths(d, RECT, "centre", radius=2, grasp_depth_m=0.1, clearance_m=0.005)
    assert est.rule == ["centre-capped"] and est.z[0] == pytest.approx(0.595)  # never below the surface - clearance
    d[48:53, 48:53] = 0.0  # a hole at the centre: the interior median (0.6), then capped
    est = grasp_depths(d, RECT, "centre", radius=2, grasp_depth_m=0.02, clearance_m=0.005)
    assert est.rule == ["interior-capped"] and est.z[0] == pytest.approx(0.595)


def test_top_rule_uses_the_highest_point_on_the_target_inside_the_rectangle():
    d = _table()
    d[46:55, 46:55] = 0.57
    d[50, 52] = 0.56  # the object's top
    d[50, 42] = 0.50  # higher, inside the rectangle but off the target box
    target = np.array([50.0, 50.0, 10.0, 10.0, 0.0])
    est = grasp_depths(d, RECT, "top", target, grasp_depth_m=0.02, clearance_m=0.005)
    assert est.rule == ["top"] and est.z[0] == pytest.approx(0.58)
    est = grasp_depths(d, RECT, "top", None, grasp_depth_m=0.02)
    assert est.z[0] == pytest.approx(0.52)
    est = grasp_depths(d, RECT, "top", target, grasp_depth_m=0.05, clearance_m=0.005)
    assert est.rule == ["top-capped"] and est.z[0] == pytest.approx(0.595)
    with pytest.raises(ValueError, match="depth rule"):
        grasp_depths(d, RECT, "middle")


def test_points_in_a_dilated_rotated_box():
    box = np.array([50.0, 50.0, 40.0, 10.0, 30.0])
    along = np.array([math.cos(math.radians(30)), -math.sin(math.radians(30))])
    across = np.array([-along[1], along[0]])
    pts = np.array([[50, 50], 50 + 19 * along, 50 + 21 * along, 50 + 4.9 * across, 50 + 5.2 * across])
    assert points_in_rbox(pts, box).tolist() == [True, True, False, True, False]
    assert points_in_rbox(pts, box, 1.1).tolist() == [True, True, True, True, True]


# --------------------------------------------------------------------------------------
# frames


INTR = CameraIntrinsics(200, 160, 500.0, 400.0, 100.0, 80.0)


def test_back_projection_and_axes_by_hand():
    T = grasp_poses(np.array([[150.0, 40.0, 20.0, 10.0, 0.0], [150.0, 40.0, 20.0, 10.0, 90.0]]), np.array([0.5, 0.5]), INTR)
    np.testing.assert_allclose(T[0, :3, 3], [50 / 500 * 0.5, -40 / 400 * 0.5, 0.5])
    # theta 0: closing along image +x = camera +x; approach z = optical axis; x = y cross z
    np.testing.assert_allclose(T[0, :3, :3], [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)
    # theta 90: closing towards image -y (up on screen) = camera -y; x = (0,-1,0) x (0,0,1) = (-1,0,0)
    np.testing.assert_allclose(T[1, :3, :3], [[-1, 0, 0], [0, -1, 0], [0, 0, 1]], atol=1e-12)
    # fx != fy: theta 45 is the image direction (1, -1), i.e. (1/fx, -1/fy) in the camera frame
    T45 = grasp_poses(np.array([[100.0, 80.0, 20.0, 10.0, 45.0]]), np.array([1.0]), INTR)
    np.testing.assert_allclose(T45[0, :3, 1], np.array([1 / 500, -1 / 400, 0]) / math.hypot(1 / 500, 1 / 400))
    for M in (*T, *T45):
        check_rigid(M, "grasp")


def test_lengths_in_metres_use_fx_along_x_and_fy_along_y():
    assert metres_per_pixel(0.0, 0.5, INTR) * 100 == pytest.approx(0.1)  # 100 px at 0.5 m with fx 500
    assert metres_per_pixel(90.0, 0.5, INTR) * 100 == pytest.approx(0.125)  # fy 400
    assert metres_per_pixel(45.0, 1.0, INTR) == pytest.approx(math.hypot(math.cos(math.pi / 4) / 500, math.sin(math.pi / 4) / 400))


def test_chain_to_the_base_frame():
    T_cam = grasp_poses(np.array([[100.0, 80.0, 20.0, 10.0, 0.0]]), np.array([0.55]), INTR)[0]
    T_base_hand = np.eye(4)
    T_base_hand[:3, 3] = [0.3, -0.1, 0.7]
    T_hand_eye = np.array([[0.0, -1, 0, 0.05], [1, 0, 0, 0], [0, 0, 1, 0.02], [0, 0, 0, 1]])  # 90 deg about z + offset
    T_base_grasp = T_base_hand @ T_hand_eye @ T_cam
    # the TCP is on the optical axis 0.55 m ahead: eye (0, 0, 0.55) -> hand (0.05, 0, 0.57) -> base (0.35, -0.1, 1.27)
    np.testing.assert_allclose(T_base_grasp[:3, 3], [0.35, -0.1, 1.27])
    np.testing.assert_allclose(T_base_grasp[:3, 1], [0, 1, 0], atol=1e-12)  # closing: camera x -> hand y
    check_rigid(T_base_grasp, "chain")


@settings(max_examples=80, deadline=None)
@given(
    fx=st.floats(200, 1500), fy=st.floats(200, 1500), cx=st.floats(0, 640), cy=st.floats(0, 480),
    u=st.floats(0, 640), v=st.floats(0, 480), z=st.floats(0.1, 3.0), theta=st.floats(0, 180, exclude_max=True),
)
def test_the_grasp_origin_projects_onto_the_rectangle_centre(fx, fy, cx, cy, u, v, z, theta):
    intr = CameraIntrinsics(640, 480, fx, fy, cx, cy)
    T = grasp_poses(np.array([[u, v, 30.0, 10.0, theta]]), np.array([z]), intr)[0]
    np.testing.assert_allclose(intr.project(T[:3, 3]), [u, v], atol=1e-6)
    check_rigid(T, "grasp", 1e-9)
    # a step along the grasp's y axis moves the projection along the closing direction on screen
    step = intr.project(T[:3, 3] + 1e-3 * T[:3, 1]) - [u, v]
    t = math.radians(theta)
    cross = step[0] * -math.sin(t) - step[1] * math.cos(t)
    assert cross == pytest.approx(0.0, abs=1e-6 * np.linalg.norm(step))
    assert np.dot(step, [math.cos(t), -math.sin(t)]) > 0


@pytest.mark.parametrize(
    "matrix, match",
    [
        (np.eye(3), "4x4"),
        (np.diag([1.0, 1, 1, 1]) * np.nan, "non-finite"),
        (np.diag([2.0, 2, 2, 1]), "not orthonormal"),
        (np.diag([1.0, 1, -1, 1]), "det"),
        (np.diag([0.0, 0, 0, 1]), "singular"),
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "last row"),
    ],
)
def test_check_rigid_refuses(matrix, match):
    with pytest.raises(StackgraspError, match=match) as err:
        check_rigid(matrix, "pose.txt")
    assert str(err.value).startswith("pose.txt: ") and "\n" not in str(err.value)


def test_check_rigid_accepts_a_rounded_rotation():
    a = math.radians(37)
    R = np.round([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], 6)
    T = np.eye(4)
    T[:3, :3] = R
    np.testing.assert_array_equal(check_rigid(T, "T"), T)


# --------------------------------------------------------------------------------------
# collision zones


@pytest.mark.parametrize("rule", ["corners", "centre", "top"])
def test_bite_cap_keeps_the_palm_off_a_tall_object(rule):
    d = _table()
    d[47:54, 45:56] = 0.50  # a 10 cm tall object under the rectangle's middle; the corners on the table
    free = grasp_depths(d, RECT, rule, grasp_depth_m=0.08, clearance_m=0.005)
    capped = grasp_depths(d, RECT, rule, grasp_depth_m=0.08, clearance_m=0.005, max_bite_m=0.04)
    assert free.z[0] == pytest.approx(0.58 if rule != "corners" else 0.595)  # 8 cm below the top, or the table
    assert capped.z[0] == pytest.approx(0.54) and capped.rule == [f"{free.rule[0]}-bite"]  # top + 4 cm
    shallow = grasp_depths(d, RECT, rule, grasp_depth_m=0.02, clearance_m=0.005, max_bite_m=0.04)
    if rule != "corners":  # 2 cm below the top is within the bite: untouched
        assert shallow.z[0] == pytest.approx(0.52) and shallow.rule == [rule]
    d[:] = 0.6  # a flat table: the top is the table, the cap (0.64) lies below the corners' Z
    assert grasp_depths(d, RECT, "corners", max_bite_m=0.04).rule == ["corners"]


@pytest.mark.parametrize("top, z, rule", [
    (0.6 - 0.0072, 0.598, "corners-thin"),  # a 7 mm pencil: 2 mm above the table, not 5 mm (its top edges)
    (0.6 - 0.012, 0.6 - 0.004, "corners-thin"),  # 12 mm: 8 mm below its top
    (0.6 - 0.03, 0.595, "corners"),  # a 3 cm object: the corners rule's 5 mm clearance is 25 mm below its top
])
def test_thin_objects_are_held_below_their_top_and_above_the_table(top, z, rule):
    d = _table()
    d[47:54, 45:56] = top
    est = grasp_depths(d, RECT, "corners", clearance_m=0.005, max_bite_m=0.04, min_bite_m=0.008, min_clearance_m=0.002)
    assert est.z[0] == pytest.approx(z, abs=1e-6) and est.rule == [rule]
    assert grasp_depths(d, RECT, "corners", clearance_m=0.005).z[0] == pytest.approx(0.595)  # without it
    d[:] = np.nan  # nothing known: nothing changes
    assert np.isnan(grasp_depths(d, RECT, "corners", min_bite_m=0.008).z[0])


CAM = CameraIntrinsics(200, 200, 500.0, 500.0, 99.5, 99.5)


def test_palm_clearance_by_hand():
    from stackgrasp.pipeline.collision import palm_clearance

    # TCP at 0.545 m, 45 mm fingers: the palm's underside at 0.5 m, where 1 px = 1 mm; a 130 x 40 mm footprint
    # around (100, 100) along x: x 35..165, y 80..120
    d = _table(0.6, 200)
    rect, z = np.array([[100.0, 100.0, 40.0, 12.0, 0.0]]), np.array([0.545])
    assert palm_clearance(d, rect, z, CAM, 0.045)[0] == pytest.approx(0.1, abs=1e-6)
    d[85:90, 150:160] = 0.48  # a tall neighbour under the palm's end, far from the fingers
    assert palm_clearance(d, rect, z, CAM, 0.045)[0] == pytest.approx(-0.02, abs=1e-6)
    assert palm_clearance(d, np.array([[100.0, 100.0, 40.0, 12.0, 90.0]]), z, CAM, 0.045)[0] == pytest.approx(0.1, abs=1e-6)
    d[:] = np.nan
    assert np.isnan(palm_clearance(d, rect, z, CAM, 0.045)[0])


def test_finger_zones_by_hand():
    # Z 0.5 m with f 500: 1 px = 1 mm. Opening 40 mm: inner edges 20 px from the centre; 8 mm thick, 22 mm wide
    zones = finger_zones(np.array([[50.0, 50.0, 40.0, 10.0, 0.0]]), np.array([0.5]), np.array([0.04]), CAM, 0.022, 0.008)
    np.testing.assert_allclose(zones[0], [[26.0, 50.0, 8.0, 22.0, 0.0], [74.0, 50.0, 8.0, 22.0, 0.0]])
    zr = finger_zones(np.array([[50.0, 50.0, 40.0, 10.0, 0.0]]), np.array([0.5]), np.array([0.04]), CAM, width_from="rect")
    assert zr[0, 0, 3] == 10.0


def test_a_bar_beside_the_target_raises_the_landing_zone():
    d = _table(0.6, 200)
    d[90:111, 60:141] = 0.57  # the target, a bar 20 px tall (x 60..140)
    rects = np.array([[100.0, 100.0, 40.0, 12.0, 90.0]])  # closing across the bar (vertical), zones at y 73-80 / 120-127
    z = np.array([0.595])
    opening = rects[:, 2] * 0.595 / 500
    clear = zone_clearance(d, rects, z, opening, CAM)
    assert clear[0] == pytest.approx(0.6 - 0.595, abs=1e-6)  # the table (float32 depth)
    d[122:133, 80:121] = 0.55  # a neighbour 5 cm high beside the target, under one finger
    clear = zone_clearance(d, rects, z, opening, CAM)
    assert clear[0] == pytest.approx(0.55 - 0.595, abs=1e-6)
    d[:] = 0.0  # no reading in either zone: unknown, not a collision
    assert np.isnan(zone_clearance(d, rects, z, opening, CAM)[0])


def test_collision_order_modes_are_stable():
    c = np.array([True, False, True, False, False])
    assert collision_order(c, "off").tolist() == [0, 1, 2, 3, 4]
    assert collision_order(c, "reject").tolist() == [1, 3, 4]
    assert collision_order(c, "rank").tolist() == [1, 3, 4, 0, 2]
    with pytest.raises(ValueError):
        collision_order(c, "on")
    up = np.array([False, True, False, False, True])  # raised (cleared) grasps go after the clear ones
    assert collision_order(c, "rank", up).tolist() == [3, 1, 4, 0, 2]
    assert collision_order(c, "reject", up).tolist() == [3, 1, 4]
    assert collision_order(c, "off", up).tolist() == [0, 1, 2, 3, 4]


def test_raised_depths_by_hand():
    # TCP at 0.595 m (5 mm above the table), the target's top at 0.57 (bite 25 mm): a neighbour 1.5 cm high
    # (0.585) under a finger gives clearance -0.010; raised to 2 mm above it, 0.583, the bite is 13 mm,
    # at least max(10 mm, half of 25 mm)
    z, top = np.full(6, 0.595), np.full(6, 0.57)
    c = np.array([-0.010, -0.0121, 0.005, -0.0004, np.nan, -0.010])
    top[5] = np.nan
    z_up, up = raised_depths(z, c, top, tolerance_m=0.0005, min_bite_m=0.01, min_bite_fraction=0.5, margin_m=0.002)
    assert up.tolist() == [True, False, False, False, False, False]  # too little bite left / clear / within tolerance / unknown
    assert z_up[0] == pytest.approx(0.583) and np.array_equal(z_up[1:], z[1:])
    # the absolute floor: a 13 mm bite with min_bite 14 mm stays put
    assert not raised_depths(z[:1], c[:1], top[:1], min_bite_m=0.014)[1][0]
    with pytest.raises(ValueError, match="same length"):
        raised_depths(z, c[:2], top)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.3, 0.8), st.floats(-0.05, 0.05), st.floats(0.001, 0.06), st.floats(0.0, 0.03), st.floats(0.0, 1.0))
def test_a_raised_grasp_is_clear_of_what_stopped_it_and_keeps_its_bite(z, c, bite, min_bite, frac):
    top = z - bite
    z_up, up = raised_depths(np.array([z]), np.array([c]), np.array([top]), 0.0005, min_bite, frac, 0.002)
    if up[0]:
        assert c < -0.0005 and z_up[0] < z
        assert (z + c) - z_up[0] == pytest.approx(0.002)  # 2 mm above the highest point in the zones
        assert z_up[0] - top >= max(min_bite, frac * bite) - 1e-12
    else:
        assert z_up[0] == z


# --------------------------------------------------------------------------------------
# the pipeline with a stub stage 2


class StubGrasp(torch.nn.Module):
    """Stage 2 that returns fixed rectangles (crop pixels) and records its inputs."""

    def __init__(self, rects: np.ndarray, scores: np.ndarray, input_size: int = 64, crop_size: int | None = None):
        super().__init__()
        self.config = GraspModelConfig(channels="rgd", input_size=input_size, crop_size=crop_size)
        self.postprocess = SimpleNamespace(pre_nms_top_k=100)
        self.rects, self.scores = torch.tensor(rects), torch.tensor(scores)
        self.inputs: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor):
        self.inputs.append(x.clone())
        return [{"grasps": self.rects, "scores": self.scores}]


BOX = np.array([100.0, 100.0, 80.0, 20.0, 0.0])  # the target bar x 60..140, y 90..110
DETECTIONS = {"boxes": np.array([[30.0, 30.0, 20.0, 10.0, 0.0], BOX]), "scores": np.array([0.4, 0.9]), "labels": np.array([1, 0])}


def _scene() -> tuple[np.ndarray, np.ndarray]:
    rgb = np.zeros((200, 200, 3), np.uint8)
    rgb[90:111, 60:141] = (200, 120, 40)
    d = _table(0.6, 200)
    d[90:111, 60:141] = 0.57
    d[122:133, 80:121] = 0.55  # a neighbour under one finger of the first grasp
    d[10:40, 150:190] = 0.0  # a depth hole
    return rgb, d


def _pipeline(image_rects: np.ndarray, scores: np.ndarray, **cfg) -> tuple[GraspPipeline, StubGrasp]:
    m, _ = crop_matrix(BOX, 64, PipelineConfig().crop_margin, PipelineConfig().crop_min_side)
    stub = StubGrasp(transform_grasps(image_rects, m), scores)
    return GraspPipeline(None, stub, PipelineConfig(**cfg), class_names=["bar", "other"]), stub


IMAGE_RECTS = np.array([
    [100.0, 100.0, 40.0, 12.0, 90.0],  # on the target, one finger on the neighbour
    [40.0, 150.0, 40.0, 12.0, 90.0],  # off the target
    [132.0, 100.0, 40.0, 12.0, 90.0],  # on the target, clear
    [143.0, 100.0, 40.0, 12.0, 90.0],  # just off the box (x 60..140), inside it dilated by 1.15: kept, clear
])
SCORES = np.array([0.9, 0.8, 0.7, 0.6])


def test_pipeline_target_crop_mapping_filter_and_3d():
    rgb, depth = _scene()
    pipe, stub = _pipeline(IMAGE_RECTS, SCORES)
    res = pipe(rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS)
    assert res.target == 0 and np.allclose(res.target_box, BOX)  # sorted by score: the bar first
    assert res.detections["labels"].tolist() == [0, 1]
    # stage 2 saw the crop itself (no second crop or resize)
    expect = crop_object(rgb, depth, BOX, 64, "rgd", pipe.config.crop_margin, pipe.config.crop_min_side).image
    np.testing.assert_array_equal(stub.inputs[0][0].numpy().transpose(1, 2, 0), expect)
    assert res.counts["candidates"] == 4 and res.counts["off_target"] == 1 and res.counts["kept"] == 3
    kept = np.stack([g.rect_px for g in res.grasps])
    np.testing.assert_allclose(kept[:, :4], IMAGE_RECTS[[0, 2, 3], :4], atol=1e-6)  # mapped back to image pixels
    g = res.grasps[0]
    # corners at y 80 / 120 on the table: Z = 0.6 - 0.005; the TCP 5 mm above the table, below the camera centre
    assert g.depth_rule == "corners" and g.depth_m == pytest.approx(0.595)
    assert g.opening_m == pytest.approx(40 * 0.595 / 500) and not g.too_wide
    np.testing.assert_allclose(g.T_cam_grasp[:3, 3], [0.5 / 500 * 0.595, 0.5 / 500 * 0.595, 0.595], atol=1e-6)
    np.testing.assert_allclose(g.T_base_grasp, T_TOP_DOWN @ g.T_cam_grasp)
    np.testing.assert_allclose(g.T_base_grasp[:3, 3], [0.000595, -0.000595, 0.005], atol=1e-6)  # float32 depth
    np.testing.assert_allclose(g.T_base_grasp[:3, 2], [0, 0, -1], atol=1e-12)  # approach straight down
    assert g.collision and g.clearance_m == pytest.approx(0.55 - 0.595, abs=1e-6)
    assert not res.grasps[1].collision
    assert set(res.timings_ms) == {"stage1", "crop", "stage2", "depth_3d", "total"}
    assert all(v >= 0 for v in res.timings_ms.values())
    d = res.to_dict()
    assert d["target_class"] == "bar" and len(d["grasps"]) == 3 and d["crop_matrix"] == res.crop.matrix.tolist()


def test_collision_aware_rank_and_reject_and_max_grasps():
    rgb, depth = _scene()
    ranked = _pipeline(IMAGE_RECTS, SCORES, collision_aware="rank")[0](rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS)
    assert [g.score for g in ranked.grasps] == pytest.approx([0.7, 0.6, 0.9])
    rejected = _pipeline(IMAGE_RECTS, SCORES, collision_aware="reject")[0](rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS)
    assert [g.score for g in rejected.grasps] == pytest.approx([0.7, 0.6]) and rejected.counts["rejected"] == 1
    one = _pipeline(IMAGE_RECTS, SCORES, max_grasps=1)[0](rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS)
    assert len(one.grasps) == 1


def test_a_collision_with_something_lower_than_the_target_is_raised_clear():
    rgb, depth = _scene()
    depth[122:133, 80:121] = 0.585  # the neighbour under the first grasp's finger now 1.5 cm high, the bar 3 cm
    rank = _pipeline(IMAGE_RECTS, SCORES, collision_aware="rank")[0](rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS)
    assert [g.score for g in rank.grasps] == pytest.approx([0.7, 0.6, 0.9])  # clear at their own depth first
    g = rank.grasps[2]
    assert g.depth_rule == "corners-raised" and not g.collision and rank.counts["raised"] == 1
    assert g.depth_m == pytest.approx(0.585 - 0.002, abs=1e-6)  # 2 mm (min_clearance_m) above the neighbour
    assert g.clearance_m == pytest.approx(0.002, abs=1e-6)
    np.testing.assert_allclose(g.T_base_grasp[:3, 3], T_TOP_DOWN[:3, :3] @ g.T_cam_grasp[:3, 3] + T_TOP_DOWN[:3, 3])
    assert g.T_base_grasp[2, 3] == pytest.approx(0.6 - 0.583, abs=1e-6)  # 17 mm above the table, 13 mm below the bar's top
    # off only reports; raise_min_bite_m=None never raises
    off = _pipeline(IMAGE_RECTS, SCORES)[0](rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS)
    assert off.grasps[0].collision and off.grasps[0].depth_rule == "corners" and "raised" not in off.counts
    never = _pipeline(IMAGE_RECTS, SCORES, collision_aware="rank", raise_min_bite_m=None)[0](rgb, depth, CAM, T_TOP_DOWN,
                                                                                               detections=DETECTIONS)
    assert never.grasps[2].collision and never.grasps[2].depth_m == pytest.approx(0.595)
    # a neighbour as high as the bar leaves no bite above it: the grasp stays colliding
    depth[122:133, 80:121] = 0.571
    high = _pipeline(IMAGE_RECTS, SCORES, collision_aware="rank")[0](rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS)
    assert high.grasps[2].collision and high.counts.get("raised", 0) == 0


@pytest.mark.parametrize("field, value", [("raise_min_bite_m", -0.001), ("raise_min_bite_m", float("nan")),
                                          ("raise_min_bite_fraction", 1.5), ("raise_min_bite_fraction", -0.1)])
def test_raise_settings_out_of_range_are_named_errors(field, value):
    with pytest.raises(StackgraspError, match=field):
        PipelineConfig(**{field: value}).validate()


def test_a_palm_collision_is_a_collision_and_its_clearance_is_the_grasps():
    rgb, depth = _scene()
    pipe, _ = _pipeline(IMAGE_RECTS, SCORES)
    rect = np.array([[132.0, 100.0, 40.0, 12.0, 90.0]])  # clear finger zones (the second kept grasp above)
    assert not pipe.lift_grasps(rect, np.ones(1), depth, CAM, T_TOP_DOWN, BOX)[0].collision
    depth[140:151, 125:141] = 0.50  # a 10 cm block 3 cm beside a finger zone (y 120..128): under the palm only
    g = pipe.lift_grasps(rect, np.ones(1), depth, CAM, T_TOP_DOWN, BOX)[0]
    assert g.collision and g.clearance_m == pytest.approx(0.50 - (0.595 - 0.045), abs=1e-6)
    no_palm = GraspPipeline(None, pipe.grasp_model, PipelineConfig(finger_length_m=None), class_names=["bar", "other"])
    assert not no_palm.lift_grasps(rect, np.ones(1), depth, CAM, T_TOP_DOWN, BOX)[0].collision


def test_lift_grasps_drops_holes_and_flags_too_wide():
    rgb, depth = _scene()
    pipe, _ = _pipeline(IMAGE_RECTS, SCORES)
    rects = np.array([[170.0, 25.0, 20.0, 10.0, 0.0], [100.0, 100.0, 160.0, 12.0, 0.0]])  # in the hole; 9.5 cm wide
    out = pipe.lift_grasps(rects, np.array([0.9, 0.5]), depth, CAM, T_TOP_DOWN)
    assert len(out) == 1 and out[0].score == 0.5
    assert out[0].too_wide and out[0].opening_m == pytest.approx(0.085)
    res = _pipeline(np.vstack([IMAGE_RECTS, [[100.0, 100.0, 20.0, 10.0, 0.0]]]), np.r_[SCORES, 0.1])[0]
    depth[85:116, 85:116] = np.nan  # the fifth rectangle's corners, windows and interior are all holes
    r = res(rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS)
    assert r.counts["no_depth"] >= 1 and all(np.isfinite(g.depth_m) for g in r.grasps)


def test_no_detection_no_target_and_bad_inputs():
    rgb, depth = _scene()
    pipe, _ = _pipeline(IMAGE_RECTS, SCORES)
    empty = {"boxes": np.zeros((0, 5)), "scores": np.zeros(0), "labels": np.zeros(0, int)}
    res = pipe(rgb, depth, CAM, T_TOP_DOWN, detections=empty)
    assert res.target is None and res.grasps == [] and res.to_dict()["target_box"] is None
    with pytest.raises(StackgraspError, match="T_base_cam"):
        pipe(rgb, depth, CAM, np.diag([1.0, 1, 2, 1]), detections=DETECTIONS)
    with pytest.raises(StackgraspError, match="depth size"):
        pipe(rgb, depth[:, :-1], CAM, T_TOP_DOWN, detections=DETECTIONS)
    with pytest.raises(StackgraspError, match="intrinsics are for"):
        pipe(rgb, depth, INTR, T_TOP_DOWN, detections=DETECTIONS)
    with pytest.raises(StackgraspError, match="no detector"):
        pipe(rgb, depth, CAM, T_TOP_DOWN)
    with pytest.raises(StackgraspError, match="crop_size"):
        GraspPipeline(None, StubGrasp(IMAGE_RECTS, SCORES, crop_size=48))
    with pytest.raises(StackgraspError, match="depth_rule"):
        PipelineConfig(depth_rule="mean").validate()


class SequenceStub(StubGrasp):
    """Stage 2 that answers its k-th call with the k-th (rects, scores) pair."""

    def __init__(self, answers: list[tuple[np.ndarray, np.ndarray]], input_size: int = 64):
        super().__init__(answers[0][0], answers[0][1], input_size)
        self.answers = [(torch.tensor(r), torch.tensor(s)) for r, s in answers]

    def forward(self, x: torch.Tensor):
        self.inputs.append(x.clone())
        r, s = self.answers[min(len(self.inputs) - 1, len(self.answers) - 1)]
        return [{"grasps": r, "scores": s}]


OTHER = np.array([30.0, 30.0, 20.0, 10.0, 0.0])


def _two_targets(second_rect: np.ndarray, **cfg) -> GraspPipeline:
    c = PipelineConfig(**cfg)
    m_a, _ = crop_matrix(BOX, 64, c.crop_margin, c.crop_min_side)
    m_b, _ = crop_matrix(OTHER, 64, c.crop_margin, c.crop_min_side)
    stub = SequenceStub([(transform_grasps(IMAGE_RECTS[:1], m_a), np.array([0.9])),  # on the bar, a finger on the neighbour
                         (transform_grasps(second_rect[None], m_b), np.array([0.5]))])
    return GraspPipeline(None, stub, c, class_names=["bar", "other"])


@pytest.mark.parametrize("choice, candidates, second, target, tried, ratio", [
    ("score", 3, "clear", 0, 1, 0.0),  # the paper's: the best-scored detection, whatever its grasps
    ("clear", 3, "clear", 1, 2, 0.0),  # its only grasp collides: the next detection, whose grasp is clear
    ("clear", 1, "clear", 0, 1, 0.0),  # may try one detection only
    ("clear", 3, "blocked", 0, 2, 0.0),  # nothing clear anywhere: the best-scored detection stays the target
    ("clear", 3, "clear", 0, 1, 0.5),  # the next one scores 0.4, under half the first's 0.9: not a candidate
])
def test_clear_target_choice(choice, candidates, second, target, tried, ratio):
    rgb, depth = _scene()
    second_rect = np.array([30.0, 30.0, 20.0, 8.0, 90.0])
    if second == "blocked":
        depth[12:20, 24:37] = 0.50  # a block under one finger of the second detection's grasp
    pipe = _two_targets(second_rect, target_choice=choice, target_candidates=candidates, clear_min_score_ratio=ratio)
    res = pipe(rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS)
    assert res.target == target and res.counts["targets_tried"] == tried
    assert len(pipe.grasp_model.inputs) == tried  # stage 2 ran once per detection tried
    np.testing.assert_allclose(res.target_box, DETECTIONS["boxes"][1 - target])  # sorted by score: BOX first
    assert res.grasps and res.grasps[0].collision == (target == 0)
    if target == 1:
        np.testing.assert_allclose(res.grasps[0].rect_px[:4], second_rect[:4], atol=1e-6)


@pytest.mark.parametrize("second, target", [("clear", 1), ("blocked", 0)])
def test_clear_moves_from_a_target_whose_only_grasp_had_to_be_raised(second, target):
    """A grasp cleared by the raise does not hold ``clear`` on its target (all of a target's grasps colliding
    says it may be covered): a clear grasp on the next detection wins; without one the first target stays,
    with its raised grasp rather than the colliding one."""
    rgb, depth = _scene()
    depth[122:133, 80:121] = 0.585  # the neighbour under the bar's grasp 1.5 cm high: raisable
    if second == "blocked":
        depth[12:20, 24:37] = 0.50
    pipe = _two_targets(np.array([30.0, 30.0, 20.0, 8.0, 90.0]), target_choice="clear", collision_aware="rank",
                        clear_min_score_ratio=0.0)
    res = pipe(rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS)
    assert res.target == target and res.counts["targets_tried"] == 2
    g = res.grasps[0]
    assert not g.collision and g.raised == (target == 0)
    assert g.to_dict()["depth_rule"].endswith("-raised") == (target == 0)


def test_target_choice_is_validated():
    with pytest.raises(StackgraspError, match="target_choice"):
        PipelineConfig(target_choice="random").validate()
    with pytest.raises(StackgraspError, match="target_candidates"):
        PipelineConfig(target_candidates=0).validate()


def test_detector_tta_views_are_checked_and_kept_as_a_tuple():
    assert PipelineConfig(detector_tta=["identity", "rot90"]).validate().detector_tta == ("identity", "rot90")
    assert PipelineConfig.from_dict({"detector_tta": ["hflip"]}).detector_tta == ("hflip",)
    with pytest.raises(StackgraspError, match="unknown test-time augmentation"):
        PipelineConfig(detector_tta=("spin",)).validate()


def test_avoid_boxes_make_the_pipeline_choose_another_target():
    rgb, depth = _scene()
    pipe = _two_targets(np.array([30.0, 30.0, 20.0, 8.0, 90.0]))
    res = pipe(rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS, avoid_boxes=BOX[None])
    np.testing.assert_allclose(res.target_box, OTHER)
    assert res.counts["targets_tried"] == 1
    res = pipe(rgb, depth, CAM, T_TOP_DOWN, detections=DETECTIONS, avoid_boxes=np.stack([BOX, OTHER]))
    np.testing.assert_allclose(res.target_box, BOX)  # everything avoided: the best-scored


def test_a_neighbour_inside_the_opening_is_a_sweep_collision():
    from stackgrasp.pipeline.collision import sweep_clearance

    rgb, depth = _scene()
    pipe, _ = _pipeline(IMAGE_RECTS, SCORES)
    rect = np.array([[132.0, 100.0, 40.0, 12.0, 90.0]])  # closing along image y: the opening spans y 80..120
    assert not pipe.lift_grasps(rect, np.ones(1), depth, CAM, T_TOP_DOWN, BOX)[0].collision
    depth[115:120, 125:136] = 0.58  # a 2 cm block between the bar (y 90..110) and the lower finger's landing zone (y 120..128)
    g = pipe.lift_grasps(rect, np.ones(1), depth, CAM, T_TOP_DOWN, BOX)[0]
    assert g.collision and g.clearance_m == pytest.approx(0.58 - 0.595, abs=1e-6)
    z, opening = np.array([g.depth_m]), np.array([g.opening_m])
    assert zone_clearance(depth, rect, z, opening, CAM)[0] > 0  # the landing zones alone see nothing
    assert sweep_clearance(depth, rect, z, opening, CAM, BOX)[0] == pytest.approx(0.58 - 0.595, abs=1e-6)
    # the target itself (inside its grown box) is no obstacle, and the check can be switched off
    depth[115:120, 125:136] = 0.6
    depth[90:111, 60:141] = 0.50
    assert sweep_clearance(depth, rect, z, opening, CAM, BOX)[0] == pytest.approx(0.005, abs=1e-6)
    depth[90:111, 60:141] = 0.57
    depth[115:120, 125:136] = 0.58
    assert pipe.lift_grasps(rect, np.ones(1), depth, CAM, T_TOP_DOWN, BOX)[0].collision
    off = GraspPipeline(None, pipe.grasp_model, PipelineConfig(sweep_check=False), class_names=["bar", "other"])
    assert not off.lift_grasps(rect, np.ones(1), depth, CAM, T_TOP_DOWN, BOX)[0].collision


@pytest.mark.parametrize("kw, what", [
    ({"avoid_iou": 1.0}, "avoid_iou"), ({"avoid_iou": -0.1}, "avoid_iou"),
    ({"finger_length_m": 0.004}, "finger_length_m"), ({"palm_along_m": 0.0}, "palm_along_m"), ({"palm_margin_m": -0.001}, "palm_margin_m"),
    ({"min_bite_m": -0.001}, "min_bite_m"), ({"min_clearance_m": -0.001}, "min_clearance_m"),
])
def test_new_pipeline_settings_are_validated(kw, what):
    with pytest.raises(StackgraspError, match=what):
        PipelineConfig(**kw).validate()


@settings(max_examples=60, deadline=None)
@given(cx=st.floats(5, 95), cy=st.floats(5, 95), w=st.floats(2, 60), h=st.floats(2, 30), theta=st.floats(0, 180),
       seed=st.integers(0, 2**16), boxed=st.booleans())
def test_object_top_is_the_min_over_the_rectangles_pixels_up_to_the_boundary_ones(cx, cy, w, h, theta, seed, boxed):
    from stackgrasp.pipeline.depth import object_top

    rng = np.random.default_rng(seed)
    d = rng.uniform(0.4, 0.6, (100, 100)).astype(np.float32)
    d[rng.random((100, 100)) < 0.1] = 0.0  # holes
    rect = np.array([cx, cy, w, h, theta])
    box = np.array([50.0, 50.0, 40.0, 30.0, 20.0]) if boxed else None
    yy, xx = np.mgrid[0:100, 0:100]
    centres = np.stack([xx + 0.5, yy + 0.5], -1)

    def min_over(grow: float) -> float:  # pixel centres inside the rectangle grown by `grow` px on each side
        r = rect.copy()
        r[2:4] = np.maximum(r[2:4] + 2 * grow, 0)
        m = points_in_rbox(centres, r) & (d > 0)
        if box is not None:
            b = box.copy()
            b[2:4] = np.maximum(b[2:4] + 2 * grow, 0)
            m &= points_in_rbox(centres, b)
        return float(d[m].min()) if m.any() else np.inf

    top = object_top(d, rect[None], box)[0]
    inner, outer = min_over(-1.0), min_over(1.0)
    if np.isnan(top):
        assert inner == np.inf
    else:
        assert outer <= top <= inner


# --- too-wide grasps re-centred on what they straddle (collision.centre_in_stroke)


def _box_depth(cx: float, cy: float, w_px: float, h_px: float, theta: float, top: float = 0.55) -> np.ndarray:
    """Table at 0.6 m with a box of top ``top`` (metres), centred (cx, cy), w along theta (degrees CCW)."""
    import cv2

    from stackgrasp.geometry import rbox_to_corners

    d = _table(0.6, 200)
    mask = np.zeros((200, 200), np.uint8)
    cv2.fillPoly(mask, [np.rint(rbox_to_corners(np.array([cx, cy, w_px, h_px, theta]))).astype(np.int32)], 1)
    d[mask > 0] = top
    return d


def test_a_too_wide_grasp_is_centred_on_the_box_it_straddles():
    from stackgrasp.pipeline.collision import centre_in_stroke

    # z 0.57 m, f 500: 1.14 mm/px; the stroke (85 mm) is 74.6 px; the box is 60 px (68 mm) wide, x 70..130
    d = _box_depth(100.0, 100.0, 60.0, 30.0, 0.0)
    rect = np.array([[108.0, 101.0, 90.0, 12.0, 0.0]])  # 102.6 mm: too wide, and 8 px off the middle
    z = np.array([0.57])
    out, moved = centre_in_stroke(d, rect, z, CAM)
    assert moved[0]
    assert out[0, 0] == pytest.approx(100.0, abs=1.0) and out[0, 1] == pytest.approx(101.0)  # moved along x only
    assert out[0, 2] * 0.57 / 500 == pytest.approx(0.085, rel=1e-6) and out[0, 4] == 0.0
    # the fingers now land on the table either side
    assert zone_clearance(d, out, z, np.array([0.085]), CAM)[0] == pytest.approx(0.6 - 0.57, abs=1e-6)
    assert zone_clearance(d, rect, z, np.array([0.085]), CAM)[0] < 0  # as predicted, one finger on the box

    # left alone: a box wider than the stroke, a centre off the object, a grasp that fits
    # a box 80 px wide: 88 mm at its top's depth (0.55 m), + 2 x 1 mm fit margin > 85 mm; its run lies
    # inside the line looked at, so it is the width that refuses it
    wide = _box_depth(100.0, 100.0, 80.0, 30.0, 0.0)
    assert not centre_in_stroke(wide, np.array([[101.0, 101.0, 90.0, 12.0, 0.0]]), z, CAM)[1][0]
    narrower = _box_depth(100.0, 100.0, 74.0, 30.0, 0.0)  # 81.4 mm + 2 mm: fits
    assert centre_in_stroke(narrower, np.array([[101.0, 101.0, 90.0, 12.0, 0.0]]), z, CAM)[1][0]
    off = np.array([[150.0, 101.0, 90.0, 12.0, 0.0]])
    assert not centre_in_stroke(d, off, z, CAM)[1][0]
    fits = np.array([[108.0, 101.0, 70.0, 12.0, 0.0]])
    o, m = centre_in_stroke(d, fits, z, CAM)
    assert not m[0] and np.array_equal(o, fits)


@settings(max_examples=60, deadline=None)
@given(st.floats(20, 66), st.floats(0, 179.9), st.floats(-12, 12), st.floats(-4, 4))
def test_a_centred_grasp_lands_both_fingers_off_the_box(width_px, theta, shift, across):
    from stackgrasp.pipeline.collision import centre_in_stroke

    d = _box_depth(100.0, 100.0, width_px, 24.0, theta)
    t = math.radians(theta)
    along, normal = np.array([math.cos(t), -math.sin(t)]), np.array([-math.sin(t), -math.cos(t)])
    c = np.array([100.0, 100.0]) + shift * along + across * normal
    rect = np.array([[c[0], c[1], 95.0, 12.0, theta]])
    z = np.array([0.57])
    out, moved = centre_in_stroke(d, rect, z, CAM)
    assert moved[0]  # every box here fits: 66 px = 75 mm, with room for the rasterised edges
    # the rule's promise: both landing zones (at the stroke) are clear of the box, within the tolerance
    clear = zone_clearance(d, out, z, np.array([0.085]), CAM)[0]
    assert clear >= -0.003
    # and it moved only along the closing line
    assert abs(float((out[0, :2] - rect[0, :2]) @ normal)) < 1e-9


def test_the_pipeline_centres_too_wide_grasps_by_default():
    d = _box_depth(100.0, 100.0, 60.0, 30.0, 0.0)
    pipe = _pipeline(IMAGE_RECTS, SCORES)[0]
    rect = np.array([[108.0, 101.0, 90.0, 12.0, 0.0]])
    g = pipe.lift_grasps(rect, np.array([0.9]), d, CAM, T_TOP_DOWN)[0]
    assert not g.too_wide and g.opening_m == pytest.approx(0.085) and g.rect_px[0] == pytest.approx(100.0, abs=1.0)
    g_off = _pipeline(IMAGE_RECTS, SCORES, centre_too_wide=False)[0].lift_grasps(rect, np.array([0.9]), d, CAM, T_TOP_DOWN)[0]
    assert g_off.too_wide and g_off.rect_px[0] == 108.0
