"""Split files and a dataset card (README.md) for a simulated dataset folder.

Splits are scene-wise, stratified by scene kind (so train and validation keep the
200:200:800 mix), 80/20 by default as in the paper: ``splits/train.txt`` and
``splits/val.txt`` list file stems, one a line. Augment only training images (validating on
augmented data inflates scores; DESIGN.md section 7).

:func:`dataset_statistics` counts a dataset (JSON-ready), :func:`format_statistics` prints
those counts as plain-text tables, and :func:`occlusion_agreement` compares the visual
top-layer flag with the contact-based "nothing rests on it" test.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from stackgrasp.errors import MissingFileError

__all__ = ["dataset_statistics", "format_statistics", "occlusion_agreement", "write_dataset_card", "write_splits"]


def _records(root: Path) -> list[dict[str, Any]]:
    paths = sorted((root / "scenes").glob("*.json"))
    if not paths:
        raise MissingFileError(f"{root}: no scenes/*.json records (not a simulated dataset, or not generated yet)")
    out = []
    for p in paths:
        rec = json.loads(p.read_text())
        rec["_stem"] = p.stem
        out.append(rec)
    return out


def write_splits(dataset_dir: str | Path, val_fraction: float = 0.2, seed: int = 0) -> dict[str, list[str]]:
    """Write ``splits/train.txt`` and ``splits/val.txt`` (stratified by scene kind); returns them."""
    if not (0.0 <= val_fraction < 1.0):
        raise ValueError(f"write_splits: val_fraction must be in [0, 1), got {val_fraction}")
    root = Path(dataset_dir)
    recs = _records(root)
    rng = np.random.default_rng(seed)
    train: list[str] = []
    val: list[str] = []
    for kind in sorted({r["kind"] for r in recs}):
        stems = [r["_stem"] for r in recs if r["kind"] == kind]
        order = rng.permutation(len(stems))
        n_val = int(round(val_fraction * len(stems)))
        val += [stems[i] for i in order[:n_val]]
        train += [stems[i] for i in order[n_val:]]
    splits = {"train": sorted(train), "val": sorted(val)}
    (root / "splits").mkdir(exist_ok=True)
    for name, stems in splits.items():
        tmp = root / "splits" / f".{name}.txt.tmp"
        tmp.write_text("".join(s + "\n" for s in stems))
        tmp.replace(root / "splits" / f"{name}.txt")
    return splits


def _agreement(recs: list[dict[str, Any]]) -> dict[str, Any]:
    """:func:`occlusion_agreement` on loaded scene records."""
    counts = Counter()  # (kind, visual top, contact free)
    for r in recs:
        objs = r.get("objects", [])
        if not objs or any("rests_on" not in o for o in objs):
            continue  # a record without the support graph
        ids = [o.get("instance_id", k + 1) for k, o in enumerate(objs)]
        supporting = {i for o in objs for i in o["rests_on"] if i != 0}
        for o, i in zip(objs, ids):
            counts[(r.get("kind", "?"), bool(o["top_layer"]), i not in supporting)] += 1

    def summary(sel: dict[tuple[bool, bool], int]) -> dict[str, Any]:
        n = sum(sel.values())
        agree = sel.get((True, True), 0) + sel.get((False, False), 0)
        return {
            "objects": n,
            "agree": agree,
            "agreement": agree / n if n else None,
            "top_and_free": sel.get((True, True), 0),
            "top_but_supporting": sel.get((True, False), 0),
            "occluded_but_free": sel.get((False, True), 0),
            "occluded_and_supporting": sel.get((False, False), 0),
        }

    def select(pred) -> dict[tuple[bool, bool], int]:
        out: Counter = Counter()
        for (kind, top, free), n in counts.items():
            if pred(kind):
                out[(top, free)] += n
        return out

    result = summary(select(lambda k: True))
    result["multi_object"] = summary(select(lambda k: k != "single"))
    order = {k: i for i, k in enumerate(("single", "scattered", "stacked"))}
    kinds = sorted({k for k, _, _ in counts}, key=lambda k: (order.get(k, 9), k))
    result["per_kind"] = {kind: summary(select(lambda k, kind=kind: k == kind)) for kind in kinds}
    return result


def occlusion_agreement(dataset_dir: str | Path) -> dict[str, Any]:
    """How often the visual top-layer flag agrees with the contact test "nothing rests on it".

    The visual flag (``top_layer``: visible ratio >= threshold) is what the labels use; the
    contact test calls an object free when no other object's ``rests_on`` names it. They
    differ where an object overhangs another without touching it (occluded but free) or where
    a neighbour leans on an object's side without hiding it (top layer but supporting).

    Returns:
        ``objects``, ``agree``, ``agreement`` (share, ``None`` without objects), the four cells
        ``top_and_free``, ``top_but_supporting``, ``occluded_but_free``,
        ``occluded_and_supporting``; the same for ``multi_object`` scenes (all but single)
        and ``per_kind``. Records without a support graph are left out.

    Raises:
        MissingFileError: if the folder has no scene records.
    """
    return _agreement(_records(Path(dataset_dir)))


def dataset_statistics(dataset_dir: str | Path) -> dict[str, Any]:
    """Counts of a simulated dataset: scenes per kind and pile size, objects (top layer / occluded) per class, visibility."""
    root = Path(dataset_dir)
    recs = _records(root)
    kinds = Counter(r["kind"] for r in recs)
    objects = [o for r in recs for o in r["objects"]]
    per_class = Counter(o["category"] for o in objects)
    top_class = Counter(o["category"] for o in objects if o["top_layer"])
    hidden_class = Counter(o["category"] for o in objects if not o["labelled"])
    ratios = np.array([o["visible_ratio"] for o in objects]) if objects else np.zeros(0)
    grasps = [g for o in objects for g in o.get("grasps", [])]
    by_kind_size: dict[str, Counter] = {}
    for r in recs:
        by_kind_size.setdefault(r["kind"], Counter())[r["n_objects"]] += 1
    kind_order = {k: i for i, k in enumerate(("single", "scattered", "stacked"))}
    meta_path = root / "dataset.json"
    try:
        classes = list(json.loads(meta_path.read_text()).get("classes", [])) if meta_path.is_file() else []
    except ValueError:
        classes = []
    splits = {}
    for name in ("train", "val"):
        f = root / "splits" / f"{name}.txt"
        if f.is_file():
            splits[name] = len(f.read_text().split())
    return {
        "scenes": len(recs),
        "kinds": dict(sorted(kinds.items())),
        "scenes_per_kind_and_size": {
            k: dict(sorted(c.items())) for k, c in sorted(by_kind_size.items(), key=lambda kv: (kind_order.get(kv[0], 9), kv[0]))
        },
        "classes": classes,
        "objects": len(objects),
        "top_layer": int(sum(o["top_layer"] for o in objects)),
        "occluded": int(sum(not o["top_layer"] for o in objects)),
        "per_class": dict(sorted(per_class.items())),
        "top_layer_per_class": dict(sorted(top_class.items())),
        "occluded_per_class": {c: n - top_class.get(c, 0) for c, n in sorted(per_class.items())},
        "unlabelled_per_class": dict(sorted(hidden_class.items())),
        "objects_per_scene": dict(sorted(Counter(r["n_objects"] for r in recs).items())),
        "visible_ratio_quartiles": [float(q) for q in np.quantile(ratios, [0.25, 0.5, 0.75])] if ratios.size else [],
        "unlabelled_hidden": int(sum(not o["labelled"] for o in objects)),
        "grasp_trials": len(grasps),
        "grasp_successes": int(sum(g["success"] for g in grasps)),
        "grasp_by_support": grasp_support_statistics(recs) if grasps else None,
        "occlusion_agreement": _agreement(recs),
        "splits": splits,
    }


GRASP_OUTCOMES: tuple[str, ...] = ("success", "collision", "blocked", "empty", "slipped")
"""The outcomes of a simulated grasp trial (:class:`~stackgrasp.simulation.gripper.GraspOutcome`)."""


def grasp_support_statistics(recs: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Grasp-trial figures of top-layer objects split by what they rest on.

    ``"table"``: objects whose ``rests_on`` holds only the table (id 0) or nothing;
    ``"objects"``: objects resting on at least one other object. Per group: ``objects`` (top-layer
    objects with trials), ``graspable`` (of them, with at least one successful trial),
    ``graspable_share``, ``trials``, ``successes``, ``trial_success`` (share) and
    ``outcomes`` (trial count per outcome). Shares are ``None`` for an empty group.
    """
    groups: dict[str, dict[str, Any]] = {}
    for name in ("table", "objects"):
        groups[name] = {"objects": 0, "graspable": 0, "trials": 0, "successes": 0, "outcomes": {k: 0 for k in GRASP_OUTCOMES}}
    for r in recs:
        for o in r["objects"]:
            if not o.get("top_layer") or not o.get("grasps"):
                continue
            g = groups["objects" if any(b != 0 for b in o.get("rests_on", [])) else "table"]
            g["objects"] += 1
            g["graspable"] += int(any(t["success"] for t in o["grasps"]))
            g["trials"] += len(o["grasps"])
            g["successes"] += sum(bool(t["success"]) for t in o["grasps"])
            for t in o["grasps"]:
                oc = t.get("outcome", "unknown")  # records written by hand may leave it out
                g["outcomes"][oc] = g["outcomes"].get(oc, 0) + 1
    for g in groups.values():
        g["graspable_share"] = g["graspable"] / g["objects"] if g["objects"] else None
        g["trial_success"] = g["successes"] / g["trials"] if g["trials"] else None
    return groups


