"""Readers and writers for the file formats users already have (DESIGN.md section 3).

Everything returned follows the package conventions (DESIGN.md section 2): pixels with x right
and y down, angles in **degrees counter-clockwise as seen on screen**, grasps
``(cx, cy, w, h, theta)`` with ``theta`` in ``[0, 180)`` the closing direction and ``w`` the
opening along it, object boxes with ``w >= h`` and ``theta`` the long side in ``[0, 180)``.

Formats:

* Cornell grasping: ``pcdNNNNcpos.txt`` / ``cneg.txt`` (4 lines ``x y`` per rectangle, ``NaN``
  corners mark invalid rectangles), ``pcdNNNNr.png`` colour images, ``pcdNNNNd.tiff`` depth.
* Jacquard grasps: ``x;y;theta;w;h`` per line (Jacquard's ``theta`` has the opposite sign).
* DOTA v1 oriented-box labels: optional ``imagesource:`` / ``gsd:`` header lines, then
  ``x1 y1 x2 y2 x3 y3 x4 y4 class difficult`` (here ``difficult=1`` means occluded).
* DOTA task-1 results: ``Task1_<class>.txt`` with ``image_id score x1 y1 ... x4 y4``.
* Grasp predictions (ours): one ``<image_id>.txt`` per image, ``cx cy w h theta score``.
* Depth PNG: 16-bit, millimetres (RealSense convention), read as float32 metres.

Readers never guess: a malformed file raises :class:`~stackgrasp.errors.FormatError` naming
the file, the 1-based line and what was expected. A missing file raises
:class:`MissingDataFileError`, which is both a ``FormatError`` and a ``FileNotFoundError``.
Readers tolerate blank lines, leading/trailing spaces and tabs, CRLF line ends and a UTF-8
byte-order mark. Writers are atomic (temporary file in the same folder + ``os.replace``), write
numbers with ``repr`` precision (exact round trip) and raise ``ValueError`` on bad arguments.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np

from stackgrasp.errors import FormatError, MissingFileError
from stackgrasp.utils.io import write_bytes_atomic, write_text_atomic
from stackgrasp.geometry import corners_to_rbox, normalize_grasp, normalize_obox, rbox_to_corners

__all__ = [
    "CornellRects",
    "CornellSample",
    "DotaDetections",
    "DotaLabels",
    "MissingDataFileError",
    "find_cornell_samples",
    "read_cornell_depth",
    "read_cornell_image",
    "read_cornell_rects",
    "read_depth_png",
    "read_dota_label_dir",
    "read_dota_labels",
    "read_dota_task1",
    "read_dota_task1_dir",
    "read_grasp_prediction_dir",
    "read_grasp_predictions",
    "read_jacquard_grasps",
    "write_cornell_rects",
    "write_depth_png",
    "write_dota_labels",
    "write_dota_task1",
    "write_dota_task1_dir",
    "write_grasp_predictions",
    "write_jacquard_grasps",
]

logger = logging.getLogger(__name__)

PathLike = Union[str, "os.PathLike[str]"]


class MissingDataFileError(FormatError, MissingFileError):
    """A data file or folder does not exist (a :class:`FormatError` and a ``FileNotFoundError``)."""


# --------------------------------------------------------------------------------------
# text input


_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_NAN = re.compile(r"[+-]?nan", re.IGNORECASE)
_NONFINITE = re.compile(r"[+-]?(?:inf|infinity|nan)", re.IGNORECASE)


def _show(text: str, limit: int = 60) -> str:
    """A line quoted for an error message, shortened."""
    return repr(text if len(text) <= limit else text[: limit - 3] + "...")


def _read_bytes(path: PathLike, kind: str) -> bytes:
    p = Path(path)
    try:
        return p.read_bytes()
    except FileNotFoundError:
        raise MissingDataFileError(p, f"no such file (expected {kind})") from None
    except IsADirectoryError:
        raise FormatError(p, f"is a directory, expected {kind}") from None
    except OSError as e:
        raise FormatError(p, f"cannot read ({e.strerror or e}), expected {kind}") from None


def _read_lines(path: PathLike, kind: str) -> list[tuple[int, str]]:
    """Non-blank lines of a text file as ``(1-based line number, stripped text)``."""
    data = _read_bytes(path, kind)
    nul = data.find(b"\0")
    if nul >= 0:
        line = data.count(b"\n", 0, nul) + 1
        raise FormatError(path, f"binary data (NUL byte), expected {kind} as text", line)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise FormatError(
            path, f"not UTF-8 text (byte 0x{data[e.start]:02x}), expected {kind} as text", line
        ) from None
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    out = []
    for number, raw in enumerate(text.split("\n"), start=1):
        stripped = raw.strip()
        if stripped:
            out.append((number, stripped))
    return out


def _number(token: str, path: PathLike, line: int, what: str, allow_nan: bool = False) -> float:
    """One decimal number; infinities (and NaN unless allowed) are errors."""
    if _NUMBER.fullmatch(token):
        value = float(token)
        if math.isinf(value):
            raise FormatError(path, f"{what}: {token!r} is too large (overflows to infinity)", line)
        return value
    if allow_nan and _NAN.fullmatch(token):
        return math.nan
    if _NONFINITE.fullmatch(token):
        raise FormatError(path, f"{what} must be a finite number, got {token!r}", line)
    raise FormatError(path, f"{what} must be a number, got {token!r}", line)


def _is_number_like(token: str) -> bool:
    return bool(_NUMBER.fullmatch(token) or _NONFINITE.fullmatch(token))


def _require_dir(path: PathLike, kind: str) -> Path:
    p = Path(path)
    if not p.exists():
        raise MissingDataFileError(p, f"no such directory (expected {kind})")
    if not p.is_dir():
        raise FormatError(p, f"is not a directory (expected {kind})")
    return p


def _visible_files(directory: Path, pattern: str) -> list[Path]:
    """Files matching ``pattern`` directly in ``directory``, hidden ones left out, sorted."""
    return sorted(p for p in directory.glob(pattern) if p.is_file() and not p.name.startswith("."))


# --------------------------------------------------------------------------------------
# output


def _as_array(x: Any, name: str) -> np.ndarray:
    """float64 NumPy copy of an array-like or a (CPU or GPU, grad or not) torch tensor."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    try:
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__} ({e})") from None
    return arr


