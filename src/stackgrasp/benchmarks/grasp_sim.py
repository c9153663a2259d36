"""Stage 2 judged by physics: the top-1 grasp of a model on each top-layer object of held-out
simulated scenes, executed by the simulated gripper.

For scene ``i`` of ``seed`` (the scenes ``stackgrasp data simulate --seed S`` makes, rebuilt
here from their seed: :func:`~stackgrasp.simulation.dataset.scene_rng`), every top-layer object
(the simulator's truth: its visible box, as stage 1 would ideally find it) is cropped and fed to
the grasp model through the pipeline (:class:`~stackgrasp.pipeline.GraspPipeline` with the box
as its detection, so crop, on-target filter, depth rule and 3D pose are the pipeline's own);
its best grasp is executed once with :class:`~stackgrasp.simulation.gripper.SimGripper`:

* ``pile``: in the scene as it lies (neighbours can block or be pushed: what the loop meets);
* ``alone``: as the simulator's labels judge grasps (``GraspConfig.alone``): the gripper passes
  through what holds the object, the rest of the pile plays no part.

A grasp counts as a success when the object comes up held between both fingers (the trial of
the labels). An object for which the pipeline keeps no grasp counts as a failure
(``no_grasp``). Results per object, overall and by what the object rests on.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["evaluate_sim_grasps", "format_sim_grasps"]

MODES = ("pile", "alone")


def _scene_objects(index: int, seed: int, mode: str, pipe, render) -> list[dict[str, Any]]:
    from stackgrasp.simulation.bullet import import_pybullet
    from stackgrasp.simulation.camera import LightSettings, SimCamera
    from stackgrasp.simulation.dataset import kind_for_index, scene_rng
    from stackgrasp.simulation.grasps import move_out_of_scene, holding_chain
    from stackgrasp.simulation.gripper import SimGripper
    from stackgrasp.simulation.labels import label_objects
    from stackgrasp.simulation.scene import SceneConfig, make_scene

    pb = import_pybullet()
    kind = kind_for_index(index)
    rng = scene_rng(seed, index)
    world = make_scene(kind, rng, SceneConfig())  # the same draws as simulate_scene, so the same scene
    out: list[dict[str, Any]] = []
    try:
        cam = SimCamera(world.client, render.intrinsics, render.T_world_cam)
        light = LightSettings.random(rng) if render.light_jitter else LightSettings()
        frame = cam.render(light)
        labels = label_objects(world, cam, frame.seg, render.top_layer_threshold, render.min_label_pixels)
        gripper = SimGripper(world.client)
        state = pb.saveState(physicsClientId=world.client)
        world.step(1)
        support, contacts = world.supports(), world.supports(min_normal_z=-2.0)
        pb.restoreState(stateId=state, physicsClientId=world.client)
        for lab in labels:
            if not lab.top_layer or lab.rbox is None:
                continue
            rec: dict[str, Any] = {
                "scene": index, "instance_id": lab.instance_id, "name": lab.name, "category": lab.category,
                "support": "objects" if any(b != 0 for b in lab.rests_on) else "table",
            }
            res = pipe(frame.rgb, frame.depth, render.intrinsics, cam.T_world_cam,
                       detections={"boxes": np.asarray([lab.rbox]), "scores": np.ones(1), "labels": np.asarray([lab.class_id])})
            if not res.grasps:
                out.append({**rec, "outcome": "no_grasp", "success": False})
                continue
            g = res.grasps[0]
            T = g.T_base_grasp
            yaw = math.atan2(T[1, 1], T[0, 1])  # the closing direction (grasp y) in the world
            pb.restoreState(stateId=state, physicsClientId=world.client)
            ignore = None
            if mode == "alone":
                others = {o.body for o in world.objects if o.body != lab.body}
                ignore = holding_chain(support, lab.body, contacts.get(lab.body, set()))
                move_out_of_scene(world, others - ignore)
            trial = gripper.try_grasp(world, lab.body, T[:3, 3], yaw, g.opening_m, ignore=ignore)
            out.append({
                **rec, "rect": [float(v) for v in g.rect_px], "score": float(g.score), "depth_rule": g.depth_rule,
                "tcp": [float(v) for v in T[:3, 3]], "opening": float(g.opening_m),
                "outcome": trial.outcome, "success": bool(trial.success), "touched_others": bool(trial.touched_others),
            })
            pb.restoreState(stateId=state, physicsClientId=world.client)
    finally:
        world.close()
    return out


def evaluate_sim_grasps(
    grasp_weights: str | Path,
    scenes: int = 100,
    seed: int = 1,
    first: int = 0,
    mode: str = "pile",
    pipeline_config: Any = None,
    progress: bool = True,
    backend: str | None = "torch",
) -> dict[str, Any]:
    """Top-1 grasps of ``grasp_weights`` executed on the top-layer objects of scenes ``first ..
    first+scenes-1`` of ``seed`` (the network on ``backend``: :func:`~stackgrasp.models.onnx.on_backend`); returns ``{"objects": [...], "overall": {...}, "by_support": {...},
    "config": {...}}`` with ``success_rate`` in [0, 1] and outcome counts.

    Raises:
        StackgraspError: a bad mode, scene count or weights file.
    """
    import torch

    from stackgrasp.errors import StackgraspError
    from stackgrasp.pipeline import GraspPipeline, PipelineConfig
    from stackgrasp.pipeline.models import load_grasp_detector
    from stackgrasp.simulation.dataset import RenderConfig
    from stackgrasp.simulation.objects import CATEGORIES

    if mode not in MODES:
        raise StackgraspError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if scenes < 1 or first < 0 or seed < 0:
        raise StackgraspError(f"need scenes >= 1, first >= 0, seed >= 0; got {scenes}, {first}, {seed}")
    cfg = pipeline_config or PipelineConfig()
    from stackgrasp.models.onnx import on_backend
    from stackgrasp.pipeline.models import resolve_weights

    model = on_backend(load_grasp_detector(grasp_weights), resolve_weights(grasp_weights, "grasp"), backend)
    pipe = GraspPipeline(None, model, cfg, class_names=CATEGORIES)
    render = RenderConfig()
    objects: list[dict[str, Any]] = []
    indices: Sequence[int] = range(first, first + scenes)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(indices), unit="scene", desc="sim grasps", dynamic_ncols=True)
    with torch.inference_mode():
        for i in indices:
            objects += _scene_objects(i, seed, mode, pipe, render)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()

    def summary(objs: list[dict[str, Any]]) -> dict[str, Any]:
        n = len(objs)
        ok = sum(o["success"] for o in objs)
        return {"objects": n, "successes": ok, "success_rate": ok / n if n else None,
                "outcomes": dict(sorted(Counter(o["outcome"] for o in objs).items()))}

    from dataclasses import asdict

    return {
        "objects": objects,
        "overall": summary(objects),
        "by_support": {s: summary([o for o in objects if o["support"] == s]) for s in ("table", "objects")},
        "config": {"weights": str(grasp_weights), "backend": backend or "auto", "scenes": scenes, "first": first, "seed": seed, "mode": mode,
                   "pipeline": asdict(cfg)},
    }


def format_sim_grasps(result: dict[str, Any]) -> str:
    """A plain table of :func:`evaluate_sim_grasps`: a row per support group and overall."""
    rows = [("the table", result["by_support"]["table"]), ("other objects", result["by_support"]["objects"]),
            ("all", result["overall"])]
    names = sorted({k for _, s in rows for k in s["outcomes"]})
    header = ["top objects resting on", "objects", "top-1 success", *names]
    cells = [header] + [
        [name, str(s["objects"]), "n/a" if s["success_rate"] is None else f"{100 * s['success_rate']:.1f}%",
         *(str(s["outcomes"].get(k, 0)) for k in names)]
        for name, s in rows
    ]
    w = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r)) for r in cells]
    lines.insert(1, "  ".join("-" * x for x in w))
    c = result["config"]
    lines.append(f"{c['scenes']} scenes from {c['first']} of seed {c['seed']}, mode {c['mode']}, "
                 f"depth rule {c['pipeline']['depth_rule']}, clearance {c['pipeline']['surface_clearance_m']} m, "
                 f"grasp depth {c['pipeline']['grasp_depth_m']} m, collision-aware {c['pipeline']['collision_aware']}; "
                 f"weights {c['weights']}")
    return "\n".join(lines)
