# pdm demo --out runs/demo   (make demo runs exactly this: the shipped demo weights)
# pdm demo --train --out runs/demo-train   (trains from scratch within demo.minutes on a small CPU)
# The demo preset: a 4-block, 64-wide PDM on 512 points, conditioned on the photo only (projected pixels, mask
# and small-CNN features, and a global photo embedding; the category embedding is the prior's alone), a wide
# HFINet, DDIM-25 (eta 1) with image guidance 2, silhouette guidance and DWS. The shipped weights
# (pdmcli/assets/demo/) were trained with this preset by bench/release/make_demo_weights.py on the demo's objects
# (220 per category, 20 of them test objects), eight views of each training object (--train-views 8; the demo's
# own data renders one).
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
  hfinet_dropout: 0.0               # no dropout or drop path: a 1.2 M model that is short of steps, not of data
  drop_path: 0.0
  d_state: 8
  encoder: cnn                      # a small trainable CNN reads the photo: identifies the object better than
                                    # the raw pixels (docs/results.md, 'What the ladder found')
  feature_resolution: native        # its 28 x 28 maps sampled where they are, not upsampled: a cheaper step
  use_mask: true
  num_categories: 3     # the prior's category embedding (pdm sample --no-dws / the prior-only row)
  recon_categories: false   # the reconstruction sees no label: with it, it returned one shape per category
  image_embedding: true     # a global embedding of the photo beside the projected pixels: the object is
                            # identified more often with it (docs/results.md, 'What the ladder found')
train:
  image_drop: 0.1         # some steps without the photo: the unconditional branch of sample.guidance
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
  threads: 2          # sampling a batch of 16 is faster on two threads, training on one (docs/benchmarks.md)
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
  recon_steps: [80, 430]     # 10pct, 100pct (pdm demo --train): sized so that the whole demo fits demo.minutes
  prior_steps: 150           # with the CNN's dearer step (docs/benchmarks.md)
  minutes: 10.0
