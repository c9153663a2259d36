"""Collision-aware grasp choice: do the fingers land on something? (the paper's stated future work)

Rule. A parallel-jaw grasp puts its two fingers down at both ends of the rectangle along the
closing direction, just outside the opening. Each **landing zone** is a rectangle in the image:
along the closing direction from ``opening / 2`` to ``opening / 2 + thickness`` on either side of
the centre, across it ``finger width`` wide (all converted to pixels at the TCP depth ``Z`` with
:func:`~stackgrasp.pipeline.frames.metres_per_pixel`; the width is the gripper's
``finger_width_m`` or, by option, the rectangle's ``h``). The fingertips come down to ``Z``
(the TCP lies between them). Anything in a zone higher than that is hit on the way down:

    clearance = min(valid depth in the zone) - Z        (metres along the optical axis)

per zone. The **palm** (``palm_along_m`` along the closing direction by ``palm_across_m``
across, centred on the grasp) comes down to ``finger_length`` above the fingertips, so in its
footprint anything higher than ``Z - finger_length`` is hit as well (:func:`palm_clearance`,
the same sampling). Closing, each finger then **sweeps** inward from ``opening / 2`` towards
the object: in the strip the fingers sweep (``finger width`` across, the opening along), every
point off the target box (grown by ``target_dilation`` and ``target_margin_px``) must be no
higher than the fingertips either, or the finger pushes a neighbour on its way in
(:func:`sweep_clearance`; only with a target box). The palm footprint and the sweep strip are
sampled every :data:`FOOTPRINT_STEP_PX` pixels, the landing zones every pixel. A grasp's clearance is the smallest of its
two zones', its palm's and its sweep's (without a finger length, no palm; without a target box,
no sweep). ``clearance < -tolerance`` is a **collision**. A zone without a valid reading (holes, outside the image) says nothing: its
clearance is NaN and it does not count as a collision. Zones are sampled on a grid about one
pixel apart (the same number of samples per zone for all grasps, so it is one NumPy gather).

Too wide. A rectangle whose opening exceeds the stroke cannot be executed as predicted: the
opening is clamped, and any centring error lands a finger on the object. :func:`centre_in_stroke`
looks at the depth along the closing line (each position's highest point across the finger
width): the run of positions higher than the fingertips (by more than the tolerance) that holds
the centre is what the fingers must straddle. When that run, plus ``fit_margin_m`` on each side,
fits in the stroke (its extent measured in metres, each point back-projected at its own depth),
the rectangle is moved along its closing direction to the run's middle and given the stroke as
its opening, at the same TCP depth; otherwise (the object is wider than the stroke, the centre is
not on it, or the line leaves the image) it is left as it is. Positions without depth count as
lower than the fingertips.

Raise. A collision is often with something lower than the target's top: a neighbour beside it,
or the object it lies on, under a finger's landing zone. Moving the TCP up along the approach by
``-clearance`` plus a margin clears the zones, the palm and the sweep alike (each clearance is a
depth minus the fingertips' or the palm's height, both of which move with ``Z``), and the
fingers still close on the target when enough of it stays between them. With the collision-aware
choice on (``reject`` or ``rank``) and ``raise_min_bite_m`` set, a colliding grasp is raised
to ``Z' = Z + clearance - margin`` when the fingertips there stay at least
``max(raise_min_bite_m, raise_min_bite_fraction * (Z - top))`` below the target's top inside
the rectangle (:func:`raised_depths`); its clearance is then computed again at ``Z'`` (the
zones' pixel sizes change with the depth) and the raise kept only if the grasp is clear there.
A raised grasp's ``depth_rule`` ends in ``-raised``.

Modes (``collision_aware``): ``off`` reports clearance and collision and keeps the order;
``reject`` drops colliding grasps; ``rank`` moves them after the clear ones, keeping the order
(by score) within each group. Raised grasps come after those clear at their own depth (a deeper
grasp holds more of the object) and before the colliding ones.
"""

