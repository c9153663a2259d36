"""The depth ``Z`` of a grasp: where the TCP (between the fingertips) goes along the optical axis.

``Z`` is a distance along the camera's optical axis (metres), like the depth image's values;
the pipeline puts the grasp frame's origin, the TCP between the two fingertips, at that depth
(:mod:`~stackgrasp.pipeline.frames`). For a top-down view a larger ``Z`` is lower in the scene.
A reading is valid when finite and > 0; pixels are sampled at the nearest integer pixel, and
samples outside the image are holes. Medians and minima are over valid readings only.

Rules (``depth_rule``), each with its fallbacks in order; ``depth_rule`` of the result says which
one gave ``Z`` (a grasp with no valid depth at all gets NaN and is dropped by the pipeline):

* ``corners`` (the paper's, section 4.4): the **surface** under the fingers is the mean of the
  depths at the rectangle's 4 corners (where the fingertips land, beside the object). A corner
  that is a hole takes the median of the valid depths in the ``(2r+1)^2`` window around it
  instead (``corners-window`` when any corner needed that, or had no valid depth and was left
  out); with no corner value at all, the median of the rectangle's interior (``interior``).
  The TCP stops ``clearance_m`` above that surface: ``Z = surface - clearance_m`` (the paper puts
  the fingertips on it; a small clearance keeps them from pressing on the table).
* ``centre``: the object's surface at the grasp centre (median of the valid depths in the
  ``(2r+1)^2`` window; else the interior median, ``interior``), then ``grasp_depth_m`` deeper:
  ``Z = centre + grasp_depth_m``, so the pads close below the top rather than at it.
* ``top``: the object's top inside the rectangle (the smallest valid depth of the rectangle's
  pixels that lie on the target box, or of the whole rectangle without a box), then
  ``grasp_depth_m`` deeper: ``Z = top + grasp_depth_m``.

``centre`` and ``top`` never go deeper than the ``corners`` rule's ``Z`` (the surface the
fingertips would land on, minus the clearance): then the result is ``<rule>-capped``.

The palm. Fingers are ``finger_length`` long, so the fingertips can go at most that far below
the object's top before the palm lands on it. With ``max_bite_m`` (finger length minus a margin)
no rule goes deeper than the object's top inside the rectangle (as the ``top`` rule finds it)
plus ``max_bite_m``: a tall object (a standing bottle, a box) is gripped near its top instead of
the palm pressing on it. The result is then ``<rule>-bite``.

Thin objects. With ``min_bite_m`` the fingertips go at least that far below the object's top, but
stop at least ``min_clearance_m`` above the corners rule's surface: a pencil lying on the table
(7 mm) is held at mid-height, 2 mm above the table, rather than by its top edges 5 mm up, where
the closing pads squeeze it out. ``Z = min(max(Z, top + min_bite_m), surface - min_clearance_m)``
(never shallower than before); the result is then ``<rule>-thin``. The simulated grasp labels
place the fingertips the same way (``GraspConfig.min_bite``, 2 mm above what lies under the pads).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from stackgrasp.geometry import rbox_to_corners

__all__ = [
    "DEPTH_RULES",
    "DepthEstimate",
    "corner_surface",
    "grasp_depths",
    "object_top",
    "points_in_rbox",
    "rect_samples",
    "sample_depth",
    "window_median",
]

DEPTH_RULES = ("corners", "centre", "top")


@dataclass(frozen=True)
class DepthEstimate:
    """Per grasp: ``z`` ``(k,)`` TCP depth in metres (NaN = no valid depth), ``rule`` ``(k,)``
    which rule or fallback gave it (``'none'`` for NaN), ``surface`` ``(k,)`` the corners rule's
    surface (NaN where it has none)."""

    z: np.ndarray
    rule: list[str]
    surface: np.ndarray


def sample_depth(depth: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Depths (float64) at the nearest pixels of ``points`` ``(..., 2)`` (x, y); NaN for holes and outside."""
    pts = np.asarray(points, dtype=np.float64)
    H, W = depth.shape
    ix = np.rint(pts[..., 0])
    iy = np.rint(pts[..., 1])
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    ix = np.where(inside, ix, 0).astype(np.intp)
    iy = np.where(inside, iy, 0).astype(np.intp)
    v = depth[iy, ix].astype(np.float64)
    return np.where(inside & np.isfinite(v) & (v > 0), v, np.nan)


def _nan_reduce(fn, values: np.ndarray, axis: int) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices give NaN, which is what we want
        return fn(values, axis=axis)


