"""k-fold cross-validation of stage 2 (engine/crossval.py) and the inner validation split."""

from __future__ import annotations

import json
import statistics

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from stackgrasp.cli import main as cli_main
from stackgrasp.data.cornell import CornellDataConfig, kfold_split, load_cornell_splits
from stackgrasp.data.formats import find_cornell_samples
from stackgrasp.engine.crossval import CrossValidation, FoldScore, evaluate_folds, format_folds, train_folds
from stackgrasp.errors import StackgraspError
from stackgrasp.metrics.grasp import evaluate_grasps
from stackgrasp.models.grasp.detector import load_grasp_model
from stackgrasp.models.grasp.inference import predict_grasps

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = [
    "name=g-resnet18", "model.input_size=64", "model.feature_stride=16", "model.head_channels=32",
    "model.depth_in_blue=true", "model.pre_nms_top_k=50", "train.batch_size=3", "train.epochs=1",
    "train.warmup_epochs=0", "train.ema=0.9", "train.threads=1",
]


def test_inner_validation_split_never_touches_the_folds_test_part(tiny_cornell):
    ids = [s.id for s in find_cornell_samples(tiny_cornell)]
    _, test = kfold_split({i: i for i in ids}, 3, 1, seed=0)
    cfg = CornellDataConfig(root=str(tiny_cornell), folds=3, fold=1, inner_val=0.25)
    train, val = load_cornell_splits(cfg)
    tr, va = {s.id for s in train}, {s.id for s in val}
    assert not (tr | va) & set(test)  # the fold's test part is out entirely
    assert tr | va == set(ids) - set(test) and not tr & va
    assert len(va) == round(0.25 * (len(ids) - len(test)))


def test_folds_train_score_and_summarise(tiny_cornell, tmp_path):
    out = tmp_path / "cv"
    train_folds(None, [*TINY, f"data.root={tiny_cornell}"], out, folds=3, quiet=True)
    cv = evaluate_folds(out)
    assert cv.complete and [f.fold for f in cv.folds] == [0, 1, 2]
    ids = sorted(s.id for s in find_cornell_samples(tiny_cornell))
    # the test parts are the k-fold partition: every image tested exactly once
    tested = []
    for f in cv.folds:
        ckpt = torch.load(out / f"fold-{f.fold}" / "last.pt", weights_only=False)
        part = ckpt["split"]["val_ids"]
        assert part == kfold_split({i: i for i in ids}, 3, f.fold, seed=0)[1]
        assert f.test_images == len(part) and f.train_images == len(ids) - len(part)
        tested += part
        # an independent scoring of the same final (EMA) weights on the same images
        model = load_grasp_model(out / f"fold-{f.fold}" / "last.pt")
        samples = [s for s in find_cornell_samples(tiny_cornell) if s.id in set(part)]
        from stackgrasp.data.cornell import load_cornell_input
        from stackgrasp.data.formats import read_cornell_rects

        preds = predict_grasps(model, [load_cornell_input(s, "rgd", True) for s in samples])
        ev = evaluate_grasps({s.id: np.c_[g, sc] for s, (g, sc) in zip(samples, preds)},
                             {s.id: read_cornell_rects(s.cpos).rects for s in samples})
        assert ev.correct == f.correct and f.weights_source == "ema"
    assert sorted(tested) == ids
    gpsrs = [f.gpsr for f in cv.folds]
    j = cv.to_json()
    assert j["mean_gpsr"] == pytest.approx(statistics.mean(gpsrs))
    assert j["std_gpsr"] == pytest.approx(statistics.stdev(gpsrs))
    assert j["pooled_gpsr"] == pytest.approx(sum(f.correct for f in cv.folds) / len(ids))
    assert "mean" in format_folds(cv) and "PARTIAL" not in format_folds(cv)

    # the CLI prints the same table and writes the JSON
    res = CliRunner().invoke(cli_main, ["eval", "grasp-model", "--folds", str(out), "--json", str(tmp_path / "cv.json")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "cv.json").read_text())["mean_gpsr"] == pytest.approx(j["mean_gpsr"])

    # a missing fold is an error unless partial results are asked for
    (out / "fold-2" / "last.pt").unlink()
    with pytest.raises(StackgraspError, match="2 of 3 folds"):
        evaluate_folds(out)
    part = evaluate_folds(out, allow_partial=True)
    assert not part.complete and "PARTIAL" in format_folds(part)
    res = CliRunner().invoke(cli_main, ["eval", "grasp-model", "--folds", str(out)])
    assert res.exit_code == 2 and "2 of 3 folds" in res.output
    # --finished: the folds that ran all their epochs, the others left out (fold 1 made unfinished)
    ckpt = torch.load(out / "fold-1" / "last.pt", weights_only=False)
    ckpt["train_state"]["epoch"] = 0
    torch.save(ckpt, out / "fold-1" / "last.pt")
    done = evaluate_folds(out, finished_only=True)
    assert [f.fold for f in done.folds] == [0] and not done.complete
    assert done.folds[0].correct == cv.folds[0].correct and "PARTIAL" in format_folds(done)
    assert [f.fold for f in evaluate_folds(out, allow_partial=True).folds] == [0, 1]  # --partial scores it
    res = CliRunner().invoke(cli_main, ["eval", "grasp-model", "--folds", str(out), "--finished", "--json", str(tmp_path / "f.json")])
    assert res.exit_code == 0, res.output
    assert [f["fold"] for f in json.loads((tmp_path / "f.json").read_text())["folds"]] == [0]
    res = CliRunner().invoke(cli_main, ["eval", "grasp-model", "--folds", str(out), "--finished", "--partial"])
    assert res.exit_code == 2 and "give one of them" in res.output
    c0 = torch.load(out / "fold-0" / "last.pt", weights_only=False)
    c0["train_state"]["epoch"] = 0
    torch.save(c0, out / "fold-0" / "last.pt")
    with pytest.raises(StackgraspError, match="no fold has finished"):
        evaluate_folds(out, finished_only=True)
    # a fold whose last.pt is not a checkpoint (a copy cut short): one line naming it, exit code 2
    (out / "fold-1" / "last.pt").write_bytes(b"not a checkpoint")
    res = CliRunner().invoke(cli_main, ["eval", "grasp-model", "--folds", str(out), "--partial"])
    assert res.exit_code == 2 and f"{out / 'fold-1' / 'last.pt'}: not a readable checkpoint" in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_fold_settings_are_the_drivers(tiny_cornell, tmp_path):
    for bad in ("data.fold=1", "data.folds=4", "data.inner_val=0.2"):
        with pytest.raises(StackgraspError, match="sets the folds itself"):
            train_folds(None, [*TINY, f"data.root={tiny_cornell}", bad], tmp_path / "x", folds=3)
    with pytest.raises(StackgraspError, match="not in 0..2"):
        train_folds(None, [*TINY, f"data.root={tiny_cornell}"], tmp_path / "x", folds=3, only=[3])
    with pytest.raises(StackgraspError, match="no fold-K"):
        evaluate_folds(tmp_path / "nothing")


