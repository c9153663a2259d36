#!/usr/bin/env python
"""Stage 1's target choice on the first frame of every `bench sim` pile, without the physics.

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

The cached files are pickles this script wrote: load only your own.
"""

from __future__ import annotations

import argparse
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
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(".tmp")
                tmp.write_bytes(pickle.dumps(rec))
                tmp.replace(path)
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["cache", "score"])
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
    a = ap.parse_args()
    torch.set_num_threads(1)
    seeds = [int(s) for s in a.seeds.split(",")]
    pipe = bench_pipeline(tta=not a.no_tta)
    if a.command == "cache":
        cache(pipe, a.out, seeds, parse_sizes(a.objects), a.trials)
    else:
        dets = {f"detector={f}": bench_pipeline(tta=not a.no_tta, detector_weights=f) for f in a.detector}
        score(pipe, a.out, seeds, a.variants, a.failures, dets)


if __name__ == "__main__":
    from stackgrasp.errors import StackgraspError

    try:
        main()
    except StackgraspError as err:  # e.g. --set with an unknown PipelineConfig field or a value of the wrong type
        sys.exit(f"error: {err}")
