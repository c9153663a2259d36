"""stackgrasp demo: model resolution, the per-step line, bad input, and one real run on a small pile."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from stackgrasp.cli import main
from stackgrasp.errors import MissingFileError
from stackgrasp.loop import AttemptRecord, read_attempts, rescore_run
from stackgrasp.loop import demo as D

REPO = Path(__file__).resolve().parents[1]


def test_resolve_models_prefers_sim_grasp_then_falls_back_to_cornell(tmp_path, monkeypatch):
    det, cornell = tmp_path / "sim-detector.pt", tmp_path / "cornell-rgd.pt"
    det.write_bytes(b"d")
    monkeypatch.setattr("stackgrasp.pipeline.models.MODELS_DIR", tmp_path)
    with pytest.raises(MissingFileError, match="--grasp-weights"):
        D.resolve_models(None, None)  # neither sim-grasp.pt nor the fallback
    cornell.write_bytes(b"c")
    d, g, notes = D.resolve_models(None, None)
    assert (d, g) == (det, cornell) and "sim-grasp.pt is not trained yet" in notes[0]
    (tmp_path / "sim-grasp.pt").write_bytes(b"g")
    assert D.resolve_models(None, None) == (det, tmp_path / "sim-grasp.pt", [])
    assert D.resolve_models(None, cornell) == (det, cornell, [])
    with pytest.raises(MissingFileError, match="grasp weights not found"):
        D.resolve_models(None, tmp_path / "nope.pt")


def test_format_step_by_hand():
    rec = AttemptRecord(2, 1, "success", "pen placed", target={"name": "pen", "score": 0.934}, truth={"name": "pen_ballpoint"},
                        grasp={"score": 0.71, "opening_m": 0.0424, "T_base_grasp": [[1, 0, 0, 0.01], [0, 1, 0, -0.02], [0, 0, 1, 0.035], [0, 0, 0, 1]]},
                        erroneous_touches={"count": 1}, timings_ms={"step": 2345.0})
    assert D.format_step(rec) == ("attempt 1  success        pen_ballpoint (pen 0.93)  grasp 0.71 at (+0.010, -0.020, +0.035) m, "
                                  "opening 42 mm  erroneous touches 1  [2.3 s]")
    rec.outcome, rec.cause = "missed", "the gripper closed on nothing"
    assert D.format_step(rec).endswith("-- the gripper closed on nothing")
    assert D.format_step(AttemptRecord(5, None, "cleared", "none left")) == "step 5: cleared: none left"
    assert D.default_max_attempts(5) == 12


@pytest.mark.parametrize("args, message", [(["--objects", "0"], "--objects"), (["--objects", "23"], "1..22"),
                                           (["--grasp-weights", "/nonexistent/g.pt"], "not found"),
                                           (["--detector-weights", "/nonexistent/d.pt"], "not found"),
                                           (["--clearance", "0.5"], "--clearance")])
def test_demo_bad_input_exits_2(args, message, tmp_path):
    res = CliRunner().invoke(main, ["demo", "--out", str(tmp_path / "run"), *args])
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output


def test_demo_on_a_small_pile(tmp_path):
    if not (REPO / "models" / "sim-detector.pt").is_file():
        pytest.skip("committed models not found")
    out = tmp_path / "run"
    res = CliRunner().invoke(main, ["demo", "--out", str(out), "--objects", "2", "--seed", "0", "--threads", "1",
                                    "--depth-rule", "centre", "--clearance", "0.004"])
    assert res.exit_code == 0, res.output
    rows = read_attempts(out)
    lines = [ln for ln in res.output.splitlines() if ln.startswith(("attempt ", "step "))]
    assert len(lines) == len(rows) >= 1  # a line per step
    assert all((out / r.frame["overlay"]).is_file() and (out / r.frame["rgb"]).is_file() for r in rows)
    assert (out / "contact_sheet.png").read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((out / "summary.json").read_text())
    assert summary == rescore_run(out) and summary["n_objects"] == 2
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["command"] == "demo" and cfg["models"]["detector"].endswith("sim-detector.pt")
    assert cfg["pipeline"]["depth_rule"] == "centre" and cfg["pipeline"]["surface_clearance_m"] == 0.004
    assert "objects in the bin" in res.output.splitlines()[-1]
    # the same folder is not silently overwritten
    again = CliRunner().invoke(main, ["demo", "--out", str(out), "--objects", "2"])
    assert again.exit_code == 2 and "already holds a run" in again.output


def test_pipeline_config_checks_the_exposed_settings():
    from stackgrasp.errors import StackgraspError

    pc = D.pipeline_config("rank", "top", 0.01)
    assert (pc.collision_aware, pc.depth_rule, pc.surface_clearance_m) == ("rank", "top", 0.01)
    assert D.pipeline_config().surface_clearance_m == 0.005  # the pipeline's default
    assert (D.pipeline_config("on").collision_aware, D.pipeline_config("on").target_choice) == ("rank", "clear")
    assert D.pipeline_config("rank").target_choice == "score" and D.pipeline_config("off").collision_aware == "off"
    for kw, what in (({"clearance": -0.001}, "--clearance"), ({"clearance": True}, "--clearance"), ({"clearance": D.MAX_CLEARANCE}, "--clearance"),
                     ({"depth_rule": "bottom"}, "depth_rule"), ({"collision_aware": "maybe"}, "collision-aware")):
        with pytest.raises(StackgraspError, match=what):
            D.pipeline_config(**kw)


def test_the_cli_collision_choices_are_the_pipeline_mapping_keys():
    from stackgrasp.cli.options import COLLISION_CHOICES

    assert set(COLLISION_CHOICES) == set(D.COLLISION_CHOICES)