def format_grasp_support(groups: dict[str, dict[str, Any]]) -> str:
    """The table of :func:`grasp_support_statistics` (a row per support group)."""
    rows = []
    for name, g in groups.items():
        oc = g["outcomes"]
        rows.append([
            {"table": "the table", "objects": "other objects"}[name], g["objects"], _pct(g["graspable_share"]),
            f"{_pct(g['trial_success'])} ({g['successes']} / {g['trials']})", *(oc.get(k, 0) for k in GRASP_OUTCOMES[1:]),
        ])
    return _table(["top objects resting on", "objects", ">= 1 success", "trials successful", *GRASP_OUTCOMES[1:]], rows)


def _table(header: list[str], rows: list[list[Any]]) -> str:
    """Plain aligned text table: first column left-aligned, the others right-aligned."""
    cells = [[str(c) for c in r] for r in [header, *rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]

    def line(r: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip()

    return "\n".join([line(cells[0]), "  ".join("-" * w for w in widths), *(line(r) for r in cells[1:])])


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def format_statistics(stats: dict[str, Any]) -> str:
    """The counts of :func:`dataset_statistics` as plain-text tables (for a terminal or a log).

    Scenes per kind and pile size (objects per scene), objects per class (top layer /
    occluded / hidden without a box), visible-ratio quartiles, the visual-vs-contact
    agreement, splits and grasp trials.
    """
    lines = [
        (
            f"{stats['scenes']} scenes, {stats['objects']} objects: {stats['top_layer']} top layer, "
            f"{stats.get('occluded', stats['objects'] - stats['top_layer'])} occluded "
            f"({stats['unlabelled_hidden']} of them hidden, no box)"
        ),
        "",
    ]
    per = stats.get("scenes_per_kind_and_size") or {}
    sizes = sorted({int(n) for c in per.values() for n in c})
    if per:
        rows = []
        for kind, c in per.items():
            c = {int(n): v for n, v in c.items()}
            rows.append([kind, *(c.get(n, "") for n in sizes), sum(c.values())])
        col_tot = [sum({int(n): v for n, v in c.items()}.get(s, 0) for c in per.values()) for s in sizes]
        rows.append(["total", *col_tot, stats["scenes"]])
        lines += ["scenes per kind and pile size (objects per scene):", _table(["kind", *map(str, sizes), "total"], rows), ""]
    hidden = stats.get("unlabelled_per_class", {})
    names = list(stats.get("classes") or []) + [c for c in stats["per_class"] if c not in (stats.get("classes") or [])]
    rows = []
    for c in names:
        n = stats["per_class"].get(c, 0)
        top = stats["top_layer_per_class"].get(c, 0)
        rows.append([c, n, top, n - top, hidden.get(c, 0)])
    rows.append(["total", stats["objects"], stats["top_layer"], stats["objects"] - stats["top_layer"], stats["unlabelled_hidden"]])
    lines += ["objects per class:", _table(["class", "objects", "top layer", "occluded", "no box"], rows), ""]
    q = stats.get("visible_ratio_quartiles") or []
    if q:
        lines.append("visible ratio quartiles (25/50/75%): " + " / ".join(f"{v:.3f}" for v in q))
    agr = stats.get("occlusion_agreement")
    if agr and agr.get("objects"):
        multi = agr.get("multi_object", {})
        lines.append(
            f"visual top layer vs contact test (nothing rests on it): agree on {_pct(agr['agreement'])} of objects, "
            f"{_pct(multi.get('agreement'))} in multi-object scenes"
        )
        lines.append(
            f"  disagreements: {agr['top_but_supporting']} top layer but something rests on it, "
            f"{agr['occluded_but_free']} occluded but nothing rests on it"
        )
    sp = stats.get("splits") or {}
    if sp:
        lines.append(f"splits: {sp.get('train', 0)} train / {sp.get('val', 0)} val scenes (splits/*.txt)")
    if stats.get("grasp_trials"):
        lines.append(
            f"grasp trials: {stats['grasp_trials']}, {stats['grasp_successes']} successful "
            f"({_pct(stats['grasp_successes'] / stats['grasp_trials'])})"
        )
        if stats.get("grasp_by_support"):
            lines += ["grasp trials of top-layer objects by what they rest on:", format_grasp_support(stats["grasp_by_support"])]
    return "\n".join(lines).rstrip() + "\n"


def write_dataset_card(dataset_dir: str | Path) -> Path:
    """Write ``README.md`` describing the dataset (contents, layout, conventions, statistics); returns its path."""
    root = Path(dataset_dir)
    stats = dataset_statistics(root)
    meta_path = root / "dataset.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    intr = meta.get("camera", {}).get("intrinsics", {})
    rows = "\n".join(
        f"| {c} | {n} | {stats['top_layer_per_class'].get(c, 0)} |" for c, n in stats["per_class"].items()
    )
    splits = ""
    if (root / "splits" / "train.txt").is_file():
        n_tr = len((root / "splits" / "train.txt").read_text().split())
        n_va = len((root / "splits" / "val.txt").read_text().split()) if (root / "splits" / "val.txt").is_file() else 0
        splits = f"\nSplits (scene-wise, stratified by kind): {n_tr} train / {n_va} validation in `splits/`.\n"
    grasp = ""
    if stats["grasp_trials"]:
        grasp = (
            f"\nGrasp labels: {stats['grasp_trials']} simulated top-down trials with a 2F-85-like gripper on top-layer "
            f"objects, {stats['grasp_successes']} successful (`objects[k].grasps` in the scene records; rectangles "
            "`cx cy w h theta`, theta the closing direction in degrees CCW on screen, w the opening).\n"
        )
        if stats.get("grasp_by_support"):
            grasp += "\nBy what the top-layer object rests on:\n\n```\n" + format_grasp_support(stats["grasp_by_support"]) + "\n```\n"
    text = f"""# Simulated stacked-object dataset

Generated by `{meta.get('generator', 'stackgrasp')}` (format `{meta.get('format', '?')}`, seed {meta.get('seed', '?')})
in PyBullet (CPU TinyRenderer) for the two-stage stacked-pile grasping method of Zhang et al. 2024:
the paper's 10 classes and 22 object instances, rebuilt from generated geometry, dropped into
piles on a table and seen from above by a D415-like camera.

## Contents

- {stats['scenes']} scenes: {', '.join(f'{v} {k}' for k, v in stats['kinds'].items())}
  (single = one object; scattered = several, none resting on another; stacked = a pile).
- {stats['objects']} objects, {stats['top_layer']} of them top layer (unoccluded); objects per scene: {stats['objects_per_scene']}.
- Visible ratio quartiles (visible pixels / pixels when alone): {[round(q, 3) for q in stats['visible_ratio_quartiles']]};
  {stats['unlabelled_hidden']} objects are (almost) hidden and have no box.
{splits}{grasp}
| class | objects | top layer |
|---|---|---|
{rows}

## Layout

- `images/<id>.png` RGB {intr.get('width', '?')}x{intr.get('height', '?')}; `depth/<id>.png` 16-bit millimetres;
  `masks/<id>.png` 8-bit instance ids (0 = table, k = `objects[k-1]` of the scene record).
- `labelTxt/<id>.txt` DOTA v1: `x1 y1 x2 y2 x3 y3 x4 y4 class difficult`; `difficult 1` = occluded
  (not top layer). Top-only training ignores difficult objects; full-label training uses all.
- `scenes/<id>.json`: object names, classes, 6D poses (world and camera frame), visible ratios,
  support graph (`rests_on`, 0 = table), light, camera.
- `dataset.json`: generator settings, class list, camera.

## Conventions

Pixels x right, y down; angles in degrees counter-clockwise on screen; object boxes with w >= h and
theta (the long side) in [0, 180). Intrinsics: fx = {intr.get('fx', '?')}, fy = {intr.get('fy', '?')},
cx = {intr.get('cx', '?')}, cy = {intr.get('cy', '?')} (pixel centres at integers); the camera looks
straight down from {meta.get('render_config', {}).get('camera_height', '?')} m, image x = world x, image y = world -y.
Top layer = visible ratio >= {meta.get('render_config', {}).get('top_layer_threshold', '?')} (a visual test,
as a camera sees it; a contact-based test disagrees on some objects).

## Limitations

Rendered with a simple rasteriser (no textures, hard-edged shadows, no specular highlights on
metal); objects are simplified shapes of real tools with jittered size (+-5%) and colours. Train
with real images as well, or expect a sim-to-real gap.
"""
    path = root / "README.md"
    tmp = root / ".README.md.tmp"
    tmp.write_text(text)
    tmp.replace(path)
    return path