def window_median(depth: np.ndarray, points: np.ndarray, radius: int) -> np.ndarray:
    """Median of the valid depths in the ``(2 radius + 1)^2`` window around each of ``points`` ``(..., 2)``."""
    r = int(radius)
    off = np.stack(np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1)), -1).reshape(-1, 2)
    pts = np.asarray(points, dtype=np.float64)
    vals = sample_depth(depth, np.rint(pts)[..., None, :] + off)
    return _nan_reduce(np.nanmedian, vals, -1)


def rect_samples(rects: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Points ``(k, n, 2)`` on a regular grid over each rectangle ``(k, 5)``, about ``step`` px apart
    on the largest one (all rectangles get the same number ``n`` of samples, edges included)."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    if len(r) == 0:
        return np.zeros((0, 0, 2))
    nu = int(np.ceil(r[:, 2].max() / step)) + 1
    nv = int(np.ceil(r[:, 3].max() / step)) + 1
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, max(nu, 2)), np.linspace(-0.5, 0.5, max(nv, 2)))
    t = np.radians(r[:, 4])
    d = np.stack([np.cos(t), -np.sin(t)], -1)  # along theta (closing direction)
    n = np.stack([-np.sin(t), -np.cos(t)], -1)  # across it (rbox_to_corners' p1 -> p2)
    pu = u.reshape(1, -1, 1) * r[:, 2, None, None] * d[:, None, :]
    pv = v.reshape(1, -1, 1) * r[:, 3, None, None] * n[:, None, :]
    return r[:, None, :2] + pu + pv


