"""The simulated cell: arm moves, gripper, eye-in-hand camera chain, a scripted pick into the bin, ground truth.

Small piles (1-3 objects); every expectation is computed independently of the code under
test (PyBullet link states, mesh projections, the dataset's own camera).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pb = pytest.importorskip("pybullet")

from stackgrasp.errors import StackgraspError  # noqa: E402
from stackgrasp.robot.interfaces import RobotError  # noqa: E402
from stackgrasp.robot.limits import LimitError  # noqa: E402
from stackgrasp.robot.motion import pose_error, trapezoid_profile  # noqa: E402
from stackgrasp.robot.sim import HandEyeMount, SimCell, SimCellConfig  # noqa: E402
from stackgrasp.simulation.camera import LightSettings, SimCamera, look_at_pose, top_down_pose  # noqa: E402
from stackgrasp.simulation.dataset import RenderConfig  # noqa: E402
from stackgrasp.simulation.meshes import rpy_to_matrix  # noqa: E402
from stackgrasp.simulation.objects import get_spec, nominal_appearance  # noqa: E402
from stackgrasp.simulation.scene import PileWorld  # noqa: E402

STILL = SimCellConfig(render=RenderConfig(light_jitter=False), kinematic_transfers=False)  # every move stepped
"""Fixed light, so two renders of one scene can be compared pixel for pixel."""


def _top_down(xyz, yaw: float = 0.0) -> np.ndarray:
    """Tool pose looking straight down, closing direction at ``yaw`` (radians) in the table plane."""
    d = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = np.cross(d, z), d, z, xyz
    return T


def _side_by_side_cell(config: SimCellConfig = STILL) -> tuple[SimCell, int, int]:
    """Two objects lying flat 12 cm apart (a pencil at x = -0.06, a screwdriver at x = +0.06)."""
    world = PileWorld()
    a = world.place_flat(get_spec("pen_pencil_hb"), nominal_appearance(get_spec("pen_pencil_hb")), (-0.06, 0.0), math.pi / 2)
    b = world.place_flat(get_spec("screwdriver_flat_6mm"), nominal_appearance(get_spec("screwdriver_flat_6mm")), (0.06, 0.0), math.pi / 2)
    world.settle(0.5)
    return SimCell(world, config), a.body, b.body


def _link_position(body: int, link: int, client: int) -> np.ndarray:
    return np.asarray(pb.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)[0])


# -- arm -------------------------------------------------------------------------------------------


def test_tool_frame_is_the_grasp_frame_of_the_fingers():
    """z = approach (palm behind the TCP), y = closing direction (finger to finger), origin between the fingertips."""
    with SimCell.from_pile(1, 0, STILL) as cell:
        g = cell.sim_gripper
        T = _top_down((0.1, -0.1, 0.3), yaw=0.0)
        T[:3, :3] = T[:3, :3] @ rpy_to_matrix((0.4, -0.3, 0.9))  # a tilted, turned tool
        assert cell.arm.move_to(T, 0.5, 1.5)
        Tn = cell.arm.pose()
        c = cell.world.client
        palm = np.asarray(pb.getBasePositionAndOrientation(g.body, physicsClientId=c)[0])
        f0, f1 = _link_position(g.body, 0, c), _link_position(g.body, 1, c)  # finger centres of mass
        cfg = g.config
        sep = f0 - f1
        assert np.linalg.norm(np.cross(sep, Tn[:3, 1])) < 1e-4  # fingers apart along the tool y
        assert abs(sep @ Tn[:3, 1]) == pytest.approx(cell.gripper.width() + cfg.finger_thickness, abs=1e-4)
        mid = (f0 + f1) / 2  # half a finger length behind the TCP, on the approach axis
        assert np.allclose(mid, Tn[:3, 3] - Tn[:3, 2] * cfg.finger_length / 2, atol=1e-4)
        assert np.allclose(palm, Tn[:3, 3] - Tn[:3, 2] * (cfg.finger_length + cfg.palm_size[2] / 2), atol=1e-4)
        # a top-down tool pose is the palm pose of SimGripper.teleport(tcp, yaw) (its grasp trials' convention)
        g.teleport(np.array([0.05, 0.02, 0.2]), 0.7, 0.05)
        assert np.allclose(g.tool_pose(), _top_down((0.05, 0.02, 0.2), 0.7), atol=1e-9)


@pytest.mark.parametrize(
    "rpy",
    [(0.0, 0.0, 0.0), (0.0, 0.0, 2.5), (0.5, 0.0, -1.0), (-0.3, 0.6, 1.7)],
)
def test_move_to_reaches_the_target_pose_with_the_commanded_profile(rpy):
    with SimCell.from_pile(1, 1, STILL) as cell:
        start = cell.arm.pose()
        T = _top_down((0.15, 0.1, 0.25))
        T[:3, :3] = T[:3, :3] @ rpy_to_matrix(rpy)
        seen: list[np.ndarray] = []
        step = cell._physics.step

        def recording_step(n: int = 1) -> None:
            for _ in range(n):
                step(1)
                seen.append(cell.arm.pose()[:3, 3])

        cell._physics.step = recording_step  # type: ignore[method-assign]
        assert cell.arm.move_to(T, 0.4, 1.2)
        d, a = pose_error(cell.arm.pose(), T)
        assert d < 5e-4 and math.degrees(a) < 0.1
        dist, angle = pose_error(start, T)
        tr = cell.config.tracking
        n_path = len(trapezoid_profile(max(dist, angle * tr.rotation_radius), 0.4, 1.2, cell.world.config.time_step))
        # the profile's set-points, then a wait of 1..settle_steps steps: until the tool has arrived
        settled = cell.raw_arm.last_move_steps - n_path
        assert 1 <= settled <= tr.settle_steps
        if settled < tr.settle_steps:
            d_end, a_end = pose_error(cell.arm.pose(), T)
            assert d_end <= tr.settle_tolerance and math.degrees(a_end) <= tr.settle_angle_deg
        v = np.linalg.norm(np.diff(np.array(seen), axis=0), axis=1) / cell.world.config.time_step
        assert v.max() <= 0.4 * 1.05  # the TCP never ran faster than asked (5 %: the constraint's lag)


def test_a_blocked_move_stops_short_and_returns_false():
    with SimCell.from_pile(1, 2, STILL) as cell:
        obj = cell.world.objects[0]
        top = cell.world.aabb(obj)[1][2]
        x, y, _ = cell.world.pose(obj)[0]
        cell.gripper.close()  # closed fingers cannot straddle the object
        assert not cell.gripper.holding()  # closed on nothing
        assert cell.arm.move_to(_top_down((x, y, top + 0.05)), 0.5, 1.5)
        before = cell.world.pose(obj)[0]
        assert cell.arm.move_to(_top_down((x, y, 0.001)), 0.1, 0.5) is False
        tcp = cell.arm.pose()[:3, 3]
        assert tcp[2] > top - 0.004  # stopped on the object's top, not through it
        assert np.linalg.norm(cell.world.pose(obj)[0] - before) < 0.01
        # the table stops it too (the raw arm: the gate would refuse a target below the table)
        assert cell.raw_arm.move_to(_top_down((-0.15, 0.15, 0.05)), 0.5, 1.5)
        assert cell.raw_arm.move_to(_top_down((-0.15, 0.15, -0.02)), 0.1, 0.5) is False
        assert cell.arm.pose()[2, 3] > -0.003


def test_the_cells_arm_is_behind_the_safety_gate():
    with SimCell.from_pile(1, 0, STILL) as cell:
        pose, steps = cell.arm.pose(), cell.steps
        far = _top_down((0.9, 0.0, 0.3))
        with pytest.raises(LimitError) as err:
            cell.arm.move_to(far, 0.5, 1.0)
        assert err.value.limit == "workspace"
        with pytest.raises(LimitError) as err:
            cell.arm.move_to(_top_down((0.0, 0.0, 0.3)), 5.0, 1.0)
        assert err.value.limit == "speed"
        with pytest.raises(LimitError) as err:
            cell.arm.move_to(np.diag([1.0, 1.0, 3.0, 1.0]), 0.5, 1.0)
        assert err.value.limit == "pose"
        assert cell.steps == steps and np.array_equal(cell.arm.pose(), pose)  # nothing moved
        with pytest.raises(RobotError):
            cell.raw_arm.move_to(far, 0.0, 1.0)
        assert cell.config.limits.contains(cell.observation_pose) and cell.config.limits.contains(cell.place_pose)


# -- gripper ------------------------------------------------------------------------------------------


def test_gripper_open_close_and_bad_commands():
    with SimCell.from_pile(1, 0, STILL) as cell:
        gr = cell.gripper
        assert gr.stroke == pytest.approx(0.085)
        assert gr.open(0.04) == pytest.approx(0.04, abs=1e-3)
        assert gr.open() == pytest.approx(0.085, abs=1e-3)
        assert gr.open(0.2) == pytest.approx(0.085, abs=1e-3)  # clamped to the stroke
        assert gr.close(40.0) < 0.001 and not gr.holding()
        bad_commands = (
            lambda: gr.open(math.nan), lambda: gr.open(-0.01), lambda: gr.open("wide"), lambda: gr.close(0.0), lambda: gr.close(300.0),
            lambda: cell.raw_arm.move_to(cell.observation_pose, "fast", 1.0),
        )
        for bad in bad_commands:
            with pytest.raises(RobotError):
                bad()


# -- camera ---------------------------------------------------------------------------------------------


def test_observation_capture_is_the_training_camera():
    with SimCell.from_pile(3, 1, STILL) as cell:
        frame = cell.camera.capture()
        cap = cell.last_capture
        T_base_cam = cell.arm.pose() @ cell.T_hand_eye
        assert np.allclose(T_base_cam, top_down_pose(0.60), atol=1e-6)
        assert np.abs(cell.T_hand_eye[:3, :3] - np.eye(3)).max() > 0.1 and np.linalg.norm(cell.T_hand_eye[:3, 3]) > 0.05
        # the dataset's camera, rendered directly with the gripper where it is
        ref = SimCamera(cell.world.client, RenderConfig().intrinsics, top_down_pose(0.60)).render(LightSettings())
        assert frame.rgb.shape == (416, 416, 3) and frame.depth.dtype == np.float32
        assert np.mean(ref.seg == cap.seg) > 0.999
        assert np.abs(ref.depth - frame.depth).max() < 1e-3
        assert np.mean(np.abs(ref.rgb.astype(int) - frame.rgb.astype(int)) > 8) < 0.002
        for body in (cell.sim_gripper.body, cell.bin_body):  # the mount keeps the gripper out of view; the bin is beside it
            assert not np.any(ref.seg == body) and not np.any(cap.seg == body)
        # image x = world x, image y = world -y
        intr = frame.intrinsics
        T_cam_base = np.linalg.inv(T_base_cam)
        u = intr.project((T_cam_base @ np.array([[0.1, 0, 0, 1], [0, 0.1, 0, 1], [0, 0, 0, 1.0]]).T).T[:, :3])
        assert u[0, 0] - u[2, 0] > 80 and abs(u[0, 1] - u[2, 1]) < 1e-6
        assert u[2, 1] - u[1, 1] > 80 and abs(u[1, 0] - u[2, 0]) < 1e-6


def test_camera_chain_puts_the_object_where_the_render_shows_it():
    """From a turned, tilted hand pose: object mesh -> T_base_hand @ T_hand_eye -> intrinsics == its mask in the render."""
    with SimCell.from_pile(1, 5, STILL) as cell:
        obj = cell.world.objects[0]
        centre = cell.world.pose(obj)[0]
        T_cam = look_at_pose(centre + [0.08, -0.05, 0.40], centre, np.array([0.6, 0.8, 0.0]))
        T_hand = T_cam @ np.linalg.inv(cell.T_hand_eye)
        assert cell.arm.move_to(T_hand, 0.5, 1.5)
        frame = cell.camera.capture()
        T_base_cam = cell.arm.pose() @ cell.T_hand_eye
        pts = cell.world.world_vertices(obj)
        cam = (np.linalg.inv(T_base_cam) @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
        uv = frame.intrinsics.project(cam)
        ys, xs = np.nonzero(cell.last_capture.seg == obj.body)
        assert len(xs) > 200
        # the silhouette's extreme pixels are projections of mesh vertices (pixel centres: +-0.5 px, rasterisation +-1 px)
        for got, want in ((xs.min(), uv[:, 0].min()), (xs.max(), uv[:, 0].max()), (ys.min(), uv[:, 1].min()), (ys.max(), uv[:, 1].max())):
            assert abs(got - want) < 1.6
        # the camera sits well away from the TCP: leaving T_hand_eye out of the chain would miss by far
        assert np.linalg.norm(cell.arm.pose()[:3, 3] - T_base_cam[:3, 3]) > 0.1


def test_capture_hides_the_gripper_and_leaves_the_physics_alone():
    looking_at_the_palm = SimCellConfig(render=RenderConfig(light_jitter=False), hand_eye=HandEyeMount(0.0, 0.0, (0.0, 0.0, -0.3)))
    with SimCell.from_pile(1, 0, looking_at_the_palm) as cell:
        g = cell.sim_gripper
        T_base_cam = cell.arm.pose() @ cell.T_hand_eye
        shown = SimCamera(cell.world.client, cell.camera.intrinsics, T_base_cam).render(LightSettings())
        assert np.count_nonzero(shown.seg == g.body) > 1000  # the palm fills the middle of this camera's view
        c = cell.world.client

        def gripper_state():
            joints = [pb.getJointState(g.body, j, physicsClientId=c)[:2] for j in (0, 1)]
            return pb.getBasePositionAndOrientation(g.body, physicsClientId=c), pb.getBaseVelocity(g.body, physicsClientId=c), joints

        before = gripper_state()
        cell.camera.capture()
        after = gripper_state()
        assert not np.any(cell.last_capture.seg == g.body)
        assert after == before  # bit for bit


def test_light_jitter_and_depth_noise_are_seeded():
    noisy = SimCellConfig(render=RenderConfig(light_jitter=True, depth_noise=True))
    frames = []
    for _ in range(2):
        with SimCell.from_pile(1, 3, noisy) as cell:
            frames.append(cell.camera.capture())
            clean = cell.last_capture.clean_depth
    assert np.array_equal(frames[0].rgb, frames[1].rgb) and np.array_equal(frames[0].depth, frames[1].depth)
    assert not np.array_equal(frames[0].depth, clean) and np.mean(frames[0].depth == 0) < 0.05


# -- the cell --------------------------------------------------------------------------------------------------


def _grasp_from_truth(cell: SimCell, label, frame, T_base_cam) -> tuple[np.ndarray, float]:
    """A top-down grasp across the object's box centre, from the frame's depth, 1.5 cm below its top."""
    cx, cy, _, h, theta = label.rbox
    intr = frame.intrinsics
    z = float(frame.depth[int(round(cy)), int(round(cx))])
    p = T_base_cam[:3, :3] @ intr.backproject(np.array([cx, cy]), z) + T_base_cam[:3, 3]
    phi = math.radians(theta + 90.0)
    d = T_base_cam[:3, :3] @ np.array([math.cos(phi), -math.sin(phi), 0.0])
    T = _top_down((p[0], p[1], max(0.0015, p[2] - 0.015)), math.atan2(d[1], d[0]))
    return T, min(cell.gripper.stroke, h * z / intr.fx + 0.02)


def test_scripted_pick_carries_a_lone_object_into_the_bin():
    with SimCell.from_pile(1, 5, STILL) as cell:
        m = cell.config.motion
        frame = cell.camera.capture()
        label = cell.frame_truth()[0]
        assert label.top_layer and label.rbox is not None
        grasp, opening = _grasp_from_truth(cell, label, frame, cell.arm.pose() @ cell.T_hand_eye)
        pre = grasp.copy()
        pre[:3, 3] -= grasp[:3, 2] * m.pre_grasp_height
        cell.gripper.open(opening)
        assert cell.arm.move_to(pre, m.speed, m.acceleration)
        cell.set_phase("approach")
        assert cell.arm.move_to(grasp, m.approach_speed, m.approach_acceleration)
        cell.set_phase("close")
        width = cell.gripper.close()
        assert cell.gripper.holding() and 0.01 < width < opening
        lift = grasp.copy()
        lift[2, 3] += m.lift_height
        cell.set_phase("lift")
        assert cell.arm.move_to(lift, m.approach_speed, m.approach_acceleration)
        (state,) = cell.object_states()
        assert state.held and not state.in_bin
        cell.set_phase("carry")
        assert cell.arm.move_to(cell.place_pose, m.speed, m.acceleration)
        (state,) = cell.object_states()
        assert state.held and cell.gripper.holding()
        assert np.linalg.norm(state.position[:2] - cell.place_pose[:2, 3]) < 0.05  # it came along, by friction only
        cell.gripper.open()
        cell.wait(m.release_wait)
        (state,) = cell.object_states()
        assert state.in_bin and not state.held and not state.in_workspace
        assert not cell.gripper.holding()
        touched = cell.touches()
        assert touched["approach"] <= {state.body} and state.body in touched["close"]
        assert set(touched) == {"idle", "approach", "close", "lift", "carry"}


def test_touches_record_gripper_contacts_with_objects_only():
    cell, pencil, screwdriver = _side_by_side_cell()
    with cell:
        x, y, _ = cell.world.pose(next(o for o in cell.world.objects if o.body == screwdriver))[0]
        cell.gripper.close()
        assert cell.arm.move_to(_top_down((x, y, 0.08)), 0.5, 1.5)
        cell.reset_touches()
        cell.set_phase("probe")
        assert cell.arm.move_to(_top_down((x, y, 0.001)), 0.1, 0.5) is False  # the fingers land on the screwdriver
        assert cell.touches() == {"idle": set(), "probe": {screwdriver}}  # reset keeps the phase it was in
        assert cell.arm.move_to(_top_down((x, y, 0.08)), 0.1, 0.5)
        cell.set_phase("table")
        assert cell.arm.move_to(_top_down((0.0, 0.12, 0.08)), 0.5, 1.5)
        assert cell.raw_arm.move_to(_top_down((0.0, 0.12, -0.01)), 0.1, 0.5) is False  # on the bare table
        assert cell.touches()["table"] == set()
        cell.reset_touches()
        assert cell.touches() == {"table": set()}
        assert pencil not in set().union(*cell.touches().values())


def test_piles_are_deterministic_per_seed_and_capture_changes_no_physics():
    def poses(cell):
        return np.array([cell.world.pose(o)[0] for o in cell.world.objects])

    a, b, c = (SimCell.from_pile(2, 7, STILL) for _ in range(3))
    with a, b, c:
        assert [o.spec.name for o in a.world.objects] == [o.spec.name for o in b.world.objects]
        assert np.array_equal(poses(a), poses(b))
        states = a.object_states()
        assert [s.instance_id for s in states] == [1, 2] and all(s.in_workspace and not s.in_bin and not s.held for s in states)
        a.camera.capture()  # a capture leaves the physics bit for bit alone
        for cell in (b, c):  # labelling does not (PyBullet drops the contact caches of bodies it resets): same calls, same result
            cell.camera.capture()
            cell.frame_truth()
        T = _top_down((0.05, 0.05, 0.2), 0.3)
        moved = []
        for cell in (a, b, c):
            assert cell.arm.move_to(T, 0.5, 1.5)
            cell.wait(0.2)
            moved.append(poses(cell))
        assert np.array_equal(moved[1], moved[2]) and np.abs(moved[0] - moved[1]).max() < 1e-4
        with SimCell.from_pile(2, 7, STILL) as d:
            assert d.arm.move_to(T, 0.5, 1.5)
            d.wait(0.2)
            assert np.array_equal(poses(d), moved[0]) and np.array_equal(d.arm.pose(), a.arm.pose())
        names = [o.spec.name for o in a.world.objects]
    with SimCell.from_pile(2, 8, STILL) as c:
        assert [o.spec.name for o in c.world.objects] != names


def test_frame_truth_is_of_the_last_capture_even_after_the_world_moved():
    (a, _, _), (b, _, _) = _side_by_side_cell(), _side_by_side_cell()
    with a, b:
        a.camera.capture()
        want = a.frame_truth()
        b.camera.capture()
        x, y, _ = b.world.pose(b.world.objects[1])[0]  # push the screwdriver away with the closed fingers
        b.gripper.close()
        assert b.raw_arm.move_to(_top_down((x + 0.06, y, 0.005), 0.0), 0.5, 1.5)
        b.raw_arm.move_to(_top_down((x - 0.04, y, 0.005), 0.0), 0.2, 1.0)
        moved = np.array([b.world.pose(o)[0] for o in b.world.objects])
        assert np.linalg.norm(moved[1] - a.world.pose(a.world.objects[1])[0]) > 0.02
        got = b.frame_truth()
        now = np.array([b.world.pose(o)[0] for o in b.world.objects])
        assert np.array_equal(now, moved)  # the present state is back
        assert [lab.top_layer for lab in got] == [lab.top_layer for lab in want] == [True, True]
        for g, w in zip(got, want):
            assert np.allclose(g.rbox, w.rbox) and g.rests_on == w.rests_on == [0] and np.allclose(g.position, w.position)
    with SimCell(PileWorld(), STILL) as empty, pytest.raises(RobotError, match="no frame"):
        empty.frame_truth()


def test_validated_grasps_are_real_grasps_and_restore_the_world():
    with SimCell.from_pile(1, 5, STILL) as cell:
        obj = cell.world.objects[0]
        cell.camera.capture()
        cell.set_phase("oracle")
        before = (cell.world.pose(obj), cell.arm.pose(), cell.gripper.width(), cell.steps)
        rects = cell.validated_grasps(obj.body)
        after = (cell.world.pose(obj), cell.arm.pose(), cell.gripper.width(), cell.steps)
        assert rects.ndim == 2 and rects.shape[1] == 5 and len(rects) >= 3
        mask = cell.last_capture.seg == obj.body
        assert all(mask[int(round(r[1])), int(round(r[0]))] for r in rects)  # centred on the object
        assert all(np.array_equal(x, y) for x, y in zip(before[0], after[0]))
        assert np.array_equal(before[1], after[1]) and before[2:] == after[2:]
        assert cell.touches()["oracle"] == set()  # trials are hypothetical: no touches
        cell.wait(0.3)  # the arm's set-point and the fingers' drive were put back: nothing drifts
        assert pose_error(cell.arm.pose(), before[1])[0] < 1e-5
        assert cell.gripper.width() == pytest.approx(before[2], abs=1e-5)
        with pytest.raises(StackgraspError):
            cell.validated_grasps(9999)


@pytest.mark.parametrize("n", [0, 23, 2.5, True])
def test_pile_sizes_the_simulator_cannot_build_are_one_line_errors(n):
    with pytest.raises(StackgraspError, match="pile size"):
        SimCell.from_pile(n, 0)
    with pytest.raises(StackgraspError, match="seed"):
        SimCell.from_pile(2, -1)


# -- speed-ups that must not change what is judged ------------------------------------------------------


def _bodies_in_world(client: int) -> set[int]:
    return {pb.getBodyUniqueId(i, physicsClientId=client) for i in range(pb.getNumBodies(physicsClientId=client))}


def test_objects_settled_in_the_bin_or_on_the_floor_leave_the_world_and_still_count():
    from stackgrasp.loop.referee import count_in_workspace, judge_attempt

    with SimCell.from_pile(3, 7, STILL) as cell:
        c = cell.world.client
        a, b, rest = cell.world.objects
        before = cell.object_states()
        # a: into the bin, falling; b: beyond the table's edge, onto the floor
        pb.resetBasePositionAndOrientation(a.body, [0.40, 0.0, 0.06], [0, 0, 0, 1], physicsClientId=c)
        pb.resetBaseVelocity(a.body, [0.0, 0.0, -0.5], [0, 0, 0], physicsClientId=c)
        pb.resetBasePositionAndOrientation(b.body, [0.0, 0.9, -0.6], [0, 0, 0, 1], physicsClientId=c)
        pb.resetBaseVelocity(b.body, [0.0, 0.0, -0.5], [0, 0, 0], physicsClientId=c)
        cell._physics.step(1)
        cell.camera.capture()  # both still moving: nothing leaves yet
        assert cell.removed == {} and len(cell.world.objects) == 3
        assert cell.settle(3.0)
        settled = cell.object_states()
        assert settled[0].in_bin and not settled[0].in_workspace and settled[1].position[2] < -0.6
        cell.camera.capture()
        assert set(cell.removed) == {a.body, b.body} and [o.body for o in cell.world.objects] == [rest.body]
        assert not {a.body, b.body} & _bodies_in_world(c)
        after = cell.object_states()  # still every object, in instance-id order, as they were when they left
        assert [s.instance_id for s in after] == [1, 2, 3] and [s.body for s in after] == [a.body, b.body, rest.body]
        for got, want in zip(after[:2], settled[:2]):
            assert (got.body, got.in_bin, got.in_workspace, got.held) == (want.body, want.in_bin, want.in_workspace, want.held)
            assert np.array_equal(got.position, want.position)
        assert after[0].in_bin and not after[1].in_bin and not after[1].in_workspace
        assert count_in_workspace(after) == 1
        j = judge_attempt(a.body, before, None, after, False)
        assert j.outcome == "success" and j.placed == [a.body] and j.knocked_out == [b.body]
        assert [lab.body for lab in cell.frame_truth()] == [rest.body]  # the truth of the capture is of what is left
        p0 = cell.world.pose(rest)[0]
        cell.wait(0.2)  # the physics of what is left goes on
        assert np.linalg.norm(cell.world.pose(rest)[0] - p0) < 1e-3
    with SimCell.from_pile(1, 7, SimCellConfig(render=RenderConfig(light_jitter=False), remove_settled=False)) as cell:
        o = cell.world.objects[0]
        pb.resetBasePositionAndOrientation(o.body, [0.40, 0.0, 0.03], [0, 0, 0, 1], physicsClientId=cell.world.client)
        assert cell.settle(2.0)
        cell.camera.capture()
        assert cell.removed == {} and cell.object_states()[0].in_bin  # switched off: it stays


def test_in_the_bin_means_inside_its_footprint_and_low_enough_not_to_bridge_its_walls():
    # the rule read from the pose alone (no physics step): standing up inside counts, lying across the rim does not
    with SimCell.from_pile(1, 7, STILL) as cell:
        b, c = cell.config.bin, cell.world.client
        o = cell.world.objects[0]
        half = np.asarray(b.inner_size) / 2

        def put(x, y, lowest, upright=False):
            q = pb.getQuaternionFromEuler([0.0, math.pi / 2, 0.0] if upright else [0.0, 0.0, 0.0])
            pb.resetBasePositionAndOrientation(o.body, [x, y, 1.0], q, physicsClientId=c)
            z = 1.0 + lowest - cell.world.aabb(o)[0][2]
            pb.resetBasePositionAndOrientation(o.body, [x, y, z], q, physicsClientId=c)
            st = cell.object_states()[0]
            assert abs(float(cell.world.aabb(o)[0][2]) - lowest) < 1e-9
            return st

        cx, cy = b.centre
        rim = b.wall_height
        assert put(cx, cy, b.floor_thickness).in_bin  # lying on the floor
        upright = put(cx, cy, b.floor_thickness, upright=True)
        assert upright.in_bin and upright.position[2] > b.floor_thickness + 0.05  # standing on end: its centre well up
        assert put(cx, cy, rim - b.inside_depth - 1e-3).in_bin  # on something else in the bin
        assert not put(cx, cy, rim - b.inside_depth + 1e-3).in_bin  # as high as the walls' tops: bridging them
        assert not put(cx + half[0] + 0.005, cy, b.floor_thickness).in_bin  # centre beyond the inner footprint
        assert not put(cx, cy - half[1] - 0.005, b.floor_thickness).in_bin


def test_the_bin_holds_the_catalogues_longest_object_and_stays_out_of_the_cameras_view():
    from stackgrasp.robot.sim import BinConfig
    from stackgrasp.simulation.objects import CATALOGUE

    b = BinConfig()
    longest = max(float(spec.extents()[0]) for spec in CATALOGUE)
    assert longest < max(b.inner_size) - 0.05  # lying along the long side, 2.5 cm to spare at each end
    cfg = SimCellConfig()
    K = cfg.render.intrinsics
    half_view = max(K.cx + 0.5, K.width - K.cx - 0.5) / K.fx * cfg.render.camera_height  # half the view on the table, x
    assert b.centre[0] - b.inner_size[0] / 2 - b.wall_thickness > half_view  # the walls start beyond what the camera sees


@pytest.mark.parametrize("field, value, match", [
    ("inner_size", (0.3, 0.0), "inner_size: both sides"),
    ("inner_size", (0.3,), "inner_size: expected"),
    ("centre", (0.5, float("nan")), "centre: expected a finite number"),
    ("wall_height", -0.01, "wall_height: must be > 0"),
    ("wall_thickness", "thick", "wall_thickness: expected a finite number"),
    ("place_clearance", -0.1, "place_clearance: must be >= 0"),
    ("floor_thickness", 0.08, "floor_thickness .* must be below wall_height"),
    ("inside_depth", 0.079, "inside_depth .* at most the bin's depth inside"),
])
def test_bin_config_refuses_a_bin_it_cannot_build_with_a_named_error(field, value, match):
    from stackgrasp.robot.sim import BinConfig

    with pytest.raises(StackgraspError, match=match):
        BinConfig(**{field: value})
    BinConfig(inside_depth=0.075)  # the whole depth inside: allowed


def test_no_grasp_at_the_edge_of_the_view_brings_the_gripper_against_the_bin():
    """The gripper, wide open, at a top-down grasp on the table at the view's +x edge (the side of
    the bin), at every turn about its approach and every height from the table to the pre-grasp:
    its links' boxes stay clear of the bin's (PyBullet AABBs)."""
    cfg = SimCellConfig()
    K = cfg.render.intrinsics
    edge_x = (K.width - K.cx) / K.fx * cfg.render.camera_height  # the view's +x edge on the table
    with SimCell.from_pile(1, 0, STILL) as cell:
        g, cid = cell.sim_gripper, cell.world.client
        bin_lo, _ = pb.getAABB(cell.bin_body, -1, physicsClientId=cid)
        reach = 0.0
        for yaw in np.radians(np.arange(0, 180, 15)):
            for z in (0.002, 0.03, 0.08):
                for y in (-0.1, 0.0, 0.1):
                    cell.raw_arm.teleport(_top_down((edge_x, y, z), float(yaw)), g.config.max_opening)
                    hi_x = max(pb.getAABB(g.body, link, physicsClientId=cid)[1][0] for link in range(-1, pb.getNumJoints(g.body, physicsClientId=cid)))
                    reach = max(reach, hi_x)
        assert reach > edge_x + 0.06  # the palm's half length along the closing direction: the check has teeth
        assert reach < bin_lo[0]


def test_frame_boxes_are_the_truths_boxes_without_the_top_layer_test():
    with SimCell.from_pile(4, 1, STILL) as cell:
        cell.camera.capture()
        boxes = cell.frame_boxes()
        truth = cell.frame_truth()
        assert [b.body for b in boxes] == [t.body for t in truth] and [b.name for b in boxes] == [t.name for t in truth]
        assert any(t.top_layer for t in truth) and all(b.top_layer is None for b in boxes)
        for b, t in zip(boxes, truth):
            assert b.visible_pixels == t.visible_pixels and b.category == t.category
            assert (b.rbox is None) == (t.rbox is None)
            if b.rbox is not None:
                assert np.array_equal(b.rbox, t.rbox)


def test_settle_steps_until_the_objects_rest():
    with SimCell.from_pile(1, 4, STILL) as cell:
        o = cell.world.objects[0]
        steps = cell.steps
        assert cell.settle() and cell.steps == steps  # already at rest: not a step
        pb.resetBaseVelocity(o.body, [0.0, 0.0, 1.0], [0, 0, 0], physicsClientId=cell.world.client)  # tossed up
        assert not cell.settle(0.05)  # too short to land
        assert cell.settle(2.0) and cell.world.at_rest()
        assert 0.2 / cell.world.config.time_step < cell.steps - steps < 2.05 / cell.world.config.time_step


def test_validated_grasps_early_stop_gives_the_full_runs_best_grasp():
    with SimCell.from_pile(3, 2, STILL) as cell:
        cell.camera.capture()
        top = [lab.body for lab in cell.frame_truth() if lab.top_layer and lab.rbox is not None]
        assert top
        state = (cell.arm.pose(), [cell.world.pose(o)[0] for o in cell.world.objects])
        found = 0
        for body in top:
            full = cell.validated_grasps(body)
            early = cell.validated_grasps(body, max_clean=1)
            assert len(early) <= len(full)
            if len(full):
                found += 1
                assert np.array_equal(early[0], full[0])  # the executed grasp is the same
                assert all(any(np.array_equal(r, f) for f in full) for r in early)
                break
            assert len(early) == 0
        assert found
        assert np.array_equal(state[0], cell.arm.pose())
        assert all(np.array_equal(p, cell.world.pose(o)[0]) for p, o in zip(state[1], cell.world.objects))
        with pytest.raises(StackgraspError, match="max_clean"):
            cell.validated_grasps(top[0], max_clean=0)


def test_a_transfer_through_free_space_is_not_stepped_and_one_near_a_body_is():
    cfg = SimCellConfig(render=RenderConfig(light_jitter=False))
    assert cfg.kinematic_transfers
    with SimCell.from_pile(1, 2, cfg) as cell:
        obj = cell.world.objects[0]
        top = cell.world.aabb(obj)[1][2]
        x, y, _ = cell.world.pose(obj)[0]
        steps = cell.steps
        high = _top_down((x, y, top + 0.15))
        assert cell.arm.move_to(high, 0.5, 1.5)  # from the observation pose to well above the object: free
        assert cell.raw_arm.last_move_steps == 0 and cell.steps == steps and cell.raw_arm.kinematic_moves == 1
        np.testing.assert_allclose(cell.arm.pose(), high, atol=1e-9)
        assert cell.raw_arm.free_path(high, _top_down((x, y, top + 0.06)))
        assert not cell.raw_arm.free_path(high, _top_down((x, y, top + 0.01)))  # within the 3 cm margin
        assert not cell.raw_arm.free_path(high, _top_down((x, y, top - 0.01)))
        assert cell.arm.move_to(_top_down((x, y, top + 0.01)), 0.5, 1.5)  # near the object: stepped
        assert cell.raw_arm.last_move_steps > 0 and cell.steps > steps
        # the gripper stays where it was put: the constraint holds it there
        here = cell.arm.pose()
        cell.wait(0.2)
        assert pose_error(cell.arm.pose(), here)[0] < 1e-3


def test_the_floor_plane_blocks_a_free_path_below_it():
    with SimCell.from_pile(1, 2, SimCellConfig(render=RenderConfig(light_jitter=False))) as cell:
        assert not cell.raw_arm.free_path(cell.arm.pose(), _top_down((0.9, 0.9, -0.9)))


def _shove(sleeping: bool) -> tuple[float, float, set]:
    """Drift of a lone object over 0.5 s, then how far closed fingers swept through its middle shove it, and the touches."""
    with SimCell.from_pile(1, 3, SimCellConfig(render=RenderConfig(light_jitter=False), sleeping=sleeping)) as cell:
        obj = cell.world.objects[0]
        lo, hi = cell.world.aabb(obj)
        y = cell.world.pose(obj)[0][1]
        before = np.array(cell.world.pose(obj)[0])
        cell.wait(0.5)
        drift = float(np.linalg.norm(np.array(cell.world.pose(obj)[0]) - before))
        cell.gripper.close()
        assert cell.raw_arm.move_to(_top_down((lo[0] - 0.05, y, hi[2] / 2)), 0.5, 1.5)
        cell.set_phase("push")
        cell.raw_arm.move_to(_top_down((hi[0] + 0.05, y, hi[2] / 2)), 0.2, 1.0)
        cell.settle()
        return drift, float(np.linalg.norm(np.array(cell.world.pose(obj)[0]) - before)), cell.touches()["push"]


def test_a_sleeping_object_wakes_when_the_gripper_pushes_it_and_moves_as_an_awake_one():
    drift, moved, touched = _shove(True)
    assert drift < 1e-4  # asleep: no creep beyond a first step's
    drift_awake, moved_awake, touched_awake = _shove(False)
    assert moved > 0.05 and touched == touched_awake != set()
    assert moved == pytest.approx(moved_awake, abs=2e-3)


def _creep_after_waking(nap_time: float | None) -> float:
    """Largest pose change (m / quaternion units) of a lone object over 0.5 s, starting 0.3 s after it was woken."""
    with SimCell.from_pile(1, 3, SimCellConfig(render=RenderConfig(light_jitter=False), nap_time=nap_time)) as cell:
        obj = cell.world.objects[0]
        pb.changeDynamics(obj.body, -1, activationState=pb.ACTIVATION_STATE_WAKE_UP, physicsClientId=cell.world.client)
        cell.wait(0.3)
        before = np.concatenate(cell.world.pose(obj))
        cell.wait(0.5)
        return float(np.abs(np.concatenate(cell.world.pose(obj)) - before).max())


def test_an_object_woken_at_rest_naps_after_nap_time_and_creeps_without_naps():
    assert _creep_after_waking(0.1) == 0.0  # asleep 0.1 s after it was found at rest: not a bit moves
    assert _creep_after_waking(None) > 0.0  # Bullet's own rule (2 s) has not put it to sleep yet: solver creep


def test_an_object_resting_in_the_closed_gripper_is_lifted_with_it_after_a_nap_time():
    with SimCell.from_pile(1, 5, STILL) as cell:
        assert cell.config.nap_time is not None
        m = cell.config.motion
        frame = cell.camera.capture()
        grasp, opening = _grasp_from_truth(cell, cell.frame_truth()[0], frame, cell.arm.pose() @ cell.T_hand_eye)
        pre = grasp.copy()
        pre[:3, 3] -= grasp[:3, 2] * m.pre_grasp_height
        cell.gripper.open(opening)
        assert cell.arm.move_to(pre, m.speed, m.acceleration)
        assert cell.arm.move_to(grasp, m.approach_speed, m.approach_acceleration)
        cell.gripper.close()
        cell.wait(10 * cell.config.nap_time)  # the object rests between the fingers far longer than a nap time
        (state,) = cell.object_states()
        z0 = state.position[2]
        lift = grasp.copy()
        lift[2, 3] += m.lift_height
        assert cell.arm.move_to(lift, m.approach_speed, m.approach_acceleration)
        (state,) = cell.object_states()
        assert state.held and state.position[2] - z0 == pytest.approx(m.lift_height, abs=0.01)  # it came up with the fingers


@pytest.mark.parametrize("bad", [0, -0.1, float("nan"), "0.1"])
def test_a_nap_time_that_is_not_positive_seconds_is_a_named_error(bad):
    with pytest.raises(StackgraspError, match="nap_time"):
        SimCellConfig(nap_time=bad)
