"""Drawing grasps and boxes over images (for `predict` overlays and `data show`)."""

from __future__ import annotations

import cv2
import numpy as np

from stackgrasp.geometry import rbox_to_corners


def draw_grasps(image_rgb: np.ndarray, grasps: np.ndarray, scores: np.ndarray | None = None, top_k: int = 5) -> np.ndarray:
    """Draw up to ``top_k`` grasps ``(N, 5)`` (best first) on a copy of an ``(H, W, 3)`` uint8 image.

    Jaw edges (where the fingers are, ``p1->p2`` and ``p3->p0``) are red, opening edges
    blue; the best grasp is drawn thicker and labelled with its score.
    """
    out = np.ascontiguousarray(image_rgb.copy())
    scale = max(1, round(max(out.shape[:2]) / 320))
    for i in reversed(range(min(top_k, len(grasps)))):
        c = rbox_to_corners(np.asarray(grasps[i], dtype=np.float64))
        pts = np.round(c).astype(np.int32)
        t = (2 if i == 0 else 1) * scale
        for a, b, colour in ((0, 1, (0, 90, 255)), (1, 2, (255, 40, 40)), (2, 3, (0, 90, 255)), (3, 0, (255, 40, 40))):
            cv2.line(out, tuple(int(v) for v in pts[a]), tuple(int(v) for v in pts[b]), colour, t, cv2.LINE_AA)
        if i == 0 and scores is not None:
            org = tuple(int(v) for v in pts.min(0))
            cv2.putText(out, f"{float(scores[0]):.2f}", (org[0], max(org[1] - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4 * scale, (255, 255, 0), scale, cv2.LINE_AA)
    return out


def save_rgb(path, image_rgb: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG atomically."""
    from stackgrasp.utils.io import atomic_open

    ok, buf = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"could not encode an image of shape {image_rgb.shape}")
    with atomic_open(path, "wb") as f:
        f.write(buf.tobytes())