from __future__ import annotations

import numpy as np

from stackgrasp.pipeline.depth import sample_depth
from stackgrasp.pipeline.frames import Pinhole, metres_per_pixel

__all__ = ["COLLISION_MODES", "centre_in_stroke", "collision_order", "finger_zones", "palm_clearance", "raised_depths",
           "sweep_clearance", "zone_clearance"]

COLLISION_MODES = ("off", "reject", "rank")
FOOTPRINT_STEP_PX = 2.0
"""Sample spacing (px) of the palm footprint and the sweep strip: anything that can stop the palm or be
pushed by a closing finger is several pixels wide; the finger landing zones are sampled every pixel."""


def _zone_geometry(
    rects: np.ndarray, z: np.ndarray, opening_m: np.ndarray, intr: Pinhole, finger_width_m: float,
    finger_thickness_m: float, width_from: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per rectangle: inner half-distance, thickness, width (px); unit along / across vectors."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    t = np.radians(r[:, 4])
    mpp_along = metres_per_pixel(r[:, 4], z, intr)
    mpp_across = metres_per_pixel(r[:, 4] + 90.0, z, intr)
    half_open = np.asarray(opening_m, dtype=np.float64).reshape(-1) / mpp_along / 2
    thick = finger_thickness_m / mpp_along
    if width_from == "rect":
        width = r[:, 3]
    elif width_from == "gripper":
        width = finger_width_m / mpp_across
    else:
        raise ValueError(f"zone width must come from 'gripper' or 'rect', got {width_from!r}")
    d = np.stack([np.cos(t), -np.sin(t)], -1)
    n = np.stack([-np.sin(t), -np.cos(t)], -1)
    return half_open, thick, width, d, n


def finger_zones(
    rects: np.ndarray, z: np.ndarray, opening_m: np.ndarray, intr: Pinhole, finger_width_m: float = 0.022,
    finger_thickness_m: float = 0.008, width_from: str = "gripper",
) -> np.ndarray:
    """The two landing zones of each grasp as rotated boxes ``(k, 2, 5)`` in image pixels (for drawing and tests)."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    half_open, thick, width, d, _ = _zone_geometry(r, z, opening_m, intr, finger_width_m, finger_thickness_m, width_from)
    out = np.zeros((len(r), 2, 5))
    for j, sgn in enumerate((-1.0, 1.0)):
        out[:, j, :2] = r[:, :2] + sgn * (half_open + thick / 2)[:, None] * d
        out[:, j, 2] = thick
        out[:, j, 3] = width
        out[:, j, 4] = r[:, 4]
    return out


def zone_clearance(
    depth: np.ndarray, rects: np.ndarray, z: np.ndarray, opening_m: np.ndarray, intr: Pinhole,
    finger_width_m: float = 0.022, finger_thickness_m: float = 0.008, width_from: str = "gripper",
) -> np.ndarray:
    """Clearance ``(k,)`` metres of each grasp's landing zones above the fingertips (module rule; NaN = unknown).

    Args:
        depth: ``(H, W)`` metres, 0 / NaN = missing.
        rects: ``(k, 5)`` grasp rectangles in image pixels.
        z: ``(k,)`` TCP (fingertip) depths in metres.
        opening_m: ``(k,)`` the opening the gripper will use (metres, already clamped to its stroke).
        intr: the intrinsics (``fx, fy``).
    """
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    if len(r) == 0:
        return np.zeros(0)
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    half_open, thick, width, d, n = _zone_geometry(r, z, opening_m, intr, finger_width_m, finger_thickness_m, width_from)
    fin = np.isfinite(thick) & np.isfinite(width)
    na = int(np.ceil(np.max(thick[fin], initial=1.0))) + 1
    nb = int(np.ceil(np.max(width[fin], initial=1.0))) + 1
    a = np.linspace(0.0, 1.0, max(na, 2))  # from the inner edge outwards
    b = np.linspace(-0.5, 0.5, max(nb, 2))
    sides = np.array([-1.0, 1.0])
    # (k, side, a, b, 2)
    along = sides[None, :, None, None] * (half_open[:, None, None, None] + a[None, None, :, None] * thick[:, None, None, None])
    across = b[None, None, None, :] * width[:, None, None, None]
    pts = (r[:, None, None, None, :2] + along[..., None] * d[:, None, None, None, :]
           + across[..., None] * n[:, None, None, None, :])
    vals = sample_depth(depth, pts).reshape(len(r), 2, -1)
    ok = np.isfinite(vals)
    zone_min = np.where(ok.any(-1), np.min(np.where(ok, vals, np.inf), -1), np.nan)  # (k, 2)
    clear = zone_min - z[:, None]
    both = np.isfinite(clear)
    return np.where(both.any(1), np.min(np.where(both, clear, np.inf), 1), np.nan)


def palm_clearance(
    depth: np.ndarray, rects: np.ndarray, z: np.ndarray, intr: Pinhole, finger_length_m: float,
    palm_along_m: float = 0.13, palm_across_m: float = 0.04,
) -> np.ndarray:
    """Clearance ``(k,)`` metres of the palm's footprint above the palm's underside (module rule; NaN = unknown).

    Args:
        depth: ``(H, W)`` metres, 0 / NaN = missing.
        rects: ``(k, 5)`` grasp rectangles in image pixels (centre and closing direction used).
        z: ``(k,)`` TCP (fingertip) depths in metres; the palm's underside is ``finger_length_m`` less.
        palm_along_m, palm_across_m: the footprint along / across the closing direction.
    """
    from stackgrasp.pipeline.depth import rect_samples

    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    if len(r) == 0:
        return np.zeros(0)
    z_palm = np.asarray(z, dtype=np.float64).reshape(-1) - finger_length_m
    foot = r.copy()
    foot[:, 2] = palm_along_m / metres_per_pixel(r[:, 4], z_palm, intr)
    foot[:, 3] = palm_across_m / metres_per_pixel(r[:, 4] + 90.0, z_palm, intr)
    foot[~np.isfinite(foot[:, 2:4]).all(1), 2:4] = 0.0
    vals = sample_depth(depth, rect_samples(foot, step=FOOTPRINT_STEP_PX))
    ok = np.isfinite(vals)
    lowest = np.where(ok.any(-1), np.min(np.where(ok, vals, np.inf), -1), np.nan)
    return lowest - z_palm


def sweep_clearance(
    depth: np.ndarray, rects: np.ndarray, z: np.ndarray, opening_m: np.ndarray, intr: Pinhole, target_box: np.ndarray,
    finger_width_m: float = 0.022, target_dilation: float = 1.15, target_margin_px: float = 3.0,
) -> np.ndarray:
    """Clearance ``(k,)`` metres of the strip the closing fingers sweep, off the target, above the fingertips (module rule; NaN = unknown).

    Args:
        depth: ``(H, W)`` metres, 0 / NaN = missing.
        rects: ``(k, 5)`` grasp rectangles in image pixels.
        z: ``(k,)`` TCP (fingertip) depths in metres.
        opening_m: ``(k,)`` the opening the gripper will use (metres).
        target_box: ``(5,)`` the target's box (image px); points inside it grown by
            ``target_dilation`` (scale) and ``target_margin_px`` (each side) belong to the target.
    """
    from stackgrasp.pipeline.depth import points_in_rbox, rect_samples

    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    if len(r) == 0:
        return np.zeros(0)
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    strip = r.copy()
    strip[:, 2] = np.asarray(opening_m, dtype=np.float64).reshape(-1) / metres_per_pixel(r[:, 4], z, intr)
    strip[:, 3] = finger_width_m / metres_per_pixel(r[:, 4] + 90.0, z, intr)
    strip[~np.isfinite(strip[:, 2:4]).all(1), 2:4] = 0.0
    pts = rect_samples(strip, step=FOOTPRINT_STEP_PX)
    grown = np.asarray(target_box, dtype=np.float64).reshape(5).copy()
    grown[2:4] = grown[2:4] * target_dilation + 2 * target_margin_px
    vals = np.where(points_in_rbox(pts, grown), np.nan, sample_depth(depth, pts))
    ok = np.isfinite(vals)
    lowest = np.where(ok.any(-1), np.min(np.where(ok, vals, np.inf), -1), np.nan)
    return lowest - z


def collision_order(collision: np.ndarray, mode: str, raised: np.ndarray | None = None) -> np.ndarray:
    """Indices of the grasps to keep, in order, for ``collision`` ``(k,)`` bool (input best first) and ``mode``.

    ``raised`` ``(k,)`` bool: grasps cleared by the raise (rule "Raise"); they come after the
    grasps that were clear at their own depth and before the colliding ones (``rank``), score
    order kept within each group.
    """
    c = np.asarray(collision, dtype=bool).reshape(-1)
    idx = np.arange(len(c))
    up = np.zeros(len(c), bool) if raised is None else np.asarray(raised, dtype=bool).reshape(-1) & ~c
    if mode == "off":
        return idx
    if mode == "reject":
        return np.concatenate([idx[~c & ~up], idx[up]])
    if mode == "rank":
        return np.concatenate([idx[~c & ~up], idx[up], idx[c]])
    raise ValueError(f"collision_aware must be one of {', '.join(COLLISION_MODES)}, got {mode!r}")


def raised_depths(
    z: np.ndarray, clearance: np.ndarray, top: np.ndarray, tolerance_m: float = 0.0005, min_bite_m: float = 0.01,
    min_bite_fraction: float = 0.5, margin_m: float = 0.002,
) -> tuple[np.ndarray, np.ndarray]:
    """TCP depths of colliding grasps raised until clear (module rule "Raise"), where the bite allows.

    Args:
        z: ``(k,)`` TCP (fingertip) depths along the optical axis (metres; larger is lower).
        clearance: ``(k,)`` the grasps' clearance at ``z`` (metres; NaN = unknown, never raised).
        top: ``(k,)`` depth of the target's top inside each rectangle (metres; NaN: never raised).
        tolerance_m: only grasps with ``clearance < -tolerance_m`` (collisions) are raised.
        min_bite_m, min_bite_fraction: the raised fingertips stay at least
            ``max(min_bite_m, min_bite_fraction * (z - top))`` below the top.
        margin_m: the raised fingertips stop this far above the highest point that stopped them.

    Returns:
        ``z_raised`` ``(k,)`` (``z`` where not raised) and ``raised`` ``(k,)`` bool.
    """
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    c = np.asarray(clearance, dtype=np.float64).reshape(-1)
    top = np.asarray(top, dtype=np.float64).reshape(-1)
    if not (len(z) == len(c) == len(top)):
        raise ValueError(f"raised_depths: z, clearance and top must have the same length, got {len(z)}, {len(c)}, {len(top)}")
    with np.errstate(invalid="ignore"):
        z_up = z + c - margin_m
        need = np.maximum(min_bite_m, min_bite_fraction * (z - top))
        raised = np.isfinite(c) & np.isfinite(top) & (c < -tolerance_m) & (z_up - top >= need)
    return np.where(raised, z_up, z), raised


def centre_in_stroke(
    depth: np.ndarray, rects: np.ndarray, z: np.ndarray, intr: Pinhole, stroke_m: float = 0.085,
    finger_width_m: float = 0.022, finger_thickness_m: float = 0.008, tolerance_m: float = 0.003,
    fit_margin_m: float = 0.001,
) -> tuple[np.ndarray, np.ndarray]:
    """Re-centre too-wide grasps on what they straddle (module rule "Too wide").

    Args:
        depth: ``(H, W)`` metres, 0 / NaN = missing.
        rects: ``(k, 5)`` grasp rectangles in image pixels; only those whose ``w`` at ``z``
            exceeds ``stroke_m`` are considered.
        z: ``(k,)`` TCP (fingertip) depths in metres.
        stroke_m: the gripper's widest opening (metres).
        finger_width_m: the band across the closing line that is looked at (metres).
        finger_thickness_m: the line reaches this far beyond the stroke on each side (metres).
        tolerance_m: a position is part of the object when higher than the fingertips by more than this.
        fit_margin_m: the run plus this on each side must fit in the stroke (metres; a run is
            measured to about a pixel).

    Returns:
        ``(rects', moved)``: ``(k, 5)`` rectangles, the moved ones with their new centre and
        ``w`` the stroke in pixels (just under it, so the opening is the stroke); ``(k,)`` bool.
    """
    from stackgrasp.pipeline.frames import closing_direction_cam

    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5).copy()
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    moved = np.zeros(len(r), dtype=bool)
    if len(r) == 0:
        return r, moved
    mpp = metres_per_pixel(r[:, 4], z, intr)
    mpp_across = metres_per_pixel(r[:, 4] + 90.0, z, intr)
    wide = np.isfinite(mpp) & (mpp > 0) & (r[:, 2] * mpp > stroke_m)
    t = np.radians(r[:, 4])
    d = np.stack([np.cos(t), -np.sin(t)], -1)
    n = np.stack([-np.sin(t), -np.cos(t)], -1)
    close3 = closing_direction_cam(r[:, 4], intr)  # (k, 3) unit, camera frame
    for i in np.flatnonzero(wide):
        reach = int(np.ceil((stroke_m / 2 + finger_thickness_m) / mpp[i]))
        offs = np.arange(-reach, reach + 1, dtype=np.float64)
        band = np.linspace(-0.5, 0.5, max(int(np.ceil(finger_width_m / mpp_across[i])) + 1, 2)) * finger_width_m / mpp_across[i]
        pts = r[i, :2] + offs[:, None, None] * d[i] + band[None, :, None] * n[i]  # (positions, band, 2)
        vals = sample_depth(depth, pts)
        with np.errstate(invalid="ignore"):
            hit = np.isfinite(vals) & (vals < z[i] - tolerance_m)  # (positions, band)
        high = hit.any(1)
        mid = reach
        if not high[mid]:
            near = [j for j in (mid - 1, mid + 1, mid - 2, mid + 2) if high[j]]
            if not near:
                continue
            mid = near[0]
        a = mid
        while a > 0 and high[a - 1]:
            a -= 1
        b = mid
        while b < len(high) - 1 and high[b + 1]:
            b += 1
        if a == 0 or b == len(high) - 1:
            continue  # the run reaches the end of the line: wider than the stroke
        # the run's extent along the closing direction in metres, each point at its own depth
        # (perspective: a tall object's top and the side walls seen beside it project at other scales)
        sel = hit[a:b + 1]
        p = pts[a:b + 1][sel]
        zz = vals[a:b + 1][sel]
        P = np.stack([(p[:, 0] - intr.cx) / intr.fx * zz, (p[:, 1] - intr.cy) / intr.fy * zz], -1)
        along = P @ close3[i, :2]
        lo, hi = float(along.min()), float(along.max())
        if hi - lo + 2 * fit_margin_m > stroke_m:
            continue
        C = np.array([(r[i, 0] - intr.cx) / intr.fx * z[i], (r[i, 1] - intr.cy) / intr.fy * z[i]])
        C = C + ((lo + hi) / 2 - float(C @ close3[i, :2])) * close3[i, :2]
        r[i, 0] = C[0] / z[i] * intr.fx + intr.cx
        r[i, 1] = C[1] / z[i] * intr.fy + intr.cy
        r[i, 2] = stroke_m / mpp[i] * (1 - 1e-9)
        moved[i] = True
    return r, moved
