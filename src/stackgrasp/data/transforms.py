"""Image + grasp transforms for stage-2 training and inference.

All geometric steps are composed into one 2x3 affine matrix applied once with
``cv2.warpAffine``; grasps are moved by transforming their 4 corners with the same matrix and
refitting (so rotations, flips and scaling stay exact). Pixel centres sit at integer
coordinates, as in OpenCV.

The paper's training augmentation (section 4.3): centre crop 320, random shift of 20-50 px
in x and y, colour jitter and brightness change; rotation and flips are optional extras.
Validation uses the same centre crop and resize with no randomness and no look at the labels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from stackgrasp.geometry import corners_to_rbox, rbox_to_corners


def crop_resize_matrix(image_hw: tuple[int, int], crop: int | None, out_size: int) -> np.ndarray:
    """Affine ``(2, 3)`` that takes a centred ``crop x crop`` square (``None``: the largest
    centred square) and scales it to ``out_size x out_size``."""
    h, w = image_hw
    c = min(h, w) if crop is None else crop
    s = out_size / c
    # pixel-centre convention: the crop's centre maps to the output's centre
    cx, cy = (w - 1) / 2, (h - 1) / 2
    oc = (out_size - 1) / 2
    return np.array([[s, 0, oc - s * cx], [0, s, oc - s * cy]], dtype=np.float64)


def _about_centre(m: np.ndarray, size: int) -> np.ndarray:
    """Conjugate a 2x2 linear map ``m`` so it acts about the centre of a ``size`` square: (2, 3)."""
    c = (size - 1) / 2
    t = np.array([c, c]) - m @ np.array([c, c])
    return np.c_[m, t]


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Affine ``a`` after ``b`` (both (2, 3))."""
    a3 = np.vstack([a, [0, 0, 1]])
    b3 = np.vstack([b, [0, 0, 1]])
    return (a3 @ b3)[:2]


def transform_grasps(grasps: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Apply an affine ``(2, 3)`` (rotation / scale / shift / flip) to grasps ``(N, 5)``."""
    if len(grasps) == 0:
        return np.zeros((0, 5), dtype=np.float64)
    c = rbox_to_corners(np.asarray(grasps, dtype=np.float64))
    moved = c @ matrix[:, :2].T + matrix[:, 2]
    return corners_to_rbox(moved)


def warp(image: np.ndarray, matrix: np.ndarray, out_size: int) -> np.ndarray:
    """Warp an ``(H, W, C)`` image with an affine ``(2, 3)`` to ``(out_size, out_size, C)``; zero border."""
    out = cv2.warpAffine(
        image, matrix, (out_size, out_size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    return out.reshape(out_size, out_size, -1)


@dataclass
class GraspAugmentConfig:
    """Random training augmentation (sizes in output pixels, angles in degrees)."""

    shift_min: float = 0.0  # |shift| drawn uniformly in [shift_min, shift_max], random sign, per axis
    shift_max: float = 35.0
    rotation: float = 0.0  # uniform in [-rotation, rotation]; 180 = any angle
    scale_min: float = 1.0
    scale_max: float = 1.0
    hflip: float = 0.0  # probability
    vflip: float = 0.0
    brightness: float = 0.2  # multiplicative factor in [1 - b, 1 + b] on the colour channels
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.0  # not applied to R,G,D images
    depth_noise: float = 0.0  # std of additive noise on the depth channel, in [0, 1] units


class GraspAugment:
    """Random affine + colour jitter; call with ``(image (S, S, C) float32 [0,1], grasps (N, 5), rng)``."""

    def __init__(self, config: GraspAugmentConfig, colour_channels: tuple[int, ...] = (0, 1, 2), depth_channel: int | None = None):
        self.cfg = config
        self.colour_channels = colour_channels
        self.depth_channel = depth_channel

    def random_matrix(self, size: int, rng: np.random.Generator) -> np.ndarray:
        cfg = self.cfg
        ang = math.radians(rng.uniform(-cfg.rotation, cfg.rotation)) if cfg.rotation > 0 else 0.0
        s = rng.uniform(cfg.scale_min, cfg.scale_max)
        # a CCW turn on screen (y down) by ang: x' = x cos + y sin, y' = -x sin + y cos
        lin = s * np.array([[math.cos(ang), math.sin(ang)], [-math.sin(ang), math.cos(ang)]])
        if rng.random() < cfg.hflip:
            lin = lin @ np.diag([-1.0, 1.0])
        if rng.random() < cfg.vflip:
            lin = lin @ np.diag([1.0, -1.0])
        m = _about_centre(lin, size)
        shift = rng.uniform(cfg.shift_min, cfg.shift_max, 2) * rng.choice([-1.0, 1.0], 2)
        m[:, 2] += shift
        return m

    def colour(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        cfg = self.cfg
        ch = list(self.colour_channels)
        col = image[..., ch]
        if cfg.brightness > 0:
            col = col * rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
        if cfg.contrast > 0:
            mean = col.mean()
            col = (col - mean) * rng.uniform(1 - cfg.contrast, 1 + cfg.contrast) + mean
        if cfg.saturation > 0 and len(ch) > 1:
            grey = col.mean(-1, keepdims=True)
            col = (col - grey) * rng.uniform(1 - cfg.saturation, 1 + cfg.saturation) + grey
        image = image.copy()
        image[..., ch] = col
        if self.depth_channel is not None and cfg.depth_noise > 0:
            image[..., self.depth_channel] += rng.normal(0, cfg.depth_noise, image.shape[:2])
        return np.clip(image, 0.0, 1.0).astype(np.float32)
