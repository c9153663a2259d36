"""Stage-2 pretraining set: domain-randomised views of simulated scenes with validated grasps.

The grasp trials of ``data simulate --grasps`` are the expensive part of a simulated grasp
set (a physics run per candidate); a rendering is cheap. So every top-layer object of such a
dataset is seen again from ``views_per_object`` new cameras, and its validated grasps are
carried into each view through 3D:

* **Grasps in 3D.** A trial's rectangle lies in the image of the scene's own camera. Its four
  corners are lifted to the plane at the object's top under the rectangle (the 20th
  percentile of the scene depth over the object's own pixels inside the rectangle, i.e. the
  surface the fingers straddle) and become world points; in a new view they are projected
  and :func:`~stackgrasp.geometry.corners_to_rbox` makes the rectangle again (``p0 -> p1``
  stays the closing direction). With the tilts used here the corners stay a near-rectangle.
* **Views.** The scene is rebuilt from its record (the objects' names, scales, colours and
  poses; no physics is stepped) and rendered at ``image_size`` square pixels by a camera that
  looks at a point near the object (offset up to ``shift_fraction`` of the field in the
  table plane), from ``distance_m`` away, its axis tilted up to ``tilt_deg`` from vertical in
  a random direction, rolled uniformly about its axis; the focal length makes the image
  cover ``field_m`` metres at the target. Lighting is random
  (:meth:`~stackgrasp.simulation.camera.LightSettings.random`), each object keeps its colours
  or (probability ``recolour_p``) gets random ones, and the table is Cornell-white
  (probability ``white_table_p``) or a random colour.
* **Depth as Cornell's blue channel.** The real set (``cornell-rgd-224``, Chu et al.'s R,G,D
  images) holds depth in the png's blue channel: the table near 200-230, objects darker the
  higher they stand, 0 where the sensor had no reading. The rendered depth gets D415-like
  noise and holes (:func:`~stackgrasp.simulation.camera.add_depth_noise`; dark pixels, which
  active-stereo sensors often miss, drop out with a chance drawn from ``dark_hole_p``), is turned into
  height above the table plane, and encoded as
  ``blue = level - gain * height_mm`` (``level``, ``gain`` drawn per view from
  ``table_level`` and ``gain_per_mm``), mixed with a share ``colour_mix`` of the rendered
  blue (the real channel correlates with the colour on objects), plus sensor speckle; holes
  read 0. Red and green are the rendered colour. A sample therefore reads exactly like a
  Cornell one with ``channels: rgd``, ``depth_in_blue: true``.

Written, in Cornell layout: ``NNN/pcd<scene:05d><k:03d>r.png`` with ``cpos.txt`` /
``cneg.txt`` (successful / failed trials that land in the view), ``objects.txt`` (``id
scene-instance`` lines, for an object-wise split: the views of one object stay together),
``index.json`` (per sample: scene, instance, camera pose, intrinsics, the draws) and
``views.json`` (the settings). One scene at a time, each scene's files then its record
``done/<scene>.json`` written atomically: a killed run resumes where it stopped, and the
output depends only on ``seed`` and the scene (any number of workers gives the same files).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stackgrasp.errors import FormatError, MissingFileError, StackgraspError

__all__ = ["ViewConfig", "render_pretraining_views", "lift_rects", "encode_depth_blue"]

VIEWS_FORMAT = "stackgrasp-views-v1"


@dataclass(frozen=True)
class ViewConfig:
    """The randomisation of the pretraining views (module docstring); ranges are ``(low, high)``."""

    views_per_object: int = 8
    image_size: int = 224  # px, square: the written image
    field_m: tuple[float, float] = (0.30, 0.48)  # side covered at the target (metres)
    distance_m: tuple[float, float] = (0.45, 0.80)  # camera to target
    tilt_deg: float = 20.0  # largest angle of the view axis from vertical
    shift_fraction: float = 0.15  # target offset from the object, fraction of the field
    recolour_p: float = 0.5
    white_table_p: float = 0.5
    depth_noise: bool = True
    table_level: tuple[float, float] = (195.0, 228.0)  # blue of the table
    gain_per_mm: tuple[float, float] = (3.0, 10.0)  # blue levels per mm of height
    colour_mix: tuple[float, float] = (0.0, 0.1)  # share of the rendered blue
    dark_hole_p: tuple[float, float] = (0.0, 0.5)  # chance a dark pixel has no depth (IR-absorbing surfaces)
    dark_level: float = 50.0  # mean RGB below which a pixel is dark
    speckle: tuple[float, float] = (1.0, 6.0)  # std of per-pixel blue noise (levels)
    off_table_level: tuple[float, float] = (90.0, 200.0)  # blue beyond the table's edge
    min_visible_fraction: float = 0.6  # of the object's pixels in this view vs. a view centred on it

    def validate(self) -> None:
        if self.views_per_object < 1:
            raise StackgraspError(f"views_per_object must be >= 1, got {self.views_per_object}")
        if self.image_size < 32:
            raise StackgraspError(f"image_size must be >= 32 px, got {self.image_size}")
        for name in ("field_m", "distance_m", "table_level", "gain_per_mm", "colour_mix", "speckle", "off_table_level",
                     "dark_hole_p"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise StackgraspError(f"{name}: expected low <= high, got ({lo}, {hi})")
        if self.field_m[0] <= 0 or self.distance_m[0] <= 0:
            raise StackgraspError("field_m and distance_m must be positive")
        if not 0 <= self.tilt_deg < 80:
            raise StackgraspError(f"tilt_deg must be in [0, 80), got {self.tilt_deg}")


# ------------------------------------------------------------------------------------ geometry


def lift_rects(rects_px: np.ndarray, z_m: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Grasp rectangles ``(k, 5)`` of one camera -> their corners ``(k, 4, 3)`` in the world (metres).

    Each rectangle's corners are back-projected to the plane of constant camera depth
    ``z_m[i]`` (metres) and moved to the world by ``T_world_cam`` (4x4).
    """
    from stackgrasp.geometry import rbox_to_corners

    rects = np.asarray(rects_px, dtype=np.float64).reshape(-1, 5)
    z = np.asarray(z_m, dtype=np.float64).reshape(-1)
    if len(z) != len(rects):
        raise ValueError(f"lift_rects: {len(rects)} rectangles but {len(z)} depths")
    c = rbox_to_corners(rects)  # (k, 4, 2)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    zz = z[:, None]
    cam = np.stack([(c[..., 0] - cx) / fx * zz, (c[..., 1] - cy) / fy * zz, np.broadcast_to(zz, c.shape[:2])], -1)
    return cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def project_corners(corners_world: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """World corners ``(k, 4, 3)`` -> rectangles ``(k, 5)`` in the image of camera ``(K, T_world_cam)``."""
    from stackgrasp.geometry import corners_to_rbox

    T = np.linalg.inv(T_world_cam)
    cam = corners_world @ T[:3, :3].T + T[:3, 3]
    px = np.stack([K[0, 0] * cam[..., 0] / cam[..., 2] + K[0, 2], K[1, 1] * cam[..., 1] / cam[..., 2] + K[1, 2]], -1)
    return corners_to_rbox(px)


def encode_depth_blue(height_mm: np.ndarray, valid: np.ndarray, on_table: np.ndarray, blue: np.ndarray,
                      rng: np.random.Generator, cfg: ViewConfig) -> tuple[np.ndarray, dict[str, float]]:
    """Cornell-like blue channel ``(H, W)`` uint8 from the height above the table (mm) and the
    rendered blue (uint8); holes (``~valid``) read 0, pixels beyond the table ``off_table_level``."""
    level = rng.uniform(*cfg.table_level)
    gain = rng.uniform(*cfg.gain_per_mm)
    mix = rng.uniform(*cfg.colour_mix)
    speckle = rng.uniform(*cfg.speckle)
    off = rng.uniform(*cfg.off_table_level)
    d = level - gain * np.maximum(height_mm, 0.0)
    d = np.where(on_table, d, off)
    d = (1.0 - mix) * d + mix * blue.astype(np.float64)
    d = d + rng.normal(0.0, speckle, d.shape)
    d = np.where(valid, d, 0.0)
    return np.clip(np.rint(d), 0, 255).astype(np.uint8), {"level": level, "gain_per_mm": gain, "colour_mix": mix,
                                                           "speckle": speckle, "off_table_level": off}


def _random_view(rng: np.random.Generator, target_xy: np.ndarray, top_z: float, cfg: ViewConfig) -> tuple[np.ndarray, np.ndarray, dict]:
    """``(K, T_world_cam, draws)`` of one random camera looking near ``target_xy``."""
    from stackgrasp.simulation.camera import look_at_pose

    field_m = rng.uniform(*cfg.field_m)
    dist = rng.uniform(*cfg.distance_m)
    tilt = math.radians(rng.uniform(0.0, cfg.tilt_deg))
    azimuth = rng.uniform(0.0, 2 * math.pi)
    roll = rng.uniform(0.0, 2 * math.pi)
    shift = rng.uniform(-cfg.shift_fraction, cfg.shift_fraction, 2) * field_m
    target = np.array([target_xy[0] + shift[0], target_xy[1] + shift[1], top_z])
    axis = np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), math.cos(tilt)])
    eye = target + dist * axis
    down = np.array([math.cos(roll), math.sin(roll), 0.0])
    if abs(float(down @ axis)) > 0.99:  # never at these tilts; keeps look_at_pose well posed
        down = np.array([-math.sin(roll), math.cos(roll), 0.0])
    T = look_at_pose(eye, target, down)
    s = cfg.image_size
    f = s * dist / field_m
    K = np.array([[f, 0.0, (s - 1) / 2.0], [0.0, f, (s - 1) / 2.0], [0.0, 0.0, 1.0]])
    return K, T, {"field_m": field_m, "distance_m": dist, "tilt_deg": math.degrees(tilt),
                  "azimuth_deg": math.degrees(azimuth), "roll_deg": math.degrees(roll)}


