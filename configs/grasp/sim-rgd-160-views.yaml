# Stage 2 for simulated scenes from the simulator-pretrained network (issue 16's
# sim-views-224-pretrain.yaml: 18,007 domain-randomised R,G,D views of the 600 grasp-labelled
# scenes of seed 0) instead of from models/sim-grasp.pt's chain (Cornell -> 350 -> 600 scenes).
# Same model, crop, augmentation and data as sim-rgd-160-600.yaml (crops exported from the
# 600 scenes of seed 0 with today's catalogue); more epochs, as it starts further from these
# crops. The held-out scenes (seed 1) stay unseen.
name: g-resnet18
weights: runs/sim-views-224/last.pt  # stackgrasp train grasp --config configs/grasp/sim-views-224-pretrain.yaml --out runs/sim-views-224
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
  root: data/sim-grasp-crops-160  # stackgrasp data export-grasps data/sim-grasp --out data/sim-grasp-crops-160 --crop-size 160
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
  epochs: 12
  batch_size: 16
  optimizer: adamw
  lr: 0.0005
  weight_decay: 0.0005
  scheduler: cosine
  warmup_epochs: 1
  amp: auto
  ema: 0.998
  grad_clip: 10.0
  seed: 0
