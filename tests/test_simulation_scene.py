"""Scenes, labels and determinism of the pile simulator (small scenes, one process)."""

from __future__ import annotations

import numpy as np
import pytest

pb = pytest.importorskip("pybullet")

from stackgrasp.simulation.camera import SimCamera, d415_intrinsics, top_down_pose  # noqa: E402
from stackgrasp.simulation.dataset import simulate_scene  # noqa: E402
from stackgrasp.simulation.labels import instance_mask, label_objects  # noqa: E402
from stackgrasp.simulation import scene as scene_module  # noqa: E402
from stackgrasp.simulation.objects import ObjectSpec, Part  # noqa: E402
from stackgrasp.simulation.scene import PileWorld, SceneConfig, SceneGenerationError, make_scene  # noqa: E402


def _check_settled_in_workspace(world: PileWorld) -> None:
    w = world.config.workspace_half
    for obj in world.objects:
        lo, hi = world.aabb(obj)
        assert lo[2] > -0.003, obj.spec.name  # on or above the table top (z = 0)
        assert hi[2] < 0.3
        assert -w <= lo[0] and hi[0] <= w and -w <= lo[1] and hi[1] <= w, obj.spec.name
    assert world.at_rest() or world.settle(0.5)


def test_small_pile_settles_inside_the_workspace():
    with make_scene("stacked", np.random.default_rng(1), n_objects=3) as world:
        assert len(world.objects) == 3
        assert len({o.spec.name for o in world.objects}) == 3  # 3 different physical objects
        _check_settled_in_workspace(world)
        sup = world.supports()
        bodies = {o.body for o in world.objects}
        assert any(s & bodies for s in sup.values())  # it is a pile: something rests on something


def test_scattered_and_single_scenes():
    with make_scene("scattered", np.random.default_rng(2), n_objects=4) as world:
        assert len(world.objects) == 4
        _check_settled_in_workspace(world)
        bodies = {o.body for o in world.objects}
        assert not any(s & bodies for s in world.supports().values())
    with make_scene("single", np.random.default_rng(3)) as world:
        assert len(world.objects) == 1
        _check_settled_in_workspace(world)
    with pytest.raises(ValueError, match="unknown kind"):
        make_scene("heap", np.random.default_rng(0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="exactly 1 object"):
        make_scene("single", np.random.default_rng(0), n_objects=2)


def _box_spec(name: str, size: tuple[float, float, float], rgb: tuple[float, float, float]) -> ObjectSpec:
    return ObjectSpec(name, "plastic", (Part("box", size),), 0.05, {"body": rgb})


def test_box_on_a_box_is_top_layer_and_the_lower_one_is_occluded():
    with PileWorld(SceneConfig()) as world:
        low = world.add_object(_box_spec("low", (0.08, 0.05, 0.02), (0.2, 0.6, 0.2)), (0.03, -0.02, 0.0101))
        high = world.add_object(_box_spec("high", (0.03, 0.02, 0.02), (0.8, 0.2, 0.2)), (0.03, -0.02, 0.0302))
        world.settle(0.5)
        cam = SimCamera(world.client, d415_intrinsics(), top_down_pose(0.6))
        frame = cam.render()
        labels = label_objects(world, cam, frame.seg)
        by_name = {lab.name: lab for lab in labels}
        assert by_name["high"].top_layer and by_name["high"].visible_ratio == pytest.approx(1.0)
        assert not by_name["low"].top_layer and by_name["low"].difficult
        assert by_name["low"].visible_ratio < 0.97
        # the occluded box's label is the rectangle of its visible pixels: still its full outline here
        assert by_name["low"].rbox[2] == pytest.approx(0.08 * 533.87 / 0.58, rel=0.06)
        assert by_name["high"].rests_on == [by_name["low"].instance_id]
        assert by_name["low"].rests_on == [0]  # the table
        mask = instance_mask(frame.seg, [low.body, high.body])
        assert set(np.unique(mask)) == {0, 1, 2}
        assert np.count_nonzero(mask == 1) == by_name["low"].visible_pixels
        # poses are restored after the alone renders
        assert world.pose(high)[0][2] == pytest.approx(0.03, abs=0.002)


def test_same_seed_same_scene_and_seeds_differ():
    a = simulate_scene(4, seed=7, kind="stacked", n_objects=3)
    b = simulate_scene(4, seed=7, kind="stacked", n_objects=3)
    assert np.array_equal(a.rgb, b.rgb)
    assert np.array_equal(a.depth, b.depth)
    assert np.array_equal(a.mask, b.mask)
    assert a.record == b.record
    c = simulate_scene(5, seed=7, kind="stacked", n_objects=3)
    assert not np.array_equal(a.rgb, c.rgb)
    # labels are consistent with the images
    assert a.rgb.shape == (416, 416, 3) and a.depth.dtype == np.float32
    assert 0.45 < float(np.median(a.depth)) < 0.61
    for lab in a.labels:
        assert lab.visible_pixels == np.count_nonzero(a.mask == lab.instance_id)
        assert 0.0 <= lab.visible_ratio <= 1.0
        assert lab.top_layer == (lab.visible_ratio >= 0.97)
    assert any(lab.top_layer for lab in a.labels)


def test_impossible_constraints_fail_clearly():
    cfg = SceneConfig(workspace_half=0.05, max_attempts=1)
    with pytest.raises(SceneGenerationError, match="scattered"):
        make_scene("scattered", np.random.default_rng(0), cfg, n_objects=8)


def test_small_pile_that_settled_side_by_side_is_rebuilt_narrower():
    """Scene 568 of the default seed-0 set (2 objects, stacked) used to fail all 5 attempts,
    stopping a 1200-scene run; retries now use a narrower drop box."""
    from stackgrasp.simulation.dataset import simulate_scene

    scene = simulate_scene(568, seed=0)
    objects = scene.record["objects"]
    assert scene.kind == "stacked" and len(objects) == 2
    ids = {o["instance_id"] for o in objects}
    assert any(set(o["rests_on"]) & ids for o in objects)  # one object really rests on the other


def test_retry_budget_covers_a_pile_that_needs_more_than_12_attempts(monkeypatch):
    """Scene 1624 of seed 0 (2 objects, stacked) failed all 12 attempts of the old budget on the
    machine that made `data simulate --first-scene 1200`; the budget is now 40. How many attempts
    a pile needs depends on the CPU's floating point (another CPU settled it in fewer), so the
    failures are forced here: the first 15 attempts fail, whatever the physics does."""
    real_pile = scene_module._pile
    tried: list[int] = []

    def pile_failing_first_15(world, specs, rng, attempt=0):
        tried.append(attempt)
        if attempt < 15:
            raise SceneGenerationError(f"forced failure of attempt {attempt}")
        return real_pile(world, specs, rng, attempt)

    monkeypatch.setattr(scene_module, "_pile", pile_failing_first_15)
    with pytest.raises(SceneGenerationError, match=r"in 12 attempts: forced failure of attempt 11"):
        simulate_scene(1624, seed=0, scene_config=SceneConfig(max_attempts=12))
    assert tried == list(range(12))
    tried.clear()
    scene = simulate_scene(1624, seed=0)  # default budget: 40
    assert tried[:16] == list(range(16))
    objects = scene.record["objects"]
    assert scene.kind == "stacked" and len(objects) == 2
    ids = {o["instance_id"] for o in objects}
    assert any(set(o["rests_on"]) & ids for o in objects)
