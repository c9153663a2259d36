"""``stackgrasp demo``: one simulated pile cleared end to end with the committed models.

A pile of ``n_objects`` (default 5) is built from ``seed``, the loop runs on the simulated cell
with the learned pipeline (``--perception models``; never an oracle), and the run folder gets,
besides the loop's own files (``config.json``, ``attempts.jsonl``, ``summary.json``, frames),
an annotated frame per step (``frames/NNN_overlay.png``) and ``contact_sheet.png`` (all steps,
four per row). A line per step goes to ``echo``.

Models (:func:`resolve_models`): the pipeline's defaults (``models/sim-detector.pt``,
``models/sim-grasp.pt``); while ``sim-grasp.pt`` is not committed, the Cornell-trained
``models/cornell-rgd.pt`` stands in for stage 2 (and a note says so).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from os import PathLike
from pathlib import Path
from typing import Any

from stackgrasp.errors import MissingFileError, StackgraspError
from stackgrasp.loop.records import AttemptRecord
from stackgrasp.loop.report import contact_sheet
from stackgrasp.loop.runlog import ROWS
from stackgrasp.loop.sequential import LoopConfig, LoopResult, run_cell
from stackgrasp.pipeline import PipelineConfig, default_weights, load_pipeline, resolve_weights
from stackgrasp.visualize import save_rgb

__all__ = ["MAX_CLEARANCE", "default_max_attempts", "format_step", "pipeline_config", "resolve_models", "run_demo"]

FALLBACK_GRASP = "cornell-rgd.pt"


def resolve_models(detector: str | PathLike[str] | None, grasp: str | PathLike[str] | None) -> tuple[Path, Path, list[str]]:
    """The two checkpoint files to use and notes about the choice (module docstring).

    Raises:
        MissingFileError: a given file, or every default, is missing.
    """
    notes: list[str] = []
    det = resolve_weights(detector, "detector")
    if grasp is None and not default_weights("grasp").is_file():
        fallback = default_weights("grasp").with_name(FALLBACK_GRASP)
        if not fallback.is_file():
            resolve_weights(None, "grasp")  # raises the pipeline's message
        notes.append(f"{default_weights('grasp').name} is not trained yet: stage 2 uses {fallback} (a Cornell-trained model)")
        return det, fallback, notes
    return det, resolve_weights(grasp, "grasp"), notes


MAX_CLEARANCE = 0.1
"""Largest ``--clearance`` accepted (metres): beyond it the fingertips stop above most objects."""


COLLISION_CHOICES: dict[str, tuple[str, str]] = {
    "off": ("off", "score"), "on": ("rank", "clear"), "rank": ("rank", "score"), "reject": ("reject", "score"),
}
"""``--collision-aware`` -> the pipeline's ``(collision_aware, target_choice)``: ``on`` ranks colliding grasps
last *and* prefers a target whose best grasp is clear; ``rank`` / ``reject`` act on the grasps only."""


def pipeline_config(collision_aware: str = "off", depth_rule: str = "corners", clearance: float = 0.005,
                    tta: bool = False) -> PipelineConfig:
    """The pipeline settings the demo, ``run sim`` and ``bench sim`` expose, checked (one-line :class:`StackgraspError`).

    ``collision_aware``: a key of :data:`COLLISION_CHOICES`. ``clearance`` is the corners rule's
    ``surface_clearance_m`` (metres, in ``[0, MAX_CLEARANCE)``). ``tta``: stage 1 fuses the 8 views
    of :data:`~stackgrasp.models.detection.tta.D4_VIEWS` (``detector_tta``).
    """
    from stackgrasp.models.detection.tta import D4_VIEWS

    if collision_aware not in COLLISION_CHOICES:
        raise StackgraspError(f"--collision-aware: expected one of {', '.join(COLLISION_CHOICES)}, got {collision_aware!r}")
    grasps, target = COLLISION_CHOICES[collision_aware]
    if isinstance(clearance, bool) or not isinstance(clearance, (int, float)) or not (0.0 <= clearance < MAX_CLEARANCE):
        raise StackgraspError(f"--clearance: expected metres in [0, {MAX_CLEARANCE:g}), got {clearance!r}")
    try:
        return PipelineConfig(depth_rule=depth_rule, collision_aware=grasps, target_choice=target,
                              surface_clearance_m=float(clearance), detector_tta=D4_VIEWS if tta else None).validate()
    except StackgraspError as err:
        raise StackgraspError(f"pipeline settings: {err}") from None


def default_max_attempts(n_objects: int) -> int:
    """Attempt limit of a pile of ``n`` objects in the demo and ``bench sim``: ``2 n + 2``."""
    return 2 * int(n_objects) + 2


def format_step(rec: AttemptRecord) -> str:
    """One line per step: ``attempt 2  success    pen_ballpoint  (pen 0.93)  grasp 0.71 ...``."""
    if rec.attempt is None:
        return f"step {rec.index}: {rec.outcome}: {rec.cause}"
    parts = [f"attempt {rec.attempt}", f"{rec.outcome:<13}"]
    if rec.target:
        truth = f"{rec.truth['name']} " if rec.truth and rec.truth.get("name") else ""
        parts.append(f"{truth}({rec.target['name']} {rec.target['score']:.2f})")
    if rec.grasp:
        x, y, z = (row[3] for row in rec.grasp["T_base_grasp"][:3])
        parts.append(f"grasp {rec.grasp['score']:.2f} at ({x:+.3f}, {y:+.3f}, {z:+.3f}) m, opening {1e3 * rec.grasp['opening_m']:.0f} mm")
    if rec.erroneous_touches is not None:
        parts.append(f"erroneous touches {rec.erroneous_touches['count']}")
    if "step" in rec.timings_ms:
        parts.append(f"[{rec.timings_ms['step'] / 1e3:.1f} s]")
    line = "  ".join(parts)
    return line if rec.outcome == "success" else f"{line}  -- {rec.cause}"


def run_demo(
    out_dir: str | PathLike[str] | None = None,
    n_objects: int = 5,
    seed: int = 0,
    detector_weights: str | PathLike[str] | None = None,
    grasp_weights: str | PathLike[str] | None = None,
    collision_aware: str = "on",
    echo: Callable[[str], None] = print,
    depth_rule: str = "corners",
    clearance: float = 0.005,
    backend: str | None = None,
    tta: bool = False,
) -> tuple[LoopResult, Path]:
    """Clear one simulated pile (module docstring); returns the loop's result and the contact sheet's path.

    ``collision_aware``, ``depth_rule``, ``clearance``, ``tta``: the pipeline's settings (:func:`pipeline_config`);
    ``backend``: where its networks run (:func:`~stackgrasp.pipeline.load_pipeline`; ``None``: the faster installed).

    Raises:
        MissingFileError / StackgraspError: missing or mismatched model files, a pile size
        the simulator cannot build, a run folder that already holds another run.
    """
    from stackgrasp.robot.sim import SimCell

    from stackgrasp.simulation.objects import CATALOGUE

    if isinstance(n_objects, bool) or not isinstance(n_objects, int) or not 1 <= n_objects <= len(CATALOGUE):
        raise StackgraspError(f"--objects: a pile of 1..{len(CATALOGUE)} objects (the simulator has {len(CATALOGUE)} instances), got {n_objects!r}")
    out = Path(out_dir) if out_dir is not None else Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    if (out / ROWS).exists():
        raise StackgraspError(f"{out}: already holds a run ({ROWS}); choose another --out")
    pcfg = pipeline_config(collision_aware, depth_rule, clearance, tta)
    det, grasp, notes = resolve_models(detector_weights, grasp_weights)
    for note in notes:
        echo(f"note: {note}")
    pipe = load_pipeline(det, grasp, pcfg, backend=backend)
    t0 = time.perf_counter()
    with SimCell.from_pile(n_objects, seed) as cell:
        echo(f"pile of {n_objects} objects (seed {seed}): {', '.join(s.name for s in cell.object_states())}")
        cfg = LoopConfig.for_cell(cell.config.motion, max_attempts=default_max_attempts(n_objects), save_overlays=True)
        info: dict[str, Any] = {"command": "demo", "seed": seed, "n_objects_requested": n_objects,
                                "models": {"detector": str(det), "grasp": str(grasp)}, "backend": pipe.backend, "notes": notes,
                                "pipeline": asdict(pipe.config)}
        res = run_cell(cell, pipe, cfg, run_dir=out, run_info=info, on_step=lambda r: echo(format_step(r)))
    overlays = [r.frame["overlay"] for r in res.rows if r.frame.get("overlay")]
    if not overlays:
        raise MissingFileError(f"{out}: the run saved no annotated frames")
    from stackgrasp.data.detection import read_rgb

    sheet = out / "contact_sheet.png"
    save_rgb(sheet, contact_sheet([read_rgb(out / p) for p in overlays], cols=4))
    s = res.summary
    echo(f"{s['placed']}/{s['n_objects']} objects in the bin in {s['attempts']} attempts "
         f"({s['stop_reason']}; {time.perf_counter() - t0:.0f} s); run folder {out}")
    return res, sheet
