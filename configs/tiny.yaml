# pdm preprocess --run runs/tiny --dataset r2n2 --root data/synth --config tiny   (or: pdm demo --preset tiny --out runs/tiny-demo)
# CPU-sized preset for tests and quick looks: a 2-block, 32-wide PDM on 256 points; seconds per stage.
seed: 0
device: cpu
model:
  preset: custom
  dim: 32
  depth: 2
  num_groups: 16
  group_size: 16
  num_points: 256
  lga_k: 4
  d_state: 8
  hfinet_fp_channels: [512, 256]     # the tiny model keeps its own (not the reference's) decoder, no dropout
  hfinet_head_channels: [256, 128]
  hfinet_point_input: all
  hfinet_dropout: 0.0
  drop_path: 0.0
  encoder: cnn
  encoder_channels: 8
train:
  steps: 30
  batch_size: 4
  warmup_steps: 5
  val_fraction: 0.1
  val_every: 10
  val_batches: 1
  checkpoint_every: 10
  log_every: 5
sample:
  sampler: ddim
  steps: 10
  batch_size: 8
eval:
  baseline_max_shapes: 8
  baseline_points: 256
viz:
  n_objects: 4
  image_size: 128
  gif_frames: 8
  turntables: 1
demo:
  per_category: 6
  recon_steps: [20, 30]     # 10pct, 100pct
  prior_steps: 30
  minutes: 1.0
