"""The shared training engine on stage 2: checkpoints, resume, determinism, Ctrl-C, DDP."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stackgrasp.utils.config import load_config
from stackgrasp.engine.grasp import GraspTrainConfig, GraspTrainTask
from stackgrasp.engine import trainer as trainer_module
from stackgrasp.engine.trainer import ModelEMA, Trainer, TrainConfig, lr_factor, native_bf16, resolve_amp
from stackgrasp.errors import StackgraspError
from stackgrasp.models.grasp.detector import load_grasp_model


def tiny_config(root: Path, *extra: str) -> GraspTrainConfig:
    return load_config(
        GraspTrainConfig,
        None,
        [
            "name=g-resnet18",
            "model.input_size=64",
            "model.feature_stride=16",
            "model.head_channels=32",
            "model.depth_in_blue=true",
            "model.pre_nms_top_k=50",
            f"data.root={root}",
            "data.val_fraction=0.25",
            "data.augment.rotation=180",
            "train.batch_size=3",
            "train.epochs=2",
            "train.lr=0.001",
            "train.warmup_epochs=0",
            "train.ema=0.9",
            "train.threads=1",
            *extra,
        ],
    )


def run(root: Path, out: Path, *extra: str, resume: bool = True) -> dict:
    cfg = tiny_config(root, *extra)
    return Trainer(GraspTrainTask(cfg), cfg.train, out, resume=resume, quiet=True).run()


def weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=False)["state_dict"]


def test_train_writes_checkpoints_and_results(tiny_cornell, tmp_path):
    out = tmp_path / "run"
    res = run(tiny_cornell, out)
    assert (out / "last.pt").is_file() and (out / "best.pt").is_file()
    assert not list(out.glob(".*.tmp"))  # atomic writes leave nothing behind
    hist = json.loads((out / "results.json").read_text())["history"]
    assert [h["epoch"] for h in hist] == [1, 2]
    assert all(0.0 <= h["val_gpsr"] <= 1.0 and h["train_loss"] > 0 for h in hist)
    # train.amp defaults to auto: bf16 only where this CPU computes it natively, recorded per epoch
    assert {h["amp"] for h in hist} == {"bf16" if native_bf16(torch.device("cpu")) else "off"}
    assert res["best_fitness"] == max(h["val_gpsr"] for h in hist)
    model = load_grasp_model(out / "best.pt")  # --weights alone is enough
    assert model.config.input_size == 64 and len(model.config.anchor_sizes) == 3
    ckpt = torch.load(out / "best.pt", weights_only=False)
    assert ckpt["split"]["val_ids"] and ckpt["task_config"]["data"]["root"] == str(tiny_cornell)

    # shipping copy: no training state, fp16 weights, same predictions to fp16 precision
    from stackgrasp.models.checkpoint import export_checkpoint

    export_checkpoint(out / "last.pt", tmp_path / "ship.pt", half=True)
    shipped = torch.load(tmp_path / "ship.pt", weights_only=True)
    assert "train_state" not in shipped
    # the run kept an EMA: the shipped weights are the EMA (what validation scored), not the raw ones
    last = torch.load(out / "last.pt", weights_only=False)
    assert shipped["weights_source"] == "ema"
    key = "head.out.weight"
    torch.testing.assert_close(shipped["state_dict"][key].float(), last["train_state"]["ema"][key], atol=1e-3, rtol=1e-3)
    assert not torch.allclose(last["train_state"]["ema"][key], last["state_dict"][key])
    raw = export_checkpoint(out / "last.pt", tmp_path / "raw.pt", half=False, use_ema=False)
    assert raw["weights_source"] == "model" and torch.equal(raw["state_dict"][key], last["state_dict"][key])
    assert shipped["state_dict"]["head.out.weight"].dtype == torch.float16
    assert (tmp_path / "ship.pt").stat().st_size < 0.6 * (out / "last.pt").stat().st_size
    a, b = load_grasp_model(out / "last.pt"), load_grasp_model(tmp_path / "ship.pt")
    assert a.config.anchor_sizes == b.config.anchor_sizes
    x = torch.rand(1, 3, 64, 64)
    torch.testing.assert_close(b.raw_forward(x), a.raw_forward(x), atol=2e-2, rtol=2e-2)

    # int8 shipping copy: conv weights int8 + per-channel scales, dequantized on load
    from stackgrasp.models.checkpoint import INT8_SCALES, dequantize_int8

    export_checkpoint(out / "last.pt", tmp_path / "ship8.pt", half=True, int8=True)
    shipped8 = torch.load(tmp_path / "ship8.pt", weights_only=True)
    w8 = shipped8["state_dict"]["head.out.weight"]
    scales = shipped8[INT8_SCALES]
    assert w8.dtype == torch.int8 and scales["head.out.weight"].shape == (w8.shape[0],)
    assert "head.out.bias" not in scales and shipped8["state_dict"]["head.out.bias"].dtype == torch.float16
    assert (tmp_path / "ship8.pt").stat().st_size < 0.7 * (tmp_path / "ship.pt").stat().st_size
    c = load_grasp_model(tmp_path / "ship8.pt")
    ref = a.state_dict()["head.out.weight"]
    got = c.state_dict()["head.out.weight"]
    assert torch.equal(got, dequantize_int8(w8, scales["head.out.weight"]))
    # rounding (scale / 2) plus the fp16 rounding of the stored scale (127 steps of 2^-11 relative)
    bound = scales["head.out.weight"].float().view(-1, 1, 1, 1) * (0.5 + 127 / 1024) + 1e-6
    assert ((got - ref).abs() <= bound).all()
    assert c.config.anchor_sizes == a.config.anchor_sizes
    # a scale that does not fit its weight is refused with the file and the key
    shipped8[INT8_SCALES]["head.out.weight"] = torch.ones(3)
    torch.save(shipped8, tmp_path / "bad8.pt")
    with pytest.raises(StackgraspError, match="head.out.weight"):
        load_grasp_model(tmp_path / "bad8.pt")
    # an int8 weight without its scale would load unscaled: refused
    del shipped8[INT8_SCALES]["head.out.weight"]
    torch.save(shipped8, tmp_path / "bad8b.pt")
    with pytest.raises(StackgraspError, match="head.out.weight.*no scales"):
        load_grasp_model(tmp_path / "bad8b.pt")
    # --no-half --int8: everything not quantized stays fp32, and so do the scales
    export_checkpoint(out / "last.pt", tmp_path / "ship8full.pt", half=False, int8=True)
    full8 = torch.load(tmp_path / "ship8full.pt", weights_only=True)
    assert full8["state_dict"]["head.out.weight"].dtype == torch.int8
    assert full8["state_dict"]["head.out.bias"].dtype == torch.float32
    assert full8[INT8_SCALES]["head.out.weight"].dtype == torch.float32


def test_ctrl_c_then_resume_equals_uninterrupted_run(tiny_cornell, tmp_path):
    run(tiny_cornell, tmp_path / "straight", "train.epochs=2", "train.ema_tau=2")
    out = tmp_path / "split"
    cfg = tiny_config(tiny_cornell, "train.epochs=2", "train.ema_tau=2")
    task = GraspTrainTask(cfg)
    calls = {"n": 0}
    real = task.loss

    def interrupting_loss(model, batch, device):
        calls["n"] += 1
        if calls["n"] == 4:  # second step of the second epoch (2 steps per epoch)
            raise KeyboardInterrupt
        return real(model, batch, device)

    task.loss = interrupting_loss
    with pytest.raises(KeyboardInterrupt):
        Trainer(task, cfg.train, out, quiet=True).run()
    state = torch.load(out / "last.pt", weights_only=False)["train_state"]
    assert state["epoch"] == 1 and len(state["history"]) == 1
    res = run(tiny_cornell, out, "train.epochs=2", "train.ema_tau=2")  # resumes at epoch 2
    assert [h["epoch"] for h in res["history"]] == [1, 2]
    a, b = weights(tmp_path / "straight" / "last.pt"), weights(out / "last.pt")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=f"tensor {k} differs after resume")
    # the weight average (and its warm-up step count) resumes exactly too
    sa, sb = (torch.load(p / "last.pt", weights_only=False)["train_state"] for p in (tmp_path / "straight", out))
    assert sa["ema_updates"] == sb["ema_updates"] == 4
    for k in sa["ema"]:
        torch.testing.assert_close(sa["ema"][k], sb["ema"][k], rtol=0, atol=0, msg=f"EMA {k} differs after resume")


def test_same_seed_same_weights_other_seed_differs(tiny_cornell, tmp_path):
    run(tiny_cornell, tmp_path / "a", "train.epochs=1")
    run(tiny_cornell, tmp_path / "b", "train.epochs=1")
    run(tiny_cornell, tmp_path / "c", "train.epochs=1", "train.seed=1")
    a, b, c = (weights(tmp_path / x / "last.pt") for x in "abc")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_finished_run_does_nothing(tiny_cornell, tmp_path):
    run(tiny_cornell, tmp_path / "r", "train.epochs=1")
    before = (tmp_path / "r" / "last.pt").stat().st_mtime_ns
    res = run(tiny_cornell, tmp_path / "r", "train.epochs=1")
    assert res["epochs"] == 1 and (tmp_path / "r" / "last.pt").stat().st_mtime_ns == before


@pytest.mark.parametrize("tau", [0.0, 3.0])
def test_model_ema_matches_closed_form(tau):
    """Averaging a weight that jumps from 0 to 1: the EMA is 1 - prod(decay_t) over the steps."""
    model = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        model.weight.zero_()
    ema = ModelEMA(model, 0.9, tau)
    with torch.no_grad():
        model.weight.fill_(1.0)
    prod = 1.0
    for t in range(1, 8):
        d = 0.9 * (1 - math.exp(-t / tau)) if tau else 0.9
        assert ema.current_decay() == pytest.approx(d)
        ema.update(model)
        prod *= d
        assert float(ema.state["weight"]) == pytest.approx(1 - prod, rel=1e-6)
    assert ema.updates == 7
    if tau:  # the warm-up follows the jump much faster than a constant decay would
        assert float(ema.state["weight"]) > 1 - 0.9**7


def test_lr_schedules():
    cfg = TrainConfig(epochs=10, warmup_epochs=0, scheduler="exponential", gamma=0.9)
    assert lr_factor(cfg, 0) == 1.0 and lr_factor(cfg, 3.5) == pytest.approx(0.9**3)
    cfg = TrainConfig(epochs=10, warmup_epochs=2, scheduler="cosine", min_lr_ratio=0.0)
    assert lr_factor(cfg, 1.0) == pytest.approx(0.5, abs=1e-6)
    assert lr_factor(cfg, 2.0) == pytest.approx(1.0) and lr_factor(cfg, 10.0) == pytest.approx(0.0, abs=1e-12)
    assert lr_factor(cfg, 6.0) == pytest.approx(0.5)


def test_amp_modes(monkeypatch):
    cpu = torch.device("cpu")
    assert resolve_amp("off", cpu).bf16 is False
    monkeypatch.setattr(trainer_module, "native_bf16", lambda device: False)
    auto, forced = resolve_amp("auto", cpu), resolve_amp("bf16", cpu)
    assert (auto.bf16, auto.emulated) == (False, False) and "no native bf16" in auto.note
    assert (forced.bf16, forced.emulated) == (True, True) and "slower" in forced.note
    monkeypatch.setattr(trainer_module, "native_bf16", lambda device: True)
    assert resolve_amp("auto", cpu)[:2] == (True, False) and resolve_amp("bf16", cpu)[:2] == (True, False)
    with pytest.raises(StackgraspError, match=r"train.amp must be one of auto, bf16, off, got 'fp16'"):
        resolve_amp("fp16", cpu)


def test_forced_emulated_bf16_warns_and_bad_amp_fails_first(tiny_cornell, tmp_path, monkeypatch):
    monkeypatch.setattr(trainer_module, "native_bf16", lambda device: False)
    with pytest.warns(UserWarning, match="emulated"):
        res = run(tiny_cornell, tmp_path / "bf16", "train.amp=bf16", "train.epochs=1")
    assert res["history"][0]["amp"] == "bf16"
    with pytest.raises(StackgraspError, match="train.amp"):
        run(tiny_cornell, tmp_path / "bad", "train.amp=half")
    assert not (tmp_path / "bad").exists()  # refused before any work


def test_bad_config_values_are_named(tiny_cornell):
    from stackgrasp.errors import StackgraspError

    with pytest.raises(StackgraspError, match="train.epochs"):
        tiny_config(tiny_cornell, "train.epochs=many")
    with pytest.raises(StackgraspError, match="nope"):
        tiny_config(tiny_cornell, "train.nope=1")


def test_ddp_two_cpu_processes_gloo(tiny_cornell, tmp_path):
    """torchrun with 2 CPU processes on gloo: each trains on its share, rank 0 writes the checkpoint."""
    out = tmp_path / "ddp"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29531",
        "-m", "stackgrasp", "train", "grasp", "--out", str(out), "--quiet",
        "name=g-resnet18", "model.input_size=64", "model.feature_stride=16", "model.head_channels=32",
        "model.depth_in_blue=true", "model.pre_nms_top_k=50", f"data.root={tiny_cornell}", "data.val_fraction=0.25",
        "train.batch_size=3", "train.epochs=1", "train.threads=1",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    hist = json.loads((out / "results.json").read_text())["history"]
    assert len(hist) == 1
    # 6 training images, 2 processes x batch 3 -> one step of 6 images per epoch
    assert hist[0]["images_per_second"] > 0
    load_grasp_model(out / "best.pt")
