"""Dataset generation: layout, formats, resumability, settings check (2 tiny scenes, one process)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")

from stackgrasp.data.formats import read_depth_png, read_dota_labels  # noqa: E402
from stackgrasp.errors import StackgraspError  # noqa: E402
from stackgrasp.simulation.dataset import RenderConfig, kind_for_index, scene_rng, simulate_dataset  # noqa: E402
from stackgrasp.simulation.objects import CATEGORIES  # noqa: E402
from stackgrasp.simulation.scene import SceneConfig  # noqa: E402

SMALL = SceneConfig(max_objects=3)


def test_kind_cycle_has_the_paper_proportions():
    kinds = [kind_for_index(i) for i in range(1200)]
    assert (kinds.count("single"), kinds.count("scattered"), kinds.count("stacked")) == (200, 200, 800)
    assert [kind_for_index(i, (0, 1, 1)) for i in range(4)] == ["scattered", "stacked"] * 2
    with pytest.raises(ValueError, match="kind_mix"):
        kind_for_index(0, (0, 0, 0))


def test_scene_rng_depends_only_on_seed_and_index():
    assert scene_rng(3, 10).random() == scene_rng(3, 10).random()
    assert scene_rng(3, 10).random() != scene_rng(3, 11).random()
    assert scene_rng(3, 10).random() != scene_rng(4, 10).random()


def test_simulate_dataset_writes_readable_files_and_resumes(tmp_path):
    out = tmp_path / "ds"
    seen: list[int] = []
    summary = simulate_dataset(out, scenes=2, seed=11, kind_mix=(0, 1, 1), scene_config=SMALL, progress=False, on_scene=seen.append)
    assert summary["generated"] == 2 and summary["skipped"] == 0 and sorted(seen) == [0, 1]
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["classes"] == list(CATEGORIES) and meta["seed"] == 11
    assert meta["camera"]["intrinsics"]["fx"] == pytest.approx(533.8667, abs=1e-3)
    for sid in ("00000", "00001"):
        rec = json.loads((out / "scenes" / f"{sid}.json").read_text())
        labels = read_dota_labels(out / "labelTxt" / f"{sid}.txt")
        boxed = [o for o in rec["objects"] if o["labelled"]]
        assert len(labels) == len(boxed) >= 1
        assert labels.classes == [o["category"] for o in boxed]
        assert list(labels.difficult) == [not o["top_layer"] for o in boxed]
        assert np.allclose(labels.corners, [o["corners"] for o in boxed])
        depth = read_depth_png(out / rec["files"]["depth"])
        assert depth.shape == (416, 416) and 0.45 < float(np.median(depth)) < 0.61
        import cv2

        mask = cv2.imread(str(out / rec["files"]["mask"]), cv2.IMREAD_UNCHANGED)
        assert mask.dtype == np.uint8 and mask.max() <= rec["n_objects"]
        for o in rec["objects"]:
            assert np.count_nonzero(mask == o["instance_id"]) == o["visible_pixels"]
            assert len(o["quaternion_xyzw"]) == 4 and np.array(o["T_cam_obj"]).shape == (4, 4)
            assert all(r == 0 or 1 <= r <= rec["n_objects"] for r in o["rests_on"])
    # resuming: finished scenes are skipped; a scene whose record is missing is made again, identically
    image_1 = (out / "images" / "00001.png").read_bytes()
    (out / "scenes" / "00001.json").unlink()
    (out / "images" / "00001.png").unlink()
    summary = simulate_dataset(out, scenes=2, seed=11, kind_mix=(0, 1, 1), scene_config=SMALL, progress=False)
    assert summary["skipped"] == 1 and summary["generated"] == 1
    assert (out / "images" / "00001.png").read_bytes() == image_1
    assert not list(out.rglob("*.tmp"))
    # other settings in the same folder are refused
    with pytest.raises(StackgraspError, match="other settings"):
        simulate_dataset(out, scenes=2, seed=12, kind_mix=(0, 1, 1), scene_config=SMALL, progress=False)
    with pytest.raises(StackgraspError, match="other settings"):
        simulate_dataset(out, scenes=2, seed=11, kind_mix=(0, 1, 1), scene_config=SMALL, render_config=RenderConfig(depth_noise=True), progress=False)
    # the retry budget is not a scene setting: a dataset resumes with another one
    more_tries = SceneConfig(max_objects=3, max_attempts=SMALL.max_attempts + 5)
    summary = simulate_dataset(out, scenes=2, seed=11, kind_mix=(0, 1, 1), scene_config=more_tries, progress=False)
    assert summary["skipped"] == 2
    # nor is a dataset of another object catalogue (other physics) resumed
    meta = json.loads((out / "dataset.json").read_text())
    meta["catalogue"] = "0" * 16
    (out / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(StackgraspError, match=r"other settings \(catalogue\)"):
        simulate_dataset(out, scenes=2, seed=11, kind_mix=(0, 1, 1), scene_config=SMALL, progress=False)


def test_first_scene_makes_the_continuation_of_a_dataset(tmp_path):
    """Scenes 1.. of seed 11 in a second folder are those a longer dataset would hold, with the same ids."""
    whole, more = tmp_path / "whole", tmp_path / "more"
    simulate_dataset(whole, scenes=2, seed=11, kind_mix=(0, 1, 1), scene_config=SMALL, progress=False)
    summary = simulate_dataset(more, scenes=1, seed=11, kind_mix=(0, 1, 1), scene_config=SMALL, progress=False, first=1)
    assert summary["generated"] == 1 and summary["stacked"] == 1  # index 1 of the cycle (scattered, stacked)
    assert sorted(p.name for p in (more / "images").iterdir()) == ["00001.png"]
    assert (more / "images" / "00001.png").read_bytes() == (whole / "images" / "00001.png").read_bytes()
    assert (more / "labelTxt" / "00001.txt").read_text() == (whole / "labelTxt" / "00001.txt").read_text()
    with pytest.raises(ValueError, match="first"):
        simulate_dataset(more, scenes=1, seed=11, kind_mix=(0, 1, 1), scene_config=SMALL, progress=False, first=-1)
    # a resume names the folder's own first scene: no scenes 0.. beside scene 1, no scene 2 added to 0-1 by first=2
    with pytest.raises(StackgraspError, match="holds scenes 1-1, so it resumes from first scene 1, not 0"):
        simulate_dataset(more, scenes=1, seed=11, kind_mix=(0, 1, 1), scene_config=SMALL, progress=False)
    with pytest.raises(StackgraspError, match="holds scenes 0-1, so it resumes from first scene 0, not 2"):
        simulate_dataset(whole, scenes=1, seed=11, kind_mix=(0, 1, 1), scene_config=SMALL, progress=False, first=2)
    assert sorted(p.name for p in (whole / "images").iterdir()) == ["00000.png", "00001.png"]


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="workers"):
        simulate_dataset(tmp_path, scenes=1, workers=0, progress=False)
    with pytest.raises(ValueError, match="scenes"):
        simulate_dataset(tmp_path, scenes=-1, progress=False)


def test_preview_draws_boxes(tmp_path):
    import cv2

    from stackgrasp.data.formats import write_dota_labels
    from stackgrasp.errors import MissingFileError
    from stackgrasp.simulation.preview import OCCLUDED_BGR, TOP_LAYER_BGR, draw_labels, render_preview

    img = np.full((100, 120, 3), 128, np.uint8)
    corners = np.array([[[10, 60], [50, 60], [50, 40], [10, 40]], [[60, 90], [110, 90], [110, 20], [60, 20]]], float)
    drawn = draw_labels(img, corners, ["pen", "tape"], [False, True], scale=1, text=False)
    assert drawn.shape == img.shape
    assert tuple(drawn[60, 30]) == TOP_LAYER_BGR  # on the solid top-layer edge
    assert (np.abs(drawn.astype(int) - OCCLUDED_BGR).sum(-1) < 60).any()
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), img)
    write_dota_labels(tmp_path / "labelTxt" / "a.txt", corners, ["pen", "tape"], [0, 1])
    out = render_preview(tmp_path, "a", tmp_path / "show" / "a.png")
    assert cv2.imread(str(out)).shape == (200, 240, 3)
    with pytest.raises(MissingFileError, match="no such label file"):
        render_preview(tmp_path, "b", tmp_path / "b.png")
    with pytest.raises(MissingFileError, match="instance mask"):
        render_preview(tmp_path, "a", tmp_path / "a2.png", with_mask=True)


def test_grasp_labels_and_cornell_export(tmp_path):
    from stackgrasp.data.formats import find_cornell_samples, read_cornell_depth, read_cornell_image, read_cornell_rects
    from stackgrasp.simulation.export import export_cornell
    from stackgrasp.simulation.grasps import GraspConfig

    out = tmp_path / "ds"
    gcfg = GraspConfig(trials_per_object=3)
    simulate_dataset(out, scenes=1, seed=2, kind_mix=(1, 0, 0), grasp_config=gcfg, progress=False)
    rec = json.loads((out / "scenes" / "00000.json").read_text())
    (obj,) = rec["objects"]
    assert obj["top_layer"] and len(obj["grasps"]) == 3
    for g in obj["grasps"]:
        assert len(g["rect"]) == 5 and g["outcome"] in {"success", "collision", "blocked", "empty", "slipped"}
    n = export_cornell(out, tmp_path / "cornell", crop_size=200, min_positive=0)
    assert n == 1
    (sample,) = find_cornell_samples(tmp_path / "cornell")
    assert read_cornell_image(sample.image).shape == (200, 200, 3)
    assert read_cornell_depth(sample.depth).shape == (200, 200)
    pos, neg = read_cornell_rects(sample.cpos), read_cornell_rects(sample.cneg)
    assert len(pos) + len(neg) == 3 and len(pos) == sum(g["success"] for g in obj["grasps"])
    index = json.loads((tmp_path / "cornell" / "index.json").read_text())
    assert index[sample.id]["name"] == obj["name"]
    # the same scene without grasps is byte-identical in everything else
    plain = tmp_path / "plain"
    simulate_dataset(plain, scenes=1, seed=2, kind_mix=(1, 0, 0), progress=False)
    assert (plain / "images" / "00000.png").read_bytes() == (out / "images" / "00000.png").read_bytes()
    with pytest.raises(StackgraspError, match="no grasp labels"):
        export_cornell(plain, tmp_path / "c2")