def _random_colour(rng: np.random.Generator) -> tuple[float, float, float, float]:
    import colorsys

    # a third dark (Cornell's objects are often black or navy), the rest any hue
    v = rng.uniform(0.05, 0.3) if rng.random() < 0.33 else rng.uniform(0.3, 1.0)
    r, g, b = colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.0, 1.0), v)
    return (float(r), float(g), float(b), 1.0)


# ------------------------------------------------------------------------------------ one scene


@dataclass
class _SceneJob:
    dataset_dir: str
    scene_path: str
    out_dir: str
    seed: int
    config: ViewConfig = field(default_factory=ViewConfig)


def _grasp_planes(rec: dict, obj: dict, depth: np.ndarray, mask: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Camera depth (m) of the surface each rectangle straddles: the 20th percentile of the
    valid depths of the object's own pixels inside the rectangle (whole-object fallback)."""
    import cv2

    from stackgrasp.geometry import rbox_to_corners

    own = (mask == obj["instance_id"]) & (depth > 0) & np.isfinite(depth)
    if not own.any():
        raise StackgraspError(f"scene {rec['index']}: object {obj['instance_id']} has no pixel with depth")
    whole = float(np.percentile(depth[own], 20))
    out = np.full(len(rects), whole)
    for i, c in enumerate(rbox_to_corners(rects)):
        poly = np.zeros(depth.shape, np.uint8)
        cv2.fillPoly(poly, [np.rint(c).astype(np.int32)], 1)
        sel = own & (poly > 0)
        if sel.sum() >= 5:
            out[i] = float(np.percentile(depth[sel], 20))
    return out


def _render_scene(job: _SceneJob) -> dict[str, Any]:
    """Render and write every view of one scene; returns its ``done`` record.

    Raises:
        FormatError: the scene record is not JSON, or lacks a field (or has one of another type)."""
    from stackgrasp.utils.io import read_json

    rec = read_json(job.scene_path, "a scene record of `data simulate --grasps`")
    try:
        return _render_record(job, rec)
    except (KeyError, TypeError, IndexError) as err:
        what = f"field {err}" if isinstance(err, KeyError) else str(err)
        raise FormatError(job.scene_path, f"not a scene record with grasp labels: {type(err).__name__} ({what})") from None


def _render_record(job: _SceneJob, rec: dict[str, Any]) -> dict[str, Any]:
    import cv2

    from stackgrasp.data.formats import read_depth_png, write_cornell_rects
    from stackgrasp.simulation.bullet import import_pybullet
    from stackgrasp.simulation.camera import CameraIntrinsics, LightSettings, SimCamera, add_depth_noise
    from stackgrasp.simulation.objects import Appearance, get_spec
    from stackgrasp.simulation.scene import PileWorld
    from stackgrasp.utils.io import write_bytes_atomic, write_json_atomic

    pb = import_pybullet()
    cfg = job.config
    root, out = Path(job.dataset_dir), Path(job.out_dir)
    index = int(rec["index"])
    objects = [o for o in rec["objects"] if o.get("top_layer") and any(g["success"] for g in o.get("grasps", []))]
    samples: dict[str, Any] = {}
    if objects:
        depth0 = read_depth_png(root / rec["files"]["depth"], float(rec.get("depth_scale", 0.001)))
        mask0 = cv2.imread(str(root / rec["files"]["mask"]), cv2.IMREAD_UNCHANGED)
        if mask0 is None:
            raise MissingFileError(f"{root / rec['files']['mask']}: missing scene mask")
        K0 = np.asarray(rec["camera"]["intrinsics"]["K"], dtype=np.float64)
        T0 = np.asarray(rec["camera"]["T_world_cam"], dtype=np.float64)
        rng = np.random.default_rng(np.random.SeedSequence(entropy=job.seed, spawn_key=(index,)))
        k = 0
        with PileWorld() as world:
            bodies = {}
            for o in rec["objects"]:
                colours = {name: (*c, 1.0) for name, c in o["colors"].items()}
                so = world.add_object(get_spec(o["name"]), tuple(o["position"]), tuple(o["quaternion_xyzw"]),
                                      Appearance(float(o["scale"]), colours))
                bodies[o["instance_id"]] = so.body
            own_colours = {b: [(v[1], tuple(v[7])) for v in pb.getVisualShapeData(b, physicsClientId=world.client)]
                           for b in bodies.values()}
            for obj in objects:
                rects = np.array([g["rect"] for g in obj["grasps"]], dtype=np.float64).reshape(-1, 5)
                success = np.array([bool(g["success"]) for g in obj["grasps"]])
                world_corners = lift_rects(rects, _grasp_planes(rec, obj, depth0, mask0, rects), K0, T0)
                target_xy = np.asarray(obj["position"][:2], dtype=np.float64)
                top_z = float(world_corners[..., 2].max())
                for _ in range(cfg.views_per_object):
                    white = bool(rng.random() < cfg.white_table_p)
                    table_rgb = rng.uniform(0.85, 1.0, 3) if white else rng.uniform(0.1, 0.9, 3)
                    pb.changeVisualShape(world.table, -1, rgbaColor=[*table_rgb, 1.0], physicsClientId=world.client)
                    for b, links in own_colours.items():
                        recolour = rng.random() < cfg.recolour_p
                        for link, rgba in links:
                            c = _random_colour(rng) if recolour else rgba
                            pb.changeVisualShape(b, link, rgbaColor=list(c), physicsClientId=world.client)
                    K, T, draws = _random_view(rng, target_xy, top_z, cfg)
                    s = cfg.image_size
                    intr = CameraIntrinsics(width=s, height=s, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
                    cam = SimCamera(world.client, intr, T)
                    frame = cam.render(LightSettings.random(rng))
                    seen = int((frame.seg == bodies[obj["instance_id"]]).sum())
                    # the object's pixels were it all in view: its visible pixels in the scene image,
                    # scaled by the squared ratio of pixels per metre at the object
                    scale = (K[0, 0] / draws["distance_m"]) / (K0[0, 0] / float(T0[2, 3] - top_z))
                    expected = obj["visible_pixels"] * scale**2
                    depth = add_depth_noise(frame.depth, rng, intr.fx) if cfg.depth_noise else frame.depth
                    dark_p = rng.uniform(*cfg.dark_hole_p)
                    dark = frame.rgb.mean(-1) < cfg.dark_level
                    depth = np.where(dark & (rng.random(depth.shape) < dark_p), 0.0, depth)
                    if seen < cfg.min_visible_fraction * expected:
                        continue
                    vis_rects = project_corners(world_corners, K, T)
                    inside = (vis_rects[:, 0] >= 0) & (vis_rects[:, 0] <= s - 1) & (vis_rects[:, 1] >= 0) & (vis_rects[:, 1] <= s - 1)
                    if not (inside & success).any():
                        continue
                    valid = (depth > 0) & np.isfinite(depth) & (depth < cam.far * 0.999)
                    ys, xs = np.mgrid[0:s, 0:s].astype(np.float64)
                    z = np.where(valid, depth, 0.0)
                    pts = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], -1)
                    world_z = pts @ T[2, :3] + T[2, 3]
                    on_table = ~valid | (world_z > -0.01)
                    blue, enc = encode_depth_blue(world_z * 1000.0, valid, on_table, frame.rgb[..., 2], rng, cfg)
                    img = np.dstack([frame.rgb[..., 0], frame.rgb[..., 1], blue])
                    sid = f"pcd{index:05d}{k:03d}"
                    folder = out / f"{index // 100:03d}"
                    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
                    if not ok:
                        raise StackgraspError("OpenCV could not encode a view")
                    write_bytes_atomic(folder / f"{sid}r.png", buf.tobytes())
                    write_cornell_rects(folder / f"{sid}cpos.txt", vis_rects[inside & success])
                    write_cornell_rects(folder / f"{sid}cneg.txt", vis_rects[inside & ~success])
                    samples[sid] = {
                        "folder": folder.name, "scene": index, "instance_id": obj["instance_id"], "name": obj["name"],
                        "category": obj["category"], "object": f"{index:05d}-{obj['instance_id']}",
                        "K": K.tolist(), "T_world_cam": T.tolist(), "white_table": bool(white),
                        "positives": int((inside & success).sum()), "negatives": int((inside & ~success).sum()),
                        "depth_dark_hole_p": float(dark_p),
                        **{f"view_{a}": float(b) for a, b in draws.items()}, **{f"depth_{a}": float(b) for a, b in enc.items()},
                    }
                    k += 1
    done = {"scene": index, "samples": samples}
    write_json_atomic(out / "done" / f"{index:05d}.json", done)
    return done


