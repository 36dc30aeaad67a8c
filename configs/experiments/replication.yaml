# python -m bench.experiments.replicate --experiment configs/experiments/replication.yaml --out runs/replication \
#   --ledger docs/replication/ledger --max-minutes 150 [--shard 0/2]
# The miniature replication at a budget where the full model beats both baselines (mean shape, retrieval),
# with three seeds for every variant, so the paper's orderings can be read against the seed spread.
# Hours of CPU in all (docs/replication/results.md has the cost of each job), more than one run of the
# script, so every finished job is kept in the ledger (docs/replication/ledger/, one JSON per job, in the
# repository) and a later run does only what is missing. The ledger's tables are in
# docs/replication/results.md; docs/results.md reads them.

# The demo preset of 2026-12-16 on its data (frozen beside this file as demo-labelled.yaml: today's demo
# preset and data are the instance work's): that demo's learning curve said where the model passes the mean
# shape (docs/results.md, 'The replication at three seeds').
preset: demo-labelled.yaml
overrides: []
synth:
  categories: [chair, airplane, car]
  per_category: 30        # 24 train / 6 test per category: exactly pdm demo's data
  views: 1
  seed: 0

# DWS's prior: the demo prior shipped until 2026-12-20 (3000 steps on this very data with this preset) instead
# of training the same prior again in every run; today's shipped priors were trained on other data, so
# bench/experiments/replicate.py refuses `shipped` for this experiment now: a new run needs `prior: train`,
# which trains one with steps.prior (and keys its jobs afresh).
prior: shipped
steps:
  recon: {100pct: 6000, 10pct: 3000}   # near the step count where that demo's 100pct model had converged
  prior: 0

splits: [100pct, 10pct]
seeds: [0, 1, 2]
all_seeds: true          # every variant with every seed, seed by seed

# Table 4 (left): the paper ran its ablations on the full Pix3D chair set, so ours run at 100pct.
ablation_split: 100pct
ablations:
  w/o LGA: [model.lga=false]
  w/o HFINet: [model.hfinet=false]
  self-attention: [model.mixer=attention]
  one direction (One-SSM): [model.directions=1]

sample_overrides: []      # the preset's sampler: DDIM-100 (eta 1) with DWS; Table 5 right adds direct sampling

speed_quality:
  configs: [ddpm-1000, ddim-25, ddim-50, ddim-100]
  limit: 18               # every test object
  ddpm_limit: 3

quick:
  preset: tiny
  per_category: 8
  recon_steps: 10
  prior_steps: 10
  prior: train
  limit: 4
  ddpm_limit: 1
