"""Rotated boxes: conversions, normalisation, exact and fast IoU, rotated NMS, box fitting.

A rotated box is ``(cx, cy, w, h, theta)``: centre in pixels (x right, y down), size in
pixels, ``theta`` in **degrees, counter-clockwise as seen on screen** (from +x towards -y).
``w`` is measured along ``theta``, ``h`` across it. Corners come as 4 points ``p0..p3``
with the edge ``p0 -> p1`` along ``theta`` (length ``w``) and ``p1 -> p2`` of length ``h``.

Two normalisations (DESIGN.md section 2):

* object boxes (stage 1): ``w >= h`` and ``theta`` in ``[0, 180)``: :func:`normalize_obox`;
* grasp rectangles (stage 2): ``theta`` in ``[0, 180)``, no ``w``/``h`` swap: :func:`normalize_grasp`.

Every function takes NumPy arrays or torch tensors and returns the same kind. IoU is exact
(polygon intersection with shapely 2) in :func:`rbox_iou`; :func:`rbox_iou_fast` is a
vectorised torch implementation for hot paths, tested to agree with it, including on
near-identical boxes and on a box inside another.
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


def _candidate_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs whose circumscribed circles overlap (all others have IoU 0)."""
    ra = np.hypot(a[:, 2], a[:, 3]) / 2
    rb = np.hypot(b[:, 2], b[:, 3]) / 2
    dx = a[:, None, 0] - b[None, :, 0]
    dy = a[:, None, 1] - b[None, :, 1]
    reach = ra[:, None] + rb[None, :]
    return np.nonzero(dx * dx + dy * dy < reach * reach)


def _result_like(out: np.ndarray, like: Array) -> Array:
    if _is_torch(like):
        dtype = like.dtype if like.is_floating_point() else torch.get_default_dtype()
        return torch.from_numpy(out).to(device=like.device, dtype=dtype)
    return out


def rbox_iou(boxes1: Array, boxes2: Array) -> Array:
    """Exact pairwise IoU of rotated boxes by polygon intersection (shapely 2, vectorised).

    Args:
        boxes1: ``(N, 5)`` boxes ``(cx, cy, w, h, theta_deg)``.
        boxes2: ``(M, 5)`` boxes.

    Returns:
        ``(N, M)`` IoU in ``[0, 1]`` (0 where a union is empty), same kind as ``boxes1``.
    """
    import shapely

    a = _check_boxes(_to_numpy64(boxes1), "rbox_iou boxes1")
    b = _check_boxes(_to_numpy64(boxes2), "rbox_iou boxes2")
    out = np.zeros((a.shape[0], b.shape[0]), dtype=np.float64)
    if a.size == 0 or b.size == 0:
        return _result_like(out, boxes1)
    ia, ib = _candidate_pairs(a, b)
    if ia.size:
        pa = shapely.polygons(rbox_to_corners(a))
        pb = shapely.polygons(rbox_to_corners(b))
        inter = shapely.area(shapely.intersection(pa[ia], pb[ib]))
        area_a = a[:, 2] * a[:, 3]
        area_b = b[:, 2] * b[:, 3]
        union = area_a[ia] + area_b[ib] - inter
        with np.errstate(divide="ignore", invalid="ignore"):
            iou = np.where(union > 0, inter / union, 0.0)
        out[ia, ib] = np.clip(iou, 0.0, 1.0)
    return _result_like(out, boxes1)


def _cross(ax: torch.Tensor, ay: torch.Tensor, bx: torch.Tensor, by: torch.Tensor) -> torch.Tensor:
    return ax * by - ay * bx


