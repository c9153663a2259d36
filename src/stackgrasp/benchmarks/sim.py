"""``bench sim``: the simulated analogue of the paper's Table 5 (sequential grasping of stacked piles).

A *trial* is a fresh stacked pile of ``n`` objects (``SimCell.from_pile(n, trial_seed)``)
cleared by the loop (:mod:`stackgrasp.loop`) until nothing is detected or a limit is hit
(``2 n + 2`` attempts, 3 failures in a row); a grasp that failed is not repeated until the next
success, and an object that failed is tried after the others (``LoopConfig.avoid_failed_grasps``,
``avoid_failed_targets``; ``--repeat-failed`` turns both off, as in the paper's Algorithm 1). Trial seeds come from
``SeedSequence([seed, n, trial])``, so a pile depends on the seed, its size and its index only:
the same piles for every perception mode, any number of trials or sizes, any worker count.

Perception (``--perception``): ``models`` (both learned stages), ``oracle-detection`` (the true
top-layer objects, learned grasps), ``oracle`` (true objects and the simulator's validated
grasps), :mod:`stackgrasp.loop.oracle`. ``--collision-aware``
(:data:`stackgrasp.loop.demo.COLLISION_CHOICES`): ``on`` ranks grasps whose fingers or palm
collide last and prefers the best-scored of the first three detections whose best grasp is
clear; ``rank`` / ``reject`` act on the grasps of the best-scored detection only.
``--depth-rule`` and ``--clearance``: the pipeline's ``depth_rule`` (``corners``, the paper's,
``centre`` or ``top``) and ``surface_clearance_m`` (how far above the surface the corners rule
finds the TCP stops), so the table can say which depth rule works best.

The cell and the loop run with their defaults (``SimCellConfig()``, ``LoopConfig.for_cell``):
transfers at the cell's limits, only the end of the descent and the start of the lift slow,
objects settled in the bin taken out of the physics world, the held object released centred
over the bin. Their motion settings, the bin and the release rule are part of a run's
identity, so a folder of trials run with other settings is never resumed.

Metrics per pile size and overall (all trials pooled); rates are fractions in [0, 1], ``None``
when undefined (no attempt):

* ``trials``: trials run.
* ``detection_success``: share of trials whose *first* chosen object is truly top layer and of
  the detected class (matched at rotated IoU > 0.5 to an unoccluded labelled object of that
  first frame): Table 5's "top object detection".
* ``hgsr``: share of trials whose first chosen object was also grasped, lifted and placed in the
  bin by the first attempt: the paper's handling grasp success rate.
* ``declutter_rate``: objects placed in the bin / objects in the piles, once the loops ended
  (VGN's clutter-removal figure, pooled over trials).
* ``grasp_success_per_attempt``: successful attempts / attempts.
* ``erroneous_touches_per_attempt``: erroneously touched objects (the paper's definition,
  :mod:`stackgrasp.loop.referee`) / attempts.
* ``attempts``: attempts made (a count).
* ``perception_ms``: median over every step of the perception's total time (the only figure
  that depends on the machine and the load; all others are deterministic per seed).

Layout of ``--json``: ``{"sizes": {"2": {...}, ...}, "overall": {...}, "config": {...}}``.

Resumable: each finished trial writes ``OUT/results/nN_tTTT.json`` atomically (and its loop run
folder ``OUT/runs/nN/tTTT/``); a rerun with the same settings skips finished trials, and a
folder made with other settings is refused. Workers are a spawn pool, each with its own
pipeline (one torch thread); results are merged by key, so their order never matters.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from stackgrasp.errors import StackgraspError
from stackgrasp.loop.oracle import PERCEPTIONS
from stackgrasp.utils.io import file_sha256, write_json_atomic
from stackgrasp.utils.parallel import run_jobs

__all__ = [
    "METRIC_KEYS",
    "PAPER_TABLE5",
    "PERCEPTIONS",
    "SimBenchConfig",
    "aggregate",
    "markdown_table",
    "parse_sizes",
    "plot_report",
    "run_sim_benchmark",
    "run_trial",
    "trial_seed",
]

METRIC_KEYS = ("trials", "detection_success", "hgsr", "declutter_rate", "grasp_success_per_attempt",
               "erroneous_touches_per_attempt", "attempts", "perception_ms")

PAPER_TABLE5: dict[str, tuple[float, float]] = {
    "2": (97.5, 95.0), "3": (97.5, 92.5), "4": (97.5, 87.5), "5": (95.0, 85.0),
    "6": (95.0, 80.0), "7": (92.5, 75.0), "8": (90.0, 72.5), "overall": (95.0, 83.93),
}
"""The paper's Table 5 (real UR5 cell, 40 trials per size): (top-object detection %, HGSR %)."""


