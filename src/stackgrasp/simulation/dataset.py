"""Simulated stacked-object dataset: scenes rendered and labelled, written to disk resumably.

Layout of a dataset folder (``<id>`` is the 5-digit scene index)::

    dataset.json            generator settings, classes, camera intrinsics and pose
    images/<id>.png         416x416 RGB
    depth/<id>.png          16-bit depth in millimetres (RealSense convention; 0 = missing)
    depth/<id>.tiff         float32 depth in metres (only with ``save_float_depth``)
    masks/<id>.png          8-bit instance ids (0 = table, k = ``objects[k-1]`` of the scene JSON)
    labelTxt/<id>.txt       DOTA v1: ``x1 y1 ... x4 y4 class difficult`` (difficult 1 = occluded)
    scenes/<id>.json        per-scene record (objects, poses, visibility, support graph); written
                            last, so its presence marks a finished scene

Scene ``i`` depends only on ``(seed, i)`` (its generator is
``SeedSequence(seed, spawn_key=(i,))`` and it is built in a fresh PyBullet client), so the
output is identical whatever the number of workers and however often a run is resumed.
Scene kinds cycle through ``kind_mix`` (default 200 single : 200 scattered : 800 stacked,
i.e. 1:1:4), so any prefix of the dataset has the paper's proportions.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from stackgrasp.errors import StackgraspError
from stackgrasp.simulation.camera import CameraIntrinsics, LightSettings, SimCamera, add_depth_noise, d415_intrinsics, top_down_pose
from stackgrasp.simulation.meshes import quaternion_to_matrix
from stackgrasp.simulation.grasps import GraspConfig, GraspLabel, label_grasps
from stackgrasp.simulation.labels import ObjectLabel, instance_mask, label_objects, write_scene_dota
from stackgrasp.simulation.objects import CATEGORIES, catalogue_digest
from stackgrasp.simulation.scene import SCENE_KINDS, SceneConfig, make_scene
from stackgrasp.utils.parallel import run_jobs

__all__ = [
    "DATASET_FORMAT",
    "RenderConfig",
    "SimulatedScene",
    "kind_for_index",
    "save_scene",
    "scene_rng",
    "simulate_dataset",
    "simulate_scene",
]

DATASET_FORMAT = "stackgrasp-sim-v1"
DEFAULT_KIND_MIX = (200, 200, 800)


@dataclass(frozen=True)
class RenderConfig:
    """Camera and labelling parameters.

    Attributes:
        image_size: square image side (pixels); intrinsics from :func:`d415_intrinsics`.
        camera_height: height of the optical centre above the table top (metres).
        depth_noise: add D415-like depth noise (see :func:`add_depth_noise`).
        light_jitter: random light direction/intensity per scene.
        top_layer_threshold: visible/alone pixel ratio from which an object is top layer.
        min_label_pixels: objects with fewer visible pixels get no DOTA line.
        save_float_depth: also write float32 metres as TIFF.
    """

    image_size: int = 416
    camera_height: float = 0.60
    depth_noise: bool = False
    light_jitter: bool = True
    top_layer_threshold: float = 0.97
    min_label_pixels: int = 10
    save_float_depth: bool = False

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return d415_intrinsics(self.image_size)

    @property
    def T_world_cam(self) -> np.ndarray:
        return top_down_pose(self.camera_height)


@dataclass
class SimulatedScene:
    """One generated scene in memory.

    Attributes:
        index: scene index; kind: scene kind; rgb ``(H, W, 3)`` uint8; depth ``(H, W)``
        float32 metres; mask ``(H, W)`` uint8 instance ids; labels: per object;
        record: the JSON-ready scene record (without file names).
    """

    index: int
    kind: str
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    labels: list[ObjectLabel]
    record: dict[str, Any] = field(default_factory=dict)


def scene_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of scene ``index`` of a dataset with ``seed`` (independent of everything else)."""
    if seed < 0 or index < 0:
        raise ValueError(f"scene_rng: seed and index must be >= 0, got seed={seed}, index={index}")
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(index,)))


