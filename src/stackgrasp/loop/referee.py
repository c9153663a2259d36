"""The referee: the simulator's truth turned into an attempt's outcome, its cause and its erroneous touches.

The cell implements the data side (the :class:`Referee` protocol: object states, the labels of
the last capture, gripper contacts per phase); this module holds the rules, as pure functions
of hand-checkable inputs.

Target identity. The pipeline's target box is matched to the labelled objects of the frame it
was detected in (:func:`match_target`): the object whose visible box has the highest rotated
IoU with it, if that IoU reaches ``min_iou`` (ties: the first label). The *detection* is
correct (:func:`detection_correct`, Table 5's "top object detection") when that object is top
layer, of the detected class, and the IoU exceeds 0.5. Labels may leave ``top_layer`` unknown
(``None``: visible boxes only, which is all the identity of the target needs); the match then
has ``top_layer = None`` and the loop records no detection verdict for it.

Outcome of an executed attempt (:func:`judge_attempt`), first rule that applies:

1. ``success``: the target was newly placed in the bin.
2. ``wrong_object``: another object was held after the lift or newly placed in the bin.
3. ``slipped``: the gripper held something after closing (its own sensor) or the target was
   held after the lift, yet the target did not reach the bin (lost in the lift, dropped in
   transport).
4. ``knocked_out``: an object that was in the workspace left it without reaching the bin.
5. ``missed``: the gripper closed on nothing.

*Newly placed*: in the bin now, not in it before the attempt, and not placed by an earlier
attempt of the run (an object high on the bin's heap can read outside it, its centre above the
walls, and settle in later: it is placed once).

Objects placed and knocked out are listed whatever the outcome (a success may knock a
neighbour off the table). Outcomes of steps that execute nothing are set by the loop:
``nothing_detected`` / ``cleared`` (no top object: the loop stops; ``cleared`` when the referee
sees no object left in the workspace), ``no_grasp`` (no grasp on the target), ``blocked`` (the
pre-grasp pose could not be reached) and ``robot_error``.

Erroneous touches (the paper, section 4.4): gripper contact with a non-target object, or with
the target before the jaws close, while approaching and closing. From the contacts recorded per
phase: every object touched in ``approach`` or ``descend``, and every object but the target
touched in ``close``. The count of an attempt is the number of distinct objects so touched.
When the target is unknown (no labelled object matches the box), every contact counts.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from stackgrasp.geometry import rbox_iou

__all__ = [
    "ERRONEOUS_PHASES",
    "OUTCOMES",
    "Judgement",
    "ObjectStateLike",
    "Referee",
    "TargetMatch",
    "TruthLabelLike",
    "count_in_workspace",
    "detection_correct",
    "erroneous_touches",
    "judge_attempt",
    "match_target",
]

OUTCOMES = (
    "success",
    "wrong_object",
    "slipped",
    "knocked_out",
    "missed",
    "blocked",
    "no_grasp",
    "robot_error",
    "nothing_detected",
    "cleared",
)
"""Every outcome a step can have (the module docstring gives the rules)."""

ERRONEOUS_PHASES: dict[str, str] = {"approach": "any", "descend": "any", "close": "others"}
"""Phases whose contacts are erroneous: ``any`` object, or ``others`` than the target."""


class ObjectStateLike(Protocol):
    """What the referee reads of the cell's ``ObjectState``."""

    body: int
    name: str
    category: str
    in_workspace: bool
    in_bin: bool
    held: bool


class TruthLabelLike(Protocol):
    """What the referee reads of :class:`stackgrasp.simulation.labels.ObjectLabel` (or of the visible boxes
    :class:`stackgrasp.robot.sim.VisibleObject`, whose ``top_layer`` is ``None``)."""

    body: int
    name: str
    category: str
    top_layer: bool | None
    rbox: np.ndarray | None


@runtime_checkable
class Referee(Protocol):
    """The simulator's truth, as the simulated cell provides it (never used by the perception).

    ``frame_truth`` labels the objects in the last capture; ``touches`` gives the bodies the
    gripper touched per phase name since ``reset_touches``; ``set_phase`` names the phase the
    following physics steps belong to.

    Optional, used by the loop when present: ``frame_boxes()`` (labels of the last capture with
    the visible boxes only, ``top_layer`` ``None``: cheaper than ``frame_truth``) and
    ``settle()`` (let the world come to rest before an attempt is judged).
    """

    def object_states(self) -> Sequence[ObjectStateLike]: ...

    def frame_truth(self) -> Sequence[TruthLabelLike]: ...

    def reset_touches(self) -> None: ...

    def set_phase(self, name: str) -> None: ...

    def touches(self) -> Mapping[str, set[int]]: ...


@dataclass(frozen=True)
class TargetMatch:
    """The labelled object a target box was matched to (or the best candidate below the threshold).

    ``visible_ratio``: the label's share of the object in view (``top_layer`` is this at least the
    labels' threshold, 0.97); ``None`` when the label has none (visible boxes only).
    """

    body: int | None
    name: str | None
    category: str | None
    iou: float
    top_layer: bool | None
    visible_ratio: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {"body": self.body, "name": self.name, "category": self.category, "iou": self.iou, "top_layer": self.top_layer,
                "visible_ratio": self.visible_ratio}


