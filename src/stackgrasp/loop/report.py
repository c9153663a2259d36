"""Pictures of a loop run: an annotated frame per step and a contact sheet of all steps.

:func:`annotate_step` draws a row's detections (thin, class colours; the top object thick and
yellow, as :func:`stackgrasp.models.detection.inference.draw_detections` does), the executed
grasp (:func:`stackgrasp.visualize.draw_grasps`: jaws red, opening blue) and a caption bar
``#step outcome: target (score)``, all from the row's JSON, so any run folder can be redrawn.
:func:`contact_sheet` tiles images row by row (left to right, top to bottom) into one grid.
"""

from __future__ import annotations

from collections.abc import Sequence
from os import PathLike
from pathlib import Path

import cv2
import numpy as np

from stackgrasp.loop.records import AttemptRecord
from stackgrasp.loop.runlog import read_attempts
from stackgrasp.models.detection.inference import draw_detections
from stackgrasp.visualize import draw_grasps

__all__ = ["annotate_step", "contact_sheet", "caption", "redraw_run"]

_OUTCOME_COLOURS = {"success": (40, 200, 60), "cleared": (40, 200, 60)}
_FAIL = (230, 50, 40)


def caption(rec: AttemptRecord) -> str:
    """``#3 success: pen (0.93)``: the step, its outcome and the target."""
    t = rec.target
    what = f": {t['name']} ({t['score']:.2f})" if t else ""
    return f"#{rec.index} {rec.outcome}{what}"


def _banner(image: np.ndarray, text: str, colour: tuple[int, int, int]) -> np.ndarray:
    scale = max(1, round(image.shape[1] / 416))
    bar = np.full((18 * scale, image.shape[1], 3), 30, np.uint8)
    cv2.putText(bar, text, (4 * scale, 13 * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale, colour, scale, cv2.LINE_AA)
    return np.concatenate([bar, image], axis=0)


def annotate_step(rgb: np.ndarray, rec: AttemptRecord) -> np.ndarray:
    """The capture of step ``rec`` ``(H, W, 3)`` uint8 with its detections, grasp and caption ``(H + bar, W, 3)``."""
    det = rec.detections or {}
    out = np.ascontiguousarray(rgb)
    if det.get("boxes"):
        names = list(det.get("classes") or [])
        classes = sorted(set(names))  # one colour per class name
        labels = np.asarray([classes.index(n) for n in names], np.int64)
        out = draw_detections(out, {"boxes": np.asarray(det["boxes"], np.float64), "scores": np.asarray(det["scores"]), "labels": labels}, classes)
    if rec.grasp is not None:
        out = draw_grasps(out, np.asarray([rec.grasp["rect_px"]], np.float64), np.asarray([rec.grasp["score"]]), top_k=1)
    return _banner(out, caption(rec), _OUTCOME_COLOURS.get(rec.outcome, _FAIL))


def contact_sheet(images: Sequence[np.ndarray], cols: int = 4, tile_width: int = 320, gap: int = 4) -> np.ndarray:
    """Tile RGB images (any sizes; each scaled to ``tile_width``, aspect kept) into a grid of ``cols`` columns."""
    if not images:
        raise ValueError("contact_sheet: no images")
    tiles = [cv2.resize(im, (tile_width, max(1, round(im.shape[0] * tile_width / im.shape[1]))), interpolation=cv2.INTER_AREA) for im in images]
    cols = max(1, min(cols, len(tiles)))
    rows = -(-len(tiles) // cols)
    th = max(t.shape[0] for t in tiles)
    sheet = np.full((rows * th + (rows + 1) * gap, cols * tile_width + (cols + 1) * gap, 3), 255, np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        y, x = gap + r * (th + gap), gap + c * (tile_width + gap)
        sheet[y : y + t.shape[0], x : x + tile_width] = t
    return sheet


def redraw_run(run_dir: str | PathLike[str]) -> list[np.ndarray]:
    """Annotated frames of every step of a run folder that saved its captures."""
    from stackgrasp.data.detection import read_rgb

    root = Path(run_dir)
    return [annotate_step(read_rgb(root / r.frame["rgb"]), r) for r in read_attempts(root) if r.frame.get("rgb")]
