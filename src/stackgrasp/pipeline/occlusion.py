"""Which detections the depth image shows covered by another detection.

Stage 1 is trained to find only unoccluded objects, but an object a few percent hidden under
another one still scores high now and then (the main loss of the simulated Table 5). The
depth image can tell which of two overlapping objects is on top: where the boxes of detections
``A`` and ``B`` overlap, the visible surface belongs to the upper one.

Rule: detection ``A`` is **covered** when, for some other detection ``B`` whose box overlaps
``A``'s in at least ``min_overlap_px`` pixels, the overlap holds at least ``min_area_m2`` of
*raised* surface: points more than ``min_rise_m`` nearer the camera than ``A``'s own top *next to
the overlap* -- the 25th percentile of the depths in ``A``'s box outside ``B``'s within
``band_m`` (12 mm at their depth) of the overlap (the object's higher parts there, robust to
the table between its edges; all of ``A``'s own part when the band holds fewer than 10 valid
depths, or with ``band_m=None``) -- that are ``B``'s surface: no more than
``occluder_margin_m`` (5 mm) above ``B``'s own highest part, the 5th percentile of the depths in
``B``'s box outside ``A``'s (when ``B`` has at least 10 valid depths there; else every raised
point counts). A point's area is that of its pixel at its depth, ``z**2 / (fx * fy)``, so the
threshold means the same for any camera and height (at 0.6 m and ``fx = fy = 534`` px, 50 mm^2
is 40 pixels).

Next to the overlap, not all of ``A``: an object lying on ``B`` tilts up towards it, so its
surface next to ``B`` is already high, while most of it lies low on the table; measured against
its lowest parts, ``B``'s surface beside it in the overlap (a thin pen's box over a mouse shows
the mouse on both sides of the pen) rises far enough to take the object on top for the one
underneath. An object ``B`` lies on keeps its own height next to ``B``, so its occluder rises
above it there as much as anywhere.

Raised points, not the overlap's median: an occluder that crosses only a corner or an edge of
``A``'s box, or whose own box is loose, leaves an overlap that is mostly ``A``'s surface and
table. (Taking the first uncovered one of stage 1's first 3 detections, with its TTA, on the
first frames of 840 simulated piles, 40 per size 2-8 of bench seeds 0, 1 and 2, the target was
a top-layer object of its class in 95.4 % of them with this rule, in 94.9 % with ``A``'s whole
own part as its top, the rule before it (10 piles won, 6 lost; 6 of the old rule's 37 moves
away from the first detection had left a top object), and in 91.9 % in plain score order; on
the 280 piles of seed 3, not used to choose the band: 95.0, 94.6 and 91.4 %.)
An object lying on ``B`` shows its own surface in the overlap, at or below its top. An object
*tilted* over ``B`` rises in the overlap above the rest of itself too, but that rise is also far
above anything ``B`` shows of itself: the second condition keeps it uncovered. Missing depths
(0 / NaN) are left out; with fewer than 10 valid depths in the overlap, or in ``A``'s own part
fewer than 10 or than 20 % of ``A``'s pixels (a sliver beside a nearly coincident box is mostly
edge and table), the pair says nothing. Depths are metres along the optical axis of a camera
looking down at the pile.

The pipeline tries covered detections after the others (score order within each group);
it never drops one, since an occluder stage 1 missed leaves nothing better to try.
"""

from __future__ import annotations

import cv2
import numpy as np

from stackgrasp.geometry import rbox_to_corners
from stackgrasp.pipeline.depth import box_window_mask, pixel_window

__all__ = ["cover_area", "covered"]

MIN_VALID = 10
MIN_OWN_SHARE = 0.2
OCCLUDER_MARGIN_M = 0.005
BAND_M = 0.012


