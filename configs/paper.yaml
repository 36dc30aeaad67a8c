# pdm train --run runs/shapenet-chair --split 10pct --config paper   (then pdm sample / pdm eval with the same --config)
# The paper's own text where it is explicit and differs from configs/default.yaml (the paper's method on the
# reference code's sizes and recipe; configs/reference.yaml is the reference code as it runs). Only these keys
# change; docs/fidelity.md has every row:
# - "Both the generative and reconstruction models were trained for 140,000 iterations" (the default, as the
#   reference, trains 10k / 50k / 100k steps for the 10 / 50 / 100 % subsets);
# - "we performed guided point cloud fusion every 32 steps" (the default fuses in windows of 16 steps that
#   start at t = 936, 872, 128, 64, 32, the reference fusion script's milestones);
# - "H_r is the reverse feature obtained by channel flipping": eta reads H with its channel axis flipped (the
#   default scans the token sequence backwards; the reference flips the Mamba in_proj's output);
# - H_l = tau(C, H', X_t, X_f^t): HFINet's feature propagation also sees each point's projected image features
#   (the default, as the reference, gives it xyz only).
# The paper's "ViT-32" encoder has no released MSN checkpoint; the reference's ViT-S/16 stays.
model:
  reverse: channel-input
  hfinet_point_input: all
train:
  steps: 140000
sample:
  dws_schedule: paper
  dws_every: 32
