# Full-label ablation (paper Table 3, AP 76.3 vs 91.3): R-YOLOv3 exactly as r-yolov3.yaml but trained
# on all objects, occluded ones included, and still scored the top-layer way (eval_labels: top):
# the ablation asks how well a full-label net finds the top layer. Adam lr 1e-4, batch 8,
# lr x0.9 after each epoch, 60 epochs, 80/20 split.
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
  labels: full            # every object is a target (occluded ones too)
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
