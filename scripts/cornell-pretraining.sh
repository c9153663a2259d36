#!/usr/bin/env bash
# Stage 2 on real Cornell data with the simulator as pretraining (issue 16): the whole command
# sequence, each step resumable (run the script again after an interruption: finished steps are
# skipped, unfinished runs resume from their last epoch).
#
#   scripts/cornell-pretraining.sh            # everything that is missing, then the fold tables
#   STEP=views scripts/cornell-pretraining.sh # one step: sim | views | pretrain | scratch | pretrained | choose | final
#
#   sim         600 grasp-labelled simulated scenes (data simulate --grasps)
#   views       the domain-randomised R,G,D pretraining set (data render-views, 12 views per object)
#   pretrain    G-ResNet on the views (configs/grasp/sim-views-224-pretrain.yaml)
#   scratch     5-fold CV of the scratch recipe (cornell-rgd-224.yaml, EPOCHS epochs)
#   pretrained  5-fold CV of the same recipe started from the pretrained network
#   choose      the two recipes on fold 0 with data.inner_val=0.2: validated on a fifth of fold 0's
#               training part, its test part never seen (the choice that looks at no test part)
#   final       the chosen recipe on all 530 views, no validation (CHOICE=scratch|pretrained; default
#               auto: the higher inner-validation GPSR of the choose step, a tie to the pretrained start)
#
# Needs ../shared/data/cornell-rgd-224. One CPU thread per run: THREADS=1 (two runs side by
# side use both cores of a 2-core machine: e.g. STEP=scratch and STEP=pretrained at once).
set -euo pipefail
EPOCHS=${EPOCHS:-30}
THREADS=${THREADS:-1}
WORKERS=${WORKERS:-2}
CORNELL=${CORNELL:-../shared/data/cornell-rgd-224}
STEP=${STEP:-all}
run() { [ "$STEP" = all ] || [ "$STEP" = "$1" ]; }

if run sim; then  # resumes: finished scenes are skipped (dataset.json is written first, so it says nothing about them)
  stackgrasp data simulate --out data/sim-grasp --scenes 600 --grasps --workers "$WORKERS" --seed 0
fi
if run views; then
  stackgrasp data render-views data/sim-grasp --out data/sim-views-224 --views 12 --seed 0 --workers "$WORKERS"
fi
if run pretrain; then
  stackgrasp train grasp --config configs/grasp/sim-views-224-pretrain.yaml --out runs/sim-views-224 "train.threads=$THREADS"
fi
if run scratch; then
  stackgrasp train grasp --config configs/grasp/cornell-rgd-224.yaml --folds 5 --out runs/cv-scratch \
    "data.root=$CORNELL" "train.epochs=$EPOCHS" train.val_every=5 "train.threads=$THREADS"
fi
if run pretrained; then
  stackgrasp train grasp --config configs/grasp/cornell-rgd-224-finetune.yaml --folds 5 --out runs/cv-pretrained \
    "data.root=$CORNELL" "train.epochs=$EPOCHS" train.val_every=5 "train.threads=$THREADS"
fi
if run choose; then
  for recipe in scratch pretrained; do
    config=configs/grasp/cornell-rgd-224.yaml
    [ "$recipe" = pretrained ] && config=configs/grasp/cornell-rgd-224-finetune.yaml
    stackgrasp train grasp --config "$config" --out "runs/choose-$recipe" "data.root=$CORNELL" data.folds=5 data.fold=0 \
      data.inner_val=0.2 "train.epochs=$EPOCHS" "train.val_every=$EPOCHS" "train.threads=$THREADS"
  done
  for recipe in scratch pretrained; do
    python -c "import json,sys; h=json.load(open(sys.argv[1]))['history'][-1]; print(sys.argv[2], 'inner validation GPSR', h.get('val_gpsr'))" \
      "runs/choose-$recipe/results.json" "$recipe"
  done
fi
if run final && [ "${CHOICE:-auto}" = auto ] && [ -f runs/choose-scratch/results.json ] && [ -f runs/choose-pretrained/results.json ]; then
  # the choice's rule, fixed before its runs: the higher inner-validation GPSR, a tie to the pretrained start
  CHOICE=$(python -c "import json; g = {r: json.load(open(f'runs/choose-{r}/results.json'))['history'][-1].get('val_gpsr') or 0 for r in ('scratch', 'pretrained')}; print('scratch' if g['scratch'] > g['pretrained'] else 'pretrained')")
  echo "chosen on fold 0's inner validation: $CHOICE"
fi
if run final && [ -n "${CHOICE:-}" ] && [ "$CHOICE" != auto ]; then
  config=configs/grasp/cornell-rgd-224.yaml
  [ "$CHOICE" = pretrained ] && config=configs/grasp/cornell-rgd-224-finetune.yaml
  stackgrasp train grasp --config "$config" --out "runs/final-$CHOICE" "data.root=$CORNELL" data.split=all train.val_every=0 \
    "train.epochs=$EPOCHS" "train.threads=$THREADS"
  echo "ship it: stackgrasp model export runs/final-$CHOICE/last.pt --out models/cornell-rgd.pt"
fi
for cv in runs/cv-scratch runs/cv-pretrained; do
  if ls "$cv"/fold-*/last.pt > /dev/null 2>&1; then
    echo "== $cv"
    stackgrasp eval grasp-model --folds "$cv" --partial --json "$cv/crossval.json"
  fi
done
