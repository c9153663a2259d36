"""bench sim: sizes, seeds, aggregation by hand, JSON layout, workers/resume with a fake trial, CLI bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stackgrasp.benchmarks.sim import (
    METRIC_KEYS,
    SimBenchConfig,
    aggregate,
    markdown_table,
    parse_sizes,
    plot_report,
    run_sim_benchmark,
    trial_seed,
)
from stackgrasp.cli import main
from stackgrasp.errors import StackgraspError


def test_parse_sizes():
    assert parse_sizes("2-8") == (2, 3, 4, 5, 6, 7, 8)
    assert parse_sizes("8, 2,4,2") == (2, 4, 8)
    assert parse_sizes("22") == (22,)
    for bad in ("0-3", "23", "2-30", "x", "3-2", "", "2,,3"):
        with pytest.raises(StackgraspError, match="--objects"):
            parse_sizes(bad)


def test_trial_seed_is_seed_sequence_of_seed_size_trial():
    expected = int(np.random.SeedSequence([7, 3, 11]).generate_state(1, np.uint32)[0])
    assert trial_seed(7, 3, 11) == expected
    seeds = {trial_seed(0, n, t) for n in range(2, 9) for t in range(40)}
    assert len(seeds) == 7 * 40


def result(n, trial, attempts, successes, placed, touches, detected, hgsr, steps):
    return {"n": n, "trial": trial, "n_objects": n, "attempts": attempts, "successes": successes, "placed": placed,
            "erroneous_touches": touches, "detection_success": detected, "hgsr": hgsr, "perception_steps_ms": steps}


def test_aggregate_by_hand():
    rs = [
        result(2, 0, attempts=2, successes=2, placed=2, touches=0, detected=True, hgsr=True, steps=[10.0, 20.0, 30.0]),
        result(2, 1, attempts=4, successes=1, placed=1, touches=3, detected=True, hgsr=False, steps=[40.0]),
        result(3, 0, attempts=3, successes=3, placed=3, touches=1, detected=False, hgsr=False, steps=[50.0, 60.0]),
        result(3, 1, attempts=0, successes=0, placed=0, touches=0, detected=False, hgsr=False, steps=[5.0]),
    ]
    rep = aggregate(list(reversed(rs)), {"seed": 1})
    assert list(rep) == ["sizes", "overall", "config"] and list(rep["sizes"]) == ["2", "3"]
    for m in [*rep["sizes"].values(), rep["overall"]]:
        assert tuple(m) == METRIC_KEYS
    s2, s3, o = rep["sizes"]["2"], rep["sizes"]["3"], rep["overall"]
    assert s2 == {"trials": 2, "detection_success": 1.0, "hgsr": 0.5, "declutter_rate": 3 / 4, "grasp_success_per_attempt": 3 / 6,
                  "erroneous_touches_per_attempt": 3 / 6, "attempts": 6, "perception_ms": 25.0}
    assert s3 == {"trials": 2, "detection_success": 0.0, "hgsr": 0.0, "declutter_rate": 3 / 6, "grasp_success_per_attempt": 1.0,
                  "erroneous_touches_per_attempt": 1 / 3, "attempts": 3, "perception_ms": 50.0}  # median of 50, 60, 5
    assert o == {"trials": 4, "detection_success": 0.5, "hgsr": 0.25, "declutter_rate": 6 / 10, "grasp_success_per_attempt": 6 / 9,
                 "erroneous_touches_per_attempt": 4 / 9, "attempts": 9, "perception_ms": 30.0}  # of all 7 steps
    assert rep["config"] == {"seed": 1}
    # no attempt at all: per-attempt rates are undefined, not zero
    none = aggregate([result(4, 0, 0, 0, 0, 0, False, False, [])])["overall"]
    assert none["grasp_success_per_attempt"] is None and none["erroneous_touches_per_attempt"] is None and none["perception_ms"] is None


def test_markdown_table_and_plot(tmp_path):
    rep = aggregate([result(2, 0, 2, 2, 2, 0, True, True, [10.0]), result(8, 0, 3, 1, 1, 2, True, False, [12.0])], {"perception": "models"})
    table = markdown_table(rep)
    lines = table.splitlines()
    assert len(lines) == 2 + 3
    assert "| 2 | 1 | 100.0 (97.5) | 100.0 (95.0) |" in lines[2]
    assert "| 8 | 1 | 100.0 (90.0) | 0.0 (72.5) |" in lines[3]
    # declutter (2 + 1) / (2 + 8) objects, 3 of 5 attempts, 2 touches / 5, median of 10 and 12
    assert lines[4].startswith("| overall | 2 | 100.0 (95.00) | 50.0 (83.93) | 30.0 | 60.0 | 0.40 | 5 | 11 |")
    plot_report(rep, tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- running ---------------------------------------------------------------------------------
def fake_trial(cfg: SimBenchConfig, n: int, trial: int, out: str) -> dict:
    """A deterministic stand-in for run_trial: outcomes drawn from the trial seed; logs each call."""
    rng = np.random.default_rng(trial_seed(cfg.seed, n, trial))
    attempts = int(rng.integers(n, 2 * n + 1))
    successes = int(rng.integers(0, min(n, attempts) + 1))
    with open(Path(out) / "calls.log", "a") as f:
        f.write(f"{n} {trial}\n")
    return result(n, trial, attempts, successes, successes, int(rng.integers(0, 3)), bool(rng.random() < 0.9),
                  bool(rng.random() < 0.7), [float(v) for v in rng.uniform(10, 20, attempts)])


def calls(out: Path) -> list[str]:
    return (out / "calls.log").read_text().splitlines() if (out / "calls.log").exists() else []


CFG = SimBenchConfig(sizes=(2, 3), trials=3, seed=5)


def test_same_report_with_one_or_two_workers(tmp_path):
    one = run_sim_benchmark(CFG, tmp_path / "a", workers=1, progress=False, trial_fn=fake_trial)
    two = run_sim_benchmark(CFG, tmp_path / "b", workers=2, progress=False, trial_fn=fake_trial)
    assert one["sizes"] == two["sizes"] and one["overall"] == two["overall"]
    assert sorted(calls(tmp_path / "b")) == sorted(f"{n} {t}" for n in (2, 3) for t in range(3))
    assert one["config"]["trials_run"] == 6 and two["config"]["workers"] == 2
    assert len(list((tmp_path / "b" / "results").glob("n*_t*.json"))) == 6


def test_resume_skips_finished_trials_and_reruns_lost_ones(tmp_path):
    out = tmp_path / "run"
    full = run_sim_benchmark(CFG, out, progress=False, trial_fn=fake_trial)
    (out / "results" / "n3_t001.json").unlink()  # killed before this trial finished
    (out / "results" / "n2_t002.json").write_text('{"n": 2, "tri')  # or while writing (not atomic elsewhere)
    (out / "calls.log").unlink()
    again = run_sim_benchmark(CFG, out, progress=False, trial_fn=fake_trial)
    assert sorted(calls(out)) == ["2 2", "3 1"]
    assert again["sizes"] == full["sizes"] and again["config"]["trials_resumed"] == 4
    # more trials extend the same piles: the first three are reused
    (out / "calls.log").unlink()
    more = run_sim_benchmark(SimBenchConfig(sizes=(2, 3), trials=4, seed=5), out, progress=False, trial_fn=fake_trial)
    assert sorted(calls(out)) == ["2 3", "3 3"] and more["sizes"]["2"]["trials"] == 4


def test_folder_of_other_settings_is_refused(tmp_path):
    run_sim_benchmark(CFG, tmp_path, progress=False, trial_fn=fake_trial)
    with pytest.raises(StackgraspError, match="other settings .*perception.*seed"):
        run_sim_benchmark(SimBenchConfig(sizes=(2,), trials=1, seed=6, perception="oracle"), tmp_path, progress=False, trial_fn=fake_trial)


def test_a_folder_simulated_with_another_object_catalogue_is_refused(tmp_path, monkeypatch):
    import dataclasses

    from stackgrasp.simulation import objects

    run_sim_benchmark(CFG, tmp_path, progress=False, trial_fn=fake_trial)
    assert json.loads((tmp_path / "bench.json").read_text())["catalogue"] == objects.catalogue_digest()
    heavier = tuple(dataclasses.replace(s, mass=2 * s.mass) if s.name == "sticks_wooden" else s for s in objects.CATALOGUE)
    monkeypatch.setattr(objects, "CATALOGUE", heavier)  # one object's mass: other physics, other piles
    with pytest.raises(StackgraspError, match=r"other settings \(catalogue\)"):
        run_sim_benchmark(CFG, tmp_path, progress=False, trial_fn=fake_trial)


@pytest.mark.parametrize("change", ["bin", "release"])
def test_a_folder_run_with_another_bin_or_release_rule_is_refused(tmp_path, monkeypatch, change):
    import stackgrasp.loop as loop
    import stackgrasp.robot.sim as sim

    run_sim_benchmark(CFG, tmp_path, progress=False, trial_fn=fake_trial)
    assert json.loads((tmp_path / "bench.json").read_text())["cell"]["bin"]["inner_size"] == list(sim.BinConfig().inner_size)
    assert run_sim_benchmark(CFG, tmp_path, progress=False, trial_fn=fake_trial)["config"]["trials_resumed"] == 6  # as read back
    if change == "bin":  # the earlier 0.24 x 0.22 m bin
        old = sim.SimCellConfig(bin=sim.BinConfig(inner_size=(0.24, 0.22)))
        monkeypatch.setattr(sim, "SimCellConfig", lambda: old)
        key = "cell"
    else:  # the TCP to the place pose itself
        monkeypatch.setattr(loop, "LoopConfig", lambda: loop.sequential.LoopConfig(place_object_centre=False))
        key = "loop"
    with pytest.raises(StackgraspError, match=rf"other settings \({key}\)"):
        run_sim_benchmark(CFG, tmp_path, progress=False, trial_fn=fake_trial)


def test_config_validation():
    for kw, what in (({"trials": 0}, "--trials"), ({"perception": "magic"}, "--perception"), ({"collision_aware": "maybe"}, "--collision-aware"),
                     ({"seed": -1}, "--seed"), ({"sizes": (2, 40)}, "--objects"), ({"grasp_weights": "/nonexistent/g.pt"}, "grasp weights"),
                     ({"clearance": -0.001}, "--clearance"), ({"clearance": 0.2}, "--clearance"), ({"clearance": float("nan")}, "--clearance"),
                     ({"depth_rule": "bottom"}, "depth_rule")):
        with pytest.raises(StackgraspError, match=what):
            SimBenchConfig(**kw).validate()
    cfg = SimBenchConfig(sizes=(2,), collision_aware="on").validate()
    assert cfg.identity()["collision_aware"] == "on" and cfg.models_sha["detector"]
    pc = cfg.pipeline_config()
    assert (pc.collision_aware, pc.target_choice) == ("rank", "clear")
    assert cfg.pipeline_config().collision_aware == "rank"


def test_depth_rule_and_clearance_reach_the_pipeline_and_the_json(tmp_path):
    cfg = SimBenchConfig(sizes=(2,), trials=1, depth_rule="top", clearance=0.012).validate()
    pc = cfg.pipeline_config()
    assert (pc.depth_rule, pc.surface_clearance_m) == ("top", 0.012)
    ident = cfg.identity()
    assert ident["depth_rule"] == "top" and ident["clearance"] == 0.012
    assert ident["cell"]["motion"]["speed"] == 1.0 and ident["cell"]["remove_settled"] is True  # the cell's settings count too
    rep = run_sim_benchmark(cfg, tmp_path / "a", progress=False, trial_fn=fake_trial)
    assert rep["config"]["depth_rule"] == "top" and rep["config"]["clearance"] == 0.012
    json.dumps(rep)
    # another clearance is another benchmark: its folder is not resumed
    with pytest.raises(StackgraspError, match="other settings .*clearance"):
        run_sim_benchmark(SimBenchConfig(sizes=(2,), trials=1, depth_rule="top").validate(), tmp_path / "a", progress=False, trial_fn=fake_trial)


def test_tta_and_the_pipelines_own_rules_are_part_of_the_benchmark(tmp_path, monkeypatch):
    from functools import partial

    from stackgrasp.loop import demo
    from stackgrasp.models.detection.tta import D4_VIEWS

    cfg = SimBenchConfig(sizes=(2,), trials=1, tta=True).validate()
    assert cfg.pipeline_config().detector_tta == D4_VIEWS and SimBenchConfig().pipeline_config().detector_tta is None
    ident = cfg.identity()
    assert ident["tta"] is True and ident["pipeline"]["detector_tta"] == list(D4_VIEWS)
    assert json.loads(json.dumps(ident)) == ident  # what bench.json holds compares equal to it on resume
    run_sim_benchmark(cfg, tmp_path / "a", progress=False, trial_fn=fake_trial)
    with pytest.raises(StackgraspError, match="other settings .*pipeline"):  # the same flags, a pipeline default changed
        monkeypatch.setattr(demo, "PipelineConfig", partial(demo.PipelineConfig, cover_rise_m=0.02))
        run_sim_benchmark(SimBenchConfig(sizes=(2,), trials=1, tta=True).validate(), tmp_path / "a", progress=False, trial_fn=fake_trial)


@pytest.mark.parametrize(
    "args, message",
    [(["--objects", "0-3"], "--objects"), (["--objects", "2-30"], "1..22"), (["--trials", "0"], "--trials"),
     (["--workers", "0"], "--workers"), (["--grasp-weights", "/nonexistent/g.pt"], "not found"), (["--clearance", "-0.01"], "--clearance")],
)
def test_cli_bad_input_exits_2(args, message, tmp_path):
    res = CliRunner().invoke(main, ["bench", "sim", *args, "--out", str(tmp_path)])
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output
    assert len([ln for ln in res.output.splitlines() if ln.startswith("error:")]) == 1


def test_cli_bad_choice_exits_2():
    res = CliRunner().invoke(main, ["bench", "sim", "--perception", "psychic"])
    assert res.exit_code == 2 and "psychic" in res.output


@pytest.mark.slow
def test_real_tiny_run_same_with_one_or_two_workers_and_resumes(tmp_path):
    cfg = SimBenchConfig(sizes=(2,), trials=2, seed=0).validate()
    one = run_sim_benchmark(cfg, tmp_path / "a", workers=1, progress=False)
    two = run_sim_benchmark(cfg, tmp_path / "b", workers=2, progress=False)
    strip = lambda m: {k: v for k, v in m.items() if k != "perception_ms"}  # noqa: E731 - wall-clock
    assert strip(one["overall"]) == strip(two["overall"])
    again = run_sim_benchmark(cfg, tmp_path / "a", workers=1, progress=False)
    assert again["config"]["trials_run"] == 0 and again["overall"] == one["overall"]
    json.dumps(one)