def _clipped_boundary_area(
    ca: torch.Tensor, cb: torch.Tensor, tol: torch.Tensor, keep_collinear: bool
) -> torch.Tensor:
    """Green's-theorem contribution of ``ca``'s edges clipped to the inside of ``cb``.

    ``ca``, ``cb``: ``(P, 4, 2)`` counter-clockwise (y-up) corners; ``tol``: ``(P,)``
    collinearity tolerance. Each edge of ``ca`` is clipped to ``cb`` (Cyrus-Beck) and adds
    ``cross(start, end) / 2``. An edge lying on one of ``cb``'s edge lines counts as inside
    only when ``keep_collinear`` and both run the same way, so a shared boundary is counted
    once and a touching (opposite) one never. Returns ``(P,)``.
    """
    p0 = ca[:, :, None, :]  # (P, 4 edges, 1, 2)
    p1 = ca.roll(-1, dims=1)[:, :, None, :]
    q0 = cb[:, None, :, :]  # (P, 1, 4 planes, 2)
    e = (cb.roll(-1, dims=1) - cb)[:, None, :, :]
    d0 = _cross(e[..., 0], e[..., 1], p0[..., 0] - q0[..., 0], p0[..., 1] - q0[..., 1])  # (P, 4, 4)
    d1 = _cross(e[..., 0], e[..., 1], p1[..., 0] - q0[..., 0], p1[..., 1] - q0[..., 1])
    t_tol = tol[:, None, None]
    collinear = (d0.abs() <= t_tol) & (d1.abs() <= t_tol)
    if keep_collinear:
        r = p1 - p0
        same_dir = (r[..., 0] * e[..., 0] + r[..., 1] * e[..., 1]) > 0
        coll_in = collinear & same_dir
    else:
        coll_in = torch.zeros_like(collinear)
    d0 = torch.where(collinear, torch.where(coll_in, torch.ones_like(d0), -torch.ones_like(d0)), d0)
    d1 = torch.where(collinear, torch.where(coll_in, torch.ones_like(d1), -torch.ones_like(d1)), d1)
    out = (d0 < 0) & (d1 < 0)
    denom = d0 - d1
    t_cross = d0 / torch.where(denom == 0, torch.ones_like(denom), denom)
    entering = (d0 < 0) & (d1 >= 0)
    leaving = (d0 >= 0) & (d1 < 0)
    t_lo = torch.where(entering, t_cross, torch.zeros_like(t_cross)).amax(dim=2)  # (P, 4)
    t_hi = torch.where(leaving, t_cross, torch.ones_like(t_cross)).amin(dim=2)
    valid = ~out.any(dim=2) & (t_hi > t_lo)
    a = ca
    r = ca.roll(-1, dims=1) - ca
    s = a + t_lo[..., None] * r
    f = a + t_hi[..., None] * r
    contrib = _cross(s[..., 0], s[..., 1], f[..., 0], f[..., 1]) / 2
    return torch.where(valid, contrib, torch.zeros_like(contrib)).sum(dim=1)


def _pair_intersection_area(ca: torch.Tensor, cb: torch.Tensor) -> torch.Tensor:
    """Intersection areas ``(P,)`` of convex quadrilaterals ``(P, 4, 2)`` paired along the first axis.

    Corners must be counter-clockwise in a y-up frame. The intersection's boundary is made
    of the parts of each box's edges inside the other; its area is the sum of their
    ``cross(start, end) / 2`` terms (Green's theorem) — no vertex sorting needed.
    """
    scale = torch.maximum(ca.abs().amax(dim=(1, 2)), cb.abs().amax(dim=(1, 2))).clamp_min(1.0)
    tol = 1e-9 * scale * scale
    area = _clipped_boundary_area(ca, cb, tol, keep_collinear=True) + _clipped_boundary_area(
        cb, ca, tol, keep_collinear=False
    )
    return area.clamp_min(0.0)


