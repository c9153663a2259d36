"""The sequential pile-clearing loop (the paper's Algorithm 1), its referee, run logs and pictures.

* :mod:`~stackgrasp.loop.sequential`: :func:`run_loop` / :func:`run_cell`, :class:`LoopConfig`, :class:`LoopResult`.
* :mod:`~stackgrasp.loop.motion`: the pre-grasp / grasp / lift / place poses of a grasp.
* :mod:`~stackgrasp.loop.referee`: outcome, cause and erroneous touches from the simulator's truth.
* :mod:`~stackgrasp.loop.records`: :class:`AttemptRecord` (a row) and :func:`summarize` (a run's figures).
* :mod:`~stackgrasp.loop.runlog`: the run folder (``config.json``, ``attempts.jsonl``, frames,
  ``summary.json``) and :func:`rescore_run`.
* :mod:`~stackgrasp.loop.oracle`: perception that takes the simulator's truth for a stage.
* :mod:`~stackgrasp.loop.report`: annotated frames and the contact sheet.
* :mod:`~stackgrasp.loop.demo`: ``stackgrasp demo``.
"""

from stackgrasp.loop.motion import PickPoses, pick_poses
from stackgrasp.loop.records import AttemptRecord, summarize
from stackgrasp.loop.referee import OUTCOMES, Judgement, Referee, judge_attempt
from stackgrasp.loop.runlog import RunLog, read_attempts, rescore_run
from stackgrasp.loop.sequential import LoopConfig, LoopResult, Perception, run_cell, run_loop

__all__ = [
    "OUTCOMES",
    "AttemptRecord",
    "Judgement",
    "LoopConfig",
    "LoopResult",
    "Perception",
    "PickPoses",
    "Referee",
    "RunLog",
    "judge_attempt",
    "pick_poses",
    "read_attempts",
    "rescore_run",
    "run_cell",
    "run_loop",
    "summarize",
]
