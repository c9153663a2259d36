#!/usr/bin/env python
"""The first frame (stage 1's target choice) and the first attempt of every `bench sim` pile.

A pile's `detection_success` (and so its HGSR) hangs on the target chosen in its first frame.
`cache` builds each pile of `bench sim --seed S` (the same trial seeds), moves the arm to the
observation pose as the loop does, and stores the frame, the referee's truth and stage 1's
detections (TTA, the bench's pipeline) in one pickle per pile. `score` then re-runs only the
target choice (cover test, stage 2, the `clear` rule) on the cached frames, for the pipeline's
defaults and for each `--set KEY=VALUE` variant of `PipelineConfig`, and prints the share of
piles whose target is a top-layer object of its class (Table 5's detection), per pile size, with
the piles won and lost against the defaults. `--failures` lists the defaults' misses by kind.

    python scripts/first-frames.py cache --seeds 0,2 --out runs/first-frames        # ~1.3 s per pile, 1 thread
    python scripts/first-frames.py score --seeds 0,2 --out runs/first-frames --set cover_rise_m=0.004 --failures
    python scripts/first-frames.py score --seeds 0,2 --detector runs/det-hard/best.pt   # another stage 1 on the same frames
    python scripts/first-frames.py attempt --seeds 0 --set KEY=VALUE --part 0/2   # the first attempt of each pile, executed

`attempt` builds each pile again and runs the loop for one attempt (stage 1's detections from the
cache, the rest as the bench: stage 2, the choice, the physics), so a pile's HGSR verdict is the
bench's (checked: the defaults on seed 2 give the 2-8 object HGSR of `bench sim --seed 2` run on
the same code, pile by pile); ~2 s per pile on one thread. Variants: `KEY=VALUE` of
`PipelineConfig`, `loop:KEY=VALUE` of `LoopConfig`, `grasp_tta=VIEW+VIEW...` (a trial: stage 2's
grasps re-scored by their agreement over views of the crop). A pipeline variant whose executed
grasp on a pile is the defaults' (same target box, rectangle, depth and opening) takes the
defaults' row ("reused"): the simulation is deterministic, so only changed piles are simulated.
Rows go to OUT/attempts/sS/VARIANT/nN_tTTT.json (resumable; `--part K/M` takes every M-th pile
from the K-th, for parallel processes); then each variant is compared with the defaults.

The cached files are pickles this script wrote: load only your own.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import torch

from stackgrasp.benchmarks.sim import SimBenchConfig, parse_sizes, trial_seed
from stackgrasp.loop import LoopConfig, run_cell
from stackgrasp.loop import referee as R
from stackgrasp.pipeline import load_pipeline
from stackgrasp.robot.sim import SimCell
from stackgrasp.utils.config import load_config
from stackgrasp.utils.io import write_bytes_atomic, write_json_atomic


class _Stop(Exception):
    """Raised by the recording perception: the loop ends at its first frame."""


def bench_pipeline(tta: bool = True, collision_aware: str = "on", detector_weights: str | None = None):
    cfg = SimBenchConfig(collision_aware=collision_aware, tta=tta, backend=None, detector_weights=detector_weights).validate()
    return load_pipeline(cfg.detector_weights, cfg.grasp_weights, cfg.pipeline_config(), backend=cfg.backend)


def cache(pipe, out: Path, seeds: list[int], sizes: tuple[int, ...], trials: int) -> None:
    for seed in seeds:
        for n in sizes:
            for t in range(trials):
                path = out / f"s{seed}" / f"n{n}_t{t:03d}.pkl"
                if path.exists():
                    continue  # resumable
                rec: dict = {}

                def perceive(rgb, depth, intrinsics, T_base_cam, **_):
                    rec.update(rgb=rgb, depth=depth, intrinsics=intrinsics, T_base_cam=T_base_cam, detections=pipe.detect(rgb),
                               truth=cell.frame_truth())
                    raise _Stop

                with SimCell.from_pile(n, trial_seed(seed, n, t)) as cell:
                    try:
                        run_cell(cell, perceive, LoopConfig.for_cell(cell.config.motion, max_attempts=1))
                    except _Stop:
                        pass
                write_bytes_atomic(path, pickle.dumps(rec))
            print(f"{time.strftime('%H:%M:%S')} seed {seed}: {n} objects cached", flush=True)


def choose(pipe, rec: dict, config=None, detector=None) -> tuple[bool, dict]:
    """Re-run the target choice on a cached frame (stage 1's cached detections, or those of
    ``detector``, another pipeline's stage 1), under ``config`` (a PipelineConfig; ``None``: the
    pipeline's) -> (correct, what was chosen)."""
    base = pipe.config
    pipe.config = config or base
    dets = rec["detections"] if detector is None else detector.detect(rec["rgb"])
    pipe.detect = lambda rgb: dets
    try:
        res = pipe(rec["rgb"], rec["depth"], rec["intrinsics"], rec["T_base_cam"])
    finally:
        pipe.config = base
        del pipe.detect
    if res.target is None:
        return False, {"kind": "nothing detected"}
    k = int(res.target)
    det = res.detections
    name = pipe.class_names[int(det["labels"][k])]
    lc = LoopConfig()
    m = R.match_target(det["boxes"][k], rec["truth"], lc.match_iou)
    ok = R.detection_correct(m, name, lc.detection_iou)
    kind = ("correct" if ok else "no match" if m.body is None else "not top layer" if m.top_layer is not True
            else "other class" if m.category != name else "IoU <= 0.5")
    vis = next((t.visible_ratio for t in rec["truth"] if t.body == m.body), None)
    better = [j for j in range(len(det["scores"]))
              if R.detection_correct(R.match_target(det["boxes"][j], rec["truth"], lc.match_iou),
                                     pipe.class_names[int(det["labels"][j])], lc.detection_iou)]
    return ok, {"kind": kind, "index": k, "class": name, "score": float(det["scores"][k]), "iou": m.iou,
                "visible": vis, "correct_detections": better, "detections": len(det["scores"])}


def score(pipe, out: Path, seeds: list[int], variants: list[str], failures: bool, detectors: dict | None = None) -> None:
    # each variant: the pipeline's config with one KEY=VALUE override, parsed and checked as configs are;
    # each detector: the defaults with another stage 1 run on the cached frames
    sets = {"defaults": None} | {v: load_config(type(pipe.config), overrides=[v], base=pipe.config) for v in variants}
    detectors = detectors or {}
    for seed in seeds:
        files = sorted((out / f"s{seed}").glob("*.pkl"))
        if not files:
            sys.exit(f"error: no cached frames in {out / f's{seed}'} (run: cache --seeds {seed})")
        recs = {f.stem: pickle.loads(f.read_bytes()) for f in files}
        base = {key: choose(pipe, r) for key, r in recs.items()}
        runs = [(name, config, None) for name, config in sets.items()] + [(name, None, d) for name, d in detectors.items()]
        for name, config, det in runs:
            res = base if config is None and det is None else {key: choose(pipe, r, config, det) for key, r in recs.items()}
            ok = sum(c for c, _ in res.values())
            won = sum(res[k][0] and not base[k][0] for k in res)
            lost = sum(base[k][0] and not res[k][0] for k in res)
            by: dict[str, list[bool]] = {}
            for key, (c, _) in res.items():
                by.setdefault(key.split("_")[0][1:], []).append(c)
            sizes = " ".join(f"{n}: {100 * sum(v) / len(v):.1f}" for n, v in sorted(by.items(), key=lambda kv: int(kv[0])))
            print(f"seed {seed}  {name:28s} {ok} / {len(res)} = {100 * ok / len(res):.1f} %  (won {won}, lost {lost})  by size {sizes}")
        if failures:
            for key, (c, info) in base.items():
                if not c:
                    vis = "" if info.get("visible") is None else f", truth visible {info['visible']:.2f}"
                    print(f"  {key}: {info['kind']}: #{info.get('index')} {info.get('class')} score {info.get('score', 0):.2f} "
                          f"IoU {info.get('iou', 0):.2f}{vis}; correct detections {info.get('correct_detections')} of {info.get('detections')}")


def _variant_dir(name: str) -> str:
    return "defaults" if name == "defaults" else name.replace("/", "_").replace("=", "-").replace(":", "_")


def attempt(pipe, out: Path, seeds: list[int], variants: list[str], part: tuple[int, int]) -> None:
    """Execute the first attempt of every cached pile under each variant (module docstring)."""
    # a variant: KEY=VALUE of PipelineConfig, or loop:KEY=VALUE of LoopConfig (the loop's settings of the attempt)
    sets = {"defaults": (pipe.config, {}, None)}
    for v in variants:
        if v.startswith("grasp_tta="):
            sets[v] = (pipe.config, {}, tuple(v.split("=", 1)[1].split("+")))
            continue
        if v.startswith("loop:"):
            lc = load_config(LoopConfig, overrides=[v[5:]])
            key = v[5:].split("=", 1)[0]
            sets[v] = (pipe.config, {key: getattr(lc, key)}, None)
        else:
            sets[v] = (load_config(type(pipe.config), overrides=[v], base=pipe.config), {}, None)
    base_cfg = pipe.config
    for seed in seeds:
        files = sorted((out / f"s{seed}").glob("*.pkl"))
        if not files:
            sys.exit(f"error: no cached frames in {out / f's{seed}'} (run: cache --seeds {seed})")
        k, m = part
        for name, (config, loop_set, gviews) in sets.items():
            if gviews:
                pipe.grasps_in_crop = _grasp_tta(pipe, gviews)
            t0, done = time.perf_counter(), 0
            for f in files[k::m]:
                path = out / "attempts" / f"s{seed}" / _variant_dir(name) / f"{f.stem}.json"
                if path.exists():
                    continue
                rec = pickle.loads(f.read_bytes())
                n, t = (int(v) for v in f.stem[1:].split("_t"))
                pipe.config = config
                pipe.detect = lambda rgb, _d=rec["detections"]: _d  # one frame is perceived: the cached one
                try:
                    default_row = out / "attempts" / f"s{seed}" / "defaults" / f"{f.stem}.json"
                    same = _same_first_grasp(pipe, rec, default_row) if name != "defaults" and not loop_set else None
                    if same is not None:  # the same pile and the same executed grasp: the same (deterministic) attempt
                        write_json_atomic(path, {**same, "reused": True})
                        continue
                    with SimCell.from_pile(n, trial_seed(seed, n, t)) as cell:
                        res = run_cell(cell, pipe, LoopConfig.for_cell(cell.config.motion, max_attempts=1, **loop_set))
                finally:
                    pipe.config = base_cfg
                    del pipe.detect
                row = res.rows[0]
                g = row.grasp or {}
                info = {"n": n, "trial": t, "hgsr": res.summary["hgsr"], "detection_success": res.summary["detection_success"],
                        "outcome": row.outcome, "cause": row.cause, "target": (row.target or {}).get("name"),
                        "rank": g.get("rank"), "rect_px": g.get("rect_px"), "score": g.get("score"), "collision": g.get("collision"),
                        "clearance_m": g.get("clearance_m"), "opening_m": g.get("opening_m"), "depth_m": g.get("depth_m"),
                        "target_box": (row.target or {}).get("box"), "touches": (row.erroneous_touches or {}).get("count"),
                        "n_grasps": row.n_grasps}
                write_json_atomic(path, info)
                done += 1
            if gviews:
                del pipe.grasps_in_crop
            print(f"{time.strftime('%H:%M:%S')} seed {seed} {name}: {done} piles in {time.perf_counter() - t0:.0f} s", flush=True)
        _compare_attempts(out, seed, list(sets))


def _grasp_tta(pipe, views: tuple[str, ...]):
    """Stage 2 re-scored by agreement over crop views (trial): each identity-view grasp's score becomes the
    mean over views of the best score of a grasp in that view matching it (Cornell's rule: angle within 30 deg, IoU > 0.25)."""
    import numpy as np

    from stackgrasp.data.transforms import transform_grasps
    from stackgrasp.geometry import angle_diff, rbox_iou_fast
    from stackgrasp.metrics.grasp import ANGLE_THRESHOLD, IOU_THRESHOLD
    from stackgrasp.models.detection.tta import apply_view, view_matrix

    @torch.inference_mode()
    def grasps_in_crop(crop):
        x = torch.from_numpy(np.ascontiguousarray(crop.image.transpose(2, 0, 1)))[None]
        size = x.shape[-1]
        per_view = []
        for v in views:
            (det,) = pipe.grasp_model(apply_view(x, v).contiguous())
            r = det["grasps"].double().numpy().reshape(-1, 5)
            inv = np.linalg.inv(np.vstack([view_matrix(v, size), [0.0, 0.0, 1.0]]))
            per_view.append((transform_grasps(r, inv[:2]) if len(r) else r, det["scores"].double().numpy().reshape(-1)))
        base, base_s = per_view[0]
        if not len(base):
            return transform_grasps(base, crop.inverse), base_s.astype(np.float32)
        fused = np.zeros(len(base))
        for r, sc in per_view:
            if not len(r):
                continue
            iou = np.asarray(rbox_iou_fast(base, r))
            m = (iou > IOU_THRESHOLD) & (angle_diff(base[:, None, 4], r[None, :, 4]) < ANGLE_THRESHOLD)
            fused += np.where(m, sc[None, :], 0.0).max(1)
        fused /= len(per_view)
        o = np.argsort(-fused, kind="stable")
        return transform_grasps(base[o], crop.inverse), fused[o].astype(np.float32)

    return grasps_in_crop


def _same_first_grasp(pipe, rec: dict, default_row: Path):
    """The defaults' row when the pipeline (its present config) would execute the very grasp the defaults did."""
    import numpy as np

    if not default_row.exists():
        return None
    row = json.loads(default_row.read_text())
    res = pipe(rec["rgb"], rec["depth"], rec["intrinsics"], rec["T_base_cam"])
    if res.target is None or not res.grasps or row["rect_px"] is None:
        return None
    g = res.grasps[0]
    box = res.detections["boxes"][int(res.target)]
    if (np.allclose(g.rect_px, row["rect_px"], atol=1e-6) and np.allclose(box, row["target_box"], atol=1e-3)
            and abs(g.depth_m - row["depth_m"]) < 1e-9 and abs(g.opening_m - row["opening_m"]) < 1e-9):
        return row
    return None


def _compare_attempts(out: Path, seed: int, names: list[str]) -> None:
    rows = {name: {p.stem: json.loads(p.read_text()) for p in (out / "attempts" / f"s{seed}" / _variant_dir(name)).glob("*.json")}
            for name in names}
    base = rows["defaults"]
    for name, r in rows.items():
        keys = sorted(set(r) & set(base))
        ok = sum(bool(r[k]["hgsr"]) for k in keys)
        won = sum(bool(r[k]["hgsr"]) and not base[k]["hgsr"] for k in keys)
        lost = sum(base[k]["hgsr"] and not r[k]["hgsr"] for k in keys)
        by: dict[int, list[bool]] = {}
        for k in keys:
            by.setdefault(r[k]["n"], []).append(bool(r[k]["hgsr"]))
        sizes = " ".join(f"{n}: {100 * sum(v) / len(v):.1f}" for n, v in sorted(by.items()))
        print(f"seed {seed}  {name:28s} HGSR {ok} / {len(keys)}  (won {won}, lost {lost})  by size {sizes}")


def _part(spec: str) -> tuple[int, int]:
    try:
        k, m = (int(v) for v in spec.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/M (whole numbers, 0 <= K < M), got {spec!r}") from None
    if not 0 <= k < m:
        raise argparse.ArgumentTypeError(f"expected K/M with 0 <= K < M, got {spec!r}")
    return k, m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["cache", "score", "attempt"])
    ap.add_argument("--seeds", default="0", help="bench sim seeds, comma-separated")
    ap.add_argument("--objects", default="2-8", help="pile sizes (as bench sim --objects)")
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--out", type=Path, default=Path("runs/first-frames"))
    ap.add_argument("--set", dest="variants", action="append", default=[], metavar="KEY=VALUE",
                    help="a PipelineConfig variant to score beside the defaults (repeatable)")
    ap.add_argument("--failures", action="store_true", help="list the defaults' misses")
    ap.add_argument("--no-tta", action="store_true", help="stage 1 without TTA (cache)")
    ap.add_argument("--detector", action="append", default=[], metavar="FILE",
                    help="score: another stage-1 checkpoint, re-run on the cached frames beside the cached detections (repeatable)")
    ap.add_argument("--part", default=(0, 1), type=_part, metavar="K/M", help="attempt: every M-th pile from the K-th")
    a = ap.parse_args()
    torch.set_num_threads(1)
    seeds = [int(s) for s in a.seeds.split(",")]
    pipe = bench_pipeline(tta=not a.no_tta)
    if a.command == "cache":
        cache(pipe, a.out, seeds, parse_sizes(a.objects), a.trials)
    elif a.command == "attempt":
        attempt(pipe, a.out, seeds, a.variants, a.part)
    else:
        dets = {f"detector={f}": bench_pipeline(tta=not a.no_tta, detector_weights=f) for f in a.detector}
        score(pipe, a.out, seeds, a.variants, a.failures, dets)


if __name__ == "__main__":
    from stackgrasp.errors import StackgraspError

    try:
        main()
    except StackgraspError as err:  # e.g. --set with an unknown PipelineConfig field or a value of the wrong type
        sys.exit(f"error: {err}")
