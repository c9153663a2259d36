"""Eye-in-hand calibration: ``T_hand_eye`` from views of a ChArUco board at known hand poses.

Each sample is a hand pose ``T_base_hand`` (what the arm reports) and a colour image of a
fixed ChArUco board. The board's pose in the camera, ``T_eye_board``, comes from OpenCV's
ChArUco detection (:class:`cv2.aruco.CharucoDetector`, the current aruco API) and
:func:`cv2.solvePnP` on the detected inner corners. With the board fixed in the base frame,

    T_base_board = T_base_hand_i @ T_hand_eye @ T_eye_board_i   for every sample i,

which is the AX = XB problem :func:`cv2.calibrateHandEye` solves (Park's method by default,
Tsai's as a cross-check). The result reports, per method, the spread of the board's pose in
the base frame over the samples (translation RMS about the mean in mm, rotation RMS about the
mean in degrees): a few millimetres and tenths of a degree mean a consistent calibration.

Board (``board_spec``): 7 x 5 squares of 30 mm with 22 mm markers of ``DICT_5X5_100``; its
frame is OpenCV's: origin at the first (top-left) corner of the printed board, x along its
first row, y down the columns, z into the board.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from stackgrasp.errors import StackgraspError
from stackgrasp.robot.motion import as_rigid_pose, rotation_angle
from stackgrasp.utils.poses import check_rigid

__all__ = ["BoardSpec", "HandEyeResult", "board_pose", "load_hand_eye", "rotation_angle_deg", "save_hand_eye", "solve_hand_eye"]

_PNP_TOLERANCE = 1e-4  # solvePnP's rotations are orthonormal to about 1e-7; a saved file is rounded to 1e-9

METHODS = {"park": cv2.CALIB_HAND_EYE_PARK, "tsai": cv2.CALIB_HAND_EYE_TSAI}
MIN_CORNERS = 6


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares (columns, rows), square and marker sides in metres, the ArUco dictionary."""

    squares: tuple[int, int] = (7, 5)
    square_m: float = 0.030
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"

    def board(self) -> Any:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(tuple(self.squares), self.square_m, self.marker_m, d)

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares[0] * self.square_m, self.squares[1] * self.square_m


def _K(intrinsics: Any) -> np.ndarray:
    return np.array([[intrinsics.fx, 0.0, intrinsics.cx], [0.0, intrinsics.fy, intrinsics.cy], [0.0, 0.0, 1.0]])


def board_pose(image: np.ndarray, spec: BoardSpec, intrinsics: Any, dist: np.ndarray | None = None) -> tuple[np.ndarray | None, int]:
    """``(T_eye_board (4, 4) or None, corners found)`` of one ``(H, W, 3)`` uint8 RGB (or grey) image;
    ``None`` with fewer than :data:`MIN_CORNERS` corners."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    board = spec.board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    n = 0 if ids is None else len(ids)
    if n < MIN_CORNERS:
        return None, n
    obj, img = board.matchImagePoints(corners, ids)
    ok, rvec, tvec = cv2.solvePnP(obj, img, _K(intrinsics), dist)
    if not ok:
        return None, n
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    return T, n


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle (degrees) of a rotation matrix ``(3, 3)``."""
    return math.degrees(rotation_angle(np.eye(3), R))


def _mean_rotation(Rs: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(Rs.sum(0))
    R = u @ vt
    if np.linalg.det(R) < 0:
        u[:, -1] *= -1
        R = u @ vt
    return R


@dataclass
class HandEyeResult:
    """``T_hand_eye`` ``(4, 4)`` of ``method`` and the board spread in the base frame over ``samples`` views."""

    T_hand_eye: np.ndarray
    method: str
    samples: int
    board_spread_mm: float
    board_spread_deg: float
    T_base_board: np.ndarray = field(default_factory=lambda: np.eye(4))

    def to_json(self) -> dict[str, Any]:
        return {"method": self.method, "samples": self.samples, "T_hand_eye": self.T_hand_eye.tolist(),
                "board_spread_mm": self.board_spread_mm, "board_spread_deg": self.board_spread_deg,
                "T_base_board": self.T_base_board.tolist()}


def solve_hand_eye(T_base_hand: list[np.ndarray], T_eye_board: list[np.ndarray], method: str = "park") -> HandEyeResult:
    """``T_hand_eye`` from paired samples (module docstring); at least 3 views with distinct rotations."""
    if method not in METHODS:
        raise StackgraspError(f"hand-eye method must be one of {', '.join(METHODS)}, got {method!r}")
    if len(T_base_hand) != len(T_eye_board):
        raise StackgraspError(f"hand-eye: {len(T_base_hand)} hand poses but {len(T_eye_board)} board poses")
    if len(T_base_hand) < 3:
        raise StackgraspError(f"hand-eye: need at least 3 views of the board, got {len(T_base_hand)}")
    A = [as_rigid_pose(T, "T_base_hand") for T in T_base_hand]
    B = [check_rigid(T, "T_eye_board", _PNP_TOLERANCE, error=StackgraspError) for T in T_eye_board]
    R, t = cv2.calibrateHandEye([a[:3, :3] for a in A], [a[:3, 3] for a in A], [b[:3, :3] for b in B], [b[:3, 3] for b in B],
                                method=METHODS[method])
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, np.asarray(t).reshape(3)
    boards = np.stack([a @ X @ b for a, b in zip(A, B)])
    Rm = _mean_rotation(boards[:, :3, :3])
    tm = boards[:, :3, 3].mean(0)
    spread_mm = 1e3 * float(np.sqrt(np.mean(np.sum((boards[:, :3, 3] - tm) ** 2, 1))))
    spread_deg = float(np.sqrt(np.mean([rotation_angle_deg(Rm.T @ Rb) ** 2 for Rb in boards[:, :3, :3]])))
    Tb = np.eye(4)
    Tb[:3, :3], Tb[:3, 3] = Rm, tm
    return HandEyeResult(X, method, len(A), spread_mm, spread_deg, Tb)


def save_hand_eye(path: str | PathLike[str], result: HandEyeResult, extra: dict[str, Any] | None = None) -> None:
    """Write ``T_hand_eye`` and the calibration's figures as YAML (atomic); :func:`load_hand_eye` reads it."""
    import yaml

    from stackgrasp.utils.io import write_text_atomic

    doc = {"T_hand_eye": np.round(result.T_hand_eye, 9).tolist(), "method": result.method, "samples": result.samples,
           "board_spread_mm": round(result.board_spread_mm, 4), "board_spread_deg": round(result.board_spread_deg, 5),
           **(extra or {})}
    write_text_atomic(path, yaml.safe_dump(doc, sort_keys=False))


def load_hand_eye(path: str | PathLike[str]) -> np.ndarray:
    """``T_hand_eye`` ``(4, 4)`` from a file of :func:`save_hand_eye`; one-line errors naming the file."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise StackgraspError(f"hand-eye file not found: {p} (make it with `stackgrasp calibrate handeye`)")
    try:
        doc = yaml.safe_load(p.read_text())
        T = np.asarray(doc["T_hand_eye"], dtype=np.float64)
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as err:
        raise StackgraspError(f"{p}: expected a mapping with T_hand_eye: a 4x4 list ({type(err).__name__}: {err})") from None
    if T.shape != (4, 4):
        raise StackgraspError(f"{p}: T_hand_eye must be 4x4, got shape {T.shape}")
    return check_rigid(T, f"{p}: T_hand_eye", _PNP_TOLERANCE, error=StackgraspError)