def _max_objects() -> int:
    from stackgrasp.simulation.objects import CATALOGUE

    return len(CATALOGUE)


def parse_sizes(spec: str) -> tuple[int, ...]:
    """Pile sizes from ``"2-8"``, ``"2,4,8"`` or ``"5"`` (sorted, unique); each must be one the simulator builds (1..22)."""
    top = _max_objects()
    sizes: set[int] = set()
    try:
        for part in str(spec).split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                if lo > hi:
                    raise ValueError
                sizes.update(range(lo, hi + 1))
            else:
                sizes.add(int(part))
    except ValueError:
        raise StackgraspError(f"--objects: expected sizes like 2-8 or 2,4,8, got {spec!r}") from None
    bad = sorted(n for n in sizes if not 1 <= n <= top)
    if bad or not sizes:
        raise StackgraspError(f"--objects: pile sizes must be in 1..{top} (the simulator has {top} object instances), got {bad or spec!r}")
    return tuple(sorted(sizes))


def trial_seed(seed: int, n: int, trial: int) -> int:
    """The pile seed of trial ``trial`` of size ``n``: ``SeedSequence([seed, n, trial])``'s first 32-bit word."""
    return int(np.random.SeedSequence([int(seed), int(n), int(trial)]).generate_state(1, np.uint32)[0])


def _sha(path: str | None) -> str | None:
    return None if path is None else file_sha256(path)