def kind_for_index(index: int, kind_mix: tuple[int, int, int] = DEFAULT_KIND_MIX) -> str:
    """Scene kind of scene ``index``: kinds cycle in the reduced proportions of ``kind_mix`` (single, scattered, stacked)."""
    if len(kind_mix) != 3 or any(int(k) < 0 for k in kind_mix) or sum(kind_mix) == 0:
        raise ValueError(f"kind_mix: expected 3 non-negative counts (single, scattered, stacked) not all 0, got {kind_mix}")
    g = math.gcd(*[int(k) for k in kind_mix])
    cycle: list[str] = []
    for kind, count in zip(SCENE_KINDS, kind_mix):
        cycle += [kind] * (int(count) // g)
    return cycle[index % len(cycle)]


def _objects_record(labels: list[ObjectLabel], world_objects: list, T_cam_world: np.ndarray) -> list[dict[str, Any]]:
    out = []
    for lab, obj in zip(labels, world_objects):
        T_world_obj = np.eye(4)
        T_world_obj[:3, :3] = quaternion_to_matrix(tuple(lab.quaternion))
        T_world_obj[:3, 3] = lab.position
        app = obj.built.appearance
        out.append(
            {
                "instance_id": lab.instance_id,
                "name": lab.name,
                "category": lab.category,
                "class_id": lab.class_id,
                "scale": app.scale,
                "colors": {k: list(v[:3]) for k, v in app.colors.items()},
                "position": [float(v) for v in lab.position],
                "quaternion_xyzw": [float(v) for v in lab.quaternion],
                "T_cam_obj": (T_cam_world @ T_world_obj).tolist(),
                "visible_pixels": lab.visible_pixels,
                "alone_pixels": lab.alone_pixels,
                "visible_ratio": lab.visible_ratio,
                "top_layer": lab.top_layer,
                "labelled": lab.corners is not None,
                "rbox": None if lab.rbox is None else [float(v) for v in lab.rbox],
                "corners": None if lab.corners is None else lab.corners.tolist(),
                "rests_on": lab.rests_on,
            }
        )
    return out


def simulate_scene(
    index: int,
    seed: int = 0,
    kind: str | None = None,
    scene_config: SceneConfig | None = None,
    render_config: RenderConfig | None = None,
    kind_mix: tuple[int, int, int] = DEFAULT_KIND_MIX,
    n_objects: int | None = None,
    grasp_config: GraspConfig | None = None,
) -> SimulatedScene:
    """Generate, render and label scene ``index`` of the dataset with ``seed``.

    ``kind`` defaults to :func:`kind_for_index`; ``n_objects`` to a draw from the scene config.
    With ``grasp_config``, grasps on the top-layer objects are tried with the simulated
    gripper and stored per object (``objects[k]["grasps"]``); they use their own generator,
    so turning them on changes nothing else in the scene.
    """
    scfg = scene_config or SceneConfig()
    rcfg = render_config or RenderConfig()
    kind = kind or kind_for_index(index, kind_mix)
    rng = scene_rng(seed, index)
    world = make_scene(kind, rng, scfg, n_objects=n_objects)  # type: ignore[arg-type]
    try:
        cam = SimCamera(world.client, rcfg.intrinsics, rcfg.T_world_cam)
        light = LightSettings.random(rng) if rcfg.light_jitter else LightSettings()
        frame = cam.render(light)
        labels = label_objects(world, cam, frame.seg, rcfg.top_layer_threshold, rcfg.min_label_pixels)
        depth = frame.depth
        if rcfg.depth_noise:
            depth = add_depth_noise(depth, rng, rcfg.intrinsics.fx)
        mask = instance_mask(frame.seg, [o.body for o in world.objects])
        grasps: list[GraspLabel] = []
        if grasp_config is not None:
            grasp_rng = np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(index, 1)))
            grasps = label_grasps(world, cam, frame.seg, frame.depth, labels, grasp_rng, grasp_config)
        record = {
            "format": DATASET_FORMAT,
            "index": index,
            "seed": seed,
            "kind": kind,
            "n_objects": len(labels),
            "n_top_layer": sum(lab.top_layer for lab in labels),
            "top_layer_threshold": rcfg.top_layer_threshold,
            "camera": {"intrinsics": rcfg.intrinsics.to_dict(), "T_world_cam": cam.T_world_cam.tolist()},
            "light": asdict(light),
            "depth_noise": rcfg.depth_noise,
            "table": {"top_z": 0.0},
            "objects": _objects_record(labels, world.objects, cam.T_cam_world),
        }
        if grasp_config is not None:
            record["grasp_config"] = json.loads(json.dumps(asdict(grasp_config)))
            for obj_rec in record["objects"]:
                obj_rec["grasps"] = [g.to_dict() for g in grasps if g.instance_id == obj_rec["instance_id"]]
    finally:
        world.close()
    return SimulatedScene(index=index, kind=kind, rgb=frame.rgb, depth=depth, mask=mask, labels=labels, record=record)


