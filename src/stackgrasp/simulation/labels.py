"""Labels of a rendered scene: instance masks, visibility, top-layer flags, rotated boxes, support graph.

Top layer (the paper's "unoccluded" objects) is decided visually, as a camera-based detector
sees it: an object's *visible ratio* is its pixel count in the scene render divided by its
pixel count when rendered alone (all other objects moved out of view, same camera); the
object is top-layer when the ratio is at least ``top_layer_threshold`` (default 0.97).
Each object's box is the minimum-area rectangle of its *visible* mask
(:func:`stackgrasp.geometry.fit_rbox`), written as a DOTA v1 line with ``difficult = 1``
for occluded objects (DESIGN.md section 3).

The support relation ("A rests on B") comes from contact points instead: a contact whose
normal points up into A. The two tests disagree on some objects (DESIGN.md 7); both are saved.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stackgrasp.simulation.bullet import import_pybullet
from stackgrasp.simulation.camera import LightSettings, SimCamera
from stackgrasp.simulation.scene import PileWorld, SceneObject

__all__ = [
    "ObjectLabel",
    "instance_mask",
    "isolated_objects",
    "label_objects",
    "render_alone_counts",
    "write_scene_dota",
]

_FAR_AWAY = 50.0  # metres: where objects go while another one is rendered alone


@dataclass
class ObjectLabel:
    """Label of one object of a scene.

    Attributes:
        instance_id: id in the instance mask (1..N; 0 is background).
        body: PyBullet body id (only meaningful while the world exists).
        name, category, class_id: catalogue instance and class.
        visible_pixels: pixels of the object in the scene render.
        alone_pixels: pixels when rendered alone.
        visible_ratio: ``visible_pixels / alone_pixels`` (0 if never seen).
        top_layer: ``visible_ratio >= threshold``.
        rbox: ``(5,)`` object box ``(cx, cy, w, h, theta)`` of the visible mask (pixels,
            degrees), ``None`` if fewer than ``min_pixels`` pixels are visible.
        corners: ``(4, 2)`` corners of ``rbox`` or ``None``.
        position: ``(3,)`` world position of the object frame (metres).
        quaternion: ``(4,)`` world orientation ``(x, y, z, w)``.
        rests_on: instance ids of the objects it rests on; 0 stands for the table.
    """

    instance_id: int
    body: int
    name: str
    category: str
    class_id: int
    visible_pixels: int
    alone_pixels: int
    visible_ratio: float
    top_layer: bool
    rbox: np.ndarray | None
    corners: np.ndarray | None
    position: np.ndarray
    quaternion: np.ndarray
    rests_on: list[int] = field(default_factory=list)

    @property
    def difficult(self) -> bool:
        """DOTA's ``difficult`` flag: the object is occluded (not top layer)."""
        return not self.top_layer


def instance_mask(seg: np.ndarray, bodies: list[int]) -> np.ndarray:
    """PyBullet body-id image ``(H, W)`` -> instance ids ``(H, W)`` uint8: ``bodies[k]`` -> ``k + 1``, rest 0."""
    if len(bodies) > 255:
        raise ValueError(f"instance_mask: at most 255 objects fit an 8-bit mask, got {len(bodies)}")
    lut_size = max(max(bodies, default=0), int(seg.max(initial=0))) + 2
    lut = np.zeros(lut_size, dtype=np.uint8)
    for k, b in enumerate(bodies):
        lut[b + 1] = k + 1
    return lut[np.clip(seg, -1, None) + 1]


def isolated_objects(world: PileWorld, camera: SimCamera, objects: list[SceneObject], margin_px: float = 3.0) -> list[bool]:
    """True for objects whose projected convex hull (grown by ``margin_px``) meets no other object's.

    Such an object cannot be occluded, so its alone render equals its scene render.
    """
    import cv2
    from shapely.geometry import Polygon

    hulls = []
    for o in objects:
        uv = camera.project_world(world.world_vertices(o))
        hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        hulls.append(Polygon(hull).buffer(margin_px) if len(hull) >= 3 else None)
    out = []
    for k, h in enumerate(hulls):
        out.append(h is not None and not any(g is None or h.intersects(g) for j, g in enumerate(hulls) if j != k))
    return out