@dataclass(frozen=True)
class SimBenchConfig:
    """Settings of a ``bench sim`` run (module docstring); ``validate`` checks them and resolves the model files."""

    sizes: tuple[int, ...] = (2, 3, 4, 5, 6, 7, 8)
    trials: int = 40
    perception: str = "models"
    collision_aware: str = "off"
    seed: int = 0
    detector_weights: str | None = None
    grasp_weights: str | None = None
    depth_rule: str = "corners"
    clearance: float = 0.005
    tta: bool = False
    max_consecutive_failures: int = 3
    avoid_failed: bool = True
    backend: str | None = "torch"
    save_frames: bool = False
    models_sha: dict[str, str | None] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    def validate(self) -> "SimBenchConfig":
        """Check every field (one-line :class:`StackgraspError`) and fix the model files; returns the resolved config."""
        from stackgrasp.loop.demo import resolve_models

        for n in self.sizes:
            parse_sizes(str(n))
        if not self.sizes:
            raise StackgraspError("--objects: no pile size given")
        if self.trials < 1:
            raise StackgraspError(f"--trials: expected at least 1 trial per pile size, got {self.trials}")
        if self.perception not in PERCEPTIONS:
            raise StackgraspError(f"--perception: expected one of {', '.join(PERCEPTIONS)}, got {self.perception!r}")
        if self.seed < 0:
            raise StackgraspError(f"--seed: expected a whole number >= 0, got {self.seed}")
        if self.max_consecutive_failures < 1:
            raise StackgraspError(f"max_consecutive_failures: expected >= 1, got {self.max_consecutive_failures}")
        self.pipeline_config()  # --depth-rule, --clearance
        from stackgrasp.models.onnx import check_backend

        backend = check_backend(self.backend)  # None -> the faster installed one, named in the identity
        det, grasp, notes = resolve_models(self.detector_weights, self.grasp_weights)
        return SimBenchConfig(**{**asdict(self), "backend": backend, "sizes": tuple(self.sizes), "detector_weights": str(det), "grasp_weights": str(grasp),
                                 "models_sha": {"detector": _sha(str(det)), "grasp": _sha(str(grasp))}, "notes": tuple(notes)})

    def pipeline_config(self):
        from stackgrasp.loop.demo import pipeline_config

        return pipeline_config(self.collision_aware, self.depth_rule, self.clearance, self.tta)

    def identity(self) -> dict[str, Any]:
        """What a trial's result depends on (compared on resume): all but sizes, trials, paths and notes,
        plus the cell's motion settings and bin, the loop's release rule, whether settled objects leave the physics world, the
        object catalogue's physics (:func:`~stackgrasp.simulation.objects.catalogue_digest`) and
        every setting of the pipeline (its defaults too, so a folder run under another rule is refused)."""
        from stackgrasp.robot.sim import SimCellConfig
        from stackgrasp.simulation.objects import catalogue_digest

        d = asdict(self)
        for k in ("sizes", "trials", "detector_weights", "grasp_weights", "notes", "save_frames"):
            d.pop(k)
        if d["backend"] == "torch":  # folders made before the backend existed were torch runs: they stay resumable
            d.pop("backend")
        from stackgrasp.loop import LoopConfig

        cell, loop = SimCellConfig(), LoopConfig()
        d["cell"] = json.loads(json.dumps({"motion": asdict(cell.motion), "remove_settled": cell.remove_settled,
                                           "kinematic_transfers": cell.kinematic_transfers, "bin": asdict(cell.bin)}))  # as read back
        d["loop"] = {"place_object_centre": loop.place_object_centre, "max_place_offset": loop.max_place_offset}
        d["catalogue"] = catalogue_digest()
        d["pipeline"] = json.loads(json.dumps(asdict(self.pipeline_config())))  # every setting, the cover test's too
        return d

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["sizes"], d["notes"] = list(self.sizes), list(self.notes)
        return d


# ------------------------------------------------------------------------------------------
# one trial

_PIPELINE: dict[str, Any] = {}  # per process: the loaded pipeline of the current config


def _pipeline(cfg: SimBenchConfig):
    from stackgrasp.pipeline import load_pipeline

    key = json.dumps(cfg.identity(), sort_keys=True) + str(cfg.detector_weights) + str(cfg.grasp_weights)
    if _PIPELINE.get("key") != key:
        _PIPELINE.clear()
        _PIPELINE.update(key=key, pipe=load_pipeline(cfg.detector_weights, cfg.grasp_weights, cfg.pipeline_config(),
                                                            backend=cfg.backend))
    return _PIPELINE["pipe"]


def run_trial(cfg: SimBenchConfig, n: int, trial: int, out_dir: str | PathLike[str]) -> dict[str, Any]:
    """Run one trial and return its result row (the loop summary plus ``n``, ``trial``, ``seed``, per-step perception times)."""
    from stackgrasp.loop import LoopConfig, run_cell
    from stackgrasp.loop.demo import default_max_attempts
    from stackgrasp.loop.oracle import perception_for
    from stackgrasp.robot.sim import SimCell

    seed = trial_seed(cfg.seed, n, trial)
    pipe = _pipeline(cfg)
    t0 = time.perf_counter()
    with SimCell.from_pile(n, seed) as cell:
        loop_cfg = LoopConfig.for_cell(cell.config.motion, max_attempts=default_max_attempts(n),
                                       max_consecutive_failures=cfg.max_consecutive_failures, save_frames=cfg.save_frames,
                                       avoid_failed_grasps=cfg.avoid_failed, avoid_failed_targets=cfg.avoid_failed)
        res = run_cell(cell, perception_for(cfg.perception, pipe, cell), loop_cfg, run_dir=Path(out_dir) / "runs" / f"n{n}" / f"t{trial:03d}",
                       overwrite=True, n_objects=n, run_info={"bench": cfg.identity(), "n": n, "trial": trial, "seed": seed})
    return {"n": n, "trial": trial, "seed": seed, **res.summary,
            "perception_steps_ms": [t for r in res.rows if (t := r.perception_total_ms) is not None],
            "wall_s": time.perf_counter() - t0}


