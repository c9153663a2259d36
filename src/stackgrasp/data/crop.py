"""The stage-2 object crop: one function for training export and for the pipeline (DESIGN.md 8).

Rule. The target's rotated box ``(cx, cy, w, h, theta)`` gives its 4 corners; their
axis-aligned bounds have sides ``bw, bh``. The crop is the square of side
``side = max(max(bw, bh) * (1 + margin), min_side)`` pixels centred on the box centre,
resized to ``out_size x out_size``. It is one affine ``M`` (2x3, image -> crop pixels)::

    k = out_size / side,   x' = k (x - cx) + (out_size - 1) / 2   (same for y)

so, with pixel centres at integer coordinates, the square ``[cx - side/2, cx + side/2]`` maps
onto ``[-0.5, out_size - 0.5]`` exactly (as :func:`~stackgrasp.data.transforms.crop_resize_matrix`).
The crop -> image transform is the inverse of ``M`` (:attr:`ObjectCrop.inverse`).

Sampling. Colour is resampled bilinearly *in uint8* (OpenCV rounds), so a crop written as PNG
and read back is bit-identical to the in-memory one. Depth is resampled with nearest
neighbour (holes stay holes, no mixed edges); NaN / non-positive readings are holes and become 0.
Pixels outside the image are 0 in every channel.

Network input. ``image`` is ``(S, S, C)`` float32 in ``[0, 1]`` with the grasp model's
channels: ``rgb``; ``rgd`` (red, green, depth); ``rgbd``. The depth channel is normalised per
crop by :func:`normalise_depth`, exactly as the Cornell loader
(:func:`~stackgrasp.data.cornell.load_cornell_input`) normalises a ``pcdNNNNd.tiff``: a model
trained on exported crops through that loader sees the numbers the pipeline feeds it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stackgrasp.errors import StackgraspError

__all__ = ["CROP_CHANNELS", "ObjectCrop", "crop_matrix", "crop_object", "normalise_depth"]

CROP_CHANNELS = ("rgb", "rgd", "rgbd")
DEFAULT_MARGIN = 0.4
"""Crop side beyond the object's bounds: room for the fingers outside the object (a grasp
across a near-square object such as the tape is ~40 % wider than the object)."""
DEFAULT_MIN_SIDE = 80.0
"""Smallest crop side in pixels: about the 85 mm stroke at the simulated camera's 0.6 m."""


def normalise_depth(d: np.ndarray) -> np.ndarray:
    """Depth (any unit) -> [0, 1] by the image's own valid range; holes (0 / NaN) -> 0.

    The valid range is the 1st..99th percentile of the valid readings; values are clipped to it.
    """
    d = d.astype(np.float32)
    valid = np.isfinite(d) & (d > 0)
    out = np.zeros_like(d)
    if valid.any():
        lo, hi = np.percentile(d[valid], [1, 99])
        out[valid] = np.clip((d[valid] - lo) / max(hi - lo, 1e-6), 0, 1)
    return out


@dataclass(frozen=True)
class ObjectCrop:
    """A stage-2 crop.

    Attributes:
        image: ``(S, S, C)`` float32 in ``[0, 1]``, the grasp model's input channels.
        matrix: ``(2, 3)`` float64 affine, image pixels -> crop pixels.
        rgb: ``(S, S, 3)`` uint8 colour crop (what export writes as ``pcdNNNNr.png``).
        depth: ``(S, S)`` float32 metres, nearest-resampled, 0 = hole (``pcdNNNNd.tiff``).
        side: the crop's side in image pixels.
    """

    image: np.ndarray
    matrix: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray
    side: float

    @property
    def inverse(self) -> np.ndarray:
        """``(2, 3)`` crop pixels -> image pixels."""
        return np.linalg.inv(np.vstack([self.matrix, [0.0, 0.0, 1.0]]))[:2]