def test_summary_by_hand():
    cv = CrossValidation("x", [FoldScore(0, 8, 2, 2, 1.0, 1, "ema"), FoldScore(1, 7, 3, 1, 1 / 3, 1, "ema")])
    assert cv.mean == pytest.approx(2 / 3)
    assert cv.std == pytest.approx(np.std([1.0, 1 / 3], ddof=1))
    assert cv.pooled == pytest.approx(3 / 5)


def test_split_all_trains_on_every_image_without_validation(tiny_cornell, tmp_path):
    from stackgrasp.engine.grasp import GraspTrainConfig, GraspTrainTask
    from stackgrasp.engine.trainer import Trainer
    from stackgrasp.utils.config import load_config

    base = [*TINY, f"data.root={tiny_cornell}", "data.split=all"]
    with pytest.raises(StackgraspError, match="val_every=0"):
        GraspTrainTask(load_config(GraspTrainConfig, None, base))
    with pytest.raises(StackgraspError, match="does not combine"):
        GraspTrainTask(load_config(GraspTrainConfig, None, [*base, "data.folds=3", "train.val_every=0"]))
    cfg = load_config(GraspTrainConfig, None, [*base, "train.val_every=0"])
    task = GraspTrainTask(cfg)
    assert len(task.train_samples) == len(find_cornell_samples(tiny_cornell)) and not task.val_samples
    out = tmp_path / "all"
    res = Trainer(task, cfg.train, out, quiet=True).run()
    assert (out / "last.pt").is_file() and not (out / "best.pt").exists()
    assert all("val_gpsr" not in h for h in res["history"])
    ckpt = torch.load(out / "last.pt", weights_only=False)
    assert ckpt["split"]["val_ids"] == [] and ckpt["split"]["train_images"] == len(task.train_samples)
    bad = load_config(GraspTrainConfig, None, [*base, "train.val_every=-1"])
    with pytest.raises(StackgraspError, match="val_every must be >= 0"):
        Trainer(GraspTrainTask(load_config(GraspTrainConfig, None, [*base, "train.val_every=0"])), bad.train, tmp_path / "neg", quiet=True).run()


def test_eval_grasp_model_flags_a_score_on_its_own_training_images(tiny_cornell, tmp_path):
    """A model trained on every image of a folder (data.split=all, the shipped recipe) scored on that
    folder gives an in-sample figure: the CLI says so (and in the JSON); --split val has nothing to score."""
    from stackgrasp.engine.grasp import train_grasp_run

    out = tmp_path / "all"
    train_grasp_run(None, [*TINY, f"data.root={tiny_cornell}", "data.split=all", "train.val_every=0"], out, quiet=True)
    ckpt = torch.load(out / "last.pt", weights_only=False)
    assert ckpt["split"]["val_ids"] == [] and ckpt["split"]["train_images"] == len(find_cornell_samples(tiny_cornell))
    js = tmp_path / "all.json"
    res = CliRunner().invoke(cli_main, ["eval", "grasp-model", "--weights", str(out / "last.pt"), "--data", str(tiny_cornell),
                                        "--pred-out", str(tmp_path / "p"), "--json", str(js)])
    assert res.exit_code == 0, res.output
    assert "in-sample" in res.output and json.loads(js.read_text())["in_sample"] is True
    res = CliRunner().invoke(cli_main, ["eval", "grasp-model", "--weights", str(out / "last.pt"), "--data", str(tiny_cornell),
                                        "--split", "val"])
    assert res.exit_code == 2 and "stores no validation ids" in res.output

    # a fold's weights on the whole folder: not its training set, no note
    train_folds(None, [*TINY, f"data.root={tiny_cornell}"], tmp_path / "cv", folds=3, only=[0], quiet=True)
    res = CliRunner().invoke(cli_main, ["eval", "grasp-model", "--weights", str(tmp_path / "cv" / "fold-0" / "last.pt"),
                                        "--data", str(tiny_cornell), "--pred-out", str(tmp_path / "p"), "--json", str(js)])
    assert res.exit_code == 0 and "in-sample" not in res.output and json.loads(js.read_text())["in_sample"] is False
