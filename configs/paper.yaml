# pdm train --run runs/shapenet-chair --split 10pct --config paper   (then pdm sample / pdm eval with the same --config)
# The paper's text where it differs from the reference code (configs/default.yaml is the reference network and
# recipe; only these keys change, see docs/fidelity.md):
# - "Both the generative and reconstruction models were trained for 140,000 iterations" (the reference trains
#   10k / 50k / 100k steps for the 10 / 50 / 100 % subsets);
# - "we performed guided point cloud fusion every 32 steps" (the reference fuses in windows of 16 steps that
#   start at t = 936, 872, 128, 64, 32).
# The paper's "ViT-32" encoder has no released MSN checkpoint; the reference's ViT-S/16 stays.
train:
  steps: 140000
sample:
  dws_schedule: paper
  dws_every: 32
