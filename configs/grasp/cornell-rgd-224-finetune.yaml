# cornell-rgd-224.yaml started from the simulator-pretrained G-ResNet (sim-views-224-pretrain.yaml) instead of
# from scratch: all weights and its anchors are taken over; everything else is the scratch recipe, so a
# comparison at the same budget differs only in the start. The 5-fold comparison (issue 16):
#   stackgrasp train grasp --config configs/grasp/cornell-rgd-224.yaml --folds 5 --out runs/cv-scratch train.epochs=30
#   stackgrasp train grasp --config configs/grasp/cornell-rgd-224-finetune.yaml --folds 5 --out runs/cv-pretrained
name: g-resnet18
weights: runs/sim-views-224/last.pt  # stackgrasp train grasp --config configs/grasp/sim-views-224-pretrain.yaml --out runs/sim-views-224
model:
  feature_stride: 16
  input_size: 224
  head_channels: 256
  channels: rgd
  depth_in_blue: true
  crop_size: null
  pre_nms_top_k: 100
anchors: kmeans
data:
  root: ../shared/data/cornell-rgd-224
  split: image
  val_fraction: 0.2
  seed: 0
  augment:
    shift_min: 0
    shift_max: 20
    rotation: 180
    scale_min: 0.9
    scale_max: 1.1
    hflip: 0.5
    vflip: 0.0
    brightness: 0.2
    contrast: 0.2
    saturation: 0.1
    depth_noise: 0.01
train:
  epochs: 30
  batch_size: 16
  optimizer: adamw
  lr: 0.001
  weight_decay: 0.0005
  scheduler: cosine
  warmup_epochs: 3
  amp: auto
  ema: 0.998
  grad_clip: 10.0
  seed: 0
