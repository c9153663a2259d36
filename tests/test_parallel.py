"""Job scheduling (utils.parallel): local processes and Ray tasks give the same results; the Ray runs are `slow`."""

from __future__ import annotations

import hashlib
import math
import sys
from pathlib import Path

import pytest

from stackgrasp.errors import FormatError, StackgraspError
from stackgrasp.utils.io import read_json
from stackgrasp.utils.parallel import run_jobs

JOBS = list(range(1, 9))
EXPECTED = sorted(math.factorial(j) for j in JOBS)


@pytest.mark.parametrize("workers", [1, 2])
def test_local_jobs_all_come_back(workers):
    assert sorted(run_jobs(math.factorial, JOBS, workers)) == EXPECTED
    assert list(run_jobs(math.factorial, JOBS, 1)) == [math.factorial(j) for j in JOBS]  # in order in this process


@pytest.mark.parametrize("kw, match", [
    ({"executor": "dask"}, "executor must be one of local, ray"),
    ({"workers": 0}, "workers: expected at least 1"),
    ({"address": "auto"}, "--address needs --executor ray"),
])
def test_bad_settings_are_one_line_errors(kw, match):
    with pytest.raises(StackgraspError, match=match):
        list(run_jobs(math.factorial, JOBS, **kw))


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_job_raises_its_own_error(workers):
    with pytest.raises(ValueError):
        list(run_jobs(math.factorial, [3, -1, 4], workers))


@pytest.mark.parametrize("workers", [1, 2])
def test_a_format_error_in_a_worker_reaches_the_caller_whole(workers, tmp_path):
    """A FormatError carries its own arguments through the pickling of a spawn pool: before, it
    could not be rebuilt in the parent and the pool hung."""
    good, bad = tmp_path / "good.json", tmp_path / "bad.json"
    good.write_text('{"a": 1}')
    bad.write_text('{"a": 1,\n "b": }')
    with pytest.raises(FormatError) as err:
        list(run_jobs(read_json, [good, bad, good], workers))
    assert err.value.path == str(bad) and err.value.line == 2 and "not JSON" in str(err.value)


def test_without_ray_the_extra_is_named(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(StackgraspError, match=r'pip install "stackgrasp\[ray\]"'):
        list(run_jobs(math.factorial, JOBS, 2, "ray"))


# -- Ray (a local instance of 2 CPUs) --------------------------------------------------------


@pytest.fixture
def ray_local():
    ray = pytest.importorskip("ray")
    cloudpickle = pytest.importorskip("ray.cloudpickle")

    yield cloudpickle
    if ray.is_initialized():
        ray.shutdown()


@pytest.mark.slow
def test_ray_jobs_match_local_ones(ray_local):
    assert sorted(run_jobs(math.factorial, JOBS, 2, "ray")) == EXPECTED
    with pytest.raises(ValueError):
        list(run_jobs(math.factorial, [3, -1, 4], 2, "ray"))


@pytest.mark.slow
def test_bench_sim_on_ray_gives_the_local_report_and_resumes(ray_local, tmp_path):
    import test_bench_sim as tb

    from stackgrasp.benchmarks.sim import run_sim_benchmark

    ray_local.register_pickle_by_value(tb)  # the stand-in trial travels by value to Ray's workers
    local = run_sim_benchmark(tb.CFG, tmp_path / "local", workers=2, progress=False, trial_fn=tb.fake_trial)
    on_ray = run_sim_benchmark(tb.CFG, tmp_path / "ray", workers=2, progress=False, trial_fn=tb.fake_trial, executor="ray")
    assert on_ray["sizes"] == local["sizes"] and on_ray["overall"] == local["overall"]
    assert on_ray["config"]["executor"] == "ray" and on_ray["config"]["trials_run"] == 6
    (tmp_path / "ray" / "results" / "n3_t002.json").unlink()  # as if killed before the last trial
    again = run_sim_benchmark(tb.CFG, tmp_path / "ray", workers=2, progress=False, trial_fn=tb.fake_trial, executor="ray")
    assert again["config"]["trials_run"] == 1 and again["overall"] == local["overall"]


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "dataset.json"}


@pytest.mark.slow
def test_data_simulate_on_ray_writes_the_same_files(ray_local, tmp_path):
    pytest.importorskip("pybullet")
    from stackgrasp.simulation.dataset import simulate_dataset
    from stackgrasp.simulation.scene import SceneConfig

    small = SceneConfig(max_objects=3)
    simulate_dataset(tmp_path / "local", scenes=3, seed=4, kind_mix=(0, 1, 2), scene_config=small, progress=False)
    simulate_dataset(tmp_path / "ray", scenes=3, seed=4, kind_mix=(0, 1, 2), scene_config=small, progress=False,
                     workers=2, executor="ray")
    a, b = _digest(tmp_path / "local"), _digest(tmp_path / "ray")
    assert a == b and len(a) >= 3 * 4


class _Unrebuildable(ValueError):
    """An exception whose __init__ takes other arguments than its args (the pattern that hung the pool)."""

    def __init__(self, path: str, reason: str):
        super().__init__(f"{path}: {reason}")


def _raise_unrebuildable(job: int) -> int:
    if job == 2:
        raise _Unrebuildable("job-2", "went wrong")
    return job


def test_an_error_that_cannot_be_rebuilt_still_reaches_the_caller():
    with pytest.raises(StackgraspError, match="_Unrebuildable in a worker process: job-2: went wrong"):
        list(run_jobs(_raise_unrebuildable, [1, 2, 3], 2))
