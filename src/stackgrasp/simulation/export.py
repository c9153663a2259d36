"""Stage-2 export: crops of top-layer objects with their simulated grasp labels, in Cornell layout.

For every top-layer object of a simulated dataset (made with grasp labels) that has at least
``min_positive`` successful grasps, a ``crop_size`` square window centred on the object's box
(shifted to stay inside the image) is written as ``pcdNNNNr.png`` (RGB), ``pcdNNNNd.tiff``
(float32 depth, metres), ``pcdNNNNcpos.txt`` / ``pcdNNNNcneg.txt`` (successful / failed trials,
4 corner lines ``x y`` per rectangle, ``p0 -> p1`` along the closing direction), 100 samples
per folder ``01``, ``02``, ... as in the Cornell set. ``index.json`` maps every sample id to its
scene, object instance and crop offset, so object-wise splits are possible.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from stackgrasp.errors import MissingFileError, StackgraspError

__all__ = ["export_cornell"]


def export_cornell(
    dataset_dir: str | Path,
    out_dir: str | Path,
    crop_size: int = 320,
    min_positive: int = 1,
    skip_touching: bool = False,
) -> int:
    """Write the Cornell-layout stage-2 set of a simulated dataset; returns the number of samples.

    Args:
        dataset_dir: a folder made by :func:`~stackgrasp.simulation.dataset.simulate_dataset`
            with grasp labels.
        out_dir: output folder (created).
        crop_size: crop side in pixels (at most the image size).
        min_positive: objects with fewer successful grasps are left out.
        skip_touching: count successful grasps that touched other objects as negatives.

    Raises:
        MissingFileError: if ``dataset_dir`` has no scene records.
        StackgraspError: if the dataset was made without grasp labels.
    """
    import cv2

    from stackgrasp.data.formats import read_depth_png, write_cornell_rects

    root = Path(dataset_dir)
    scenes = sorted((root / "scenes").glob("*.json"))
    if not scenes:
        raise MissingFileError(f"{root}: no scenes/*.json records (not a simulated dataset?)")
    if crop_size <= 0:
        raise ValueError(f"export_cornell: crop_size must be positive, got {crop_size}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    index: dict[str, Any] = {}
    n = 0
    any_grasps = False
    for path in scenes:
        rec = json.loads(path.read_text())
        objects = [o for o in rec["objects"] if o.get("top_layer") and "grasps" in o]
        any_grasps |= any("grasps" in o for o in rec["objects"])
        if not objects:
            continue
        rgb = None
        for o in objects:
            pos = [g for g in o["grasps"] if g["success"] and not (skip_touching and g["touched_others"])]
            neg = [g for g in o["grasps"] if g not in pos]
            if len(pos) < min_positive or o["rbox"] is None:
                continue
            if rgb is None:
                bgr = cv2.imread(str(root / rec["files"]["image"]), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise MissingFileError(f"{root / rec['files']['image']}: missing or unreadable image")
                depth = read_depth_png(root / rec["files"]["depth"])
                rgb = bgr
            H, W = rgb.shape[:2]
            size = min(crop_size, H, W)
            cx, cy = o["rbox"][0], o["rbox"][1]
            x0 = int(np.clip(round(cx - size / 2), 0, W - size))
            y0 = int(np.clip(round(cy - size / 2), 0, H - size))
            sid = f"pcd{n:04d}"
            folder = out / f"{n // 100 + 1:02d}"
            folder.mkdir(parents=True, exist_ok=True)
            crop = np.ascontiguousarray(rgb[y0 : y0 + size, x0 : x0 + size])
            ok, buf = cv2.imencode(".png", crop)
            ok2, dbuf = cv2.imencode(".tiff", np.ascontiguousarray(depth[y0 : y0 + size, x0 : x0 + size], dtype=np.float32))
            if not (ok and ok2):
                raise StackgraspError("OpenCV could not encode a crop")
            (folder / f"{sid}r.png").write_bytes(buf.tobytes())
            (folder / f"{sid}d.tiff").write_bytes(dbuf.tobytes())
            shift = np.array([x0, y0, 0.0, 0.0, 0.0])

            def rects(gs: list[dict]) -> np.ndarray:
                return np.array([np.asarray(g["rect"]) - shift for g in gs], dtype=np.float64).reshape(-1, 5)

            write_cornell_rects(folder / f"{sid}cpos.txt", rects(pos))
            write_cornell_rects(folder / f"{sid}cneg.txt", rects(neg))
            index[sid] = {
                "folder": folder.name,
                "scene": path.stem,
                "instance_id": o["instance_id"],
                "name": o["name"],
                "category": o["category"],
                "crop_offset": [x0, y0],
                "crop_size": size,
                "positives": len(pos),
                "negatives": len(neg),
            }
            n += 1
    if not any_grasps:
        raise StackgraspError(f"{root}: the dataset has no grasp labels (make it with a grasp configuration)")
    (out / "index.json").write_text(json.dumps(index, indent=1) + "\n")
    return n