def points_in_rbox(points: np.ndarray, box: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Which ``points`` ``(..., 2)`` lie inside ``box`` ``(5,)`` with its ``w`` and ``h`` times ``scale`` (edges inside)."""
    cx, cy, w, h, t = (float(v) for v in np.asarray(box, dtype=np.float64).reshape(5))
    p = np.asarray(points, dtype=np.float64)
    dx, dy = p[..., 0] - cx, p[..., 1] - cy
    c, s = np.cos(np.radians(t)), np.sin(np.radians(t))
    along = dx * c - dy * s  # onto (cos t, -sin t)
    across = -dx * s - dy * c  # onto (-sin t, -cos t)
    eps = 1e-9
    return (np.abs(along) <= w * scale / 2 + eps) & (np.abs(across) <= h * scale / 2 + eps)


def _interior_median(depth: np.ndarray, rects: np.ndarray) -> np.ndarray:
    return _nan_reduce(np.nanmedian, sample_depth(depth, rect_samples(rects)), -1)


def corner_surface(depth: np.ndarray, rects: np.ndarray, radius: int = 2) -> tuple[np.ndarray, list[str]]:
    """The corners rule's surface ``(k,)`` metres and its source per rectangle (module docstring)."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    if len(r) == 0:
        return np.zeros(0), []
    corners = rbox_to_corners(r)  # (k, 4, 2)
    exact = sample_depth(depth, corners)
    per_corner = exact.copy()
    holes = ~np.isfinite(exact)
    if holes.any():  # window medians only where a corner is a hole (the common case has none)
        per_corner[holes] = window_median(depth, corners[holes], radius)
    n_exact = np.isfinite(exact).sum(1)
    n_any = np.isfinite(per_corner).sum(1)
    surface = _nan_reduce(np.nanmean, per_corner, 1)
    rule = ["corners" if e == 4 else "corners-window" for e in n_exact]
    if np.any(n_any == 0):
        inner = _interior_median(depth, r)
        for i in np.flatnonzero(n_any == 0):
            surface[i] = inner[i]
            rule[i] = "interior" if np.isfinite(inner[i]) else "none"
    return surface, rule


def grasp_depths(
    depth: np.ndarray,
    rects: np.ndarray,
    rule: str = "corners",
    target_box: np.ndarray | None = None,
    radius: int = 2,
    grasp_depth_m: float = 0.02,
    clearance_m: float = 0.005,
    max_bite_m: float | None = None,
    min_bite_m: float | None = None,
    min_clearance_m: float = 0.002,
) -> DepthEstimate:
    """TCP depths of rectangles ``(k, 5)`` (image px) in a depth image ``(H, W)`` metres by ``rule``.

    ``target_box`` ``(5,)``: the object box, which limits the ``top`` rule (and the bite cap) to the
    object's pixels. ``max_bite_m``: the deepest the TCP goes below that top (``None``: no cap).
    ``min_bite_m``, ``min_clearance_m``: the thin-object rule (module docstring; ``None``: off).
    """
    if rule not in DEPTH_RULES:
        raise ValueError(f"depth rule must be one of {', '.join(DEPTH_RULES)}, got {rule!r}")
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    est = _rule_depths(depth, r, rule, target_box, radius, grasp_depth_m, clearance_m)
    if (max_bite_m is None and min_bite_m is None) or len(r) == 0:
        return est
    top = object_top(depth, r, target_box)
    z, names = est.z, list(est.rule)
    if min_bite_m is not None:
        floor = np.minimum(top + min_bite_m, est.surface - min_clearance_m)  # as deep as that, where both are known
        thin = np.isfinite(floor) & np.isfinite(z) & (z < floor)
        z = np.where(thin, floor, z)
        names = [f"{n}-thin" if t else n for n, t in zip(names, thin)]
    if max_bite_m is not None:
        deepest = top + max_bite_m
        bite = np.isfinite(deepest) & np.isfinite(z) & (z > deepest)
        z = np.where(bite, deepest, z)
        names = [f"{n}-bite" if b else n for n, b in zip(names, bite)]
    return DepthEstimate(z, names, est.surface)


MASK_SHIFT = 4
"""Fractional bits of the corners given to OpenCV's polygon fill (:func:`box_window_mask`)."""


def pixel_window(shape: tuple[int, int], corners: np.ndarray) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: the pixels (``x0 <= x < x1``) holding the points ``(..., 2)`` ``corners``, clipped to an
    image of ``shape`` ``(H, W)`` (empty when they lie outside)."""
    H, W = shape
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    x0, y0 = (max(0, int(np.floor(v))) for v in c.min(0))
    x1, y1 = (min(lim, int(np.ceil(v)) + 1) for v, lim in zip(c.max(0), (W, H)))
    return x0, y0, max(x0, x1), max(y0, y1)


def box_window_mask(corners: np.ndarray, x0: int, y0: int, shape: tuple[int, int]) -> np.ndarray:
    """``shape`` ``(h, w)`` bool mask of the image window at ``(x0, y0)``: the pixels the polygon ``corners``
    ``(4, 2)`` (image px, pixel centres at ``+0.5``) covers, as OpenCV fills it (sub-pixel corners)."""
    m = np.zeros(shape, np.uint8)
    pts = np.round((np.asarray(corners, dtype=np.float64) - [x0 + 0.5, y0 + 0.5]) * (1 << MASK_SHIFT)).astype(np.int32)
    cv2.fillConvexPoly(m, pts, 1, lineType=cv2.LINE_8, shift=MASK_SHIFT)
    return m.astype(bool)


def object_top(depth: np.ndarray, rects: np.ndarray, target_box: np.ndarray | None = None) -> np.ndarray:
    """``(k,)`` the smallest valid depth (metres) of each rectangle's pixels (:func:`box_window_mask`) on
    ``target_box``'s (all of them without a box); NaN for none."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    out = np.full(len(r), np.nan)
    if len(r) == 0:
        return out
    corners = rbox_to_corners(r)
    x0, y0, x1, y1 = pixel_window(depth.shape, corners)
    if x1 <= x0 or y1 <= y0:
        return out
    d = np.asarray(depth[y0:y1, x0:x1], dtype=np.float64)
    d = np.where(np.isfinite(d) & (d > 0), d, np.inf)
    if target_box is not None:
        on = box_window_mask(rbox_to_corners(np.asarray(target_box, dtype=np.float64).reshape(5)), x0, y0, d.shape)
        d = np.where(on, d, np.inf)
    for i in range(len(r)):
        a, b, c, e = pixel_window(depth.shape, corners[i])
        if c <= a or e <= b:
            continue
        sub = d[b - y0:e - y0, a - x0:c - x0]
        v = sub[box_window_mask(corners[i], a, b, sub.shape)]
        if v.size and np.isfinite(v.min()):
            out[i] = v.min()
    return out


def _rule_depths(depth: np.ndarray, r: np.ndarray, rule: str, target_box: np.ndarray | None, radius: int,
                 grasp_depth_m: float, clearance_m: float) -> DepthEstimate:
    surface, source = corner_surface(depth, r, radius)
    cap = surface - clearance_m
    if rule == "corners":
        z = cap
        names = [s if np.isfinite(v) else "none" for s, v in zip(source, z)]
        return DepthEstimate(z, names, surface)
    if rule == "centre":
        ref = window_median(depth, r[:, :2], radius)
        names = ["centre"] * len(r)
        missing = ~np.isfinite(ref)
        if missing.any():
            inner = _interior_median(depth, r)
            ref = np.where(missing, inner, ref)
            names = ["interior" if m else n for m, n in zip(missing, names)]
    else:
        ref = object_top(depth, r, target_box)
        names = ["top"] * len(r)
    z = ref + grasp_depth_m
    capped = np.isfinite(cap) & (z > cap)
    z = np.where(capped, cap, z)
    names = [("none" if not np.isfinite(v) else f"{n}-capped" if c else n) for n, v, c in zip(names, z, capped)]
    return DepthEstimate(z, names, surface)
