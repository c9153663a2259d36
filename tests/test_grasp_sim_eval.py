"""Stage 2 judged by physics (benchmarks.grasp_sim): top-1 grasps executed in rebuilt scenes."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from stackgrasp.benchmarks.grasp_sim import evaluate_sim_grasps, format_sim_grasps  # noqa: E402
from stackgrasp.errors import StackgraspError  # noqa: E402
from stackgrasp.simulation.camera import d415_intrinsics, top_down_pose  # noqa: E402
from pathlib import Path  # noqa: E402

WEIGHTS = Path(__file__).resolve().parents[1] / "models" / "cornell-rgd.pt"


@pytest.fixture(scope="module")
def result():
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    return evaluate_sim_grasps(WEIGHTS, scenes=1, seed=1, first=0, mode="pile", progress=False)


def test_counts_add_up_and_grasps_land_where_the_rectangle_is(result):
    objs = result["objects"]
    assert objs and result["overall"]["objects"] == len(objs)
    assert result["overall"]["successes"] == sum(o["success"] for o in objs)
    assert sum(result["overall"]["outcomes"].values()) == len(objs)
    assert sum(g["objects"] for g in result["by_support"].values()) == len(objs)
    cam = top_down_pose(0.60)
    intr = d415_intrinsics(416)
    for o in objs:
        assert o["outcome"] in ("success", "collision", "blocked", "empty", "slipped", "no_grasp")
        if o["outcome"] == "no_grasp":
            continue
        # the executed TCP projects back onto the rectangle's centre (pixel -> 3D -> pixel)
        p_cam = np.linalg.inv(cam) @ np.r_[o["tcp"], 1.0]
        assert np.allclose(intr.project(p_cam[:3]), o["rect"][:2], atol=0.05)
        assert 0 < o["opening"] <= 0.085
    assert "top-1 success" in format_sim_grasps(result)


def test_the_same_scene_gives_the_same_figures(result):
    again = evaluate_sim_grasps(WEIGHTS, scenes=1, seed=1, first=0, mode="pile", progress=False)
    assert [o["outcome"] for o in again["objects"]] == [o["outcome"] for o in result["objects"]]
    assert [o["rect"] for o in again["objects"]] == [o["rect"] for o in result["objects"]]


def test_bad_arguments():
    with pytest.raises(StackgraspError, match="mode"):
        evaluate_sim_grasps(WEIGHTS, scenes=1, mode="table")
    with pytest.raises(StackgraspError, match="scenes"):
        evaluate_sim_grasps(WEIGHTS, scenes=0)
