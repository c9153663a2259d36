"""Rotated boxes: conversions, normalisation, exact and fast IoU, rotated NMS, box fitting.

A rotated box is ``(cx, cy, w, h, theta)``: centre in pixels (x right, y down), size in
pixels, ``theta`` in **degrees, counter-clockwise as seen on screen** (from +x towards -y).
``w`` is measured along ``theta``, ``h`` across it. Corners come as 4 points ``p0..p3``
with the edge ``p0 -> p1`` along ``theta`` (length ``w``) and ``p1 -> p2`` of length ``h``.

Two normalisations (DESIGN.md section 2):

* object boxes (stage 1): ``w >= h`` and ``theta`` in ``[0, 180)``: :func:`normalize_obox`;
* grasp rectangles (stage 2): ``theta`` in ``[0, 180)``, no ``w``/``h`` swap: :func:`normalize_grasp`.

Every function takes NumPy arrays or torch tensors and returns the same kind.

IoU (DESIGN.md sections 2 and 7). :func:`rbox_iou` is exact: polygon intersection with
shapely 2, each pair checked against the fast kernel and, where the two disagree beyond the
kernel's error bound, recomputed in rational arithmetic (GEOS 3.14 returns IoU 1 for some
rectangles that only touch). :func:`rbox_iou_fast` is a vectorised NumPy kernel for hot
paths (1000 x 1000 boxes: ~4x faster than the torch kernel it replaced, ~20x faster than
shapely); it agrees with it to ~1e-9 and carries a per-pair error bound. :func:`rbox_nms`
keeps exactly the boxes the greedy rule with :func:`rbox_iou` keeps, in the same order, but
looks only at pairs that can suppress (bounding boxes overlap and a projection bound on the
IoU exceeds the threshold), decides them with the fast kernel, and takes the exact IoU only
for pairs whose fast IoU lies within its error bound of the threshold. torchvision's rotated
kernels are used nowhere (some return ~0.33 for near-identical boxes).
"""

from __future__ import annotations

from typing import TypeVar, Union

import numpy as np
import torch

Array = Union[np.ndarray, torch.Tensor]
A = TypeVar("A", np.ndarray, torch.Tensor)

__all__ = [
    "angle_diff",
    "corners_to_rbox",
    "fit_rbox",
    "normalize_angle",
    "normalize_grasp",
    "normalize_obox",
    "rbox_area",
    "rbox_iou",
    "rbox_iou_fast",
    "rbox_nms",
    "rbox_to_corners",
]


# --------------------------------------------------------------------------------------
# small NumPy / torch dispatch helpers


def _is_torch(x: Array) -> bool:
    return isinstance(x, torch.Tensor)


def _as_float(x: Array) -> Array:
    """A floating copy-free view when possible (ints become float64 / float32)."""
    if _is_torch(x):
        return x if x.is_floating_point() else x.to(torch.get_default_dtype())
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def _check_last(x: Array, n: int, name: str) -> None:
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{name}: expected shape (..., {n}), got {tuple(x.shape)}")


def _stack(parts: list, axis: int, like: Array) -> Array:
    if _is_torch(like):
        return torch.stack(parts, dim=axis)
    return np.stack(parts, axis=axis)


def _atan2_deg(y: Array, x: Array) -> Array:
    if _is_torch(y):
        return torch.rad2deg(torch.atan2(y, x))
    return np.degrees(np.arctan2(y, x))


def _hypot(x: Array, y: Array) -> Array:
    return torch.hypot(x, y) if _is_torch(x) else np.hypot(x, y)


def _where(c: Array, a: Array, b: Array) -> Array:
    return torch.where(c, a, b) if _is_torch(c) else np.where(c, a, b)


# --------------------------------------------------------------------------------------
# angles and normalisation


def normalize_angle(theta: A, period: float = 180.0) -> A:
    """Angles (degrees) taken into ``[0, period)``."""
    theta = _as_float(theta)
    out = theta % period  # Python-style modulo: result has the sign of the divisor
    # float rounding can give exactly `period` for tiny negative inputs
    return _where(out >= period, out - period, out)


def angle_diff(a: Array, b: Array, period: float = 180.0) -> Array:
    """Absolute angle difference modulo ``period`` (degrees), in ``[0, period / 2]``.

    ``angle_diff(178, 0) == 2`` and ``angle_diff(90, 270) == 0``. Broadcasts.
    """
    d = normalize_angle(_as_float(a) - _as_float(b), period)
    return _where(d > period / 2, period - d, d)


def normalize_grasp(boxes: A) -> A:
    """Grasp rectangles ``(..., 5)`` with ``theta`` taken into ``[0, 180)``; ``w``, ``h`` kept."""
    boxes = _as_float(boxes)
    _check_last(boxes, 5, "normalize_grasp")
    out = boxes.clone() if _is_torch(boxes) else boxes.copy()
    out[..., 4] = normalize_angle(boxes[..., 4])
    return out


def normalize_obox(boxes: A) -> A:
    """Object boxes ``(..., 5)`` with ``w >= h`` (swapping and turning by 90 deg) and ``theta`` in ``[0, 180)``."""
    boxes = _as_float(boxes)
    _check_last(boxes, 5, "normalize_obox")
    w, h, t = boxes[..., 2], boxes[..., 3], boxes[..., 4]
    swap = h > w
    out = boxes.clone() if _is_torch(boxes) else boxes.copy()
    out[..., 2] = _where(swap, h, w)
    out[..., 3] = _where(swap, w, h)
    out[..., 4] = normalize_angle(_where(swap, t + 90.0, t))
    return out


# --------------------------------------------------------------------------------------
# corners


