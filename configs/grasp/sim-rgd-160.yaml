# Stage 2 for simulated scenes: G-ResNet (ResNet18 trunk, stride 16, 160 px: 10x10 cells) on the crops of top-layer
# objects that `stackgrasp data export-grasps` makes from a simulated dataset with grasp labels
# (the same crop function as the pipeline: stackgrasp.data.crop.crop_object, R,G,D with the
# depth from pcdNNNNd.tiff normalised per crop). Fine-tuned from the Cornell model (same trunk
# and input layout); its anchors are kept (rescaled to this input size).
name: g-resnet18
# models/sim-grasp.pt's round 1 started from the cornell-rgd.pt of commit 94a8869 (200 epochs from scratch);
# the file of that name is now issue 16's simulator-pretrained model: for round 1 as it ran,
#   git show 94a8869:models/cornell-rgd.pt > cornell-rgd-r1.pt   and   weights=cornell-rgd-r1.pt
weights: models/cornell-rgd.pt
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
  epochs: 10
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
