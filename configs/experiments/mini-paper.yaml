# python -m bench.experiments.replicate --experiment configs/experiments/mini-paper.yaml --out runs/mini-paper
# A miniature replication of the paper's Tables 1, 4 (left) and 5 (right) plus a sampler speed/quality curve,
# on synthetic R2N2-format data on a CPU. Not a pdm config preset: bench/experiments/replicate.py reads it and
# drives the real CLI (pdm synth / preprocess / train / sample / eval) with one run directory per variant.
# Real data, GPU, full presets (the same file, unchanged):
#   python -m bench.experiments.replicate --experiment configs/experiments/mini-paper.yaml --out runs/paper \
#     --dataset r2n2 --root ~/data/ShapeNet --device cuda --preset default --recon-steps 0 --prior-steps 0
#   Pix3D: ... --dataset pix3d --root ~/data/pix3d --categories chair,sofa,table (Pix3D has no airplane/car).
# (--recon-steps 0: the preset's own schedule, train.steps_per_percent per percent of data).

# pdm config preset (or YAML path) every run starts from; --preset replaces it.
preset: demo
# --set overrides applied to every run (after the preset).
overrides: []

# Synthetic data (used unless --root is given): pdm synth ... --format r2n2. The categories also select
# those of a real --root (pdm preprocess --categories).
synth:
  categories: [chair, airplane, car]
  per_category: 40        # 32 train / 8 test per category (data.train_fraction 0.8)
  views: 1
  seed: 0

# Optimiser steps per run (small enough for the whole experiment to run on a small CPU); 0 = the preset's own
# schedule.
steps:
  recon: 400
  prior: 400

# The full model runs at every split; the first split also with every seed (seed spread).
splits: [10pct, 100pct]
seeds: [0, 1]

# Ablations (Table 4 left) run at ablation_split with the first seed; each is a list of --set overrides.
ablation_split: 10pct
ablations:
  w/o LGA: [model.lga=false]
  w/o HFINet: [model.hfinet=false]
  self-attention: [model.mixer=attention]
  one direction (One-SSM): [model.directions=1]
  input-channel flip (second forward scan): [model.reverse=channel-input]

# Sampler of every run (the preset's, DDIM-25 for demo). Table 5 right: the full model at ablation_split
# (every seed) sampled directly (sample.fusion=none) and with DWS.
sample_overrides: []

# Speed/quality curve (bench/sampling.py) on the full model at ablation_split, first seed.
speed_quality:
  configs: [ddpm-1000, ddim-25, ddim-50, ddim-100]
  limit: 24            # test objects for the DDIM configurations (0 = all)
  ddpm_limit: 3        # test objects for ddpm-1000 (1000 network evaluations each)

# --quick: the same pipeline at smoke-test size (validates the script end to end in a few minutes).
quick:
  preset: tiny
  per_category: 8
  recon_steps: 10
  prior_steps: 10
  limit: 4
  ddpm_limit: 1
