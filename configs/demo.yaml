# pdm demo --out runs/demo   (make demo runs exactly this: the shipped demo weights)
# pdm demo --train --out runs/demo-train   (trains from scratch within demo.minutes on 2 CPU cores)
# The demo preset: a 4-block, 64-wide PDM on 512 points, conditioned on the photo only (projected pixels, mask
# and small-CNN features, and a global photo embedding; the category embedding is the prior's alone), a wide
# HFINet, DDIM-25 (eta 1) with image guidance 2, silhouette guidance and DWS. The shipped weights (pdmcli/assets/demo/) were trained
# with this preset by bench/make_demo_weights.py on the demo's objects (220 per category, 20 of them test
# objects), eight views of each training object (--train-views 8; the demo's own data renders one).
seed: 0
device: cpu
threads: 1              # small models: 5.4 it/s with 1 thread vs 3.9 with 2 (2-core machine, narrow HFINet)
model:
  preset: custom
  dim: 64
  depth: 4
  num_groups: 32
  group_size: 16
  num_points: 512
  lga_k: 4
  patch_channels: [32, 64, 128]
  hfinet_fp_channels: [256, 256]    # wider where per-point detail is decoded: CD 86.4 vs 93.6 at 2000 steps, 1.2x cost
  hfinet_head_channels: [256, 128]
  hfinet_point_input: all           # tau sees the projected pixels too (the reference: xyz only)
  hfinet_dropout: 0.0               # no dropout or drop path: a 1.2 M model that is short of steps, not of data
  drop_path: 0.0
  d_state: 8
  encoder: cnn                      # a small trainable CNN reads the photo (instance ladder: identification
                                    # 43 % vs 23 % for the raw pixels, 3000 steps, 200 objects per category)
  feature_resolution: native        # its 28 x 28 maps sampled where they are, not upsampled: 0.53x the step
  use_mask: true
  num_categories: 3     # the prior's category embedding (pdm sample --no-dws / the prior-only row)
  recon_categories: false   # the reconstruction sees no label: with it, it returned one shape per category
  image_embedding: true     # a global embedding of the photo beside the projected pixels (instance ladder:
                            # identification 30 % vs 22 % without it, 3000 steps, 200 objects per category)
train:
  image_drop: 0.1         # 10 % of steps without the photo: the unconditional branch of sample.guidance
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
  # The fast sampler (docs/benchmarks.md, "Fast sampling"): DPM-Solver++(2M) SDE on a grid denser at the
  # low-noise end, image guidance whose image-withheld call runs every other step: 25 network calls per object
  # with DWS, scoring like DDIM-25 with guidance on every step (54 calls).
  sampler: dpm-sde
  steps: 14
  timestep_spacing: quadratic
  guidance: 2.0       # image guidance: the cloud follows its photo (docs/results.md, "The shipped weights")
  guidance_every: 2
  eta: 1.0            # used by --sampler ddim only (stochastic DDIM), kept for that switch
  silhouette: 1.0     # silhouette guidance: each step's x0 fitted to the mask's outline (docs/results.md)
  batch_size: 16
  threads: 2          # sampling a batch of 16: 0.37-0.43 s per object on 2 threads vs 0.61 on 1 (this 2-core CPU)
eval:
  baseline_max_shapes: 16
  baseline_points: 512
viz:
  n_objects: 6
  turntables: 2
demo:
  per_category: 220       # 200 training objects per category (10pct: 20), 20 test objects
  test_per_category: 20
  views: 1
  recon_steps: [80, 430]     # 10pct, 100pct (pdm demo --train): the CNN's step is 1.9x the pixels' alone (about
  prior_steps: 150           # 1.9 it/s with one thread on a quiet machine), so 0.53x the steps in the same time
  minutes: 10.0
