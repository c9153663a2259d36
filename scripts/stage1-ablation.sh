#!/usr/bin/env bash
# Stage-1 ablation (the paper's Tables 2 and 3 on simulated piles) and the scores of its runs.
#
#   scripts/stage1-ablation.sh            # train what is missing (resumes), then score
#   SCORE_ONLY=1 scripts/stage1-ablation.sh
#
# Each run is configs/detector/r-yolov3-tiny-cpu.yaml for EPOCHS (default 20) epochs with one
# thing changed; all are scored on the held-out data/sim-test scenes (made here if missing).
# Needs data/sim (stackgrasp data simulate --out data/sim). One core per run: THREADS=1.
set -euo pipefail
EPOCHS=${EPOCHS:-20}
THREADS=${THREADS:-1}
CONFIG=configs/detector/r-yolov3-tiny-cpu.yaml
declare -A RUNS=(
  [abl-r-yolov3-tiny]="model.theta_encoding=linear"                       # R-YOLOv3, the paper's angle
  [abl-cos-sin]="model.theta_encoding=cos_sin"                            # R-YOLOv3, (cos 2t, sin 2t)
  [abl-yolov3-tiny]="name=yolov3-tiny"                                     # Table 2: axis-aligned YOLOv3
  [abl-full-labels]="data.labels=full model.theta_encoding=linear"        # Table 3, the paper's angle
  [abl-full-labels-cos-sin]="data.labels=full model.theta_encoding=cos_sin"  # Table 3, (cos 2t, sin 2t)
)
ORDER=(abl-r-yolov3-tiny abl-cos-sin abl-yolov3-tiny abl-full-labels abl-full-labels-cos-sin)

[ -f data/sim-test/dataset.json ] || stackgrasp data simulate --out data/sim-test --scenes 300 --seed 1
if [ -z "${SCORE_ONLY:-}" ]; then
  for r in "${ORDER[@]}"; do
    # shellcheck disable=SC2086
    stackgrasp train detector --config "$CONFIG" --out "runs/$r" "train.epochs=$EPOCHS" "train.threads=$THREADS" ${RUNS[$r]}
  done
fi
mkdir -p runs/report
for r in "${ORDER[@]}"; do
  done_epochs=$(python -c "import json,sys; print(len(json.load(open(sys.argv[1]))['history']))" "runs/$r/results.json" 2>/dev/null || echo 0)
  if [ "$done_epochs" != "$EPOCHS" ]; then echo "runs/$r: $done_epochs of $EPOCHS epochs done, not scored"; continue; fi
  for labels in top full; do
    stackgrasp eval detector --weights "runs/$r/best.pt" --data data/sim-test --split all --labels "$labels" \
      --json "runs/report/$r-$labels.json" --pred-out "predictions/$r-test-$labels" > "runs/report/$r-$labels.txt" 2>/dev/null
  done
done
# the axis-aligned boxes of YOLOv3 against the rotated truth (what a grasp planner would get)
if [ -d predictions/abl-yolov3-tiny-test-top ] && [ -d predictions/abl-r-yolov3-tiny-test-top/gt ]; then
  stackgrasp eval detections --pred predictions/abl-yolov3-tiny-test-top --gt predictions/abl-r-yolov3-tiny-test-top/gt \
    --difficult remove --json runs/report/abl-yolov3-tiny-vs-rotated.json > /dev/null
fi
python - "${ORDER[@]}" <<'PY'
import json, sys
from pathlib import Path
print(f"{'run':26s} {'scored on':22s} {'P':>6s} {'R':>6s} {'AP50':>6s}")
for r in sys.argv[1:]:
    for name, label in ((f"{r}-top", "top layer"), (f"{r}-full", "all objects"), (f"{r}-vs-rotated", "top layer, rotated gt")):
        f = Path("runs/report") / f"{name}.json"
        if f.is_file():
            d = json.loads(f.read_text())
            print(f"{r:26s} {label:22s} {100 * d['precision']:6.1f} {100 * d['recall']:6.1f} {100 * d['map']:6.1f}")
PY
