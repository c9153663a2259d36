"""Drawing labels over images: top-layer boxes in green, occluded ones in red (dashed), saved as PNG.

Works on any DOTA-labelled image folder (``images/<id>.png`` + ``labelTxt/<id>.txt``), not only
simulated ones; with a simulated dataset the instance mask can be blended in as well.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stackgrasp.errors import MissingFileError

__all__ = ["TOP_LAYER_BGR", "OCCLUDED_BGR", "draw_labels", "render_preview"]

TOP_LAYER_BGR = (60, 200, 60)
OCCLUDED_BGR = (40, 40, 230)
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _dashed_polygon(img: np.ndarray, pts: np.ndarray, color: tuple[int, int, int], thickness: int, dash: float = 6.0) -> None:
    import cv2

    for i in range(len(pts)):
        a, b = pts[i], pts[(i + 1) % len(pts)]
        length = float(np.hypot(*(b - a)))
        n = max(1, int(length // dash))
        for k in range(0, n, 2):
            p = a + (b - a) * (k / n)
            q = a + (b - a) * (min(k + 1, n) / n)
            cv2.line(img, tuple(np.round(p).astype(int)), tuple(np.round(q).astype(int)), color, thickness, cv2.LINE_AA)


def _palette(n: int) -> np.ndarray:
    rng = np.random.default_rng(12345)
    pal = rng.integers(40, 256, size=(max(n, 1) + 1, 3)).astype(np.uint8)
    pal[0] = 0
    return pal


def draw_labels(
    image_bgr: np.ndarray,
    corners: np.ndarray,
    classes: list[str],
    difficult: np.ndarray | list[bool],
    mask: np.ndarray | None = None,
    show_occluded: bool = True,
    text: bool = True,
    scale: int = 2,
) -> np.ndarray:
    """Image ``(H, W, 3)`` BGR uint8 with the boxes drawn, upscaled by ``scale`` for legibility.

    Args:
        corners: ``(N, 4, 2)`` box corners (pixels).
        classes: N class names (drawn at the first corner).
        difficult: ``(N,)`` occluded flags (red dashed) vs top layer (green solid).
        mask: optional ``(H, W)`` instance-id image blended in (0 = background).
        show_occluded: draw occluded boxes at all.
    """
    import cv2

    img = np.asarray(image_bgr)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"draw_labels: expected a (H, W, 3) image, got shape {img.shape}")
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    flags = np.asarray(difficult, dtype=bool).reshape(-1)
    if len(classes) != len(corners) or len(flags) != len(corners):
        raise ValueError(f"draw_labels: {len(corners)} boxes but {len(classes)} classes and {len(flags)} flags")
    out = img.astype(np.float32)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != img.shape[:2]:
            raise ValueError(f"draw_labels: mask shape {m.shape} differs from the image's {img.shape[:2]}")
        pal = _palette(int(m.max()))
        colour = pal[m].astype(np.float32)
        sel = m > 0
        out[sel] = 0.55 * out[sel] + 0.45 * colour[sel]
    out = np.clip(out, 0, 255).astype(np.uint8)
    if scale != 1:
        out = cv2.resize(out, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    order = np.argsort(~flags, kind="stable")  # occluded first, top layer drawn over them
    for i in order:
        occluded = bool(flags[i])
        if occluded and not show_occluded:
            continue
        pts = (corners[i] + 0.5) * scale - 0.5
        if occluded:
            _dashed_polygon(out, pts, OCCLUDED_BGR, 1)
        else:
            cv2.polylines(out, [np.round(pts).astype(np.int32)], True, TOP_LAYER_BGR, 2, cv2.LINE_AA)
            # mark the first edge (p0 -> p1) to show the box direction
            cv2.circle(out, tuple(np.round(pts[0]).astype(int)), 3, TOP_LAYER_BGR, -1, cv2.LINE_AA)
        if text:
            label = classes[i] + (" (occluded)" if occluded else "")
            org = tuple(np.round(pts.min(0) + [0, -4]).astype(int))
            cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, OCCLUDED_BGR if occluded else TOP_LAYER_BGR, 1, cv2.LINE_AA)
    return out


def _find_image(images_dir: Path, stem: str) -> Path:
    for ext in _IMAGE_EXTS:
        p = images_dir / f"{stem}{ext}"
        if p.is_file():
            return p
    raise MissingFileError(f"{images_dir}: no image named {stem} with extension {', '.join(_IMAGE_EXTS)}")


def render_preview(
    dataset_dir: str | Path,
    scene: str | int,
    out_png: str | Path,
    with_mask: bool = False,
    show_occluded: bool = True,
    scale: int = 2,
) -> Path:
    """Draw the labels of one image of a DOTA-layout folder and write ``out_png``; returns its path.

    ``scene`` is the file stem (``"00012"``) or the index of a simulated scene (``12``).
    """
    import cv2

    from stackgrasp.data.formats import read_dota_labels

    root = Path(dataset_dir)
    stem = f"{scene:05d}" if isinstance(scene, int) else str(scene)
    label_path = root / "labelTxt" / f"{stem}.txt"
    if not label_path.is_file():
        raise MissingFileError(f"{label_path}: no such label file (is {root} a dataset folder with labelTxt/?)")
    image_path = _find_image(root / "images", stem)
    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if image is None:
        raise MissingFileError(f"{image_path}: could not be read as an image")
    labels = read_dota_labels(label_path)
    mask = None
    if with_mask:
        mask_path = root / "masks" / f"{stem}.png"
        if not mask_path.is_file():
            raise MissingFileError(f"{mask_path}: no instance mask (only simulated datasets have masks/)")
        mask = cv2.imread(str(mask_path), cv2.IMREAD_UNCHANGED)
    drawn = draw_labels(image, labels.corners, labels.classes, labels.difficult, mask, show_occluded, scale=scale)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", drawn)
    if not ok:
        raise ValueError("render_preview: OpenCV could not encode the PNG")
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_bytes(buf.tobytes())
    tmp.replace(out)
    return out
