"""Reading one frame's side files for ``predict scene``: depth, intrinsics, camera pose.

* Depth: a 16-bit PNG in millimetres (RealSense convention, 0 = missing) or a float32 TIFF in
  metres (0 / NaN = missing); returned as ``(H, W)`` float32 metres.
* Intrinsics: JSON with ``fx, fy, cx, cy`` in pixels (``width``/``height`` optional and, when
  present, checked against the image); the object may also sit under ``"intrinsics"`` or
  ``"camera": {"intrinsics": ...}`` (a simulated dataset's ``dataset.json`` or scene record).
* Pose: ``T_base_cam`` as a 4x4 text matrix (``numpy.loadtxt``), checked to be rigid.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from stackgrasp.errors import FormatError, MissingFileError
from stackgrasp.pipeline.frames import check_rigid
from stackgrasp.simulation.camera import CameraIntrinsics

__all__ = ["Frame", "intrinsics_from_dict", "read_depth_image", "read_frame", "read_intrinsics", "read_pose"]


def _require_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise MissingFileError(f"{path}: no such {what} file")


def read_depth_image(path: str | PathLike[str]) -> np.ndarray:
    """``(H, W)`` float32 metres from a 16-bit millimetre PNG or a float TIFF (module docstring)."""
    from stackgrasp.data.formats import read_cornell_depth, read_depth_png

    p = Path(path)
    _require_file(p, "depth")
    suffix = p.suffix.lower()
    if suffix == ".png":
        return read_depth_png(p)
    if suffix in (".tif", ".tiff"):
        return read_cornell_depth(p)
    raise FormatError(p, "depth must be a 16-bit PNG in millimetres (.png) or a float32 TIFF in metres (.tif/.tiff)")


def intrinsics_from_dict(d: Any, image_hw: tuple[int, int], source: str = "intrinsics") -> CameraIntrinsics:
    """:class:`CameraIntrinsics` of an ``image_hw`` image from a dict with ``fx, fy, cx, cy``."""
    if isinstance(d, dict) and "fx" not in d:
        if isinstance(d.get("intrinsics"), dict):
            d = d["intrinsics"]
        elif isinstance(d.get("camera"), dict) and isinstance(d["camera"].get("intrinsics"), dict):
            d = d["camera"]["intrinsics"]
    if not isinstance(d, dict):
        raise FormatError(source, "expected a JSON object with fx, fy, cx, cy (pixels)")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in d]
    if missing:
        raise FormatError(source, f"missing {', '.join(missing)} (expected fx, fy, cx, cy in pixels)")
    vals = {}
    for k in ("fx", "fy", "cx", "cy"):
        try:
            vals[k] = float(d[k])
        except (TypeError, ValueError):
            raise FormatError(source, f"{k} must be a number, got {d[k]!r}") from None
        if not math.isfinite(vals[k]):
            raise FormatError(source, f"{k} must be finite, got {d[k]!r}")
    if not (vals["fx"] > 0 and vals["fy"] > 0):
        raise FormatError(source, f"fx and fy must be positive, got fx={vals['fx']}, fy={vals['fy']}")
    h, w = image_hw
    for key, actual in (("width", w), ("height", h)):
        if key in d and d[key] is not None and d[key] != actual:
            raise FormatError(source, f"{key} {d[key]!r} differs from the image's {actual} px")
    return CameraIntrinsics(int(w), int(h), vals["fx"], vals["fy"], vals["cx"], vals["cy"])


def read_intrinsics(path: str | PathLike[str], image_hw: tuple[int, int]) -> CameraIntrinsics:
    """Intrinsics JSON (module docstring) for an image of ``image_hw`` ``(H, W)``."""
    p = Path(path)
    _require_file(p, "intrinsics")
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        raise FormatError(p, f"not valid JSON ({err})") from None
    return intrinsics_from_dict(d, image_hw, str(p))


def read_pose(path: str | PathLike[str] | None, tol: float = 1e-4) -> np.ndarray:
    """``T_base_cam`` ``(4, 4)`` from a text file (``None``: identity), checked by :func:`check_rigid`."""
    if path is None:
        return np.eye(4)
    p = Path(path)
    _require_file(p, "pose")
    try:
        T = np.loadtxt(p, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise FormatError(p, f"expected a 4x4 matrix of numbers ({err})") from None
    return check_rigid(T, str(p), tol)


@dataclass(frozen=True)
class Frame:
    """One frame from files: ``rgb`` ``(H, W, 3)`` uint8, ``depth`` ``(H, W)`` float32 metres,
    ``intrinsics``, ``T_base_cam`` ``(4, 4)``."""

    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: CameraIntrinsics
    T_base_cam: np.ndarray


def read_frame(rgb_path: str | PathLike[str], depth_path: str | PathLike[str], intrinsics_path: str | PathLike[str],
               pose_path: str | PathLike[str] | None = None) -> Frame:
    """Read and cross-check one frame's files; each error is one line naming the file."""
    from stackgrasp.data.detection import read_rgb

    rgb = read_rgb(rgb_path)
    depth = read_depth_image(depth_path)
    if depth.shape != rgb.shape[:2]:
        raise FormatError(depth_path, f"depth is {depth.shape[1]}x{depth.shape[0]} px but the image "
                          f"{Path(rgb_path).name} is {rgb.shape[1]}x{rgb.shape[0]} (they must be aligned)")
    intr = read_intrinsics(intrinsics_path, rgb.shape[:2])
    return Frame(rgb, depth, intr, read_pose(pose_path))