def render_alone_counts(
    world: PileWorld, camera: SimCamera, objects: list[SceneObject], skip: list[bool] | None = None
) -> list[int | None]:
    """Pixel count of each object rendered alone (others moved out of view); poses are restored after.

    Objects with ``skip[k]`` true are not rendered (their entry is ``None``).
    """
    pb = import_pybullet()

    cid = world.client
    skip = skip or [False] * len(objects)
    saved = []
    for o in objects:
        p, q = pb.getBasePositionAndOrientation(o.body, physicsClientId=cid)
        v, w = pb.getBaseVelocity(o.body, physicsClientId=cid)
        saved.append((p, q, v, w))
    light = LightSettings(shadow=False)
    counts: list[int | None] = []
    try:
        for k, o in enumerate(objects):
            if skip[k]:
                counts.append(None)
                continue
            for j, other in enumerate(objects):
                if j == k:
                    pb.resetBasePositionAndOrientation(other.body, saved[j][0], saved[j][1], physicsClientId=cid)
                else:
                    pb.resetBasePositionAndOrientation(
                        other.body, [_FAR_AWAY + 2.0 * j, _FAR_AWAY, _FAR_AWAY], saved[j][1], physicsClientId=cid
                    )
            seg = camera.render(light=light, segmentation=True).seg
            counts.append(int(np.count_nonzero(seg == o.body)))
    finally:
        for o, (p, q, v, w) in zip(objects, saved):
            pb.resetBasePositionAndOrientation(o.body, p, q, physicsClientId=cid)
            pb.resetBaseVelocity(o.body, v, w, physicsClientId=cid)
    return counts


def label_objects(
    world: PileWorld,
    camera: SimCamera,
    seg: np.ndarray,
    top_layer_threshold: float = 0.97,
    min_pixels: int = 10,
) -> list[ObjectLabel]:
    """Labels of every object of ``world`` given the scene's body-id image ``seg`` ``(H, W)``.

    Call right after settling (the support graph reads the last step's contacts).
    """
    from stackgrasp.geometry import fit_rbox, rbox_to_corners

    if not (0.0 < top_layer_threshold <= 1.0):
        raise ValueError(f"label_objects: top_layer_threshold must be in (0, 1], got {top_layer_threshold}")
    objects = list(world.objects)
    body_to_id = {o.body: k + 1 for k, o in enumerate(objects)}
    supports = world.supports()
    poses = [world.pose(o) for o in objects]
    visible_counts = [int(np.count_nonzero(seg == o.body)) for o in objects]
    rendered = render_alone_counts(world, camera, objects, isolated_objects(world, camera, objects))
    alone = [v if r is None else r for v, r in zip(visible_counts, rendered)]
    labels: list[ObjectLabel] = []
    for k, o in enumerate(objects):
        mask = seg == o.body
        visible = visible_counts[k]
        ratio = visible / alone[k] if alone[k] > 0 else 0.0
        rbox = corners = None
        if visible >= min_pixels:
            rbox = np.asarray(fit_rbox(mask), dtype=np.float64)
            corners = np.asarray(rbox_to_corners(rbox), dtype=np.float64)
        rests = sorted(0 if b == world.table else body_to_id[b] for b in supports.get(o.body, set()) if b == world.table or b in body_to_id)
        labels.append(
            ObjectLabel(
                instance_id=k + 1,
                body=o.body,
                name=o.spec.name,
                category=o.spec.category,
                class_id=o.spec.class_id,
                visible_pixels=visible,
                alone_pixels=alone[k],
                visible_ratio=float(min(ratio, 1.0)),
                top_layer=bool(ratio >= top_layer_threshold),
                rbox=rbox,
                corners=corners,
                position=poses[k][0],
                quaternion=poses[k][1],
                rests_on=rests,
            )
        )
    return labels


def write_scene_dota(path: str | Path, labels: list[ObjectLabel], header: dict[str, str] | None = None) -> int:
    """Write the DOTA v1 label file of a scene (objects with a box only); returns the line count."""
    from stackgrasp.data.formats import write_dota_labels

    boxed = [lab for lab in labels if lab.corners is not None]
    corners = np.stack([lab.corners for lab in boxed]) if boxed else np.zeros((0, 4, 2))
    write_dota_labels(path, corners, [lab.category for lab in boxed], np.array([lab.difficult for lab in boxed], dtype=bool), header)
    return len(boxed)