def match_target(box: np.ndarray, truth: Sequence[TruthLabelLike], min_iou: float = 0.25) -> TargetMatch:
    """Match a target box ``(5,)`` (px) to the labels of its frame: the highest rotated IoU, first label on ties.

    Labels without a visible box (``rbox is None``) are skipped. Below ``min_iou`` the match
    has ``body = None`` (and keeps the best IoU found, 0 when there is no label).
    """
    labelled = [t for t in truth if t.rbox is not None]
    if not labelled:
        return TargetMatch(None, None, None, 0.0, False)
    ious = np.asarray(rbox_iou(np.asarray(box, np.float64)[None], np.stack([np.asarray(t.rbox, np.float64) for t in labelled])))[0]
    k = int(np.argmax(ious))
    best = float(ious[k])
    if best < min_iou:
        return TargetMatch(None, None, None, best, False)
    t = labelled[k]
    top = getattr(t, "top_layer", None)
    ratio = getattr(t, "visible_ratio", None)
    return TargetMatch(int(t.body), str(t.name), str(t.category), best, None if top is None else bool(top),
                       None if ratio is None else float(ratio))


def detection_correct(match: TargetMatch, class_name: str, iou_threshold: float = 0.5) -> bool:
    """Table 5's top-object detection: matched at IoU > ``iou_threshold`` to a top-layer object of class ``class_name``
    (an unknown ``top_layer`` is not one)."""
    return match.body is not None and match.top_layer is True and match.category == class_name and match.iou > iou_threshold


def count_in_workspace(states: Sequence[ObjectStateLike]) -> int:
    """Objects in the workspace and not in the bin."""
    return sum(1 for s in states if s.in_workspace and not s.in_bin)


def erroneous_touches(touches: Mapping[str, set[int] | Sequence[int]], target: int | None) -> dict[str, list[int]]:
    """Erroneous contacts per phase of :data:`ERRONEOUS_PHASES` (sorted body ids; module docstring)."""
    out: dict[str, list[int]] = {}
    for phase, rule in ERRONEOUS_PHASES.items():
        bodies = {int(b) for b in touches.get(phase, ())}
        if rule == "others" and target is not None:
            bodies.discard(int(target))
        out[phase] = sorted(bodies)
    return out


@dataclass(frozen=True)
class Judgement:
    """The referee's verdict on one executed attempt (bodies are PyBullet ids; ``names`` maps them)."""

    outcome: str
    cause: str
    placed: list[int] = field(default_factory=list)
    knocked_out: list[int] = field(default_factory=list)
    held_at_lift: list[int] = field(default_factory=list)
    names: dict[int, str] = field(default_factory=dict)


def _by_body(states: Sequence[ObjectStateLike]) -> dict[int, ObjectStateLike]:
    return {int(s.body): s for s in states}


def judge_attempt(
    target: int | None,
    before: Sequence[ObjectStateLike],
    lifted: Sequence[ObjectStateLike] | None,
    after: Sequence[ObjectStateLike],
    holding_after_close: bool,
    already_placed: Collection[int] = (),
) -> Judgement:
    """Outcome and cause of an executed attempt (module docstring, rules 1-5).

    Args:
        target: body of the target (:func:`match_target`), ``None`` when unknown.
        before: object states when the frame was captured.
        lifted: states right after the lift (``held`` flags), ``None`` if the lift was skipped.
        after: states once the gripper released over the bin and went back to observe.
        holding_after_close: whether the gripper held something after closing (its own sensing).
        already_placed: bodies placed by earlier attempts of the run: never placed again.
    """
    b0, b1 = _by_body(before), _by_body(after)
    names = {body: str(s.name) for body, s in {**b0, **b1}.items()}
    placed = sorted(b for b, s in b1.items() if s.in_bin and not (b in b0 and b0[b].in_bin) and b not in already_placed)
    knocked = sorted(b for b, s in b1.items() if b in b0 and b0[b].in_workspace and not s.in_workspace and not s.in_bin)
    held = sorted(int(s.body) for s in (lifted or ()) if s.held)
    others_held = [b for b in held if b != target]
    others_placed = [b for b in placed if b != target]

    def nm(bodies: list[int]) -> str:
        return ", ".join(names.get(b, str(b)) for b in bodies)

    tname = names.get(target, "the target") if target is not None else "the target (no object under its box)"
    if target is not None and target in placed:
        extra = f"; also placed {nm(others_placed)}" if others_placed else ""
        extra += f"; knocked out {nm(knocked)}" if knocked else ""
        outcome, cause = "success", f"{tname} placed in the bin{extra}"
    elif others_held or others_placed:
        wrong = others_held or others_placed
        outcome, cause = "wrong_object", f"lifted {nm(wrong)} instead of {tname}"
    elif target is not None and target in held:
        outcome, cause = "slipped", f"{tname} held after the lift but dropped before the bin"
    elif holding_after_close:
        outcome, cause = "slipped", f"the gripper closed on {tname} but lost it while lifting"
    elif knocked:
        outcome, cause = "knocked_out", f"{nm(knocked)} left the workspace without reaching the bin"
    else:
        outcome, cause = "missed", "the gripper closed on nothing"
    return Judgement(outcome, cause, placed, knocked, held, names)
