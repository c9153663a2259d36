# Stage 2 for simulated scenes, second round: models/sim-grasp.pt (10 epochs on scenes 0-349 of
# seed 0, from the Cornell model) fine-tuned for 8 more epochs on all 600 scenes of seed 0
# (1473 object crops) at a lower learning rate. Same model, crop and augmentation as
# sim-rgd-160.yaml; the held-out scenes (seed 1) stay unseen.
name: g-resnet18
weights: models/sim-grasp.pt
model:
  feature_stride: 16
  input_size: 160
  head_channels: 256
  channels: rgd
  depth_in_blue: false
  crop_size: null
  pre_nms_top_k: 50
anchors: kmeans
data:
  root: data/sim-grasp-crops-160-600  # stackgrasp data export-grasps data/sim-grasp --out data/sim-grasp-crops-160-600 --crop-size 160
  split: image
  val_fraction: 0.1
  seed: 0
  augment:
    shift_min: 0
    shift_max: 8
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
  epochs: 8
  batch_size: 16
  optimizer: adamw
  lr: 0.0003
  weight_decay: 0.0005
  scheduler: cosine
  warmup_epochs: 1
  amp: auto
  ema: 0.998
  grad_clip: 10.0
  seed: 0
