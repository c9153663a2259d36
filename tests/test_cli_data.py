"""``stackgrasp data ...`` through click's test runner: tiny simulated sets (3-6 scenes, 1 worker)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from stackgrasp.cli.data import data_group
from stackgrasp.data.formats import (
    find_cornell_samples,
    read_cornell_rects,
    read_dota_labels,
    write_dota_labels,
)
from stackgrasp.errors import MissingFileError, StackgraspError
from stackgrasp.simulation.card import (
    dataset_statistics,
    format_statistics,
    occlusion_agreement,
)

SIM = ["--scenes", "3", "--max-objects", "3", "--seed", "5", "--no-progress"]  # single, scattered, stacked


def run(*args: str, ok: bool = True):
    result = CliRunner().invoke(data_group, [str(a) for a in args])
    if ok:
        assert result.exit_code == 0, (result.output, result.exception)
    return result


def fails(*args: str, error: type[Exception] = StackgraspError, match: str = ""):
    result = run(*args, ok=False)
    assert result.exit_code != 0
    assert isinstance(result.exception, error), (result.output, result.exception)
    assert match in str(result.exception), str(result.exception)
    assert "\n" not in str(result.exception)  # one line
    return result


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def sim3(tmp_path_factory) -> tuple[Path, str]:
    pytest.importorskip("pybullet")
    out = tmp_path_factory.mktemp("sim") / "ds"
    result = run("simulate", "--out", out, *SIM)
    return out, result.output


# --------------------------------------------------------------------------------------
# simulate


def test_simulate_writes_the_dataset_splits_and_card(sim3):
    out, output = sim3
    for sid in ("00000", "00001", "00002"):
        for rel in (f"images/{sid}.png", f"depth/{sid}.png", f"masks/{sid}.png", f"labelTxt/{sid}.txt", f"scenes/{sid}.json"):
            assert (out / rel).is_file(), rel
    for rel in ("dataset.json", "splits/train.txt", "splits/val.txt", "README.md", "card.json"):
        assert (out / rel).is_file(), rel
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["seed"] == 5 and meta["kind_mix"] == [200, 200, 800]  # 1:1:4 stored as the library default
    assert meta["scene_config"]["max_objects"] == 3 and meta["render_config"]["top_layer_threshold"] == 0.97
    assert meta["grasp_config"] is None
    kinds = [json.loads((out / "scenes" / f"{i:05d}.json").read_text())["kind"] for i in range(3)]
    assert kinds == ["single", "scattered", "stacked"]
    split = (out / "splits" / "train.txt").read_text().split() + (out / "splits" / "val.txt").read_text().split()
    assert sorted(split) == ["00000", "00001", "00002"]
    card = json.loads((out / "card.json").read_text())
    assert card["scenes"] == 3 and card["kinds"] == {"scattered": 1, "single": 1, "stacked": 1}
    assert sum(sum(c.values()) for c in card["scenes_per_kind_and_size"].values()) == 3
    assert "3 generated" in output and "0 skipped" in output and "s per generated scene" in output
    assert "scenes per kind and pile size" in output and "objects per class" in output
    assert "visual top layer vs contact test" in output
    for line in output.splitlines():  # the per-kind rows of the printed table
        if line.startswith(("single ", "scattered ", "stacked ")):
            assert line.split()[-1] == "1"


def test_rerun_skips_finished_scenes_and_extends(sim3, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(sim3[0], out)
    before = files(out / "images")
    result = run("simulate", "--out", out, *SIM)
    assert "0 generated, 3 skipped (already finished)" in result.output
    assert files(out / "images") == before
    # --kinds 1,1,4 is the default ratio: the same dataset, extended to 6 scenes (3 more stacked)
    result = run("simulate", "--out", out, "--kinds", "1,1,4", "--max-objects", "3", "--seed", "5", "--no-progress")
    assert "3 generated (3 stacked" in result.output and "3 skipped" in result.output
    assert json.loads((out / "card.json").read_text())["kinds"] == {"scattered": 1, "single": 1, "stacked": 4}
    # other settings in the same folder: refused, with the library's message
    fails("simulate", "--out", out, "--scenes", "3", "--max-objects", "3", "--seed", "6", "--no-progress", match="other settings")


def test_same_seed_gives_identical_files(sim3, tmp_path):
    out = tmp_path / "again"
    run("simulate", "--out", out, *SIM)
    assert files(out) == files(sim3[0])


def test_two_workers_give_the_same_output_as_one(sim3, tmp_path):
    out = tmp_path / "w2"
    result = run("simulate", "--out", out, *SIM, "--workers", "2")
    assert "2 worker(s)" in result.output
    assert files(out) == files(sim3[0])


def test_first_scene_continues_the_dataset_in_another_folder(sim3, tmp_path):
    out = tmp_path / "more"
    result = run("simulate", "--out", out, "--scenes", "1", "--first-scene", "2", "--max-objects", "3", "--seed", "5", "--no-progress")
    assert "1 generated (1 stacked" in result.output
    made = files(out / "images")
    assert list(made) == ["00002.png"] and made["00002.png"] == files(sim3[0] / "images")["00002.png"]
    # resuming it needs the same first scene: without it, scenes 0.. would be added beside scene 2
    fails("simulate", "--out", out, "--scenes", "1", "--max-objects", "3", "--seed", "5", "--no-progress",
          match="holds scenes 2-2, so it resumes from first scene 2, not 0 (--first-scene 2)")
    assert list(files(out / "images")) == ["00002.png"]
    again = run("simulate", "--out", out, "--scenes", "1", "--first-scene", "2", "--max-objects", "3", "--seed", "5",
                "--no-progress")
    assert "0 generated, 1 skipped" in again.output


def test_simulate_bad_arguments(tmp_path):
    out = tmp_path / "x"
    fails("simulate", "--out", out, "--scenes", "-1", match="--scenes must be at least 1, got -1")
    fails("simulate", "--out", out, "--scenes", "0", match="--scenes must be at least 1")
    fails("simulate", "--out", out, "--scenes", "3", "--workers", "0", match="--workers must be at least 1")
    fails("simulate", "--out", out, "--scenes", "3", "--seed", "-2", match="--seed")
    fails("simulate", "--out", out, "--scenes", "3", "--first-scene", "-1", match="--first-scene must be non-negative")
    fails("simulate", "--out", out, "--kinds", "1,2", match="--kinds: expected three counts")
    fails("simulate", "--out", out, "--kinds", "a,b,c", match="--kinds")
    fails("simulate", "--out", out, "--kinds", "0,0,0", match="--kinds")
    fails("simulate", "--out", out, "--kinds", "1,-1,3", match="--kinds")
    fails("simulate", "--out", out, "--kinds", "1,1,1", "--scenes", "5", match="contradicts")
    fails("simulate", "--out", out, "--scenes", "3", "--top-layer-threshold", "0", match="--top-layer-threshold")
    fails("simulate", "--out", out, "--scenes", "3", "--min-objects", "5", "--max-objects", "3", match="--min-objects")
    fails("simulate", "--out", out, "--scenes", "3", "--max-objects", "23", match="<= 22")
    fails("simulate", "--out", out, "--scenes", "3", "--val-fraction", "1", match="--val-fraction")
    fails("simulate", "--out", out, "--scenes", "3", "--grasp-trials", "3", match="--grasp-trials needs --grasps")
    fails("simulate", "--out", out, "--scenes", "3", "--grasps", "--grasp-trials", "0", match="--grasp-trials must be")
    (tmp_path / "file").write_text("")
    fails("simulate", "--out", tmp_path / "file", "--scenes", "3", match="not a directory")
    assert not out.exists()  # nothing was made


# --------------------------------------------------------------------------------------
# show, card


def test_show_writes_a_png_of_the_right_size(sim3, tmp_path):
    out, _ = sim3
    result = run("show", out, "--index", "2", "--out", tmp_path / "s.png")
    assert "image 00002" in result.output
    assert cv2.imread(str(tmp_path / "s.png")).shape == (832, 832, 3)  # 416 x scale 2
    run("show", out, "--id", "00001", "--out", tmp_path / "m.png", "--mask", "--no-occluded", "--scale", "1")
    assert cv2.imread(str(tmp_path / "m.png")).shape == (416, 416, 3)


def test_show_bad_arguments(sim3, tmp_path):
    out, _ = sim3
    png = tmp_path / "x.png"
    fails("show", out, "--index", "3", "--out", png, match="--index 3 is out of range: ")
    fails("show", out, "--index", "-1", "--out", png, match="out of range")
    fails("show", tmp_path / "nowhere", "--index", "0", "--out", png, error=MissingFileError, match="no such directory")
    fails("show", out, "--out", png, match="exactly one of --index and --id")
    fails("show", out, "--index", "0", "--id", "00000", "--out", png, match="exactly one")
    fails("show", out, "--id", "01234", "--out", png, error=MissingFileError, match="no label file 01234.txt")
    fails("show", tmp_path, "--index", "0", "--out", png, error=MissingFileError, match="no labelTxt/ folder")
    fails("show", out, "--index", "0", "--out", tmp_path, match="is a directory")
    assert not png.exists()


def test_card_prints_the_statistics_and_writes_json(sim3, tmp_path):
    out, _ = sim3
    result = run("card", out, "--json", tmp_path / "card.json")
    assert "3 scenes" in result.output and "objects per class" in result.output and "screwdriver" in result.output
    stats = json.loads((tmp_path / "card.json").read_text())
    assert stats == json.loads(json.dumps(dataset_statistics(out)))
    assert stats["objects"] == stats["top_layer"] + stats["occluded"]
    fails("card", tmp_path / "nowhere", error=MissingFileError, match="no such directory")
    fails("card", tmp_path, error=MissingFileError, match="no scenes/*.json")


# --------------------------------------------------------------------------------------
# augment


def test_augment_makes_per_image_outputs_with_readable_labels(sim3, tmp_path):
    from stackgrasp.simulation.objects import CATEGORIES

    out, _ = sim3
    aug = tmp_path / "aug"
    result = run("augment", out, "--out", aug, "--per-image", "2", "--max-objects", "2", "--seed", "1")
    assert "3 images x 2 -> 6 images" in result.output
    stems = sorted(p.stem for p in (aug / "labelTxt").glob("*.txt"))
    assert stems == [f"{i:05d}_aug{a}" for i in range(3) for a in range(2)]
    for stem in stems:
        lab = read_dota_labels(aug / "labelTxt" / f"{stem}.txt")
        original = read_dota_labels(out / "labelTxt" / f"{stem[:5]}.txt")
        assert len(original) + 1 <= len(lab) <= len(original) + 2
        assert set(lab.classes) <= set(CATEGORIES) and not lab.difficult[-1]  # the last pasted object is on top
        assert cv2.imread(str(aug / "images" / f"{stem}.png")).shape == (416, 416, 3)
    # the same seed again: identical; --split: only the listed images
    run("augment", out, "--out", tmp_path / "aug2", "--per-image", "2", "--max-objects", "2", "--seed", "1")
    assert files(tmp_path / "aug2") == files(aug)
    train = (out / "splits" / "train.txt").read_text().split()
    result = run("augment", out, "--out", tmp_path / "aug3", "--per-image", "1", "--split", "train")
    assert sorted(p.stem for p in (tmp_path / "aug3" / "labelTxt").glob("*.txt")) == [f"{s}_aug0" for s in train]
    # --kind: only scenes of that kind are canvases (the paper augments the stacked ones)
    kinds = {s: json.loads((out / "scenes" / f"{s}.json").read_text())["kind"] for s in ("00000", "00001", "00002")}
    result = run("augment", out, "--out", tmp_path / "aug4", "--per-image", "1", "--kind", "stacked")
    assert sorted(p.stem for p in (tmp_path / "aug4" / "labelTxt").glob("*.txt")) == [
        f"{s}_aug0" for s, k in sorted(kinds.items()) if k == "stacked"
    ]
    assert (tmp_path / "aug4" / "masks").is_dir()


def test_augment_plain_dota_folder_and_bad_arguments(tmp_path):
    src = tmp_path / "dota"
    (src / "images").mkdir(parents=True)
    for k in range(2):
        img = np.full((100, 100, 3), 80, np.uint8)
        img[20:40, 20:60] = (0, 0, 220)
        cv2.imwrite(str(src / "images" / f"im{k}.png"), img)
        corners = np.array([[[20, 39], [59, 39], [59, 20], [20, 20]]], float)
        write_dota_labels(src / "labelTxt" / f"im{k}.txt", corners, ["tape"], [0])
    run("augment", src, "--out", tmp_path / "a", "--per-image", "3")
    assert len(list((tmp_path / "a" / "labelTxt").glob("*.txt"))) == 6
    for p in (tmp_path / "a" / "labelTxt").glob("*.txt"):
        assert len(read_dota_labels(p)) >= 2
    o = tmp_path / "o"
    fails("augment", tmp_path / "nowhere", "--out", o, error=MissingFileError, match="no such directory")
    fails("augment", src, "--out", o, "--per-image", "0", match="--per-image must be at least 1")
    fails("augment", src, "--out", o, "--iou-threshold", "1.5", match="--iou-threshold")
    fails("augment", src, "--out", o, "--max-objects", "0", match="--min-objects/--max-objects")
    fails("augment", src, "--out", src, match="is SRC itself")
    fails("augment", src, "--out", o, "--split", "train", error=MissingFileError, match="no such split file")
    fails("augment", tmp_path / "a" / "images", "--out", o, error=MissingFileError, match="no labelTxt/ folder")
    assert not o.exists()


# --------------------------------------------------------------------------------------
# export-grasps


def test_export_grasps_writes_cornell_layout(sim3, tmp_path):
    pytest.importorskip("pybullet")
    ds = tmp_path / "g"
    result = run("simulate", "--out", ds, "--kinds", "1,0,0", "--seed", "2", "--grasps", "--grasp-trials", "3", "--no-progress")
    assert json.loads((ds / "dataset.json").read_text())["grasp_config"]["trials_per_object"] == 3
    assert "grasp trials: 3" in result.output
    result = run("export-grasps", ds, "--out", tmp_path / "c", "--crop-size", "200", "--min-positive", "0")
    assert "wrote 1 samples" in result.output
    (sample,) = find_cornell_samples(tmp_path / "c")
    assert cv2.imread(str(sample.image)).shape == (200, 200, 3)
    assert len(read_cornell_rects(sample.cpos)) + len(read_cornell_rects(sample.cneg)) == 3
    fails("export-grasps", sim3[0], "--out", tmp_path / "c2", match="no grasp labels")
    fails("export-grasps", ds, "--out", tmp_path / "c3", "--crop-size", "0", match="--crop-size must be positive")
    fails("export-grasps", tmp_path / "nowhere", "--out", tmp_path / "c4", error=MissingFileError, match="no such directory")


# --------------------------------------------------------------------------------------
# the main group's one-line errors, the agreement statistic


def test_errors_become_one_line_through_the_main_group(tmp_path):
    from stackgrasp.cli import _Group

    main = _Group("stackgrasp")
    main.add_command(data_group)
    result = CliRunner().invoke(main, ["data", "simulate", "--out", str(tmp_path / "x"), "--scenes", "-3"])
    assert result.exit_code == 2
    assert result.output.strip() == "error: --scenes must be at least 1, got -3"


def _write_records(root: Path, scenes: list[tuple[str, list[tuple[bool, list[int]]]]]) -> Path:
    (root / "scenes").mkdir(parents=True)
    for i, (kind, objs) in enumerate(scenes):
        rec = {
            "kind": kind,
            "n_objects": len(objs),
            "objects": [
                {"instance_id": k + 1, "category": "pen", "top_layer": top, "visible_ratio": 1.0 if top else 0.5,
                 "labelled": True, "rests_on": rests}
                for k, (top, rests) in enumerate(objs)
            ],
        }
        (root / "scenes" / f"{i:05d}.json").write_text(json.dumps(rec))
    return root


def test_occlusion_agreement_counts_the_four_cells(tmp_path):
    root = _write_records(tmp_path / "d", [
        ("single", [(True, [0])]),
        # 2 rests on 1; 1 is occluded: agree x2
        ("stacked", [(False, [0]), (True, [1])]),
        # 3 leans on 1, which still counts as top layer (top but supporting); 2 is hidden by an
        # overhang without contact (occluded but free)
        ("stacked", [(True, [0]), (False, [0]), (True, [0, 1])]),
    ])
    agr = occlusion_agreement(root)
    assert agr["objects"] == 6 and agr["agree"] == 4 and agr["agreement"] == pytest.approx(4 / 6)
    assert (agr["top_and_free"], agr["top_but_supporting"], agr["occluded_but_free"], agr["occluded_and_supporting"]) == (3, 1, 1, 1)
    assert agr["multi_object"]["objects"] == 5 and agr["multi_object"]["agree"] == 3
    assert agr["per_kind"]["single"]["agreement"] == 1.0 and agr["per_kind"]["stacked"]["agreement"] == pytest.approx(0.6)
    stats = dataset_statistics(root)
    assert stats["occlusion_agreement"] == agr
    text = format_statistics(stats)
    assert "agree on 66.7% of objects, 60.0% in multi-object scenes" in text
    assert "1 top layer but something rests on it, 1 occluded but nothing rests on it" in text
    with pytest.raises(MissingFileError):
        occlusion_agreement(tmp_path / "none")


def test_occlusion_agreement_on_a_simulated_set(sim3):
    agr = occlusion_agreement(sim3[0])
    recs = [json.loads(p.read_text()) for p in sorted((sim3[0] / "scenes").glob("*.json"))]
    assert agr["objects"] == sum(len(r["objects"]) for r in recs)
    assert 0.0 <= agr["agreement"] <= 1.0 and agr["per_kind"]["single"]["agreement"] == 1.0