def crop_matrix(rbox: np.ndarray, out_size: int, margin: float = DEFAULT_MARGIN,
                min_side: float = DEFAULT_MIN_SIDE) -> tuple[np.ndarray, float]:
    """The image -> crop affine ``(2, 3)`` of an object box ``(5,)`` and the crop side (image px).

    Raises:
        StackgraspError: non-finite box, ``out_size < 1``, ``margin < 0`` or ``min_side <= 0``.
    """
    box = np.asarray(rbox, dtype=np.float64).reshape(-1)
    if box.shape != (5,) or not np.all(np.isfinite(box)):
        raise StackgraspError(f"crop: expected a finite object box (cx, cy, w, h, theta), got {np.asarray(rbox).tolist()}")
    if int(out_size) < 1:
        raise StackgraspError(f"crop: out_size must be at least 1, got {out_size}")
    if not margin >= 0:
        raise StackgraspError(f"crop: margin must be >= 0, got {margin}")
    if not min_side > 0:
        raise StackgraspError(f"crop: min_side must be positive, got {min_side}")
    from stackgrasp.geometry import rbox_to_corners  # lazily: importing this module stays cheap (no torch)

    corners = rbox_to_corners(box)
    extent = corners.max(0) - corners.min(0)
    side = max(float(extent.max()) * (1.0 + margin), float(min_side))
    k = out_size / side
    oc = (out_size - 1) / 2.0
    m = np.array([[k, 0.0, oc - k * box[0]], [0.0, k, oc - k * box[1]]])
    return m, side


def _clean_depth(depth: np.ndarray) -> np.ndarray:
    d = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0))


def crop_object(
    rgb: np.ndarray,
    depth: np.ndarray | None,
    rbox: np.ndarray,
    out_size: int,
    channels: str = "rgd",
    margin: float = DEFAULT_MARGIN,
    min_side: float = DEFAULT_MIN_SIDE,
) -> ObjectCrop:
    """Crop the object ``rbox`` out of a frame (module docstring).

    Args:
        rgb: ``(H, W, 3)`` uint8 RGB.
        depth: ``(H, W)`` metres (0 / NaN = missing); may be ``None`` for ``channels='rgb'``.
        rbox: object box ``(5,)`` in image pixels.
        out_size: crop side ``S`` in pixels (the grasp model's ``input_size``).
        channels: ``rgb`` | ``rgd`` | ``rgbd``.
        margin, min_side: see :func:`crop_matrix`.

    Raises:
        StackgraspError: bad channels, image / depth shapes that differ, missing depth.
    """
    import cv2

    if channels not in CROP_CHANNELS:
        raise StackgraspError(f"crop: channels must be one of {', '.join(CROP_CHANNELS)}, got {channels!r}")
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise StackgraspError(f"crop: expected an (H, W, 3) uint8 RGB image, got shape {rgb.shape} dtype {rgb.dtype}")
    if depth is None:
        if channels != "rgb":
            raise StackgraspError(f"crop: channels={channels} needs a depth image")
        depth = np.zeros(rgb.shape[:2], np.float32)
    elif np.shape(depth) != rgb.shape[:2]:
        raise StackgraspError(f"crop: depth shape {np.shape(depth)} differs from image shape {rgb.shape[:2]}")
    m, side = crop_matrix(rbox, out_size, margin, min_side)
    size = (int(out_size), int(out_size))
    border = dict(borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    rgb_c = cv2.warpAffine(np.ascontiguousarray(rgb), m, size, flags=cv2.INTER_LINEAR, **border)
    depth_c = cv2.warpAffine(_clean_depth(depth), m, size, flags=cv2.INTER_NEAREST, **border)
    colour = rgb_c.astype(np.float32) / np.float32(255.0)
    if channels == "rgb":
        image = colour
    else:
        dn = normalise_depth(depth_c)
        image = np.dstack([colour[..., 0], colour[..., 1], dn] if channels == "rgd" else [colour, dn])
    return ObjectCrop(np.ascontiguousarray(image, dtype=np.float32), m, rgb_c, depth_c, side)
