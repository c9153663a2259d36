# R-YOLOv3 of record (Zhang et al. 2024, sections 3.3 and 4.2): Darknet-53 at 416x416, one
# angle output per anchor, trained on top-layer-only labels (occluded objects are not targets),
# Adam lr 1e-4, batch 8, lr x0.9 after each epoch, 60 epochs, 80/20 split.
# Backbone pretrained in the paper: pass --pretrained darknet53.conv.74 when you have the file
# (nothing is downloaded). Without it this trains from scratch, which needs more epochs.
name: r-yolov3
model: {}
anchors: default        # the YOLOv3 anchors (416 px), as the paper
pretrained: null
eval_labels: top        # validation AP50 scored the top-layer way (occluded objects removed, hits on them FP)
eval_conf_threshold: 0.005
eval_score_threshold: 0.5
eval_batch_size: 8
data:
  root: data/sim  # made by: stackgrasp data simulate --out data/sim (images/, labelTxt/, splits/)
  train_split: train
  val_split: val
  labels: top
  cache: true
  seed: 0
  augment:
    # the paper's simulated scattered-stacking augmentation: 5 pasted images per stacked image,
    # 1-4 objects each, an earlier object overlapped with IoU > 0.2 becomes occluded
    stacking_copies: 5
    stacking_canvases: stacked
    stacking_min: 1
    stacking_max: 4
    stacking_iou: 0.2
    stacking_rotate: false
    stacking_masks: true
    # the paper names no other augmentation
    hflip: 0.0
    vflip: 0.0
    rotation: 0.0
    brightness: 0.0
    contrast: 0.0
    saturation: 0.0
    hue: 0.0
train:
  epochs: 60
  batch_size: 8
  optimizer: adam
  lr: 1.0e-4
  weight_decay: 0.0
  scheduler: exponential
  gamma: 0.9
  warmup_epochs: 0
  amp: auto
  grad_clip: 10.0
  ema: 0.0
  seed: 0
