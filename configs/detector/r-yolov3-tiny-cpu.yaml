# CPU-practical R-YOLOv3: what we train on this 2-core CPU (the long run uses one core).
# Same method as r-yolov3.yaml (angle output, top-layer-only labels, top-layer AP50 for the best
# epoch), lighter network and a from-scratch optimisation:
# - yolov3-tiny body (2 scales, strides 32/16, 6 anchors) at half width (2.2M parameters instead
#   of 61.6M) and 320 px input: ~22 train img/s on one core with bf16 autocast versus ~5.5 img/s at
#   full width / 416 (measured). At 320 px the sim objects are >= ~7 px across (10th percentile of
#   the short side ~10 px), enough for stride-16 cells.
# - k-means anchors on the training targets (6, at 320 px): the tiny cfg's anchors are for COCO.
# - No pretrained backbone exists here (DESIGN.md section 7), so the paper's Adam 1e-4 with x0.9
#   per epoch (lr down to 0.2 % by epoch 60) is too timid: AdamW 1e-3 with 2 warm-up epochs and a
#   cosine decay over 80 epochs, weight decay 5e-4 and an EMA of the weights, as from-scratch
#   detectors are usually trained (the EMA ramps up over the first ~1000 steps).
# - Objectness by binary cross-entropy, which is what darknet's gradient (1 - C on the logit)
#   amounts to. The paper's squared error (eq. 3) times sigmoid' is ~0.02 for a positive at the
#   1 % prior (the bias init), against ~1 for BCE: with mse, recall was 27 % after 7 epochs.
# - The angle as (cos 2 theta, sin 2 theta), not the paper's theta / 180: besides having no jump
#   at 0/180, a 10 deg error costs 0.12 in squared chord against 0.003 in (dtheta / 180)^2, and
#   thin objects (pens, screwdrivers: 13-28 px wide) need the angle within a few degrees for
#   IoU > 0.5. Same schedule, validation AP50 after 6 epochs: 65 % (cos_sin) vs 30 % (linear).
# - Scattered stacking with 2 fresh pasted copies per stacked image and epoch (the paper makes 5
#   once; new pastes every epoch give more variety for less time per epoch), plus flips, any
#   rotation (the camera looks straight down) and mild colour jitter (sim-to-real).
name: r-yolov3-tiny
model:
  width: 0.5
  input_size: 320
  pre_nms_top_k: 300
  theta_encoding: cos_sin  # (cos 2theta, sin 2theta); the paper's linear theta/180 trains far slower (see above)
  conf_loss: bce  # darknet's objectness gradient; squared error (eq. 3) on a 1 % prior learns ~50x slower
anchors: kmeans
pretrained: null
eval_labels: top
eval_conf_threshold: 0.005
eval_score_threshold: 0.5
eval_batch_size: 16
data:
  root: data/sim  # made by: stackgrasp data simulate --out data/sim
  train_split: train
  val_split: val
  labels: top
  cache: true
  seed: 0
  augment:
    stacking_copies: 2
    stacking_canvases: stacked
    stacking_min: 1
    stacking_max: 4
    stacking_iou: 0.2
    stacking_rotate: false
    stacking_masks: true
    hflip: 0.5
    vflip: 0.5
    rotation: 180
    scale_min: 0.9
    scale_max: 1.1
    shift: 16
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
    hue: 5
train:
  epochs: 80
  batch_size: 16
  optimizer: adamw
  lr: 1.0e-3
  weight_decay: 5.0e-4
  scheduler: cosine
  warmup_epochs: 2
  min_lr_ratio: 0.01
  amp: auto
  ema: 0.999
  ema_tau: 500  # EMA warm-up (optimiser steps): without it the average is mostly random init for epochs
  grad_clip: 10.0
  workers: 0
  threads: 1
  seed: 0