def rbox_to_corners(boxes: A) -> A:
    """Rotated boxes ``(..., 5)`` -> corners ``(..., 4, 2)`` in pixels.

    ``p0 -> p1`` runs along ``theta`` with length ``w``; ``p1 -> p2`` has length ``h``.
    With ``theta = 0``: ``p0 = (cx - w/2, cy + h/2)``, ``p1 = (cx + w/2, cy + h/2)``,
    ``p2 = (cx + w/2, cy - h/2)``, ``p3 = (cx - w/2, cy - h/2)`` (counter-clockwise on screen).
    """
    boxes = _as_float(boxes)
    _check_last(boxes, 5, "rbox_to_corners")
    cx, cy, w, h, t = (boxes[..., i] for i in range(5))
    rad = torch.deg2rad(t) if _is_torch(t) else np.radians(t)
    c = torch.cos(rad) if _is_torch(rad) else np.cos(rad)
    s = torch.sin(rad) if _is_torch(rad) else np.sin(rad)
    # unit vector along theta on screen (y down): (cos, -sin); across it, turned +90 deg CCW: (-sin, -cos)
    ux, uy = c, -s
    vx, vy = -s, -c
    hw, hh = w / 2, h / 2
    xs = [cx - hw * ux - hh * vx, cx + hw * ux - hh * vx, cx + hw * ux + hh * vx, cx - hw * ux + hh * vx]
    ys = [cy - hw * uy - hh * vy, cy + hw * uy - hh * vy, cy + hw * uy + hh * vy, cy - hw * uy + hh * vy]
    pts = [_stack([x, y], -1, boxes) for x, y in zip(xs, ys)]
    return _stack(pts, -2, boxes)


def corners_to_rbox(corners: A) -> A:
    """Corners ``(..., 4, 2)`` -> rotated boxes ``(..., 5)``; ``theta`` in ``[0, 180)``, no ``w``/``h`` swap.

    Centre = mean of the corners; ``w`` = mean length of edges ``p0->p1`` and ``p3->p2``;
    ``h`` = mean length of ``p1->p2`` and ``p0->p3``; ``theta`` = direction of ``p0->p1``
    (averaged with ``p3->p2``). This is the Cornell rectangle -> grasp conversion, and it
    does not depend on the corners' winding.
    """
    corners = _as_float(corners)
    if corners.ndim < 2 or tuple(corners.shape[-2:]) != (4, 2):
        raise ValueError(f"corners_to_rbox: expected shape (..., 4, 2), got {tuple(corners.shape)}")
    p0, p1, p2, p3 = (corners[..., i, :] for i in range(4))
    centre = corners.mean(-2) if _is_torch(corners) else corners.mean(axis=-2)
    e01 = p1 - p0
    e32 = p2 - p3
    w = (_hypot(e01[..., 0], e01[..., 1]) + _hypot(e32[..., 0], e32[..., 1])) / 2
    e12 = p2 - p1
    e03 = p3 - p0
    h = (_hypot(e12[..., 0], e12[..., 1]) + _hypot(e03[..., 0], e03[..., 1])) / 2
    d = e01 + e32
    theta = normalize_angle(_atan2_deg(-d[..., 1], d[..., 0]))
    return _stack([centre[..., 0], centre[..., 1], w, h, theta], -1, corners)


def rbox_area(boxes: A) -> A:
    """Areas ``(...)`` of rotated boxes ``(..., 5)`` in square pixels."""
    _check_last(boxes, 5, "rbox_area")
    return _as_float(boxes)[..., 2] * _as_float(boxes)[..., 3]


# --------------------------------------------------------------------------------------
# IoU


def _to_numpy64(x: Array) -> np.ndarray:
    if _is_torch(x):
        return x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def _check_boxes(x: np.ndarray, name: str) -> np.ndarray:
    if x.ndim == 1 and x.shape[0] == 0:
        x = x.reshape(0, 5)
    if x.ndim != 2 or x.shape[1] != 5:
        raise ValueError(f"{name}: expected shape (N, 5) boxes (cx, cy, w, h, theta), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: boxes must be finite, got NaN or inf")
    if np.any(x[:, 2:4] < 0):
        raise ValueError(f"{name}: box sizes w, h must be >= 0")
    return x


def _result_like(out: np.ndarray, like: Array) -> Array:
    if _is_torch(like):
        dtype = like.dtype if like.is_floating_point() else torch.get_default_dtype()
        return torch.from_numpy(out).to(device=like.device, dtype=dtype)
    return out


def _aabb(corners: np.ndarray) -> np.ndarray:
    """Axis-aligned bounds ``(N, 4)`` = ``(x0, y0, x1, y1)`` of corners ``(N, 4, 2)``."""
    return np.concatenate([corners.min(axis=1), corners.max(axis=1)], axis=1)


