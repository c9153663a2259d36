# Stage-2 pretraining on the simulator (issue 16): G-ResNet (ResNet18 trunk, stride 16, 224 px), the
# architecture and input of cornell-rgd-224.yaml, trained from scratch on domain-randomised views of
# grasp-labelled simulated scenes, in Cornell's R,G,D layout (depth in the png's blue channel):
#   stackgrasp data simulate --out data/sim-grasp --scenes 600 --grasps --workers 2 --seed 0
#   stackgrasp data render-views data/sim-grasp --out data/sim-views-224 --views 12 --seed 0
# Validation is object-wise (the views of one object stay on one side). Its anchors (k-means over
# the simulated grasps) go on to the Cornell fine-tuning (cornell-rgd-224-finetune.yaml).
name: g-resnet18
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
  root: data/sim-views-224
  split: object
  objects_file: data/sim-views-224/objects.txt
  val_fraction: 0.03
  epoch_fraction: 0.25  # a checkpoint every quarter pass (about 16 min on one CPU thread)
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
  epochs: 8  # quarter passes: 2 passes over the views
  batch_size: 16
  optimizer: adamw
  lr: 0.001
  weight_decay: 0.0005
  scheduler: cosine
  warmup_epochs: 0.5
  amp: auto
  ema: 0.998
  ema_tau: 200
  grad_clip: 10.0
  seed: 0
