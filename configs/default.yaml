# pdm train --run runs/shapenet-chair --split 10pct --config default --set model.encoder_weights=PATH/vits16_800ep.pth.tar
# The resolved defaults: the paper's method on the reference code's sizes and recipe, with the reference's defects fixed
# (PDM-B with the frozen MSN ViT-S/16, HFINet 1536/1024 + 1024/256 with dropout 0.5, LGA k 4 in every block,
# drop path 0.2, DWS; DDPM 1000 steps, AdamW 1e-3, each split's own prior, no validation hold-out; 63.36 M parameters).
# configs/reference.yaml: the network and recipe as the reference code runs them (56.34 M, the paper's count);
# configs/paper.yaml: the paper's text where it is explicit. Every difference, row by row: docs/fidelity.md.
# Every other preset overrides some of these; tests check that this file equals the code's defaults.
# Regenerate: python -c 'from pdmcli.config import write_default_yaml; write_default_yaml()'
seed: 42
device: auto
threads: 0
data:
  dataset: r2n2
  root: ''
  categories: []
  image_size: 224
  num_points: 4096
  gt_replacement: false
  views: first
  gt_source: pc15k
  split_file: ''
  pc15k_root: ''
  train_fraction: 0.8
  norm_stats: split
  exclude_occluded: false
  exclude_slightly_occluded: false
  exclude_truncated: false
  on_error: skip
  workers: 1
  val_fraction: 0.0
  mesh_views: 4
  up_axis: +y
  seed: 0
model:
  preset: B
  dim: 384
  depth: 12
  num_groups: 128
  group_size: 32
  num_points: 4096
  token_order: fps
  patch_channels: [128, 256, 512]
  lga: true
  lga_k: 4
  lga_form: paper
  lga_placement: every
  adaln_outputs: 3
  block_init: zero
  norm_affine: false
  ddsm_residual: true
  mixer: mamba
  directions: 2
  reverse: sequence
  d_state: 16
  d_conv: 4
  expand: 2
  scan_impl: auto
  hfinet: true
  hfinet_layers: []
  hfinet_fp_channels: [1536, 1024]
  hfinet_head_channels: [1024, 256]
  hfinet_point_input: xyz
  hfinet_dropout: 0.5
  hfinet_norm: per-level
  point_conv_bias: false
  drop_path: 0.2
  point_norm: batch
  conditioning: image
  encoder: vit
  encoder_size: small
  encoder_patch_size: 16
  encoder_name: vit_small_patch16_224
  encoder_weights: ''
  encoder_channels: 64
  cnn_width: 32
  use_mask: false
  use_distance_transform: false
  splat_radius_ndc: 0.0075
  feature_sampling: bilinear
  feature_resolution: image
  rgb_norm: imagenet
  num_categories: 0
  recon_categories: true
  image_embedding: false
  image_embedding_width: 32
diffusion:
  num_train_steps: 1000
  beta_start: 1.0e-05
  beta_end: 0.008
  schedule: linear
  variance: fixed_small
  clip_sample: 0.0
  prediction: epsilon
train:
  lr: 0.001
  betas: [0.95, 0.999]
  weight_decay: 0.05
  no_decay: kind
  warmup_steps: 2000
  min_lr_ratio: 0.0
  grad_clip: 5.0
  batch_size: 16
  grad_accum: 1
  steps: 0
  steps_per_percent: 1000
  precision: auto
  ema_decay: 0.0
  val_fraction: 0.0
  val_every: 500
  val_batches: 8
  val_cd_every: 0
  val_cd_objects: 6
  val_cd_steps: 25
  log_every: 10
  checkpoint_every: 1000
  keep_last: 3
  num_workers: auto
  image_drop: 0.0
  category_drop: 0.0
  compile: false
  feature_cache_mb: 1024
sample:
  sampler: ddpm
  steps: 0
  eta: 0.0
  timestep_spacing: trailing
  batch_size: 8
  seed: 42
  limit: 0
  fusion: dws
  center_noise: false
  dws_schedule: reference
  dws_milestones: [936, 872, 128, 64, 32]
  dws_window: 16
  dws_every: 32
  dws_delta: 1.0
  guidance: 1.0
  guidance_every: 1
  silhouette: 0.0
  candidates: 1
  draws: 1
  threads: 0
  condition: image
eval:
  threshold: 0.01
  center: true
  cd_scale: 1000.0
  backend: auto
  min_points: 1
  baseline: true
  baseline_max_shapes: 32
  baseline_points: 1024
  instance: true
  instance_max_objects: 50
viz:
  n_objects: 8
  azimuths: [30.0, 120.0, 210.0]
  elevation: 20.0
  image_size: 192
  point_radius: 1
  projection: orthographic
  gif_frames: 36
  gif_fps: 12
  gif_elevation: 20.0
  turntables: 4
demo:
  categories: [chair, airplane, car]
  per_category: 30
  test_per_category: 0
  views: 1
  splits: [10pct, 100pct]
  recon_steps: [300]
  prior_steps: 300
  minutes: 10.0
