"""Object catalogue: the paper's 22 instances, graspable sizes, sane physics, buildable bodies."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from stackgrasp.simulation.meshes import annulus_mesh, box_mesh, mass_properties, matrix_to_quaternion, quaternion_to_matrix, rpy_to_matrix
from stackgrasp.simulation.objects import (
    CATALOGUE,
    CATEGORIES,
    GRIPPER_MAX_OPENING,
    ObjectSpec,
    Part,
    get_spec,
    instances_of,
    sample_appearance,
)

PAPER_COUNTS = {
    "wrench": 2, "brush": 2, "tape": 2, "plastic": 3, "sticks": 2,
    "mouse": 2, "pen": 3, "pliers": 2, "knife": 2, "screwdriver": 2,
}


def test_catalogue_matches_table_1():
    assert len(CATALOGUE) == 22
    assert Counter(s.category for s in CATALOGUE) == PAPER_COUNTS
    assert set(CATEGORIES) == set(PAPER_COUNTS)
    assert len({s.name for s in CATALOGUE}) == 22
    for cat, n in PAPER_COUNTS.items():
        assert len(instances_of(cat)) == n


@pytest.mark.parametrize("spec", CATALOGUE, ids=lambda s: s.name)
def test_every_object_is_graspable_and_realistic(spec: ObjectSpec):
    ext = spec.extents()
    # graspable top-down across its width by an 85 mm gripper, with some room
    assert spec.grasp_width() < GRIPPER_MAX_OPENING - 0.003, spec.grasp_width()
    assert ext.min() < GRIPPER_MAX_OPENING
    # realistic sizes: between 5 cm and 30 cm long, not taller than 7 cm lying down
    assert 0.05 <= ext.max() <= 0.30
    assert ext[2] <= 0.07
    assert 0.004 <= spec.mass <= 0.4
    assert 0.2 <= spec.friction <= 1.0
    assert spec.class_id == CATEGORIES.index(spec.category)


def test_tape_has_a_hole_and_tools_are_not_boxes():
    for spec in instances_of("tape"):
        assert any(p.kind == "ring" for p in spec.parts)
    for cat in ("pliers", "wrench"):
        for spec in instances_of(cat):
            assert len(spec.parts) >= 4, spec.name
            assert {p.kind for p in spec.parts} != {"box"}


def test_unknown_names_and_categories_are_clear():
    with pytest.raises(KeyError, match="unknown object instance"):
        get_spec("hammer")
    with pytest.raises(ValueError, match="unknown category"):
        ObjectSpec("x", "hammer", (Part("box", (0.1, 0.1, 0.1)),), 0.1, {"body": (1, 0, 0)})
    with pytest.raises(ValueError, match="undefined colours"):
        ObjectSpec("x", "pen", (Part("box", (0.1, 0.1, 0.1), color="red"),), 0.1, {"body": (1, 0, 0)})


def test_mass_properties_are_exact():
    vol, c, C = mass_properties(box_mesh((0.2, 0.1, 0.05)))
    assert vol == pytest.approx(0.2 * 0.1 * 0.05)
    assert np.allclose(c, 0)
    assert C[0, 0] == pytest.approx(vol * 0.2**2 / 12)
    vol, _, _ = mass_properties(annulus_mesh(0.04, 0.03, 0.02, n=512))
    assert vol == pytest.approx(np.pi * (0.04**2 - 0.03**2) * 0.02, rel=1e-3)


def test_rotation_helpers_round_trip():
    R = rpy_to_matrix((0.3, -0.7, 2.0))
    assert np.allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R)


def test_appearance_jitter_is_seeded_and_bounded():
    spec = get_spec("pliers_combination")
    a = sample_appearance(spec, np.random.default_rng(5))
    b = sample_appearance(spec, np.random.default_rng(5))
    assert a == b
    assert 0.95 <= a.scale <= 1.05
    for rgba in a.colors.values():
        assert all(0.0 <= v <= 1.0 for v in rgba)


def test_every_object_builds_and_rests_on_a_plane():
    pb = pytest.importorskip("pybullet")
    from stackgrasp.simulation.objects import build_object

    cid = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid)
        pb.createMultiBody(0, plane, physicsClientId=cid)
        bodies = []
        for i, spec in enumerate(CATALOGUE):
            x, y = (i % 6) * 0.3, (i // 6) * 0.3
            bodies.append((spec, build_object(cid, spec, (x, y, 0.05)).body))
        for _ in range(360):
            pb.stepSimulation(physicsClientId=cid)
        for spec, body in bodies:
            total = pb.getDynamicsInfo(body, -1, physicsClientId=cid)[0]
            total += sum(pb.getDynamicsInfo(body, j, physicsClientId=cid)[0] for j in range(pb.getNumJoints(body, physicsClientId=cid)))
            assert total == pytest.approx(spec.mass, rel=1e-6), spec.name
            (lo, hi) = pb.getAABB(body, -1, physicsClientId=cid)
            assert lo[2] > -0.005, spec.name  # did not sink through the plane
            assert hi[2] < 0.08, spec.name  # lying down, not floating
    finally:
        pb.disconnect(cid)
