# pdm train --run runs/ref-chair --split 10pct --config reference --set model.encoder_weights=PATH/vits16_800ep.pth.tar
# The network and recipe as the reference code (NWUzhouwei/PDM, a fork of BDM / PC^2) runs them, defects
# included, so that its published numbers can be reproduced or its defects measured: every key below is a
# switch of the one model / trainer / sampler that configs/default.yaml (the paper's method with those defects
# fixed) sets the other way. 56.34 M parameters, the paper's count (pdm eval's efficiency table;
# tests/test_reference_count.py counts it module by module). docs/fidelity.md: each row, what the reference
# does and why the default differs.
model:
  reverse: reference          # one Mamba ("bimamba v4"): eta scans the channel-flipped in_proj output, shared
                              # in_proj / out_proj
  ddsm_residual: false        # the mixer's output alone, no inner H +
  adaln_outputs: 6            # shift / scale / gate for the LGA branch and for the mixer, each on its LayerNorm
  block_init: torch           # PyTorch's default initialisation (its _init_weights is never called)
  norm_affine: true           # affine LayerNorms (eps 1e-5)
  lga_form: reference         # K-Norm with one std over the tensor, affine, exp-weighted K-Pool, LN, conv, SiLU
  lga_placement: first-call   # LGA in block 0 of the first forward call only (a flag never reset); otherwise
                              # each block adds the gated copy of its modulated LayerNorm output
  hfinet_norm: shared         # one LayerNorm for the three fused levels
  point_conv_bias: true       # biases on the 1x1 convs before BatchNorm
  feature_sampling: zbuffer   # a visible point takes the feature of the one pixel it wins in the z-buffer
  rgb_norm: pc2               # projected RGB as (x - 0.5) / 0.5
data:
  gt_replacement: true        # the 4096 ground-truth points drawn once with replacement
train:
  precision: fp32             # the denoiser and projection in fp32 (the reference autocasts only the ViT, fp16)
  no_decay: name              # weight decay off where the name holds "bias" or "LayerNorm.weight": biases only
sample:
  fusion: bdm                 # its fusion script runs BDM's blending (DWS is not in the reference's code)
  center_noise: true          # BDM's initial noise is mean-centred