# ------------------------------------------------------------------------------------ the set


def render_pretraining_views(
    dataset_dir: str | Path,
    out_dir: str | Path,
    config: ViewConfig | None = None,
    seed: int = 0,
    workers: int = 1,
    scenes: int | None = None,
    progress: bool = True,
) -> int:
    """Write the pretraining set of a grasp-labelled simulated dataset (module docstring).

    Args:
        dataset_dir: made by ``stackgrasp data simulate --grasps``.
        out_dir: output folder; an existing one made with other settings is refused.
        config: the randomisation.
        seed: the draws (a scene's views depend only on ``seed`` and the scene).
        workers: local processes.
        scenes: use only the first ``scenes`` scenes (``None``: all).
        progress: a progress bar.

    Returns:
        The number of samples written in all (including those of earlier, resumed runs).

    Raises:
        MissingFileError: no scene records under ``dataset_dir``.
        StackgraspError: bad settings, a dataset without grasp labels, or an ``out_dir`` of other settings.
    """
    from tqdm import tqdm

    from stackgrasp.utils.io import read_json, write_json_atomic, write_text_atomic
    from stackgrasp.utils.parallel import run_jobs

    cfg = config or ViewConfig()
    cfg.validate()
    root, out = Path(dataset_dir), Path(out_dir)
    paths = sorted((root / "scenes").glob("*.json"))
    if not paths:
        raise MissingFileError(f"{root}: no scenes/*.json records (not a simulated dataset?)")
    if scenes is not None:
        if scenes < 1:
            raise StackgraspError(f"scenes must be >= 1, got {scenes}")
        paths = paths[:scenes]
    first = read_json(paths[0], "a scene record of `data simulate --grasps`")
    if not isinstance(first, dict) or "grasp_config" not in first:
        raise StackgraspError(f"{root}: the dataset has no grasp labels (make it with `data simulate --grasps`)")
    settings = {"format": VIEWS_FORMAT, "dataset": str(root.resolve()), "seed": int(seed), "config": json.loads(json.dumps(asdict(cfg)))}
    out.mkdir(parents=True, exist_ok=True)
    marker = out / "views.json"
    if marker.is_file():
        old = read_json(marker, "the settings of a views folder")
        if {k: old.get(k) for k in ("format", "seed", "config")} != {k: settings[k] for k in ("format", "seed", "config")}:
            raise StackgraspError(f"{out}: made with other settings ({marker}); use a new --out folder")
    else:
        write_json_atomic(marker, settings, indent=1)
    todo = [p for p in paths if not (out / "done" / f"{p.stem}.json").is_file()]
    jobs = [_SceneJob(str(root), str(p), str(out), int(seed), cfg) for p in todo]
    bar = tqdm(total=len(paths), initial=len(paths) - len(todo), desc="views", unit="scene", disable=not progress)
    try:
        for _ in run_jobs(_render_scene, jobs, workers=workers):
            bar.update(1)
    finally:
        bar.close()
    index: dict[str, Any] = {}
    for p in paths:
        index.update(read_json(out / "done" / f"{p.stem}.json", "a scene's done record")["samples"])
    write_json_atomic(out / "index.json", index, indent=1)
    write_text_atomic(out / "objects.txt", "".join(f"{sid} {v['object']}\n" for sid, v in sorted(index.items())))
    return len(index)
