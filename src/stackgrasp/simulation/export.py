"""Stage-2 export: crops of top-layer objects with their simulated grasp labels, in Cornell layout.

For every top-layer object of a simulated dataset (made with grasp labels) that has at least
``min_positive`` successful grasps, the object's crop is made by
:func:`stackgrasp.data.crop.crop_object` -- the one function the pipeline also feeds stage 2
with (DESIGN.md 8), so scale and framing match: the axis-aligned square around the object's
box plus ``margin`` (at least ``min_side`` px), resized to ``crop_size x crop_size``. Written per
sample: ``pcdNNNNr.png`` (RGB of the crop), ``pcdNNNNd.tiff`` (float32 metres, the
nearest-resampled crop depth, 0 = hole), ``pcdNNNNcpos.txt`` / ``pcdNNNNcneg.txt`` (successful
/ failed trials moved into crop pixels with the crop's affine, 4 corner lines ``x y`` per
rectangle, ``p0 -> p1`` along the closing direction), 100 samples per folder ``01``, ``02``, ...
as in the Cornell set. ``index.json`` maps every sample id to its scene, object instance, box
and the image -> crop affine ``matrix`` (2x3), so object-wise splits and mapping back are possible.

Read back through :func:`stackgrasp.data.cornell.load_cornell_input` with ``channels='rgd'``
(``depth_in_blue`` false) a sample equals the pipeline's ``crop_object(...).image`` of the same
frame bit for bit (the depth normalisation is the same function).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from stackgrasp.data.crop import DEFAULT_MARGIN, DEFAULT_MIN_SIDE
from stackgrasp.errors import MissingFileError, StackgraspError

__all__ = ["export_cornell"]


def export_cornell(
    dataset_dir: str | Path,
    out_dir: str | Path,
    crop_size: int = 224,
    min_positive: int = 1,
    skip_touching: bool = False,
    margin: float = DEFAULT_MARGIN,
    min_side: float = DEFAULT_MIN_SIDE,
) -> int:
    """Write the Cornell-layout stage-2 set of a simulated dataset; returns the number of samples.

    Args:
        dataset_dir: a folder made by :func:`~stackgrasp.simulation.dataset.simulate_dataset`
            with grasp labels.
        out_dir: output folder (created).
        crop_size: side of the written crops in pixels (the stage-2 ``input_size``).
        min_positive: objects with fewer successful grasps are left out.
        skip_touching: count successful grasps that touched other objects as negatives.
        margin, min_side: the crop square (:func:`~stackgrasp.data.crop.crop_matrix`).

    Raises:
        MissingFileError: if ``dataset_dir`` has no scene records or an image is missing.
        StackgraspError: if the dataset was made without grasp labels, or bad sizes.
    """
    import cv2

    from stackgrasp.data.crop import crop_object
    from stackgrasp.data.formats import read_cornell_depth, read_cornell_image, read_depth_png, write_cornell_rects
    from stackgrasp.data.transforms import transform_grasps
    from stackgrasp.utils.io import read_json, write_bytes_atomic, write_json_atomic

    root = Path(dataset_dir)
    scenes = sorted((root / "scenes").glob("*.json"))
    if not scenes:
        raise MissingFileError(f"{root}: no scenes/*.json records (not a simulated dataset?)")
    if crop_size <= 0:
        raise StackgraspError(f"export_cornell: crop_size must be positive, got {crop_size}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    index: dict[str, Any] = {}
    n = 0
    any_grasps = False
    for path in scenes:
        rec = read_json(path, "a scene record of `data simulate`")
        objects = [o for o in rec["objects"] if o.get("top_layer") and "grasps" in o]
        any_grasps |= any("grasps" in o for o in rec["objects"])
        if not objects:
            continue
        frame: tuple[np.ndarray, np.ndarray] | None = None
        for o in objects:
            pos = [g for g in o["grasps"] if g["success"] and not (skip_touching and g["touched_others"])]
            neg = [g for g in o["grasps"] if g not in pos]
            if len(pos) < min_positive or o["rbox"] is None:
                continue
            if frame is None:
                files = rec["files"]
                image_path = root / files["image"]
                if not image_path.is_file():
                    raise MissingFileError(f"{image_path}: missing scene image")
                depth = (read_cornell_depth(root / files["depth_float"]) if "depth_float" in files
                         else read_depth_png(root / files["depth"]))
                frame = read_cornell_image(image_path), depth
            crop = crop_object(frame[0], frame[1], np.asarray(o["rbox"]), crop_size, "rgb", margin, min_side)
            sid = f"pcd{n:04d}"
            folder = out / f"{n // 100 + 1:02d}"
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(crop.rgb[..., ::-1]))
            ok2, dbuf = cv2.imencode(".tiff", crop.depth)
            if not (ok and ok2):
                raise StackgraspError("OpenCV could not encode a crop")
            write_bytes_atomic(folder / f"{sid}r.png", buf.tobytes())
            write_bytes_atomic(folder / f"{sid}d.tiff", dbuf.tobytes())

            def rects(gs: list[dict]) -> np.ndarray:
                r = np.array([g["rect"] for g in gs], dtype=np.float64).reshape(-1, 5)
                return transform_grasps(r, crop.matrix)

            write_cornell_rects(folder / f"{sid}cpos.txt", rects(pos))
            write_cornell_rects(folder / f"{sid}cneg.txt", rects(neg))
            index[sid] = {
                "folder": folder.name,
                "scene": path.stem,
                "instance_id": o["instance_id"],
                "name": o["name"],
                "category": o["category"],
                "rbox": [float(v) for v in o["rbox"]],
                "matrix": crop.matrix.tolist(),
                "crop_side_px": crop.side,
                "crop_size": int(crop_size),
                "margin": float(margin),
                "min_side": float(min_side),
                "positives": len(pos),
                "negatives": len(neg),
            }
            n += 1
    if not any_grasps:
        raise StackgraspError(f"{root}: the dataset has no grasp labels (make it with a grasp configuration)")
    write_json_atomic(out / "index.json", index, indent=1)
    return n
