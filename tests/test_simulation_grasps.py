"""Simulated gripper and grasp labels: a grasp across an object lifts it, bad ones fail for the right reason."""

from __future__ import annotations

import math

import numpy as np
import pytest

pb = pytest.importorskip("pybullet")

from stackgrasp.simulation.camera import SimCamera, d415_intrinsics, top_down_pose  # noqa: E402
from stackgrasp.simulation.grasps import GraspConfig, label_grasps, sample_grasp_candidates  # noqa: E402
from stackgrasp.simulation.gripper import SimGripper  # noqa: E402
from stackgrasp.simulation.labels import label_objects  # noqa: E402
from stackgrasp.simulation.objects import get_spec, nominal_appearance  # noqa: E402
from stackgrasp.simulation.scene import PileWorld  # noqa: E402


@pytest.fixture()
def pencil_world():
    with PileWorld() as world:
        spec = get_spec("pen_pencil_hb")
        obj = world.place_flat(spec, nominal_appearance(spec), (0.0, 0.0), 0.0)  # long axis along world x
        world.settle(0.5)
        yield world, obj


def test_grasp_across_lifts_and_along_fails(pencil_world):
    world, obj = pencil_world
    gripper = SimGripper(world.client)
    state = pb.saveState(physicsClientId=world.client)
    x, y, _ = world.pose(obj)[0]
    across = gripper.try_grasp(world, obj.body, np.array([x, y, 0.0015]), math.pi / 2, 0.03)
    assert across.success and across.outcome == "success" and not across.touched_others
    assert across.lift > 0.05 and 0.005 < across.final_width < 0.015
    pb.restoreState(state, physicsClientId=world.client)
    beside = gripper.try_grasp(world, obj.body, np.array([x, y + 0.05, 0.0015]), math.pi / 2, 0.03)
    assert not beside.success and beside.outcome == "empty"
    pb.restoreState(state, physicsClientId=world.client)
    # closing along the 165 mm pencil cannot work: the fingers land on it
    along = gripper.try_grasp(world, obj.body, np.array([x, y, 0.0015]), 0.0, 0.085)
    assert not along.success


def test_candidates_and_labels_on_a_single_object(pencil_world):
    world, obj = pencil_world
    cam = SimCamera(world.client, d415_intrinsics(), top_down_pose(0.6))
    frame = cam.render()
    mask = frame.seg == obj.body
    cands = sample_grasp_candidates(mask, frame.depth, cam, np.random.default_rng(0), 6, GraspConfig(across_fraction=1.0))
    assert len(cands) == 6
    for c in cands:
        assert mask[int(round(c.rect[1])), int(round(c.rect[0]))]  # centred on the object
        assert abs(((c.rect[4] - 90.0) + 90) % 180 - 90) < 35  # closing across the pencil (long axis at 0 deg)
        assert 0.005 + 0.02 < c.opening <= 0.085
        assert c.tcp[2] >= 0.0015 - 1e-9
        assert c.rect[3] == pytest.approx(0.022 * cam.intrinsics.fx / (0.6 - 0.0072), rel=0.05)  # finger width in px
    labels = label_objects(world, cam, frame.seg)
    before = world.pose(obj)[0]
    grasps = label_grasps(world, cam, frame.seg, frame.depth, labels, np.random.default_rng(1), GraspConfig(trials_per_object=3, across_fraction=1.0, angle_jitter_deg=2.0))
    assert len(grasps) == 3 and sum(g.success for g in grasps) >= 2
    assert np.allclose(world.pose(obj)[0], before)  # the scene is restored after the trials
    assert pb.getNumBodies(physicsClientId=world.client) == 2  # table + pencil: the gripper is gone


def test_labels_judge_the_object_alone_unless_asked_for_the_pile():
    """With a mouse right beside a pencil, grasps across the pencil are valid for the pencil
    alone (the issue's labels) and touch nothing there; in the pile a finger lands on the mouse
    every time (an erroneous touch: the force-limited descent shoves the mouse or stops on it)."""
    with PileWorld() as world:
        pencil = get_spec("pen_pencil_hb")
        obj = world.place_flat(pencil, nominal_appearance(pencil), (0.0, 0.0), 0.0)
        mouse = get_spec("mouse_wired_black")
        world.place_flat(mouse, nominal_appearance(mouse), (0.0, 0.036), 0.0)
        world.settle(0.5)
        cam = SimCamera(world.client, d415_intrinsics(), top_down_pose(0.6))
        frame = cam.render()
        labels = [lab for lab in label_objects(world, cam, frame.seg) if lab.body == obj.body]
        cfg = dict(trials_per_object=4, across_fraction=1.0, angle_jitter_deg=1.0)
        alone = label_grasps(world, cam, frame.seg, frame.depth, labels, np.random.default_rng(0), GraspConfig(**cfg))
        pile = label_grasps(world, cam, frame.seg, frame.depth, labels, np.random.default_rng(0), GraspConfig(alone=False, **cfg))
        assert sum(g.success for g in alone) >= 3 and not any(g.touched_others for g in alone)
        assert all(g.touched_others for g in pile)
        assert [g.rect.tolist() for g in pile] == [g.rect.tolist() for g in alone]  # the same candidates
        assert world.pose(obj)[0][2] < 0.02  # restored: the pencil still lies on the table