def _expand_ranges(starts: np.ndarray, stops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ranges ``[starts[k], stops[k])``: the owner ``k`` and the value of each element, concatenated."""
    counts = np.maximum(stops - starts, 0)
    owner = np.repeat(np.arange(len(starts)), counts)
    first = np.cumsum(counts) - counts
    return owner, np.arange(owner.size) - np.repeat(first - starts, counts)


def _overlapping_pairs(bounds_a: np.ndarray, bounds_b: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs whose axis-aligned bounds ``(N, 4)`` overlap with positive area (sweep along x).

    All other pairs have an intersection of area exactly 0: polygons inside bounds that are
    disjoint or only touch share at most a segment. With ``bounds_b`` None: pairs ``i != j``
    of ``bounds_a``, each once (in no particular orientation).
    """
    same = bounds_b is None
    bounds_b = bounds_a if same else bounds_b
    ax0, ay0, ax1, ay1 = (np.ascontiguousarray(bounds_a[:, k]) for k in range(4))
    bx0, by0, bx1, by1 = (np.ascontiguousarray(bounds_b[:, k]) for k in range(4))
    ob = np.argsort(bx0, kind="stable")
    xb = bx0[ob]
    # each pair once: x0_b in [x0_a, x1_a) (for one set: later in x0 order), then x0_a in (x0_b, x1_b)
    first = np.arange(1, len(ob) + 1) if same else np.searchsorted(xb, ax0, "left")
    if same:
        owner, pos = _expand_ranges(first, np.searchsorted(xb, bx1[ob], "left"))
        parts = [(ob[owner], ob[pos])]
    else:
        owner, pos = _expand_ranges(first, np.searchsorted(xb, ax1, "left"))
        oa = np.argsort(ax0, kind="stable")
        xa = ax0[oa]
        owner2, pos2 = _expand_ranges(np.searchsorted(xa, bx0, "right"), np.searchsorted(xa, bx1, "left"))
        parts = [(owner, ob[pos]), (oa[pos2], owner2)]
    out_a, out_b = [], []
    for ia, ib in parts:
        ok = (ay0[ia] < by1[ib]) & (by0[ib] < ay1[ia])
        ia, ib = ia[ok], ib[ok]
        ok = (ax0[ia] < bx1[ib]) & (bx0[ib] < ax1[ia])
        out_a.append(ia[ok])
        out_b.append(ib[ok])
    return np.concatenate(out_a), np.concatenate(out_b)


# The fast kernel. The intersection of convex polygons A and B is bounded by the parts of A's
# edges inside B and of B's edges inside A; by Green's theorem its area is the sum of
# cross(start, end) / 2 over those parts, about any one origin — no vertex sorting. Each part is
# found by Liang-Barsky clipping of an edge against the other box in that box's own frame, where
# it is the slab pair |x| <= w/2, |y| <= h/2. About B's centre, A's edge i (corner p_i, edge
# vector r_i, inside for t in [t_in, t_out]) adds (t_out - t_in) * cross(p_i, r_i) / 2, and each
# of B's edges adds (t_out - t_in) * area_B / 4. An edge of A and one of B each of whose two ends
# lie within `tol` of the other's line lie along one line: A's counts as inside when both run the
# same way, B's never, so a shared edge is counted once and a touching one never; that rule moves
# the area by at most tol per unit of edge length. _iou_fast_pairs bounds the error from it, from
# rounding, and from crossings at grazing angles, where rounding moves a crossing far along an edge.

_SU = np.array([-1.0, 1.0, 1.0, -1.0])  # corner i = centre + _SU[i] * u + _SV[i] * v (u, v: half sides)
_SV = np.array([-1.0, -1.0, 1.0, 1.0])
_RU = np.array([2.0, 0.0, -2.0, 0.0])  # edge i (corner i -> i + 1) = _RU[i] * u + _RV[i] * v
_RV = np.array([0.0, 2.0, 0.0, -2.0])
_NEXT = np.array([1, 2, 3, 0])
_TOL = 1e-10  # collinearity tolerance, relative to the pair's extent
_EPS = 1e-14  # bound on relative rounding of coordinates (ours and shapely's)

# rows of the per-box table made by _frames
_X, _Y, _HW, _HH, _COS, _SIN, _AREA = range(7)


def _frames(boxes: np.ndarray) -> np.ndarray:
    """A table ``(7, N)``, one column per box: centre ``x``, centre ``y`` flipped up, half ``w``, half ``h``,
    cos, sin, ``w * h`` (rows ``_X`` ... ``_AREA``).

    In the y-up frame ``theta`` turns counter-clockwise, so the corner order of
    :func:`rbox_to_corners` is counter-clockwise.
    """
    rad = np.radians(boxes[:, 4])
    return np.stack(
        [boxes[:, 0], -boxes[:, 1], boxes[:, 2] / 2, boxes[:, 3] / 2, np.cos(rad), np.sin(rad), boxes[:, 2] * boxes[:, 3]]
    )


def _clip_both_ways(fa: np.ndarray, fb: np.ndarray, with_error: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Clip A's edges against B (rows ``:P``) and B's edges against A (rows ``P:``).

    ``fa``, ``fb``: :func:`_frames` columns ``(7, P)``. Returns for the ``(2P, 4)`` edges the
    lengths, in edge parameter ``t`` in ``[0, 1]``, of their parts inside the other box; their
    weights ``cross(p_i, r_i)`` about the other box's centre; with ``with_error``, their
    sensitivities ``sum |1 / r_k|`` over their crossings with the other box's boundary lines
    inside the edge (``r_k``: the edge's component across that line): a corner off by
    ``delta`` across a line moves such a crossing by ``delta / |r_k|`` in ``t``, a lot for a
    grazing edge. Call under ``np.errstate(all="ignore")``.
    """
    p = fa.shape[1]
    x, y = np.concatenate([fa, fb], axis=1), np.concatenate([fb, fa], axis=1)  # clip x against y
    c = x[_COS] * y[_COS] + x[_SIN] * y[_SIN]  # cos(theta_x - theta_y)
    s = x[_SIN] * y[_COS] - x[_COS] * y[_SIN]  # sin(theta_x - theta_y)
    ex, ey = x[_X] - y[_X], x[_Y] - y[_Y]
    dx = (y[_COS] * ex + y[_SIN] * ey)[:, None]  # x's centre in y's frame
    dy = (y[_COS] * ey - y[_SIN] * ex)[:, None]
    hw, hh = y[_HW, :, None], y[_HH, :, None]
    tol = (_TOL * (1.0 + np.hypot(ex, ey) + x[_HW] + x[_HH] + y[_HW] + y[_HH]))[:, None]
    ux, uy = (c * x[_HW])[:, None], (s * x[_HW])[:, None]  # x's half sides in y's frame
    vx, vy = (-s * x[_HH])[:, None], (c * x[_HH])[:, None]
    px = dx + ux * _SU + vx * _SV  # corners (2P, 4)
    py = dy + uy * _SU + vy * _SV
    rx = ux * _RU + vx * _RV  # edges (2P, 4)
    ry = uy * _RU + vy * _RV
    ix, iy = 1.0 / rx, 1.0 / ry
    x1, x2 = (-hw - px) * ix, (hw - px) * ix
    y1, y2 = (-hh - py) * iy, (hh - py) * iy
    # fmin / fmax drop the NaN of 0 * inf (an edge exactly along a slab line): such an edge is
    # within tol of the line and handled below
    xlo, xhi = np.fmin(x1, x2), np.fmax(x1, x2)
    ylo, yhi = np.fmin(y1, y2), np.fmax(y1, y2)
    near_x = np.abs(np.abs(px) - hw) <= tol
    near_y = np.abs(np.abs(py) - hh) <= tol
    on_x = on_y = None
    if near_x.any() or near_y.any():
        on_x, on_y = _collinear_edges(near_x, near_y, px, py, p)
        # y's boundary runs counter-clockwise: +y on x = +hw, -y on x = -hw, -x on y = +hh, +x on y = -hh;
        # a shared edge counts once, as A's, and only where both run the same way
        keep = (np.arange(2 * p) < p)[:, None]
        in_x = on_x & keep & (np.sign(px) * ry > 0)
        in_y = on_y & keep & (np.sign(py) * rx < 0)
        xlo = np.where(on_x, np.where(in_x, -np.inf, np.inf), xlo)
        xhi = np.where(on_x, np.where(in_x, np.inf, -np.inf), xhi)
        ylo = np.where(on_y, np.where(in_y, -np.inf, np.inf), ylo)
        yhi = np.where(on_y, np.where(in_y, np.inf, -np.inf), yhi)
    span = np.maximum(np.fmin(np.fmin(xhi, yhi), 1.0) - np.fmax(np.fmax(xlo, ylo), 0.0), 0.0)
    # cross(p_i, r_i) = cross(d + a u + b v, r_i) = area_x / 2 + 2 * (cross(d, u), cross(d, v), -.., -..)_i
    kdu = dx * uy - dy * ux
    kdv = dx * vy - dy * vx
    weights = np.concatenate([kdu, kdv, -kdu, -kdv], axis=1) * 2.0 + x[_AREA, :, None] / 2
    if not with_error:
        return span, weights, None
    margin = 1e-6  # a crossing just past an end may be inside the edge in shapely's rounding
    cross_x = (np.abs(x1 - 0.5) <= 0.5 + margin).astype(np.float64) + (np.abs(x2 - 0.5) <= 0.5 + margin)
    cross_y = (np.abs(y1 - 0.5) <= 0.5 + margin).astype(np.float64) + (np.abs(y2 - 0.5) <= 0.5 + margin)
    if on_x is not None:  # an edge taken as lying on a line uses no crossing with it
        cross_x[on_x] = 0.0
        cross_y[on_y] = 0.0
    # an edge parallel to a line (1 / r_k = inf) never crosses it
    grazing = np.where(cross_x > 0, cross_x * np.abs(ix), 0.0) + np.where(cross_y > 0, cross_y * np.abs(iy), 0.0)
    return span, weights, grazing


def _collinear_edges(near_x: np.ndarray, near_y: np.ndarray, px: np.ndarray, py: np.ndarray,
                     p: int) -> tuple[np.ndarray, np.ndarray]:
    """Which of the ``(2P, 4)`` edges of :func:`_clip_both_ways` lie along a boundary line of the other box.

    An edge of one box and an edge of the other lie along one line when each has both ends
    within ``tol`` of the other's line (one way only is not enough: a short edge can be
    near a long one's line while the long one, slightly turned, is not near the short
    one's). Returns the edges along an ``x = +-hw`` and along a ``y = +-hh`` line, ``(2P, 4)``.
    """
    nxt = _NEXT
    ends_x = near_x & near_x[:, nxt] & ((px > 0) == (px[:, nxt] > 0))
    ends_y = near_y & near_y[:, nxt] & ((py > 0) == (py[:, nxt] > 0))
    # the other box's edge k lies on the line y = -hh (k = 0), x = +hw (1), y = +hh (2), x = -hw (3)
    line = np.zeros(ends_x.shape + (4,), dtype=bool)  # (2P, 4 edges, 4 lines)
    line[..., 0] = ends_y & (py < 0)
    line[..., 1] = ends_x & (px > 0)
    line[..., 2] = ends_y & (py > 0)
    line[..., 3] = ends_x & (px < 0)
    both = line[:p] & line[p:].transpose(0, 2, 1)  # (P, A's edge, B's edge): each on the other's line
    on = np.concatenate([both, both.transpose(0, 2, 1)])  # (2P, own edge, other's edge)
    return on[..., 1] | on[..., 3], on[..., 0] | on[..., 2]


def _intersection_fast(fa: np.ndarray, fb: np.ndarray, with_error: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Intersection areas ``(P,)`` of paired boxes given by :func:`_frames` columns ``(7, P)``.

    With ``with_error``, also a bound ``(P,)`` on how far it may be from shapely's, see
    :func:`_iou_fast_pairs`. Call under ``np.errstate(all="ignore")``.
    """
    p = fa.shape[1]
    span, weights, grazing = _clip_both_ways(fa, fb, with_error)
    area_a, area_b = fa[_AREA], fb[_AREA]
    # about B's centre: A's edges by their weights, each of B's edges by area_b / 2
    inter = 0.5 * (span[:p] * weights[:p]).sum(axis=1) + area_b / 4 * span[p:].sum(axis=1)
    inter = np.fmin(np.fmax(inter, 0.0), np.minimum(area_a, area_b))
    if not with_error:
        return inter, None
    extent = 1.0 + np.hypot(fa[_X] - fb[_X], fa[_Y] - fb[_Y]) + fa[_HW] + fa[_HH] + fb[_HW] + fb[_HH]
    magnitude = extent + np.abs(fa[_X]) + np.abs(fa[_Y]) + np.abs(fb[_X]) + np.abs(fb[_Y])
    perimeters = 4 * (fa[_HW] + fa[_HH] + fb[_HW] + fb[_HH])
    # an edge's contribution span * w / 2 moves by |w| / 2 per unit of t its ends move
    sensitivity = 0.5 * ((grazing[:p] * np.abs(weights[:p])).sum(axis=1) + area_b / 2 * grazing[p:].sum(axis=1))
    error = 8 * (_TOL * extent + _EPS * magnitude) * perimeters + _EPS * magnitude * sensitivity
    return inter, error


def _iou_fast_pairs(fa: np.ndarray, fb: np.ndarray, with_bound: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """IoU ``(P,)`` of paired :func:`_frames` columns by the fast kernel, and optionally a bound
    ``(P,)`` on |fast IoU - shapely's IoU| (:func:`_shapely_pair_iou`).

    The bound: the collinearity rule moves the intersection by at most ``tol`` per unit of
    edge length; rounding, ours and that of the corners shapely is given, by about
    ``_EPS * magnitude`` per unit of length, except where an edge crosses a boundary line
    at a grazing angle, where a corner's rounding moves the crossing by ``_EPS * magnitude /
    |r_k|`` along the edge (the sensitivities of :func:`_clip_both_ways`). The IoU moves by at
    most twice the intersection's error over the union; a floor of 1e-9 covers the rest.
    """
    with np.errstate(all="ignore"):
        inter, error = _intersection_fast(fa, fb, with_bound)
        union = fa[_AREA] + fb[_AREA] - inter
        iou = np.clip(np.where(union > 0, inter / union, 0.0), 0.0, 1.0)
        if not with_bound:
            return iou, None
        # no union: both boxes have no area, and both IoUs are 0 by the same rule
        return iou, np.where(union > 0, 1e-9 + 2 * error / union, 0.0)


def _polygons(corners: np.ndarray) -> np.ndarray:
    import shapely

    return shapely.polygons(corners)


def _shapely_pair_iou(pa: np.ndarray, pb: np.ndarray, area_a: np.ndarray, area_b: np.ndarray) -> np.ndarray:
    """Exact IoU ``(P,)`` of paired boxes given as shapely polygons ``(P,)`` of their corners and areas ``w * h``.

    The one formula behind :func:`rbox_iou` (and the exact decisions of :func:`rbox_nms`):
    shapely's intersection area over ``area_a + area_b - intersection``, 0 where that union
    is empty, clipped to ``[0, 1]``.
    """
    import shapely

    inter = shapely.area(shapely.intersection(pa, pb))
    union = area_a + area_b - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return np.clip(iou, 0.0, 1.0)


def _rational_intersection(ca: np.ndarray, cb: np.ndarray) -> float:
    """Intersection area of two quadrilaterals ``(4, 2)`` in exact rational arithmetic (then rounded).

    Sutherland-Hodgman: ``ca`` clipped by the closed half-planes of ``cb``'s edges, with every
    float coordinate taken exactly as a fraction. Slow; for the few pairs shapely gets wrong.
    """
    from fractions import Fraction

    def signed_area(poly):
        return sum(p[0] * q[1] - q[0] * p[1] for p, q in zip(poly, poly[1:] + poly[:1])) / 2

    a = [(Fraction(x), Fraction(y)) for x, y in ca.tolist()]
    b = [(Fraction(x), Fraction(y)) for x, y in cb.tolist()]
    if signed_area(a) == 0 or signed_area(b) == 0:
        return 0.0
    if signed_area(b) < 0:
        b = b[::-1]
    poly = a
    for q0, q1 in zip(b, b[1:] + b[:1]):
        def side(p, q0=q0, q1=q1):
            return (q1[0] - q0[0]) * (p[1] - q0[1]) - (q1[1] - q0[1]) * (p[0] - q0[0])

        clipped = []
        for p, r in zip(poly, poly[1:] + poly[:1]):
            sp, sr = side(p), side(r)
            if sp >= 0:
                clipped.append(p)
            if (sp >= 0) != (sr >= 0):
                t = sp / (sp - sr)
                clipped.append((p[0] + t * (r[0] - p[0]), p[1] + t * (r[1] - p[1])))
        poly = clipped
        if len(poly) < 3:
            return 0.0
    return float(abs(signed_area(poly)))


def _exact_pair_iou(ca: np.ndarray, cb: np.ndarray, fa: np.ndarray, fb: np.ndarray,
                    pa: np.ndarray | None = None, pb: np.ndarray | None = None,
                    fast: tuple[np.ndarray, np.ndarray] | None = None, chunk: int = 8192) -> np.ndarray:
    """Exact IoU ``(P,)`` of paired boxes: corners ``(P, 4, 2)``, :func:`_frames` columns ``(7, P)``.

    Shapely's IoU (:func:`_shapely_pair_iou`; ``pa``, ``pb``: the corners' polygons, made
    here when None), checked against the fast kernel: where the two differ by more than the
    kernel's error bound (``fast``: its IoU and bound when already computed), the
    intersection is computed in exact rational arithmetic instead. GEOS 3.14 returns the
    whole of one rectangle as its intersection with a neighbour that touches it along an
    edge whose ends differ by a rounding step; this catches that.
    """
    pa = _polygons(ca) if pa is None else pa
    pb = _polygons(cb) if pb is None else pb
    area_a, area_b = fa[_AREA], fb[_AREA]
    iou = _shapely_pair_iou(pa, pb, area_a, area_b)
    if fast is None:
        parts = [_iou_fast_pairs(fa[:, k : k + chunk], fb[:, k : k + chunk], with_bound=True) for k in range(0, iou.size, chunk)]
        fast = (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])) if parts else (iou, iou)
    off = np.flatnonzero(~(np.abs(iou - fast[0]) <= fast[1]))
    for k in off.tolist():
        inter = _rational_intersection(ca[k], cb[k])
        union = area_a[k] + area_b[k] - inter
        iou[k] = min(max(inter / union, 0.0), 1.0) if union > 0 else 0.0
    return iou


def rbox_iou(boxes1: Array, boxes2: Array) -> Array:
    """Exact pairwise IoU of rotated boxes by polygon intersection (shapely 2, vectorised).

    Only pairs whose axis-aligned bounds overlap are computed; the others are exactly 0. Each
    is checked against the fast kernel of :func:`rbox_iou_fast` and recomputed in exact
    rational arithmetic where the two disagree beyond that kernel's error bound (shapely 2.2
    on GEOS 3.14 returns IoU 1 for some pairs of rectangles that only touch).

    Args:
        boxes1: ``(N, 5)`` boxes ``(cx, cy, w, h, theta_deg)``.
        boxes2: ``(M, 5)`` boxes.

    Returns:
        ``(N, M)`` IoU in ``[0, 1]`` (0 where a union is empty), same kind as ``boxes1``.
    """
    a = _check_boxes(_to_numpy64(boxes1), "rbox_iou boxes1")
    b = _check_boxes(_to_numpy64(boxes2), "rbox_iou boxes2")
    out = np.zeros((a.shape[0], b.shape[0]), dtype=np.float64)
    if a.size == 0 or b.size == 0:
        return _result_like(out, boxes1)
    ca, cb = rbox_to_corners(a), rbox_to_corners(b)
    ia, ib = _overlapping_pairs(_aabb(ca), _aabb(cb))
    if ia.size:
        pa, pb = _polygons(ca), _polygons(cb)
        fa, fb = _frames(a).take(ia, axis=1), _frames(b).take(ib, axis=1)
        out[ia, ib] = _exact_pair_iou(ca[ia], cb[ib], fa, fb, pa[ia], pb[ib])
    return _result_like(out, boxes1)


def rbox_iou_fast(boxes1: Array, boxes2: Array, chunk: int = 8192) -> Array:
    """Pairwise rotated IoU ``(N, M)`` by a vectorised NumPy kernel (float64), for hot paths.

    Agrees with :func:`rbox_iou` to about 1e-9 (tested), including near-identical boxes, a box
    inside another, shared and touching edges. Pairs whose axis-aligned bounds do not overlap
    are 0; the rest are computed ``chunk`` pairs at a time to bound memory.
    """
    a = _check_boxes(_to_numpy64(boxes1), "rbox_iou_fast boxes1")
    b = _check_boxes(_to_numpy64(boxes2), "rbox_iou_fast boxes2")
    out = np.zeros((a.shape[0], b.shape[0]), dtype=np.float64)
    if a.size == 0 or b.size == 0:
        return _result_like(out, boxes1)
    ia, ib = _overlapping_pairs(_aabb(rbox_to_corners(a)), _aabb(rbox_to_corners(b)))
    fa, fb = _frames(a), _frames(b)
    chunk = max(int(chunk), 1)
    for start in range(0, ia.size, chunk):
        sa, sb = ia[start : start + chunk], ib[start : start + chunk]
        out[sa, sb] = _iou_fast_pairs(fa.take(sa, axis=1), fb.take(sb, axis=1))[0]
    return _result_like(out, boxes1)


# --------------------------------------------------------------------------------------
# NMS

_UNDECIDED, _KEPT, _SUPPRESSED = 0, 1, 2


def rbox_nms(
    boxes: Array,
    scores: Array,
    iou_threshold: float,
    exact: bool = False,
    *,
    labels: Array | None = None,
    max_keep: int | None = None,
) -> Array:
    """Greedy rotated non-maximum suppression with the true polygon IoU.

    In descending score order (ties keep input order) a box is kept unless its IoU with an
    already kept box of the same label exceeds ``iou_threshold``. A small box inside a big one
    keeps its true IoU (area ratio), so both survive unless that ratio exceeds the threshold.

    Both paths keep the same boxes, in the same order, as that greedy rule with the exact IoU
    of :func:`rbox_iou`. ``exact=True`` is that rule written out: the full IoU matrix, then the
    greedy loop. The default path gets there with far less work. Only pairs that can
    suppress are looked at: axis-aligned bounds overlap and an upper bound of the IoU from
    the boxes' projections on each other's axes exceeds the threshold (less rounding). Their
    IoU comes from the fast kernel of :func:`rbox_iou_fast`, in one batch when there are
    few (up to ``_EAGER_PAIRS``), else round by round for the pairs of kept boxes with boxes
    still undecided only. A pair whose fast IoU lies within the kernel's error bound of the
    threshold is decided by the exact IoU instead, so ties and near ties go as they do there.

    Args:
        boxes: ``(N, 5)`` rotated boxes.
        scores: ``(N,)`` scores.
        iou_threshold: IoU above which a lower-scoring box is suppressed (NaN or >= 1:
            nothing is; < 0: all but each label's best are).
        exact: compute every IoU with shapely (the reference; slow).
        labels: ``(N,)`` integer classes: boxes of different labels never suppress each
            other. None: one class.
        max_keep: return only the first ``max_keep`` kept boxes (the greedy order's prefix;
            stops early). None: all.

    Returns:
        Kept indices ``(K,)`` (int64) by descending score; a torch tensor on ``boxes``'
        device when ``boxes`` is one, else a NumPy array.

    Raises:
        ValueError: boxes not ``(N, 5)``, not finite or with negative sizes; scores or labels
            of another length; scores not finite.
    """
    b = _to_numpy64(boxes)
    s = _to_numpy64(scores)
    if b.ndim == 1 and b.size == 0:
        b = b.reshape(0, 5)
    if s.ndim != 1 or (b.ndim >= 1 and s.shape[0] != b.shape[0]):
        raise ValueError(f"rbox_nms: scores must have shape ({b.shape[0] if b.ndim else '?'},), got {s.shape}")
    b = _check_boxes(b, "rbox_nms boxes")
    if not np.all(np.isfinite(s)):
        raise ValueError("rbox_nms: scores must be finite")
    lab = None
    if labels is not None:
        lab = (labels.detach().cpu().numpy() if _is_torch(labels) else np.asarray(labels)).reshape(-1)
        if lab.shape[0] != b.shape[0]:
            raise ValueError(f"rbox_nms: labels must have shape ({b.shape[0]},), got {lab.shape}")
    order = np.argsort(-s, kind="stable")
    ranked = b[order]
    ranked_labels = None if lab is None else lab[order]
    limit = b.shape[0] if max_keep is None else max(int(max_keep), 0)
    if exact:
        kept_ranks = _greedy_exact(ranked, float(iou_threshold), ranked_labels)
    else:
        kept_ranks = _greedy_fast(ranked, float(iou_threshold), ranked_labels, limit)
    kept = order[kept_ranks[:limit]].astype(np.int64)
    if _is_torch(boxes):
        return torch.from_numpy(kept).to(boxes.device)
    return kept


def _greedy_exact(b: np.ndarray, thr: float, labels: np.ndarray | None) -> np.ndarray:
    """Kept ranks of boxes ``(N, 5)`` sorted best first: the full shapely IoU matrix, then the greedy loop."""
    keep: list[int] = []
    if b.shape[0]:
        suppress = rbox_iou(b, b) > thr
        if labels is not None:
            suppress &= labels[:, None] == labels[None, :]
        suppressed = np.zeros(b.shape[0], dtype=bool)
        for i in range(b.shape[0]):
            if suppressed[i]:
                continue
            keep.append(i)
            suppressed |= suppress[i]
    return np.asarray(keep, dtype=np.int64)


def _iou_upper_bound(fa: np.ndarray, fb: np.ndarray) -> np.ndarray:
    """An upper bound ``(P,)`` of the IoU of paired boxes (:func:`_frames` columns), from projections.

    The intersection lies inside A and inside the strips that B's projections on A's two axes
    cut out, so its area is at most the product of the two overlap lengths (and likewise
    with A and B swapped, and at most the smaller area); IoU grows with the intersection.
    Boxes that one of the four axes separates (all disjoint pairs of rectangles) get 0.
    """
    c = np.abs(fa[_COS] * fb[_COS] + fa[_SIN] * fb[_SIN])
    s = np.abs(fa[_SIN] * fb[_COS] - fa[_COS] * fb[_SIN])
    ex, ey = fb[_X] - fa[_X], fb[_Y] - fa[_Y]

    def overlap(d, half_moving, half_fixed):  # length of [-half_fixed, half_fixed] & [d - half_moving, d + half_moving]
        return np.maximum(np.minimum(half_fixed, d + half_moving) - np.maximum(-half_fixed, d - half_moving), 0.0)

    def in_frame_of(f, g, sign):  # the part of g inside f's strips
        du = sign * (f[_COS] * ex + f[_SIN] * ey)
        dv = sign * (f[_COS] * ey - f[_SIN] * ex)
        return overlap(du, c * g[_HW] + s * g[_HH], f[_HW]) * overlap(dv, s * g[_HW] + c * g[_HH], f[_HH])

    inter = np.minimum(np.minimum(in_frame_of(fa, fb, 1.0), in_frame_of(fb, fa, -1.0)), np.minimum(fa[_AREA], fb[_AREA]))
    union = fa[_AREA] + fb[_AREA] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def _suppression_candidates(
    corners: np.ndarray, frames: np.ndarray, thr: float, labels: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of ranks ``(lo, hi)``, ``lo < hi``, sorted by ``lo``, whose IoU may exceed ``thr >= 0``.

    Every other pair has shapely IoU <= ``thr``: bounds that do not overlap (IoU 0), other
    labels, or an IoU upper bound (:func:`_iou_upper_bound`) below ``thr`` by more than
    rounding can move shapely's IoU: ``_EPS * magnitude`` per unit of the perimeters, over
    a union >= either area, with the coordinates' largest magnitude (the bound needs no
    crossing, so no grazing term).
    """
    i, j = _overlapping_pairs(_aabb(corners))
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    if labels is not None:
        same = labels[lo] == labels[hi]
        lo, hi = lo[same], hi[same]
    magnitude = 1.0 + 4 * float(np.max(np.abs(frames[_X]) + np.abs(frames[_Y]) + frames[_HW] + frames[_HH]))
    perimeter, area = 4 * (frames[_HW] + frames[_HH]), frames[_AREA]
    larger = np.maximum(area[lo], area[hi])  # 0: both boxes have no area, IoU 0
    with np.errstate(divide="ignore", invalid="ignore"):
        margin = 1e-9 + 8 * _EPS * magnitude * (perimeter[lo] + perimeter[hi]) / larger
    possible = (larger > 0) & (_iou_upper_bound(frames.take(lo, axis=1), frames.take(hi, axis=1)) > thr - margin)
    lo, hi = lo[possible], hi[possible]
    by_lo = np.argsort(lo, kind="stable")
    return lo[by_lo], hi[by_lo]


def _suppresses(i: np.ndarray, j: np.ndarray, frames: np.ndarray, corners: np.ndarray, thr: float) -> np.ndarray:
    """Whether shapely's IoU of each pair of ranks ``(i, j)`` exceeds ``thr``: the fast kernel
    decides unless its IoU lies within its error bound of ``thr``, then shapely does."""
    iou, bound = _iou_fast_pairs(frames.take(i, axis=1), frames.take(j, axis=1), with_bound=True)
    unsure = np.abs(iou - thr) <= bound
    if unsure.any():
        iu, ju = i[unsure], j[unsure]
        fi, fj = frames.take(iu, axis=1), frames.take(ju, axis=1)
        iou[unsure] = _exact_pair_iou(corners[iu], corners[ju], fi, fj, fast=(iou[unsure], bound[unsure]))
    return iou > thr


_EAGER_PAIRS = 1024  # up to this many candidate pairs get their IoU in one batch, else round by round


def _greedy_fast(b: np.ndarray, thr: float, labels: np.ndarray | None, limit: int) -> np.ndarray:
    """Kept ranks of boxes ``(N, 5)`` sorted best first, as :func:`_greedy_exact`, from fewer IoUs.

    Only candidate pairs (:func:`_suppression_candidates`) can suppress. Up to
    ``_EAGER_PAIRS`` of them are decided in one batch and the greedy loop runs over the
    suppressing ones. Beyond that, boxes are settled in rounds: a box is settled once each of
    its candidate pairs with a better box is, that box being suppressed (the pair no longer
    matters) or kept and the pair decided; the boxes with nothing pending are kept, all of a
    round at once, and their pairs with unsettled boxes are decided in one batch. The rounds
    stop once the first ``limit`` kept boxes of the greedy order are known.
    """
    n = b.shape[0]
    if n == 0 or limit == 0:
        return np.zeros(0, dtype=np.int64)
    if not thr < 1.0:  # NaN or >= 1: an IoU (<= 1) never exceeds it
        return np.arange(n, dtype=np.int64)
    if thr < 0.0:  # every IoU (>= 0) exceeds it: the best box of each label suppresses the rest
        if labels is None:
            return np.zeros(1, dtype=np.int64)
        return np.sort(np.unique(labels, return_index=True)[1]).astype(np.int64)
    corners = rbox_to_corners(b)
    frames = _frames(b)
    lo, hi = _suppression_candidates(corners, frames, thr, labels)
    if lo.size <= _EAGER_PAIRS:
        hit = _suppresses(lo, hi, frames, corners, thr)
        return _greedy_over_hits(n, lo[hit], hi[hit])
    starts = np.searchsorted(lo, np.arange(n + 1), side="left")
    pending = np.bincount(hi, minlength=n)
    status = np.zeros(n, dtype=np.int8)
    ready = np.flatnonzero(pending == 0)
    while ready.size:
        status[ready] = _KEPT
        undecided = status == _UNDECIDED
        first_open = int(np.argmax(undecided)) if undecided.any() else n
        if np.count_nonzero(status[:first_open] == _KEPT) >= limit:
            break
        _, sel = _expand_ranges(starts[ready], starts[ready + 1])
        i, j = lo[sel], hi[sel]
        still_open = undecided[j]
        i, j = i[still_open], j[still_open]
        hit = _suppresses(i, j, frames, corners, thr)
        dropped = np.unique(j[hit])
        status[dropped] = _SUPPRESSED
        settled = np.bincount(j[~hit], minlength=n)  # pairs that did not suppress
        _, sel = _expand_ranges(starts[dropped], starts[dropped + 1])
        settled += np.bincount(hi[sel], minlength=n)  # a suppressed box suppresses nothing
        pending -= settled
        ready = np.flatnonzero((pending == 0) & (status == _UNDECIDED))
    return np.flatnonzero(status == _KEPT).astype(np.int64)


def _greedy_over_hits(n: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Kept ranks of the greedy loop over ``n`` ranked boxes when rank ``lo[k]`` would suppress ``hi[k]``
    (``lo`` sorted ascending) and no other pair suppresses."""
    suppressed = np.zeros(n, dtype=bool)
    rows = np.unique(lo)
    starts = np.searchsorted(lo, rows, side="left")
    stops = np.searchsorted(lo, rows, side="right")
    for r, a, z in zip(rows.tolist(), starts.tolist(), stops.tolist()):
        if not suppressed[r]:
            suppressed[hi[a:z]] = True
    return np.flatnonzero(~suppressed).astype(np.int64)


# --------------------------------------------------------------------------------------
# fitting


def fit_rbox(mask_or_points: Array) -> np.ndarray:
    """Minimum-area rotated rectangle as an object box ``(5,)`` with ``w >= h``, ``theta`` in ``[0, 180)``.

    Args:
        mask_or_points: a 2-D boolean mask ``(H, W)`` — the rectangle then covers the pixels'
            full extent (pixel centres at integer coordinates, each pixel 1x1) — or points
            ``(K, 2)`` in pixels ``(x, y)``.

    Raises:
        ValueError: for an empty mask / no points, or an array of another shape.
    """
    import cv2

    arr = _to_numpy64(mask_or_points) if _is_torch(mask_or_points) else np.asarray(mask_or_points)
    if arr.ndim == 2 and arr.dtype == bool:
        ys, xs = np.nonzero(arr)
        if xs.size == 0:
            raise ValueError("fit_rbox: the mask is empty")
        centres = np.stack([xs, ys], axis=1).astype(np.float64)
        hull = cv2.convexHull(centres.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        offsets = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
        pts = (hull[:, None, :] + offsets[None]).reshape(-1, 2)
    elif arr.ndim == 2 and arr.shape[1] == 2:
        pts = arr.astype(np.float64)
        if pts.shape[0] == 0:
            raise ValueError("fit_rbox: no points")
        if not np.all(np.isfinite(pts)):
            raise ValueError("fit_rbox: points must be finite")
    else:
        raise ValueError(
            f"fit_rbox: expected a boolean mask (H, W) or points (K, 2), got {arr.dtype} array of shape {arr.shape}"
        )
    # minAreaRect's angle convention changed across OpenCV versions: use only its corners,
    # then measure our own angle from them.
    rect = cv2.minAreaRect(pts.astype(np.float32))
    box_pts = cv2.boxPoints(rect).astype(np.float64)  # (4, 2), consecutive corners
    return normalize_obox(corners_to_rbox(box_pts))