def cover_area(depth: np.ndarray, boxes: np.ndarray, k: int, focal_px: tuple[float, float], min_rise_m: float,
               min_overlap_px: int = 15, occluder_margin_m: float | None = OCCLUDER_MARGIN_M,
               band_m: float | None = BAND_M) -> float:
    """The largest raised area (m^2) that another box of ``boxes`` ``(n, 5)`` (image px) shows over
    detection ``k``'s box: points of their overlap more than ``min_rise_m`` above ``k``'s own top
    and on the other object's surface (module docstring); 0.0 when no pair says anything.

    ``depth`` is ``(H, W)`` metres; ``focal_px`` the camera's ``(fx, fy)`` in pixels. A box's pixels
    are those OpenCV fills for its polygon. ``occluder_margin_m``: raised points more than this
    above the other box's own highest part are not its surface (``None``: no such check).
    ``band_m``: ``k``'s own top is taken within this distance (metres at its depth) of the overlap
    (``None``: over all of its own part).
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    if len(b) < 2:
        return 0.0
    fx, fy = (float(f) for f in focal_px)
    corners = rbox_to_corners(b)  # (n, 4, 2)
    lo, hi = corners.min(1), corners.max(1)  # axis-aligned bounds: most pairs are apart
    best = 0.0
    for j in range(len(b)):
        if j == k or (lo[j] > hi[k]).any() or (hi[j] < lo[k]).any():
            continue
        x0, y0, x1, y1 = pixel_window(depth.shape, corners[[k, j]])  # both boxes: B's own part too
        if x1 <= x0 or y1 <= y0:
            continue
        d = np.asarray(depth[y0:y1, x0:x1], dtype=np.float64)
        valid = np.isfinite(d) & (d > 0)
        a = box_window_mask(corners[k], x0, y0, d.shape)
        other = box_window_mask(corners[j], x0, y0, d.shape)
        overlap = a & other
        if overlap.sum() < min_overlap_px:
            continue
        own = a & ~other & valid
        zi, za = d[overlap & valid], d[own]
        if len(zi) < MIN_VALID or len(za) < max(MIN_VALID, MIN_OWN_SHARE * a.sum()):
            continue
        top = float(np.percentile(za, 25))
        if band_m is not None:
            band_px = band_m * np.sqrt(fx * fy) / float(np.median(za))
            near = cv2.distanceTransform((~overlap).astype(np.uint8), cv2.DIST_L2, 3) <= band_px
            zn = d[own & near]
            if len(zn) >= MIN_VALID:
                top = float(np.percentile(zn, 25))
        raised = zi[zi < top - min_rise_m]
        if occluder_margin_m is not None:
            zb = d[other & ~a & valid]
            if len(zb) >= MIN_VALID:
                raised = raised[raised >= float(np.percentile(zb, 5)) - occluder_margin_m]  # B's surface, not above it
        best = max(best, float(np.sum(raised * raised)) / (fx * fy))
    return best


def covered(depth: np.ndarray, boxes: np.ndarray, focal_px: tuple[float, float], min_rise_m: float, min_area_m2: float,
            min_overlap_px: int = 15, candidates: int | None = None, order: list[int] | None = None,
            wanted: int | None = None, band_m: float | None = BAND_M) -> np.ndarray:
    """``(n,)`` bool: detection ``i`` of ``boxes`` ``(n, 5)`` is covered (module docstring): another
    box shows at least ``min_area_m2`` of raised surface over it (:func:`cover_area`).

    Detections are tested in ``order`` (default: their own), at most ``candidates`` of them,
    stopping once ``wanted`` uncovered ones were found; the untested ones read ``False``.
    ``band_m``: as in :func:`cover_area`.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    out = np.zeros(len(b), dtype=bool)
    todo = list(range(len(b))) if order is None else list(order)
    if candidates is not None:
        todo = todo[:candidates]
    clear = 0
    for k in todo:
        out[k] = cover_area(depth, b, k, focal_px, min_rise_m, min_overlap_px, band_m=band_m) >= min_area_m2
        clear += not out[k]
        if wanted is not None and clear >= wanted:
            break
    return out