# --------------------------------------------------------------------------------------
# writing


def _atomic_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _png(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise StackgraspError("OpenCV could not encode a PNG")
    return buf.tobytes()


def scene_id(index: int) -> str:
    """File stem of scene ``index``."""
    return f"{index:05d}"


def save_scene(scene: SimulatedScene, out_dir: str | Path, save_float_depth: bool = False) -> Path:
    """Write one scene into the dataset folder (atomic per file; the JSON last). Returns the JSON path."""
    from stackgrasp.data.formats import write_depth_png

    out = Path(out_dir)
    sid = scene_id(scene.index)
    files = {
        "image": f"images/{sid}.png",
        "depth": f"depth/{sid}.png",
        "mask": f"masks/{sid}.png",
        "labels": f"labelTxt/{sid}.txt",
    }
    _atomic_bytes(out / files["image"], _png(np.ascontiguousarray(scene.rgb[..., ::-1])))
    write_depth_png(out / files["depth"], scene.depth)
    if save_float_depth:
        import cv2

        ok, buf = cv2.imencode(".tiff", scene.depth.astype(np.float32))
        if not ok:
            raise StackgraspError("OpenCV could not encode a float TIFF")
        files["depth_float"] = f"depth/{sid}.tiff"
        _atomic_bytes(out / files["depth_float"], buf.tobytes())
    _atomic_bytes(out / files["mask"], _png(scene.mask))
    write_scene_dota(out / files["labels"], scene.labels)
    record = dict(scene.record)
    record["files"] = files
    record["depth_scale"] = 0.001
    path = out / "scenes" / f"{sid}.json"
    _atomic_bytes(path, (json.dumps(record, indent=1) + "\n").encode())
    return path


def _scene_done(out_dir: Path, index: int) -> bool:
    path = out_dir / "scenes" / f"{scene_id(index)}.json"
    if not path.is_file():
        return False
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return all((out_dir / f).is_file() for f in rec.get("files", {}).values())


def _settings(seed: int, kind_mix: tuple[int, int, int], scfg: SceneConfig, rcfg: RenderConfig, gcfg: GraspConfig | None) -> dict[str, Any]:
    from stackgrasp import __version__

    return {
        "format": DATASET_FORMAT,
        "generator": f"stackgrasp {__version__}",
        "seed": seed,
        "kind_mix": list(kind_mix),
        "classes": list(CATEGORIES),
        "scene_config": json.loads(json.dumps(asdict(scfg))),
        "render_config": asdict(rcfg),
        "camera": {"intrinsics": rcfg.intrinsics.to_dict(), "T_world_cam": rcfg.T_world_cam.tolist()},
        "grasp_config": None if gcfg is None else json.loads(json.dumps(asdict(gcfg))),
        "catalogue": catalogue_digest(),  # the objects' physics: another catalogue makes other scenes
    }


def _comparable(key: str, value: Any) -> Any:
    """A ``dataset.json`` setting as compared on resume: the scene retry budget does not change
    any scene that was made (see ``SceneConfig.max_attempts``), so it may differ."""
    if key == "scene_config" and isinstance(value, dict):
        return {k: v for k, v in value.items() if k != "max_attempts"}
    return value


def _work(args: tuple) -> tuple[int, str, int, int]:
    index, seed, kind_mix, scfg, rcfg, gcfg, out_dir = args
    scene = simulate_scene(index, seed, None, scfg, rcfg, kind_mix, grasp_config=gcfg)
    save_scene(scene, out_dir, rcfg.save_float_depth)
    return index, scene.kind, len(scene.labels), sum(lab.top_layer for lab in scene.labels)


def simulate_dataset(
    out_dir: str | Path,
    scenes: int = sum(DEFAULT_KIND_MIX),
    workers: int = 1,
    seed: int = 0,
    kind_mix: tuple[int, int, int] = DEFAULT_KIND_MIX,
    scene_config: SceneConfig | None = None,
    render_config: RenderConfig | None = None,
    grasp_config: GraspConfig | None = None,
    progress: bool = True,
    on_scene: Callable[[int], None] | None = None,
    first: int = 0,
    executor: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Generate scenes ``first .. first+scenes-1`` into ``out_dir``; finished scenes are kept (resumable).

    Args:
        out_dir: dataset folder (created).
        scenes: number of scenes (default 1200 = 200 single + 200 scattered + 800 stacked).
        first: index of the first scene. Scene ``i`` depends only on ``seed`` and ``i``, so
            ``first=1200`` makes the scenes a 2400-scene dataset would add to a 1200-scene one,
            with ids that do not collide with it (a second training folder).
        workers: worker processes (1 = in this process), or CPUs of a local Ray instance. The
            output does not depend on it.
        executor, address: ``local`` processes or ``ray`` tasks, and the Ray cluster to join
            (:func:`~stackgrasp.utils.parallel.run_jobs`); the output does not depend on them.
        seed: dataset seed.
        kind_mix: proportions of (single, scattered, stacked) scenes.
        grasp_config: if given, grasp labels are made with the simulated gripper (slower:
            ~0.1-0.5 s per trial).
        progress: show a tqdm progress bar.
        on_scene: called with each finished scene index (in the main process).

    Returns:
        summary dict: ``scenes``, ``generated``, ``skipped``, counts per kind of the generated
        scenes, ``objects``, ``top_layer``.

    Raises:
        StackgraspError: if ``out_dir`` holds a dataset made with other settings, or whose
            first scene is not ``first`` (a resume must name the same first scene).
    """
    if scenes < 0:
        raise ValueError(f"simulate_dataset: scenes must be >= 0, got {scenes}")
    if workers < 1:
        raise ValueError(f"simulate_dataset: workers must be >= 1, got {workers}")
    if first < 0:
        raise ValueError(f"simulate_dataset: first must be >= 0, got {first}")
    scfg = scene_config or SceneConfig()
    rcfg = render_config or RenderConfig()
    kind_for_index(0, kind_mix)  # validates
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = _settings(seed, tuple(kind_mix), scfg, rcfg, grasp_config)
    meta = out / "dataset.json"
    if meta.is_file():
        try:
            old = json.loads(meta.read_text())
        except ValueError as err:
            raise StackgraspError(f"{meta}: not valid JSON ({err}); remove it or choose another folder") from None
        differ = [k for k in settings if k not in ("generator",) and _comparable(k, old.get(k)) != _comparable(k, settings[k])]
        if differ:
            raise StackgraspError(
                f"{out}: holds a dataset made with other settings ({', '.join(differ)}); "
                "use the same settings to resume it, or another folder"
            )
        made = [int(f.stem) for f in (out / "scenes").glob("*.json") if f.stem.isdigit()]
        if made and min(made) != first:
            raise StackgraspError(
                f"{out}: holds scenes {min(made)}-{max(made)}, so it resumes from first scene {min(made)}, not "
                f"{first} (--first-scene {min(made)}); to add scenes, keep the first scene and raise the count"
            )
    _atomic_bytes(meta, (json.dumps(settings, indent=1) + "\n").encode())

    todo = [i for i in range(first, first + scenes) if not _scene_done(out, i)]
    summary: dict[str, Any] = {"scenes": scenes, "generated": 0, "skipped": scenes - len(todo), "objects": 0, "top_layer": 0}
    summary.update({k: 0 for k in SCENE_KINDS})
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=scenes, initial=scenes - len(todo), unit="scene", desc="simulate", dynamic_ncols=True)

    def done(result: tuple[int, str, int, int]) -> None:
        index, kind, n, top = result
        summary["generated"] += 1
        summary[kind] += 1
        summary["objects"] += n
        summary["top_layer"] += top
        if bar is not None:
            bar.update(1)
        if on_scene is not None:
            on_scene(index)

    jobs = [(i, seed, tuple(kind_mix), scfg, rcfg, grasp_config, str(out)) for i in todo]
    try:
        for result in run_jobs(_work, jobs, workers, executor, address):
            done(result)
    finally:
        if bar is not None:
            bar.close()
    return summary
