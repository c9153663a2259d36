"""The run folder of a loop run, in the shape of VGN's clutter-removal logs (one row per attempt).

Layout::

    RUN/config.json        written at the start: the loop config, the cell, the models, n_objects
    RUN/attempts.jsonl     one AttemptRecord per line, appended and flushed (fsync) per step
    RUN/frames/NNN_rgb.png, NNN_depth.png (16-bit, millimetres), NNN_overlay.png (optional)
    RUN/summary.json       written at the end (the same figures rescore_run computes from the rows)

The rows file is append-only, so a run killed mid-way keeps every finished step and can be
re-scored (:func:`rescore_run`) without simulating anything; a last line cut off by the kill
is skipped.
"""

from __future__ import annotations

import json
import os
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from stackgrasp.data.formats import write_depth_png
from stackgrasp.errors import FormatError, MissingFileError, StackgraspError
from stackgrasp.loop.records import AttemptRecord, summarize
from stackgrasp.utils.io import read_json, write_json_atomic
from stackgrasp.visualize import save_rgb

__all__ = ["RunLog", "read_attempts", "read_run_config", "rescore_run"]

ROWS = "attempts.jsonl"
CONFIG = "config.json"
SUMMARY = "summary.json"


class RunLog:
    """Writes one run folder. ``overwrite``: start afresh in a folder that already holds a run."""

    def __init__(self, run_dir: str | PathLike[str], overwrite: bool = False) -> None:
        self.dir = Path(run_dir)
        if (self.dir / ROWS).exists():
            if not overwrite:
                raise StackgraspError(f"{self.dir}: already holds a run ({ROWS}); choose another folder")
            for name in (ROWS, SUMMARY, CONFIG):
                (self.dir / name).unlink(missing_ok=True)
        (self.dir / "frames").mkdir(parents=True, exist_ok=True)

    def write_config(self, config: dict[str, Any]) -> None:
        write_json_atomic(self.dir / CONFIG, config)

    def save_frame(self, index: int, rgb: np.ndarray, depth: np.ndarray) -> dict[str, str]:
        """Write a capture's colour (PNG) and depth (16-bit PNG, mm); returns their folder-relative paths."""
        rgb_rel, depth_rel = f"frames/{index:03d}_rgb.png", f"frames/{index:03d}_depth.png"
        save_rgb(self.dir / rgb_rel, rgb)
        write_depth_png(self.dir / depth_rel, np.clip(np.nan_to_num(depth, nan=0.0), 0.0, 65.535))
        return {"rgb": rgb_rel, "depth": depth_rel}

    def save_image(self, rel: str, image: np.ndarray) -> str:
        save_rgb(self.dir / rel, image)
        return rel

    def append(self, record: AttemptRecord) -> None:
        """Append one row and push it to disk before returning."""
        with open(self.dir / ROWS, "a", encoding="utf-8", newline="\n") as f:
            f.write(json.dumps(record.to_json(), allow_nan=True) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def write_summary(self, summary: dict[str, Any]) -> None:
        write_json_atomic(self.dir / SUMMARY, summary)


def read_attempts(run_dir: str | PathLike[str]) -> list[AttemptRecord]:
    """The rows of a run folder; a last line cut off by a kill is skipped, a bad line elsewhere is an error."""
    path = Path(run_dir) / ROWS
    if not path.is_file():
        raise MissingFileError(f"{path}: not found (a loop run folder holds attempts.jsonl)")
    lines = path.read_text(encoding="utf-8").splitlines()
    rows: list[AttemptRecord] = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(AttemptRecord.from_json(json.loads(line)))
        except (json.JSONDecodeError, TypeError) as err:
            if i == len(lines) - 1:
                break  # the row being written when the run was killed
            raise FormatError(path, f"line {i + 1} is not an attempt row ({err})") from None
    return rows


def read_run_config(run_dir: str | PathLike[str]) -> dict[str, Any]:
    return read_json(Path(run_dir) / CONFIG, "the config.json of a loop run folder")


def rescore_run(run_dir: str | PathLike[str]) -> dict[str, Any]:
    """The summary of a run folder computed from ``config.json`` and its rows only (no simulation)."""
    cfg = read_run_config(run_dir)
    return summarize(read_attempts(run_dir), cfg.get("n_objects"), bool(cfg.get("refereed")))