def rbox_iou_fast(boxes1: Array, boxes2: Array, chunk: int = 65536) -> Array:
    """Pairwise rotated IoU ``(N, M)`` in vectorised torch (float64), for hot paths.

    Agrees with :func:`rbox_iou` to about 1e-9 (tested), including near-identical boxes and a
    box inside another. Pairs whose circumscribed circles do not overlap are skipped (IoU 0);
    the rest are computed in chunks of ``chunk`` pairs to bound memory.
    """
    a64 = _check_boxes(_to_numpy64(boxes1), "rbox_iou_fast boxes1")
    b64 = _check_boxes(_to_numpy64(boxes2), "rbox_iou_fast boxes2")
    out = np.zeros((a64.shape[0], b64.shape[0]), dtype=np.float64)
    if a64.size == 0 or b64.size == 0:
        return _result_like(out, boxes1)
    ia, ib = _candidate_pairs(a64, b64)
    if ia.size:
        a = torch.from_numpy(a64)
        b = torch.from_numpy(b64)
        # corners flipped to y-up so that rbox_to_corners' on-screen CCW order is CCW in math sense
        ca_all = rbox_to_corners(a) * torch.tensor([1.0, -1.0], dtype=torch.float64)
        cb_all = rbox_to_corners(b) * torch.tensor([1.0, -1.0], dtype=torch.float64)
        area_a = a[:, 2] * a[:, 3]
        area_b = b[:, 2] * b[:, 3]
        ia_t = torch.from_numpy(ia)
        ib_t = torch.from_numpy(ib)
        vals = torch.empty(ia.size, dtype=torch.float64)
        for start in range(0, ia.size, chunk):
            sa = ia_t[start : start + chunk]
            sb = ib_t[start : start + chunk]
            ca = ca_all[sa]
            cb = cb_all[sb]
            # centre the pair at the origin for precision
            off = (ca.mean(1, keepdim=True) + cb.mean(1, keepdim=True)) / 2
            inter = _pair_intersection_area(ca - off, cb - off)
            inter = torch.minimum(inter, torch.minimum(area_a[sa], area_b[sb]))
            union = area_a[sa] + area_b[sb] - inter
            vals[start : start + chunk] = torch.where(union > 0, inter / union.clamp_min(1e-300), torch.zeros_like(union))
        out[ia, ib] = vals.clamp(0.0, 1.0).numpy()
    return _result_like(out, boxes1)


# --------------------------------------------------------------------------------------
# NMS


def rbox_nms(boxes: Array, scores: Array, iou_threshold: float, exact: bool = False) -> Array:
    """Greedy rotated non-maximum suppression with the true polygon IoU.

    A box is dropped when its IoU with an already kept, higher-scoring box exceeds
    ``iou_threshold``. A small box inside a big one keeps its true IoU (area ratio), so both
    survive unless that ratio exceeds the threshold.

    Args:
        boxes: ``(N, 5)`` rotated boxes.
        scores: ``(N,)`` scores.
        iou_threshold: IoU above which a lower-scoring box is suppressed.
        exact: use shapely (:func:`rbox_iou`) instead of :func:`rbox_iou_fast`; both give the
            same IoU to ~1e-9.

    Returns:
        Kept indices ``(K,)`` (int64) by descending score (ties keep input order); a torch
        tensor on ``boxes``' device when ``boxes`` is one, else a NumPy array.
    """
    b = _to_numpy64(boxes)
    s = _to_numpy64(scores)
    if b.ndim == 1 and b.size == 0:
        b = b.reshape(0, 5)
    if s.ndim != 1 or s.shape[0] != b.shape[0]:
        raise ValueError(f"rbox_nms: scores must have shape ({b.shape[0]},), got {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("rbox_nms: scores must be finite")
    order = np.argsort(-s, kind="stable")
    keep: list[int] = []
    if b.shape[0]:
        iou = (rbox_iou if exact else rbox_iou_fast)(b[order], b[order])
        suppressed = np.zeros(b.shape[0], dtype=bool)
        for i in range(b.shape[0]):
            if suppressed[i]:
                continue
            keep.append(int(order[i]))
            suppressed |= iou[i] > iou_threshold
    kept = np.asarray(keep, dtype=np.int64)
    if _is_torch(boxes):
        return torch.from_numpy(kept).to(boxes.device)
    return kept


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

