# pdm train --run RUN --config configs/experiments/demo-labelled.yaml --split 100pct   (the replication's preset:
#   python -m bench.experiments.replicate --experiment configs/experiments/replication.yaml
#   --ledger docs/replication/ledger). An experiment preset, not a user preset: pdm does not list it.
# The demo preset as it was until 2026-12-20, frozen for the replication ledger (docs/replication/ledger/), whose
# 18 jobs ran with it: a 4-block, 64-wide PDM on 512 points, pixel + mask conditioning and a learned category
# embedding in the reconstruction too (model.recon_categories true), no photo embedding, a wide HFINet,
# DDIM-100 (eta 1) with DWS, the demo data of 30 objects per category. configs/demo.yaml is today's demo
# preset (no label in the reconstruction, a photo embedding, image guidance; 220 objects per category).
seed: 0
device: cpu
threads: 1              # a small model trains faster on one thread than on two (docs/benchmarks.md)
model:
  preset: custom
  dim: 64
  depth: 4
  num_groups: 32
  group_size: 16
  num_points: 512
  lga_k: 4
  patch_channels: [32, 64, 128]
  hfinet_fp_channels: [256, 256]    # wider where per-point detail is decoded: a better CD for a little more step
  hfinet_head_channels: [256, 128]
  hfinet_point_input: all           # tau sees the projected pixels too (the reference: xyz only)
  hfinet_dropout: 0.0               # no dropout or drop path: a 0.45 M model that is short of steps, not of data
  drop_path: 0.0
  d_state: 8
  encoder: none
  use_mask: true
  num_categories: 3     # recon and prior get a learned category embedding (the label made the CD better)
train:
  lr: 0.002
  warmup_steps: 50
  batch_size: 8
  val_fraction: 0.1
  val_every: 100
  val_batches: 2
  val_cd_every: 500       # sample the held-out objects and log their CD/F1 (the loss plateaus long before CD does)
  checkpoint_every: 100
  log_every: 10
sample:
  sampler: ddim
  steps: 100          # where more DDIM steps stopped paying on that demo's weights
  eta: 1.0            # stochastic DDIM: far better clouds than deterministic DDIM on the demo model
  batch_size: 16
eval:
  baseline_max_shapes: 16
  baseline_points: 512
viz:
  n_objects: 6
  turntables: 2
demo:
  per_category: 30
  views: 1
  recon_steps: [300, 1300]   # 10pct, 100pct (pdm demo --train): sized so that the demo fits demo.minutes
  prior_steps: 270
  minutes: 10.0
