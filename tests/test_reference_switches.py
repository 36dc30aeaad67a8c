"""The switches of configs/reference.yaml, each against a hand-written twin of what the reference code computes
(NWUzhouwei/PDM's Mamba3D.py, mamba_simple.py, projection_model.py, training_utils.py, shapenet_r2n2.py), and
each at its default leaving pdm's behaviour as it was."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
import torch.nn as nn

from pdmcli.config import resolve_config
from pdmcli.models.blocks import PDMBlock
from pdmcli.models.config import ModelConfig
from pdmcli.models.ddsm import DDSM
from pdmcli.models.hfinet import HFINet
from pdmcli.models.lga import LGA, k_norm_pool_reference
from pdmcli.models.pdm import build_model

REFERENCE_SWITCHES = dict(reverse="reference", ddsm_residual=False, adaln_outputs=6, block_init="torch",
                          norm_affine=True, lga_form="reference", lga_placement="first-call", hfinet_norm="shared",
                          point_conv_bias=True, feature_sampling="zbuffer", rgb_norm="pc2")


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_the_reference_preset_sets_these_switches_and_the_default_none():
    ref, default = resolve_config(["reference"]), resolve_config([])
    for key, value in REFERENCE_SWITCHES.items():
        assert getattr(ref.model, key) == value, key
        assert getattr(default.model, key) == getattr(ModelConfig(), key) != value, key
    assert (ref.train.precision, ref.train.no_decay, ref.data.gt_replacement) == ("fp32", "name", True)
    assert (ref.sample.fusion, ref.sample.center_noise) == ("bdm", True)


def test_reference_k_norm_pool_matches_a_loop_twin():
    """K_Norm: neighbours minus the token itself, ONE unbiased std over the whole tensor, concat with the
    token, affine; K_Pool: mean(x e^x) / mean(e^x) over the neighbours, per channel."""
    g = _gen(0)
    F_ = torch.randn(2, 6, 5, generator=g, dtype=torch.float64)
    idx = torch.randint(0, 6, (2, 6, 3), generator=g)
    alpha, beta = torch.randn(10, generator=g, dtype=torch.float64), torch.randn(10, generator=g, dtype=torch.float64)
    out = k_norm_pool_reference(F_, idx, alpha, beta, 1e-5)
    diffs = [F_[b, j] - F_[b, i] for b, i in itertools.product(range(2), range(6)) for j in idx[b, i].tolist()]
    flat = torch.cat(diffs)
    std = math.sqrt(float(((flat - flat.mean()) ** 2).sum()) / (flat.numel() - 1))
    for b, i in itertools.product(range(2), range(6)):
        G = torch.stack([torch.cat([(F_[b, j] - F_[b, i]) / (std + 1e-5), F_[b, i]]) * alpha + beta
                         for j in idx[b, i].tolist()])                               # (n, 2d)
        e = torch.exp(G)
        torch.testing.assert_close(out[b, i], (G * e).mean(0) / e.mean(0))
    # the std is the batch's: another cloud in the batch changes this cloud's output
    other = F_.clone()
    other[1] *= 3
    assert not torch.allclose(k_norm_pool_reference(other, idx, alpha, beta)[0], out[0])


def test_reference_lga_is_layernorm_linear_silu_of_the_pooling():
    torch.manual_seed(0)
    lga = LGA(4, form="reference", zero_init_output=False)
    tok = torch.randn(1, 5, 4)
    idx = torch.randint(0, 5, (1, 5, 3))
    pooled = k_norm_pool_reference(tok, idx, lga.alpha, lga.beta)
    want = nn.functional.silu(lga.output_layer(nn.functional.layer_norm(pooled, (8,), lga.phi[0].weight,
                                                                        lga.phi[0].bias)))
    torch.testing.assert_close(lga(tok, idx), want)
    assert sum(p.numel() for p in lga.parameters()) == 8 + 8 + 16 + 8 * 4 + 4


def test_ddsm_without_its_residual_is_the_mixer_alone():
    torch.manual_seed(0)
    with_res = DDSM(8, d_state=4, reverse="reference")
    without = DDSM(8, d_state=4, reverse="reference", residual=False)
    without.load_state_dict(with_res.state_dict())
    h = torch.randn(2, 7, 8)
    torch.testing.assert_close(without(h), with_res(h) - h)


def _block(**kw) -> PDMBlock:
    cfg = ModelConfig(preset="custom", dim=8, depth=1, num_groups=4, group_size=4, num_points=16, d_state=4,
                      **kw)
    return PDMBlock(cfg)


def test_six_output_block_matches_the_reference_formula():
    """x += gate_msa * LGA(modulate(norm1(x))) (or the modulated norm output itself where no LGA runs);
    x += gate_mlp * mixer(modulate(norm2(x)))."""
    torch.manual_seed(0)
    block = _block(adaln_outputs=6, block_init="torch", norm_affine=True, lga_form="reference",
                   ddsm_residual=False, reverse="reference").eval()
    h, temb = torch.randn(2, 5, 8), torch.randn(2, 8)
    idx = torch.randint(0, 5, (2, 5, 3))

    def modulate(x, shift, scale):
        return x * (1 + scale) + shift

    s1, c1, g1, s2, c2, g2 = block.modulation(temb)[:, None].chunk(6, dim=2)
    with_lga = h + g1 * block.lga(modulate(block.norm_lga(h), s1, c1), idx)
    with_lga = with_lga + g2 * block.ddsm(modulate(block.norm(with_lga), s2, c2))
    torch.testing.assert_close(block(h, temb, idx), with_lga)
    plain = h + g1 * modulate(block.norm_lga(h), s1, c1)
    plain = plain + g2 * block.ddsm(modulate(block.norm(plain), s2, c2))
    torch.testing.assert_close(block(h, temb, None, use_lga=False), plain)


def test_block_init_and_norms():
    zero, torch_init = _block(), _block(block_init="torch")
    assert zero.modulation[-1].weight.abs().max() == 0 and zero.lga.output_layer.weight.abs().max() == 0
    assert torch_init.modulation[-1].weight.abs().max() > 0 and torch_init.lga.output_layer.weight.abs().max() > 0
    assert zero.norm.weight is None and zero.norm.eps == 1e-6
    affine = _block(norm_affine=True, adaln_outputs=6)
    assert affine.norm.weight.shape == (8,) and affine.norm_lga.bias.shape == (8,) and affine.norm.eps == 1e-5
    with pytest.raises(Exception, match="adaln_outputs: 6"):
        ModelConfig(lga_placement="first-call")


def _count_lga_calls(model) -> list[int]:
    calls = [0] * len(model.blocks)
    for i, block in enumerate(model.blocks):
        block.lga.register_forward_hook(lambda *_, i=i: calls.__setitem__(i, calls[i] + 1))
    return calls


def _tiny(**kw):
    """A 3-block model on 128 points with a CNN encoder, and a batch of two (clouds, timesteps, condition)."""
    from pdmcli.geometry.cameras import Camera, camera_from_r2n2
    from pdmcli.models.conditioning import Condition

    cfg = ModelConfig(preset="custom", dim=32, depth=3, num_groups=16, group_size=8, num_points=128, d_state=4,
                      encoder="cnn", encoder_channels=8, hfinet_fp_channels=[64, 32], hfinet_head_channels=[32, 16],
                      hfinet_dropout=0.0, drop_path=0.0, **kw)
    g = _gen(0)
    x = torch.randn(2, 128, 3, generator=g) * 0.3
    camera = Camera.stack([camera_from_r2n2(30.0 + 90 * i, 20.0, 1.0, image_size=32) for i in range(2)])
    cond = Condition(images=torch.rand(2, 3, 32, 32, generator=g), camera=camera)
    return build_model(cfg).eval(), (x, torch.tensor([10, 700]), cond)


def test_lga_first_call_runs_block_0_once_per_model_instance():
    """The reference's flag: LGA in block 0 of the first forward call of an instance, never again (also not
    after eval() / train()); a model built afresh (as a sampler loading a checkpoint) runs it once more."""
    model, (x, t, cond) = _tiny(adaln_outputs=6, lga_placement="first-call", block_init="torch")
    calls = _count_lga_calls(model)
    first = model(x, t, cond)
    assert calls == [1, 0, 0]
    model.train().eval()
    second = model(x, t, cond)
    assert calls == [1, 0, 0] and not torch.allclose(first, second)
    every, _ = _tiny(adaln_outputs=6, block_init="torch")
    every_calls = _count_lga_calls(every)
    every(x, t, cond)
    every(x, t, cond)
    assert every_calls == [2, 2, 2]
    again = build_model(model.cfg).eval()
    again.load_state_dict(model.state_dict())
    assert "lga_first_call_pending" not in str(list(model.state_dict()))
    torch.testing.assert_close(again(x, t, cond), first)


def test_shared_hfinet_norm_equals_per_level_norms_with_equal_weights():
    torch.manual_seed(0)
    shared = HFINet(8, 3, 3, fp_channels=[16, 8], head_channels=[8, 4], shared_norm=True).eval()
    per = HFINet(8, 3, 3, fp_channels=[16, 8], head_channels=[8, 4]).eval()
    state = {k: v for k, v in shared.state_dict().items() if not k.startswith("norms.")}
    per.load_state_dict({**state, **{f"norms.{i}.{n}": shared.norms[0].state_dict()[n] for i in range(3)
                                     for n in ("weight", "bias")}})
    levels = [torch.randn(2, 5, 8) for _ in range(3)]
    centers, points = torch.randn(2, 5, 3), torch.randn(2, 20, 3)
    torch.testing.assert_close(shared(levels, centers, points, points), per(levels, centers, points, points))
    assert len(shared.norms) == 1 and len(per.norms) == 3


def test_conv_bias_enters_the_factored_first_layer():
    """tau's first layer with a bias: the factored form (tokens first, then interpolation) equals the plain
    conv over the concatenation."""
    from pdmcli.ops import three_nn_interpolate

    torch.manual_seed(0)
    net = HFINet(64, 2, 3, fp_channels=[16, 8], head_channels=[8, 4], conv_bias=True)   # c 16 < M d 128
    assert net.propagation[0].bias is not None and net.head_local.bias is not None
    nn.init.normal_(net.propagation[0].bias)
    fused, centers, points = torch.randn(2, 5, 128), torch.randn(2, 5, 3), torch.randn(2, 20, 3)
    plain = net.propagation[0](torch.cat([three_nn_interpolate(points, centers, fused), points], -1).transpose(1, 2))
    torch.testing.assert_close(net._first_layer(fused, centers, points, points), plain, rtol=1e-5, atol=1e-5)


def test_pc2_rgb_normalisation():
    from pdmcli.models.conditioning import Condition, conditioning_image
    from pdmcli.models.encoders import ImageNetNormalize

    images = torch.rand(1, 3, 8, 8, generator=_gen(1))
    cond = Condition(images=images, camera=object())
    (pc2,) = conditioning_image(ModelConfig(rgb_norm="pc2", encoder="none"), cond, None)
    torch.testing.assert_close(pc2, images * 2 - 1)
    torch.testing.assert_close(conditioning_image(ModelConfig(encoder="none"), cond, None)[0],
                               ImageNetNormalize()(images))
    mean, std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])   # by hand
    torch.testing.assert_close(ImageNetNormalize()(images), (images - mean[:, None, None]) / std[:, None, None])


def test_weight_decay_by_name_decays_norms_a_log_and_d():
    from pdmcli.train.optim import split_decay_parameters

    model = nn.ModuleDict({"block": _block(norm_affine=True)})
    by_name = dict(zip(("decay", "keep"), (set(map(id, g)) for g in split_decay_parameters(model, "name"))))
    by_kind = dict(zip(("decay", "keep"), (set(map(id, g)) for g in split_decay_parameters(model, "kind"))))
    names = dict(model.named_parameters())
    for name, p in names.items():
        assert (id(p) in by_name["keep"]) == ("bias" in name), name       # only biases kept from decay
    for name in ("block.norm.weight", "block.ddsm.forward_branch.A_log", "block.ddsm.forward_branch.D"):
        assert id(names[name]) in by_name["decay"] and id(names[name]) in by_kind["keep"], name
    with pytest.raises(ValueError):
        split_decay_parameters(model, "everything")


def test_gt_drawn_with_replacement_repeats_about_12_percent():
    from pdmcli.data.records import choose_points

    cloud = np.random.default_rng(0).normal(size=(15000, 3))
    with_rep = choose_points(cloud, 4096, seed=3, replace=True)
    without = choose_points(cloud, 4096, seed=3)
    repeats = 1 - len(np.unique(with_rep, axis=0)) / 4096
    # expected share: 1 - M (1 - (1 - 1/M)^n) / n = 0.124 for M = 15000, n = 4096
    assert 0.10 < repeats < 0.15
    assert len(np.unique(without, axis=0)) == 4096