def _pencil_on_container(world: PileWorld):
    """A pencil lying across a flat container (the container on the table, the pencil on it only)."""
    box = get_spec("plastic_container")
    base = world.place_flat(box, nominal_appearance(box), (0.0, 0.0), 0.0)
    pencil = get_spec("pen_pencil_hb")
    top_z = float(world.aabb(base)[1][2])
    obj = world.place_flat(pencil, nominal_appearance(pencil), (0.0, 0.0), math.pi / 2, lift=top_z + 0.001)
    world.settle(1.0)
    assert world.supports()[obj.body] == {base.body}  # it rests on the container, not on the table
    return base, obj


@pytest.mark.parametrize("alone", [True, False])
def test_a_stacked_target_keeps_its_support(alone):
    """The same candidate on a pencil lying on a container, in both modes: the pencil must not
    move before the fingers touch it (alone mode used to move its support out of the scene,
    so it fell 4 cm and the jaws closed on air), and the grasp lifts it."""
    with PileWorld() as world:
        base, obj = _pencil_on_container(world)
        cam = SimCamera(world.client, d415_intrinsics(), top_down_pose(0.6))
        frame = cam.render()
        labels = [lab for lab in label_objects(world, cam, frame.seg) if lab.body == obj.body]
        assert labels and labels[0].top_layer
        gripper = SimGripper(world.client)
        state = pb.saveState(physicsClientId=world.client)
        x, y, z = world.pose(obj)[0]
        # fingertips 5 mm below the pencil's top, below its equator (its diameter is 7 mm), closing across it (world x)
        tcp = np.array([x, y, float(world.aabb(obj)[1][2]) - 0.005])
        res = gripper.try_grasp(world, obj.body, tcp, 0.0, 0.03, ignore={base.body} if alone else None)
        assert res.target_shift < 1e-3
        assert res.success and res.outcome == "success"
        pb.restoreState(state, physicsClientId=world.client)
        gripper.park()  # restoreState does not restore the constraint's target: move it out of the way for good
        # and the labeller, in this mode, finds grasps on it that succeed without moving it first
        grasps = label_grasps(
            world, cam, frame.seg, frame.depth, labels, np.random.default_rng(0),
            GraspConfig(trials_per_object=4, across_fraction=1.0, angle_jitter_deg=2.0, alone=alone),
        )
        assert sum(g.success for g in grasps) >= 3
        assert world.pose(obj)[0][2] == pytest.approx(z, abs=1e-6)  # the scene is restored


def test_ignored_bodies_let_the_fingers_through_but_still_support():
    """With the container ignored, fingers pass through it (no touch reported) and the
    collision filtering is undone after the trial."""
    with PileWorld() as world:
        base, obj = _pencil_on_container(world)
        gripper = SimGripper(world.client)
        state = pb.saveState(physicsClientId=world.client)
        x, y, _ = world.pose(obj)[0]
        # fingertips 1 cm into the container: impossible unless it is ignored
        tcp = np.array([x, y, float(world.aabb(base)[1][2]) - 0.01])
        through = gripper.try_grasp(world, obj.body, tcp, 0.0, 0.03, ignore={base.body})
        assert through.outcome != "blocked" and not through.touched_others
        pb.restoreState(state, physicsClientId=world.client)
        blocked = gripper.try_grasp(world, obj.body, tcp, 0.0, 0.03)
        assert blocked.outcome == "blocked"


def test_outcome_empty_means_the_jaws_met_on_nothing(pencil_world):
    """'empty' is about the closing (jaws met), 'slipped' about the lift (they stopped on the
    object, which did not come up): a grasp that closes on the pencil is never 'empty'."""
    world, obj = pencil_world
    gripper = SimGripper(world.client)
    x, y, _ = world.pose(obj)[0]
    # closing across the pencil 6 cm off its centre: the jaws stop on it, it may or may not come up
    res = gripper.try_grasp(world, obj.body, np.array([x + 0.06, y, 0.0015]), math.pi / 2, 0.03)
    assert res.outcome in ("success", "slipped")


def test_a_light_stick_is_held_between_the_pads_wherever_it_is_grasped_across():
    """The 235 mm wooden stick lying flat, grasped across at 11 places along it, TCP 2 mm above the
    table: lifted every time with the fingers stopped on it (wider than the cell's 2 mm holding
    threshold). At 8 g the contact solver squeezed it out in 6 of 11 (the fingers met at ~0 mm)."""
    spec = get_spec("sticks_wooden")
    held = []
    with PileWorld() as world:
        obj = world.place_flat(spec, nominal_appearance(spec), (0.0, 0.0), 0.0)  # long axis along world x
        world.settle(1.0)
        gripper = SimGripper(world.client)
        state = pb.saveState(physicsClientId=world.client)
        lo, hi = pb.getAABB(obj.body, physicsClientId=world.client)
        cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
        for along in np.linspace(-0.1, 0.1, 11):
            pb.restoreState(state, physicsClientId=world.client)
            out = gripper.try_grasp(world, obj.body, np.array([cx + along, cy, 0.002]), math.pi / 2, 0.04)
            held.append(out.success and out.final_width > 0.004)
    assert all(held), f"held at {sum(held)} of 11 places: {''.join('o' if h else '.' for h in held)}"