def _require_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name}: non-finite value at index {tuple(int(i) for i in bad)}")


def _boxes_to_corners(x: Any, name: str, kind: str) -> np.ndarray:
    """(N, 5) rotated boxes or (N, 4, 2) corners -> finite (N, 4, 2) float64 corners."""
    arr = _as_array(x, name)
    if arr.size == 0 and arr.ndim <= 1:
        return np.zeros((0, 4, 2))
    if arr.ndim == 2 and arr.shape[1] == 5:
        _require_finite(arr, name)
        corners = np.asarray(rbox_to_corners(arr), dtype=np.float64)
    elif arr.ndim == 3 and arr.shape[1:] == (4, 2):
        corners = arr
    else:
        raise ValueError(f"{name}: expected (N, 5) {kind} or (N, 4, 2) corners, got shape {arr.shape}")
    _require_finite(corners, name)
    return corners


def _fmt(value: float) -> str:
    """Shortest text that reads back as exactly the same float64."""
    return repr(float(value))


def _check_name(name: Any, what: str, numeric_ok: bool = False) -> str:
    """A single whitespace-free token (class name or image id) for a text line."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"{what} must be a non-empty string, got {name!r}")
    if any(ch.isspace() for ch in name):
        raise ValueError(f"{what} must not contain whitespace, got {name!r}")
    if not numeric_ok and _is_number_like(name):
        raise ValueError(f"{what} must not be a number, got {name!r}")
    return name


# --------------------------------------------------------------------------------------
# Cornell


@dataclass
class CornellRects:
    """Grasp rectangles of one Cornell ``cpos``/``cneg`` file.

    ``rects``: (N, 5) float64 grasps ``(cx, cy, w, h, theta)``, pixels and degrees, the edge
    ``p0 -> p1`` taken as the closing direction. ``corners``: (N, 4, 2) float64, as in the file.
    ``skipped``: rectangles dropped because a corner was NaN. ``path``: the file.
    """

    rects: np.ndarray
    corners: np.ndarray
    skipped: int
    path: str

    def __len__(self) -> int:
        return int(self.rects.shape[0])


def read_cornell_rects(path: PathLike) -> CornellRects:
    """Read a Cornell ``pcdNNNNcpos.txt`` / ``cneg.txt`` file: 4 lines ``x y`` per rectangle.

    Rectangles with any NaN corner are skipped, counted in ``skipped`` and logged (INFO).
    An empty file holds 0 rectangles. Rectangle -> grasp by :func:`corners_to_rbox`.
    """
    lines = _read_lines(path, "a Cornell rectangle file (4 lines 'x y' per rectangle)")
    points = np.empty((len(lines), 2), dtype=np.float64)
    for k, (line, text) in enumerate(lines):
        tokens = text.split()
        if len(tokens) != 2:
            raise FormatError(
                path, f"expected two numbers 'x y' (a rectangle corner), got {len(tokens)} fields: {_show(text)}", line
            )
        points[k, 0] = _number(tokens[0], path, line, "corner x", allow_nan=True)
        points[k, 1] = _number(tokens[1], path, line, "corner y", allow_nan=True)
    extra = len(lines) % 4
    if extra:
        first, last = lines[len(lines) - extra][0], lines[-1][0]
        span = f"line {first}" if first == last else f"lines {first}-{last}"
        raise FormatError(
            path,
            f"incomplete rectangle: {len(lines)} corner lines is not a multiple of 4; "
            f"the last rectangle ({span}) has {extra} of its 4 corners",
            first,
        )
    corners = points.reshape(-1, 4, 2)
    invalid = np.isnan(corners).any(axis=(1, 2))
    skipped = int(invalid.sum())
    if skipped:
        starts = [lines[4 * i][0] for i in np.flatnonzero(invalid)]
        logger.info(
            "%s: skipped %d rectangle(s) with NaN corners (starting at line %s)",
            path, skipped, ", ".join(map(str, starts)),
        )
    corners = np.ascontiguousarray(corners[~invalid])
    if len(corners):
        rects = np.asarray(normalize_grasp(corners_to_rbox(corners)), dtype=np.float64)
    else:
        rects = np.zeros((0, 5), dtype=np.float64)
    return CornellRects(rects=rects, corners=corners, skipped=skipped, path=str(path))


def write_cornell_rects(path: PathLike, rects_or_corners: Any) -> None:
    """Write (N, 5) grasps or (N, 4, 2) corners as a Cornell rectangle file (atomic).

    Grasps are turned into corners with :func:`rbox_to_corners`, so ``p0 -> p1`` is the
    closing direction; reading the file back gives the grasps with ``theta`` mod 180.
    """
    corners = _boxes_to_corners(rects_or_corners, "rects_or_corners", "grasps")
    text = "".join(f"{_fmt(x)} {_fmt(y)}\n" for x, y in corners.reshape(-1, 2))
    write_text_atomic(path, text)


def _decode_image(path: PathLike, kind: str) -> np.ndarray:
    import cv2  # imported here: only image readers need OpenCV

    data = _read_bytes(path, kind)
    image = None
    if data:
        try:
            image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error:
            image = None
    if image is None:
        raise FormatError(path, f"not a readable image (expected {kind})")
    return image


def read_cornell_image(path: PathLike) -> np.ndarray:
    """Colour image ``pcdNNNNr.png`` -> (H, W, 3) uint8 in **RGB** order.

    An alpha channel is dropped. Note the ``cornell-rgd-224`` files hold R, G, depth in their
    three channels: channel 2 of the result is then the depth channel.
    """
    image = _decode_image(path, "an 8-bit colour image")
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
        raise FormatError(
            path, f"expected an 8-bit 3-channel colour image, got shape {image.shape} dtype {image.dtype}"
        )
    return np.ascontiguousarray(image[..., 2::-1])  # OpenCV's BGR(A) -> RGB


def read_cornell_depth(path: PathLike) -> np.ndarray:
    """Depth image ``pcdNNNNd.tiff`` (floating point, one channel) -> (H, W) float32, as stored.

    The GG-CNN / GR-ConvNet tools store metres; 0 or NaN are missing readings.
    """
    image = _decode_image(path, "a one-channel floating-point depth TIFF")
    if image.ndim != 2 or not np.issubdtype(image.dtype, np.floating):
        hint = " (integer depth is usually millimetres: use read_depth_png)" if image.dtype.kind in "ui" else ""
        raise FormatError(
            path,
            f"expected a one-channel floating-point depth image, got shape {image.shape} dtype {image.dtype}{hint}",
        )
    return np.ascontiguousarray(image, dtype=np.float32)


def read_depth_png(path: PathLike, scale: float = 0.001) -> np.ndarray:
    """16-bit depth PNG (millimetres, RealSense convention) -> (H, W) float32 metres; 0 = missing."""
    image = _decode_image(path, "a 16-bit one-channel depth PNG in millimetres")
    if image.ndim != 2 or image.dtype != np.uint16:
        raise FormatError(
            path, f"expected a 16-bit one-channel depth image, got shape {image.shape} dtype {image.dtype}"
        )
    return image.astype(np.float32) * np.float32(scale)


def write_depth_png(path: PathLike, depth: Any, scale: float = 0.001) -> None:
    """Write (H, W) depth in metres as a 16-bit PNG of ``depth / scale`` (mm); NaN -> 0. Atomic."""
    import cv2

    d = _as_array(depth, "depth")
    if d.ndim != 2:
        raise ValueError(f"depth: expected shape (H, W), got {d.shape}")
    d = np.where(np.isnan(d), 0.0, d)
    if np.any(np.isinf(d)) or np.any(d < 0):
        raise ValueError("depth: values must be finite and >= 0 (NaN is written as 0, missing)")
    units = np.rint(d / scale)
    if units.size and units.max() > np.iinfo(np.uint16).max:
        raise ValueError(f"depth: {d.max():.3f} m does not fit a 16-bit PNG at scale {scale} m")
    ok, buf = cv2.imencode(".png", units.astype(np.uint16))
    if not ok:
        raise ValueError("depth: OpenCV could not encode the PNG")
    write_bytes_atomic(path, buf.tobytes())


@dataclass
class CornellSample:
    """Files of one Cornell view: ``id`` like ``'pcd0100'``; missing optional files are None."""

    id: str
    image: Path | None
    depth: Path | None
    cpos: Path
    cneg: Path | None


def find_cornell_samples(root: PathLike) -> list[CornellSample]:
    """All ``<id>cpos.txt`` files under ``root`` (recursive, e.g. folders ``01``..``10``), sorted by id.

    Beside each: ``<id>r.png`` (image), ``<id>d.tiff`` or ``.tif`` (depth), ``<id>cneg.txt``.
    Hidden files are ignored. A missing folder, no cpos file or an id found twice is an error.
    """
    base = _require_dir(root, "a Cornell dataset folder with pcdNNNNcpos.txt files")
    found: dict[str, CornellSample] = {}
    for cpos in sorted(base.rglob("*cpos.txt")):
        if cpos.name.startswith(".") or not cpos.is_file():
            continue
        sample_id = cpos.name[: -len("cpos.txt")]
        if not sample_id:
            continue
        if sample_id in found:
            raise FormatError(cpos, f"sample id {sample_id!r} also found at {found[sample_id].cpos}")
        folder = cpos.parent

        def beside(*names: str, _folder: Path = folder) -> Path | None:
            for name in names:
                candidate = _folder / name
                if candidate.is_file():
                    return candidate
            return None

        found[sample_id] = CornellSample(
            id=sample_id,
            image=beside(f"{sample_id}r.png"),
            depth=beside(f"{sample_id}d.tiff", f"{sample_id}d.tif"),
            cpos=cpos,
            cneg=beside(f"{sample_id}cneg.txt"),
        )
    if not found:
        raise FormatError(base, "no Cornell grasp files (*cpos.txt) found in this folder or below")
    return [found[k] for k in sorted(found)]


# --------------------------------------------------------------------------------------
# Jacquard


_JACQUARD_FIELDS = ("x", "y", "theta", "opening w", "jaw size h")


def read_jacquard_grasps(path: PathLike) -> np.ndarray:
    """Read a Jacquard grasp file (``x;y;theta;w;h`` per line) -> (N, 5) float64 grasps, file order.

    Jacquard's ``w`` is the opening (along ``theta``), ``h`` the jaw size; ``x``, ``y`` are the
    column and row in pixels. Jacquard's ``theta`` (degrees) is a plain math angle measured in
    the y-down image, i.e. **clockwise on screen**, so ours is ``-theta`` (taken into
    ``[0, 180)``). Evidence: the GG-CNN reference tools (dougsm/ggcnn,
    ``utils/dataset_processing/grasp.py``) load Jacquard with ``angle = -theta`` into their
    ``Grasp``, whose angle is counter-clockwise on screen (``atan2(-dy, dx)`` with y down),
    and write Jacquard with ``-angle``; GR-ConvNet and its forks do the same.
    """
    lines = _read_lines(path, "a Jacquard grasp file ('x;y;theta;w;h' per line)")
    out = np.empty((len(lines), 5), dtype=np.float64)
    for k, (line, text) in enumerate(lines):
        tokens = [t.strip() for t in text.split(";")]
        if len(tokens) != 5:
            raise FormatError(
                path, f"expected 5 fields 'x;y;theta;w;h' separated by ';', got {len(tokens)}: {_show(text)}", line
            )
        x, y, theta, w, h = (_number(t, path, line, name) for t, name in zip(tokens, _JACQUARD_FIELDS))
        if w < 0 or h < 0:
            raise FormatError(path, f"opening w and jaw size h must be >= 0, got w={w!r} h={h!r}", line)
        out[k] = (x, y, w, h, -theta)
    return np.asarray(normalize_grasp(out), dtype=np.float64) if len(out) else np.zeros((0, 5))


def write_jacquard_grasps(path: PathLike, grasps: Any) -> None:
    """Write (N, 5) grasps ``(cx, cy, w, h, theta)`` as a Jacquard file (atomic).

    The Jacquard angle written is ``-theta`` taken into ``[-90, 90)``.
    """
    g = _as_array(grasps, "grasps")
    if g.size == 0 and g.ndim <= 1:
        g = np.zeros((0, 5))
    if g.ndim != 2 or g.shape[1] != 5:
        raise ValueError(f"grasps: expected shape (N, 5), got {g.shape}")
    _require_finite(g, "grasps")
    if np.any(g[:, 2:4] < 0):
        raise ValueError("grasps: w and h must be >= 0")
    jtheta = np.mod(-g[:, 4] + 90.0, 180.0) - 90.0
    text = "".join(
        f"{_fmt(cx)};{_fmt(cy)};{_fmt(t)};{_fmt(w)};{_fmt(h)}\n" for (cx, cy, w, h, _), t in zip(g, jtheta)
    )
    write_text_atomic(path, text)


# --------------------------------------------------------------------------------------
# DOTA v1 labels


_HEADER_LINE = re.compile(r"([A-Za-z][\w-]*)\s*:(.*)")
_DOTA_OBJECT = "'x1 y1 x2 y2 x3 y3 x4 y4 class difficult'"
_DOTA_COORDS = ("x1", "y1", "x2", "y2", "x3", "y3", "x4", "y4")


@dataclass
class DotaLabels:
    """Objects of one DOTA v1 label file.

    ``corners``: (N, 4, 2) float64 pixels as in the file; ``rboxes``: (N, 5) object boxes
    ``normalize_obox(corners_to_rbox(corners))`` (``w >= h``, ``theta`` in ``[0, 180)`` degrees);
    ``classes``: N names; ``difficult``: (N,) bool (here: occluded, not top layer);
    ``header``: e.g. ``{'imagesource': ..., 'gsd': ...}``; ``path``: the file (None if built).
    """

    corners: np.ndarray
    rboxes: np.ndarray
    classes: list[str]
    difficult: np.ndarray
    header: dict[str, str]
    path: str | None = None

    def __len__(self) -> int:
        return int(self.corners.shape[0])


def _corners_to_oboxes(corners: np.ndarray) -> np.ndarray:
    if len(corners) == 0:
        return np.zeros((0, 5), dtype=np.float64)
    return np.asarray(normalize_obox(corners_to_rbox(corners)), dtype=np.float64)


def read_dota_labels(path: PathLike) -> DotaLabels:
    """Read a DOTA v1 label file.

    Optional ``key:value`` header lines (``imagesource:``, ``gsd:``) come first; then one object
    per line, ``x1 y1 x2 y2 x3 y3 x4 y4 class [difficult]`` with ``difficult`` 0 or 1
    (missing = 0). Class names must not be numbers (so a missing name is caught).
    """
    lines = _read_lines(path, f"a DOTA label file ({_DOTA_OBJECT} per line)")
    header: dict[str, str] = {}
    corners, classes, difficult = [], [], []
    for line, text in lines:
        match = _HEADER_LINE.fullmatch(text)
        if match and not classes:
            key = match.group(1)
            if key in header:
                raise FormatError(path, f"header key {key!r} given twice", line)
            header[key] = match.group(2).strip()
            continue
        tokens = text.split()
        if len(tokens) not in (9, 10):
            if match:
                problem = "a header line after the objects (header lines must come first)"
            elif len(tokens) == 8 and all(_is_number_like(t) for t in tokens):
                problem = "8 coordinates but no class name"
            else:
                problem = f"{len(tokens)} fields"
            raise FormatError(path, f"expected {_DOTA_OBJECT} (difficult optional), got {problem}: {_show(text)}", line)
        coords = [_number(t, path, line, name) for t, name in zip(tokens[:8], _DOTA_COORDS)]
        name = tokens[8]
        if _is_number_like(name):
            raise FormatError(
                path, f"expected a class name after the 8 coordinates, got the number {name!r} (class name missing?)", line
            )
        flag = tokens[9] if len(tokens) == 10 else "0"
        if flag not in ("0", "1"):
            raise FormatError(path, f"difficult must be 0 or 1, got {flag!r}", line)
        corners.append(coords)
        classes.append(name)
        difficult.append(flag == "1")
    corner_arr = np.array(corners, dtype=np.float64).reshape(-1, 4, 2)
    return DotaLabels(
        corners=corner_arr,
        rboxes=_corners_to_oboxes(corner_arr),
        classes=classes,
        difficult=np.array(difficult, dtype=bool).reshape(-1),
        header=header,
        path=str(path),
    )


def write_dota_labels(
    path: PathLike,
    corners_or_rboxes: Any,
    classes: Sequence[str],
    difficult: Any = None,
    header: Mapping[str, str] | None = None,
) -> None:
    """Write a DOTA v1 label file (atomic).

    ``corners_or_rboxes``: (N, 4, 2) corners or (N, 5) object boxes (pixels, degrees);
    ``classes``: N names (no whitespace, not numbers); ``difficult``: (N,) 0/1 or bool
    (default all 0); ``header``: ``key:value`` lines written first, in order.
    """
    corners = _boxes_to_corners(corners_or_rboxes, "corners_or_rboxes", "object boxes")
    n = len(corners)
    names = list(classes)
    if len(names) != n:
        raise ValueError(f"classes: expected {n} names, got {len(names)}")
    for name in names:
        _check_name(name, "class name")
    flags = np.zeros(n, dtype=bool) if difficult is None else np.asarray(difficult)
    if flags.shape != (n,):
        raise ValueError(f"difficult: expected shape ({n},), got {flags.shape}")
    if flags.dtype != bool:
        if not np.all(np.isin(flags, (0, 1))):
            raise ValueError("difficult: values must be 0 or 1")
        flags = flags.astype(bool)
    parts = []
    for key, value in (header or {}).items():
        if not isinstance(key, str) or not re.fullmatch(r"[A-Za-z][\w-]*", key):
            raise ValueError(f"header key {key!r}: expected a word like 'gsd'")
        value = str(value)
        if "\n" in value or "\r" in value:
            raise ValueError(f"header value for {key!r} must be one line")
        parts.append(f"{key}:{value.strip()}\n")
    for c, name, flag in zip(corners, names, flags):
        coords = " ".join(_fmt(v) for v in c.reshape(-1))
        parts.append(f"{coords} {name} {int(flag)}\n")
    write_text_atomic(path, "".join(parts))


def read_dota_label_dir(directory: PathLike) -> dict[str, DotaLabels]:
    """All ``<image_id>.txt`` label files directly in ``directory`` -> ``{image_id: DotaLabels}``, sorted."""
    base = _require_dir(directory, "a folder of DOTA label files <image_id>.txt")
    files = _visible_files(base, "*.txt")
    if not files:
        raise FormatError(base, "no DOTA label files (*.txt) in this folder")
    return {f.stem: read_dota_labels(f) for f in files}


# --------------------------------------------------------------------------------------
# DOTA task-1 results


_TASK1_FILE = re.compile(r"Task1_(.+)\.txt")
_TASK1_LINE = "'image_id score x1 y1 x2 y2 x3 y3 x4 y4'"


@dataclass
class DotaDetections:
    """Detections of one class (one DOTA ``Task1_<class>.txt`` file), in file order.

    ``image_ids``: N ids; ``scores``: (N,) float64; ``corners``: (N, 4, 2) float64 pixels;
    ``rboxes``: (N, 5) object boxes ``normalize_obox(corners_to_rbox(corners))``.
    Build one from arrays with :meth:`from_boxes`.
    """

    image_ids: list[str]
    scores: np.ndarray
    corners: np.ndarray
    rboxes: np.ndarray
    path: str | None = None

    def __len__(self) -> int:
        return len(self.image_ids)

    @classmethod
    def from_boxes(cls, image_ids: Sequence[str], scores: Any, boxes: Any) -> DotaDetections:
        """From N ids, (N,) finite scores and (N, 5) object boxes or (N, 4, 2) corners."""
        corners = _boxes_to_corners(boxes, "boxes", "object boxes")
        ids = [_check_name(i, "image id", numeric_ok=True) for i in image_ids]
        s = _as_array(scores, "scores").reshape(-1)
        if not (len(ids) == len(s) == len(corners)):
            raise ValueError(f"image_ids, scores, boxes: lengths differ ({len(ids)}, {len(s)}, {len(corners)})")
        _require_finite(s, "scores")
        return cls(image_ids=ids, scores=s, corners=corners, rboxes=_corners_to_oboxes(corners))


def read_dota_task1(path: PathLike) -> DotaDetections:
    """Read one DOTA task-1 result file (``image_id score x1 y1 ... x4 y4`` per line), file order."""
    lines = _read_lines(path, f"a DOTA task-1 result file ({_TASK1_LINE} per line)")
    ids: list[str] = []
    scores = np.empty(len(lines), dtype=np.float64)
    coords = np.empty((len(lines), 8), dtype=np.float64)
    for k, (line, text) in enumerate(lines):
        tokens = text.split()
        if len(tokens) != 10:
            raise FormatError(path, f"expected 10 fields {_TASK1_LINE}, got {len(tokens)}: {_show(text)}", line)
        ids.append(tokens[0])
        scores[k] = _number(tokens[1], path, line, "score")
        coords[k] = [_number(t, path, line, name) for t, name in zip(tokens[2:], _DOTA_COORDS)]
    corners = coords.reshape(-1, 4, 2)
    return DotaDetections(
        image_ids=ids, scores=scores, corners=corners, rboxes=_corners_to_oboxes(corners), path=str(path)
    )


def read_dota_task1_dir(directory: PathLike) -> dict[str, DotaDetections]:
    """All ``Task1_<class>.txt`` files in ``directory`` -> ``{class: DotaDetections}``, sorted by class.

    Other files are ignored; a folder without any ``Task1_*.txt`` is an error.
    """
    base = _require_dir(directory, "a folder of DOTA task-1 results Task1_<class>.txt")
    out: dict[str, DotaDetections] = {}
    for f in _visible_files(base, "Task1_*.txt"):
        match = _TASK1_FILE.fullmatch(f.name)
        if match:
            out[match.group(1)] = read_dota_task1(f)
    if not out:
        raise FormatError(base, "no DOTA task-1 result files (Task1_<class>.txt) in this folder")
    return dict(sorted(out.items()))


def write_dota_task1(path: PathLike, image_ids: Sequence[str], scores: Any, boxes: Any) -> None:
    """Write one task-1 result file from N ids, (N,) scores, (N, 5) boxes or (N, 4, 2) corners (atomic)."""
    det = DotaDetections.from_boxes(image_ids, scores, boxes)
    _write_task1(path, det)


def _write_task1(path: PathLike, det: DotaDetections) -> None:
    scores = _as_array(det.scores, "scores").reshape(-1)
    corners = _boxes_to_corners(det.corners, "corners", "object boxes")
    if not (len(det.image_ids) == len(scores) == len(corners)):
        raise ValueError("DotaDetections: image_ids, scores and corners have different lengths")
    _require_finite(scores, "scores")
    parts = []
    for image_id, score, c in zip(det.image_ids, scores, corners):
        _check_name(image_id, "image id", numeric_ok=True)
        parts.append(f"{image_id} {_fmt(score)} " + " ".join(_fmt(v) for v in c.reshape(-1)) + "\n")
    write_text_atomic(path, "".join(parts))


def write_dota_task1_dir(
    directory: PathLike,
    detections: Mapping[str, DotaDetections],
    classes: Sequence[str] | None = None,
) -> None:
    """Write ``{class: DotaDetections}`` as ``directory/Task1_<class>.txt`` files (each atomic).

    ``classes``: classes to write even without detections (an empty file each, as the DOTA
    tools expect). Other ``Task1_*.txt`` files already in the folder are removed (logged), so
    the folder holds exactly this result set.
    """
    names = list(dict.fromkeys([*(classes or []), *detections]))
    for name in names:
        _check_name(name, "class name")
        if "/" in name or "\\" in name:
            raise ValueError(f"class name must not contain a path separator, got {name!r}")
    base = Path(directory)
    base.mkdir(parents=True, exist_ok=True)
    wanted = {f"Task1_{name}.txt" for name in names}
    for old in _visible_files(base, "Task1_*.txt"):
        if old.name not in wanted:
            logger.warning("%s: removing stale result file not in this result set", old)
            old.unlink()
    empty = DotaDetections([], np.zeros(0), np.zeros((0, 4, 2)), np.zeros((0, 5)))
    for name in names:
        _write_task1(base / f"Task1_{name}.txt", detections.get(name, empty))


# --------------------------------------------------------------------------------------
# grasp predictions (ours)


_GRASP_LINE = "'cx cy w h theta score'"
_GRASP_FIELDS = ("cx", "cy", "w", "h", "theta", "score")


def read_grasp_predictions(path: PathLike) -> np.ndarray:
    """Read one image's grasp predictions -> (N, 6) float64 ``cx cy w h theta score``.

    Rows stay in **file order** (not sorted by score); ``theta`` (degrees) is taken into
    ``[0, 180)``; ``w``, ``h`` must be >= 0 and every value finite.
    """
    lines = _read_lines(path, f"a grasp prediction file ({_GRASP_LINE} per line)")
    out = np.empty((len(lines), 6), dtype=np.float64)
    for k, (line, text) in enumerate(lines):
        tokens = text.split()
        if len(tokens) != 6:
            raise FormatError(path, f"expected 6 numbers {_GRASP_LINE}, got {len(tokens)} fields: {_show(text)}", line)
        out[k] = [_number(t, path, line, name) for t, name in zip(tokens, _GRASP_FIELDS)]
        if out[k, 2] < 0 or out[k, 3] < 0:
            raise FormatError(path, f"w and h must be >= 0, got w={out[k, 2]!r} h={out[k, 3]!r}", line)
    if len(out):
        out[:, :5] = normalize_grasp(out[:, :5])
    return out


def write_grasp_predictions(path: PathLike, grasps: Any, scores: Any) -> None:
    """Write (N, 5) grasps and (N,) scores as ``cx cy w h theta score`` lines, in the given order (atomic)."""
    g = _as_array(grasps, "grasps")
    if g.size == 0 and g.ndim <= 1:
        g = np.zeros((0, 5))
    s = _as_array(scores, "scores").reshape(-1)
    if g.ndim != 2 or g.shape[1] != 5:
        raise ValueError(f"grasps: expected shape (N, 5), got {g.shape}")
    if len(s) != len(g):
        raise ValueError(f"scores: expected {len(g)} values, got {len(s)}")
    _require_finite(g, "grasps")
    _require_finite(s, "scores")
    if np.any(g[:, 2:4] < 0):
        raise ValueError("grasps: w and h must be >= 0")
    text = "".join(" ".join(_fmt(v) for v in (*row, score)) + "\n" for row, score in zip(g, s))
    write_text_atomic(path, text)


def read_grasp_prediction_dir(directory: PathLike) -> dict[str, np.ndarray]:
    """All ``<image_id>.txt`` prediction files directly in ``directory`` -> ``{image_id: (N, 6)}``, sorted."""
    base = _require_dir(directory, "a folder of grasp prediction files <image_id>.txt")
    files = _visible_files(base, "*.txt")
    if not files:
        raise FormatError(base, "no grasp prediction files (*.txt) in this folder")
    return {f.stem: read_grasp_predictions(f) for f in files}
