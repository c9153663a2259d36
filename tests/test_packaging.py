"""The wheel carries the committed models: a non-editable install finds them without a path."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_WHEEL_MB = 30


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # --no-build-isolation: the build backend already installed here (no index needed)
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation", "-q", "-w", str(out)],
                   check=True, capture_output=True, text=True, timeout=600)
    (whl,) = out.glob("stackgrasp-*.whl")
    return whl


def test_the_wheel_holds_the_models_and_stays_small(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ("sim-detector.pt", "sim-grasp.pt", "cornell-rgd.pt", "sim-grasp.md"):
        assert f"stackgrasp/weights/{f}" in names
    assert wheel.stat().st_size / 1e6 <= MAX_WHEEL_MB


def test_a_fresh_venv_runs_the_demo_and_predict_without_model_paths(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.create(env_dir, system_site_packages=True, with_pip=True)  # torch, pybullet ... from this interpreter
    py = env_dir / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--force-reinstall", str(wheel)], check=True, timeout=600)
    work = tmp_path / "elsewhere"  # not the checkout: nothing may come from the repository's models/
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["STACKGRASP_CACHE"] = str(tmp_path / "cache")
    code = ("import json, stackgrasp, stackgrasp.pipeline.models as m; "
            "print(json.dumps([stackgrasp.__file__, str(m.default_weights('detector')), m.default_weights('grasp').is_file()]))")
    pkg, det, found = json.loads(subprocess.run([str(py), "-c", code], cwd=work, env=env, check=True, capture_output=True,
                                                text=True).stdout)
    assert str(env_dir) in pkg and str(env_dir) in det and found  # the venv's copy, not the editable checkout
    stackgrasp = str(env_dir / "bin" / "stackgrasp")
    demo = subprocess.run([stackgrasp, "demo", "--objects", "2", "--out", str(work / "demo"), "--backend", "torch"],
                          cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert demo.returncode == 0, demo.stderr
    assert (work / "demo" / "summary.json").is_file()
    sim = work / "sim"
    subprocess.run([stackgrasp, "data", "simulate", "--out", str(sim), "--kinds", "0,0,1"], cwd=work, env=env, check=True,
                   capture_output=True, timeout=600)
    pred = subprocess.run([stackgrasp, "predict", "scene", str(sim / "images" / "00000.png"), "--depth", str(sim / "depth" / "00000.png"),
                           "--intrinsics", str(sim / "dataset.json"), "--out", str(work / "p.png"), "--backend", "torch"],
                          cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert pred.returncode == 0, pred.stderr
    assert json.loads((work / "p.json").read_text())["target"] is not None