def _result_path(out: Path, n: int, trial: int) -> Path:
    return out / "results" / f"n{n}_t{trial:03d}.json"


def _work(job: tuple) -> tuple[int, int, dict[str, Any]]:
    cfg, n, trial, out, trial_fn = job
    import torch

    torch.set_num_threads(1)
    result = (trial_fn or run_trial)(cfg, n, trial, out)
    write_json_atomic(_result_path(Path(out), n, trial), result)
    return n, trial, result


# ------------------------------------------------------------------------------------------
# the benchmark


def _rate(num: float, den: float) -> float | None:
    return float(num) / float(den) if den else None


def _metrics(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The :data:`METRIC_KEYS` of pooled trial results (module docstring)."""
    attempts = sum(int(r["attempts"]) for r in results)
    steps = [t for r in results for t in r.get("perception_steps_ms", [])]
    return {
        "trials": len(results),
        "detection_success": _rate(sum(bool(r["detection_success"]) for r in results), len(results)),
        "hgsr": _rate(sum(bool(r["hgsr"]) for r in results), len(results)),
        "declutter_rate": _rate(sum(int(r["placed"]) for r in results), sum(int(r["n_objects"]) for r in results)),
        "grasp_success_per_attempt": _rate(sum(int(r["successes"]) for r in results), attempts),
        "erroneous_touches_per_attempt": _rate(sum(int(r["erroneous_touches"] or 0) for r in results), attempts),
        "attempts": attempts,
        "perception_ms": float(np.median(steps)) if steps else None,
    }


def aggregate(results: Sequence[dict[str, Any]], config: dict[str, Any] | None = None) -> dict[str, Any]:
    """``{"sizes": {"n": metrics}, "overall": metrics, "config": config}`` of trial results (any order)."""
    by_size: dict[int, list[dict[str, Any]]] = {}
    for r in sorted(results, key=lambda r: (int(r["n"]), int(r["trial"]))):
        by_size.setdefault(int(r["n"]), []).append(r)
    return {"sizes": {str(n): _metrics(rs) for n, rs in sorted(by_size.items())}, "overall": _metrics(results), "config": dict(config or {})}


def _load_result(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None  # absent or unreadable: run the trial again


def _check_folder(out: Path, cfg: SimBenchConfig) -> None:
    meta = out / "bench.json"
    ident = cfg.identity()
    if meta.is_file():
        try:
            old = json.loads(meta.read_text(encoding="utf-8"))
        except ValueError as err:
            raise StackgraspError(f"{meta}: not valid JSON ({err}); remove it or choose another --out") from None
        differ = sorted(k for k in set(ident) | set(old) if old.get(k) != ident.get(k))
        if differ:
            raise StackgraspError(f"{out}: holds trials run with other settings ({', '.join(differ)}); use the same settings to resume, or another --out")
    write_json_atomic(meta, ident)


TrialFn = Callable[[SimBenchConfig, int, int, str], dict[str, Any]]


def run_sim_benchmark(
    cfg: SimBenchConfig,
    out_dir: str | PathLike[str],
    workers: int = 1,
    progress: bool = True,
    trial_fn: TrialFn | None = None,
    executor: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Run (or resume) every trial of ``cfg`` and return the report (module docstring).

    Args:
        cfg: a validated config (:meth:`SimBenchConfig.validate`).
        out_dir: where trial results and run folders go (resumed when it holds some).
        workers: processes (1 = this one), or CPUs of a local Ray instance; the report does not depend on it.
        executor, address: ``local`` processes or ``ray`` tasks and the Ray cluster to join
            (:func:`~stackgrasp.utils.parallel.run_jobs`); the report does not depend on them.
        trial_fn: replaces :func:`run_trial` (a picklable top-level function; tests).
    """
    if workers < 1:
        raise StackgraspError(f"--workers: expected at least 1, got {workers}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _check_folder(out, cfg)
    keys = [(n, t) for n in cfg.sizes for t in range(cfg.trials)]
    results: dict[tuple[int, int], dict[str, Any]] = {}
    for n, t in keys:
        r = _load_result(_result_path(out, n, t))
        if r is not None:
            results[(n, t)] = r
    todo = [(cfg, n, t, str(out), trial_fn) for n, t in keys if (n, t) not in results]
    resumed = len(results)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(keys), initial=resumed, unit="trial", desc="bench sim", dynamic_ncols=True)
    try:
        for n, t, r in run_jobs(_work, todo, workers, executor, address):
            results[(n, t)] = r
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    config = {**cfg.to_json(), "workers": workers, "executor": executor, "trials_resumed": resumed, "trials_run": len(todo),
              "wall_s": round(time.perf_counter() - t0, 1), "out": str(out)}
    return aggregate([results[k] for k in keys], config)


# ------------------------------------------------------------------------------------------
# presentation


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def markdown_table(report: dict[str, Any]) -> str:
    """The report as a markdown table beside the paper's Table 5 (percentages; paper figures in brackets)."""
    head = ("| objects | trials | top-object detection % (paper) | HGSR % (paper) | declutter % | grasp success / attempt % "
            "| erroneous touches / attempt | attempts | perception ms |")
    lines = [head, "|" + "---|" * 9]
    rows = [(k, v) for k, v in report["sizes"].items()] + [("overall", report["overall"])]
    for k, m in rows:
        det_p, hgsr_p = PAPER_TABLE5.get(k, (None, None))
        digits = 2 if k == "overall" else 1  # the paper's 83.93

        def paper(p: float | None) -> str:
            return "" if p is None else f" ({p:.{digits}f})"

        touches = "-" if m["erroneous_touches_per_attempt"] is None else f"{m['erroneous_touches_per_attempt']:.2f}"
        ms = "-" if m["perception_ms"] is None else f"{m['perception_ms']:.0f}"
        lines.append(f"| {k} | {m['trials']} | {_pct(m['detection_success'])}{paper(det_p)} | {_pct(m['hgsr'])}{paper(hgsr_p)} "
                     f"| {_pct(m['declutter_rate'])} | {_pct(m['grasp_success_per_attempt'])} | {touches} | {m['attempts']} | {ms} |")
    return "\n".join(lines)


def plot_report(report: dict[str, Any], path: str | PathLike[str]) -> None:
    """Bar plot per pile size: HGSR and top-object detection, ours beside the paper's (PNG, matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stackgrasp.utils.io import atomic_open

    keys = list(report["sizes"]) + ["overall"]
    metrics = [report["sizes"][k] for k in keys[:-1]] + [report["overall"]]
    x = np.arange(len(keys))
    series = [
        ("HGSR (ours)", [100 * (m["hgsr"] or 0) for m in metrics], "#1f77b4"),
        ("HGSR (paper)", [PAPER_TABLE5.get(k, (np.nan, np.nan))[1] for k in keys], "#aec7e8"),
        ("detection (ours)", [100 * (m["detection_success"] or 0) for m in metrics], "#d62728"),
        ("detection (paper)", [PAPER_TABLE5.get(k, (np.nan, np.nan))[0] for k in keys], "#ff9896"),
    ]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(keys) + 2), 4.0), dpi=110)
    width = 0.2
    for i, (label, values, colour) in enumerate(series):
        ax.bar(x + (i - 1.5) * width, values, width, label=label, color=colour)
    ax.set_xticks(x, keys)
    ax.set_xlabel("objects in the pile")
    ax.set_ylabel("%")
    ax.set_ylim(0, 105)
    c = report.get("config", {})
    ax.set_title(f"bench sim: perception {c.get('perception', '?')}, collision-aware {c.get('collision_aware', '?')}, seed {c.get('seed', '?')}")
    ax.legend(loc="lower left", fontsize=8, ncol=2)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png")
    plt.close(fig)
