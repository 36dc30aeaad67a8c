"""The PDM network: config, parameter counts, every switch's forward, LGA in every block on every call, time
and image conditioning, sequence reversal, overfitting one batch, gradient coverage, and the building blocks
(curves, K-Norm/K-Pool, HFINet's split head, distance transform, encoders) against naive twins."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import pytest
import torch
import torch.nn as nn

from pdmcli.errors import ConfigError
from pdmcli.geometry.cameras import Camera, camera_from_r2n2
from pdmcli.models.blocks import PDMBlock
from pdmcli.models.conditioning import Condition, distance_transform, point_inputs
from pdmcli.models.config import ModelConfig
from pdmcli.models.space_filling import curve_order, hilbert_code, morton_code, quantize
from pdmcli.models.ddsm import DDSM
from pdmcli.models.encoders import EfficientNetLiteEncoder, build_encoder
from pdmcli.models.hfinet import HFINet
from pdmcli.models.lga import k_norm_pool
from pdmcli.models.mamba import MambaMixer
from pdmcli.models.pdm import PDM, build_model, count_parameters

N_POINTS, IMG = 128, 32


def tiny(**overrides) -> ModelConfig:
    base = dict(preset="custom", dim=32, depth=3, num_groups=16, group_size=8, num_points=N_POINTS, lga_k=4,
                d_state=4, encoder="cnn", encoder_channels=8,
                # the decoder these tests were written for, deterministic in training (not the reference's)
                hfinet_fp_channels=[512, 256], hfinet_head_channels=[256, 128], hfinet_point_input="all",
                hfinet_dropout=0.0, drop_path=0.0)
    base.update(overrides)
    return ModelConfig(**base)


def batch(B=2, seed=0, images_seed=None):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, N_POINTS, 3, generator=g) * 0.3
    gi = torch.Generator().manual_seed(seed if images_seed is None else images_seed)
    images = torch.rand(B, 3, IMG, IMG, generator=gi)
    mask = (torch.rand(B, 1, IMG, IMG, generator=gi) > 0.5).float()
    camera = Camera.stack([camera_from_r2n2(30.0 + 90 * i, 20.0, 1.0, image_size=IMG) for i in range(B)])
    t = torch.tensor([10, 700, 300, 999][:B])
    cond = Condition(images=images, camera=camera, mask=mask, category=torch.arange(B) % 2)
    return x, t, cond


def activate(model: nn.Module, seed=0, scale=0.05):
    """Give the zero-initialised adaLN modulations and LGA output layers random values (a trained model's
    gates are non-zero)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for block in model.modules():
            if isinstance(block, PDMBlock):
                layers = [block.modulation[-1]] + ([block.lga.output_layer] if block.lga is not None else [])
                for layer in layers:
                    layer.weight.copy_(torch.randn(layer.weight.shape, generator=g) * scale)
                    layer.bias.copy_(torch.randn(layer.bias.shape, generator=g) * scale)
    return model


# ---------------------------------------------------------------------------------------------- config
def test_presets_fix_sizes_and_conflicts_are_refused():
    assert (ModelConfig().dim, ModelConfig().depth) == (384, 12)
    assert (ModelConfig(preset="S").dim, ModelConfig(preset="S").depth) == (192, 9)
    assert (ModelConfig(preset="L").dim, ModelConfig(preset="L").depth) == (768, 18)
    assert ModelConfig(preset="S", dim=192).dim == 192
    with pytest.raises(ConfigError, match="model.dim.*preset S"):
        ModelConfig(preset="S", dim=256)
    assert ModelConfig(preset="custom", dim=256, depth=4).dim == 256
    for bad in (dict(mixer="rnn"), dict(directions=3), dict(dim=0, preset="custom"), dict(hfinet_layers=[12]),
                dict(hfinet_layers=[3, 7]), dict(encoder="timm"), dict(num_categories=-1)):
        with pytest.raises(ConfigError):
            ModelConfig(**bad)


def test_hfinet_layers_scale_with_depth():
    assert ModelConfig().resolved_hfinet_layers() == [3, 7, 11]
    assert ModelConfig(preset="S").resolved_hfinet_layers() == [2, 5, 8]
    assert ModelConfig(preset="L").resolved_hfinet_layers() == [5, 11, 17]
    assert ModelConfig(hfinet_layers=[11, 0, 5]).resolved_hfinet_layers() == [0, 5, 11]


def _mamba_branch_params(dim, d_state=16, d_conv=4, expand=2):
    di, rank = expand * dim, math.ceil(dim / 16)
    return (dim * 2 * di + di * d_conv + di + di * (rank + 2 * d_state) + rank * di + di + di * d_state + di
            + di * dim)


@pytest.mark.parametrize("preset", ["S", "B", "L"])
def test_parameter_counts_of_presets(preset):
    cfg = ModelConfig(preset=preset, encoder_weights="random")      # the reference ViT, untrained
    with torch.device("meta"):
        model = build_model(cfg)
    d = cfg.dim
    lga = 2 * d * d + d + d * d + d
    block = 2 * _mamba_branch_params(d) + lga + d * 3 * d + 3 * d
    assert sum(p.numel() for p in model.blocks[0].parameters()) == block
    total = count_parameters(model)
    without = count_parameters(model, include_encoder=False)
    assert total - without == sum(p.numel() for p in model.encoder.parameters()) > 0
    assert without > cfg.depth * block


def test_parameter_counts_grow_with_preset():
    counts = []
    for preset in "SBL":
        with torch.device("meta"):
            counts.append(count_parameters(build_model(ModelConfig(preset=preset, encoder_weights="random"))))
    assert counts[0] < counts[1] < counts[2]


# ---------------------------------------------------------------------------------------------- forward
VARIANTS = {
    "default": {}, "no_lga": dict(lga=False), "no_hfinet": dict(hfinet=False), "attention": dict(mixer="attention"),
    "one_ssm": dict(directions=1), "channel_input": dict(reverse="channel-input"),
    "reference_flip": dict(reverse="reference"), "hilbert": dict(token_order="hilbert"),
    "zorder": dict(token_order="zorder"), "no_encoder": dict(encoder="none"),
    "mask_dt": dict(use_mask=True, use_distance_transform=True), "categories": dict(num_categories=2),
    "prior": dict(conditioning="none"), "prior_categories": dict(conditioning="none", num_categories=2),
    "sequential_scan": dict(scan_impl="sequential"), "hfinet_layers": dict(hfinet_layers=[0, 2]),
    "cnn_narrow": dict(cnn_width=4),
    "image_embedding": dict(image_embedding=True, image_embedding_width=4, use_mask=True),
    "group_norm": dict(point_norm="group"),
    # configs/reference.yaml's switches (lga_placement "every" here, so that every block runs its LGA)
    "reference_block": dict(reverse="reference", ddsm_residual=False, adaln_outputs=6, block_init="torch",
                            norm_affine=True, lga_form="reference", hfinet_norm="shared", point_conv_bias=True,
                            feature_sampling="zbuffer", rgb_norm="pc2"),
    "reference_first_call": dict(adaln_outputs=6, lga_placement="first-call"),
}


@pytest.mark.parametrize("name", list(VARIANTS))
def test_forward_shape_dtype_every_switch(name):
    torch.manual_seed(0)
    model = activate(build_model(tiny(**VARIANTS[name]))).eval()
    x, t, cond = batch()
    eps = model(x, t, cond)
    assert eps.shape == (2, N_POINTS, 3) and eps.dtype == torch.float32
    assert torch.isfinite(eps).all()


def test_cnn_width_sets_the_small_cnn_widths():
    enc = build_model(tiny(cnn_width=4)).encoder
    convs = [m for m in enc.net if isinstance(m, nn.Conv2d)]
    assert [c.out_channels for c in convs] == [4, 4, 8, 16, 8]      # w, w, 2w, 4w, then encoder_channels
    with pytest.raises(ConfigError, match="cnn_width"):
        tiny(cnn_width=0)


def test_efficientnet_encoder_forward_and_frozen():
    pytest.importorskip("efficientnet_lite_pytorch")
    torch.manual_seed(0)
    model = build_model(tiny(encoder="efficientnet")).train()
    assert model.encoder.frozen and not model.encoder.training
    assert all(not p.requires_grad for p in model.encoder.parameters())
    x, t, cond = batch()
    features = model.encode_image(cond.images)
    assert features.shape == (2, 472, IMG, IMG) and not features.requires_grad
    eps = model(x, t, cond._replace(features=features))
    assert eps.shape == (2, N_POINTS, 3)


def test_frozen_encoder_not_run_when_features_given(monkeypatch):
    pytest.importorskip("efficientnet_lite_pytorch")
    model = build_model(tiny(encoder="efficientnet")).eval()
    x, t, cond = batch()
    features = model.encode_image(cond.images)
    expected = model(x, t, cond._replace(features=features))
    monkeypatch.setattr(type(model.encoder), "forward", lambda self, images: pytest.fail("encoder ran"))
    torch.testing.assert_close(model(x, t, cond._replace(features=features)), expected)


def test_timm_encoder_loads_local_weights(tmp_path):
    timm = pytest.importorskip("timm")
    net = timm.create_model("vit_tiny_patch16_224", pretrained=False, num_classes=0)
    path = tmp_path / "vit.pth"
    torch.save(net.state_dict(), path)
    enc = build_encoder(tiny(encoder="timm", encoder_name="vit_tiny_patch16_224", encoder_weights=str(path)))
    out = enc(torch.rand(1, 3, IMG, IMG))
    assert out.shape == (1, net.num_features, IMG, IMG) and enc.frozen


def test_timm_missing_is_a_config_error():
    try:
        import timm  # noqa: F401
        pytest.skip("timm is installed")
    except ImportError:
        pass
    with pytest.raises(ConfigError, match="timm"):
        build_encoder(tiny(encoder="timm", encoder_weights="/nonexistent.pth"))


# ---------------------------------------------------------------------------------------------- behaviour
def test_lga_used_in_every_block_on_every_call():
    """The reference ran LGA in the first block of the first call only: here, after a first forward pass,
    changing any block's LGA weights must change the output of the next pass."""
    torch.manual_seed(0)
    model = activate(build_model(tiny(depth=3))).eval()
    x, t, cond = batch()
    with torch.no_grad():
        first = model(x, t, cond)
        torch.testing.assert_close(model(x, t, cond), first, rtol=0, atol=0)
        for k, block in enumerate(model.blocks):
            saved = [p.clone() for p in block.lga.parameters()]
            for p in block.lga.parameters():
                p.add_(torch.randn_like(p) * 0.1)
            assert (model(x, t, cond) - first).abs().max() > 1e-4, f"block {k}'s LGA is not used"
            for p, s in zip(block.lga.parameters(), saved):
                p.copy_(s)
        torch.testing.assert_close(model(x, t, cond), first, rtol=0, atol=0)


def test_fresh_block_is_identity_and_time_changes_output():
    torch.manual_seed(0)
    cfg = tiny()
    block = PDMBlock(cfg)
    h = torch.randn(2, 16, cfg.dim)
    idx = torch.randint(0, 16, (2, 16, 4))
    temb = torch.randn(2, cfg.dim)
    torch.testing.assert_close(block(h, temb, idx), h, rtol=0, atol=0)
    model = activate(build_model(cfg)).eval()
    x, _, cond = batch()
    with torch.no_grad():
        a = model(x, torch.tensor([10, 10]), cond)
        b = model(x, torch.tensor([900, 900]), cond)
    assert (a - b).abs().max() > 1e-4


def test_prior_ignores_images():
    torch.manual_seed(0)
    model = activate(build_model(tiny(conditioning="none"))).eval()
    x, t, cond = batch(images_seed=1)
    _, _, other = batch(images_seed=2)
    other = other._replace(camera=Camera.stack([camera_from_r2n2(200.0, 5.0, 1.3, image_size=IMG)] * 2))
    with torch.no_grad():
        ref = model(x, t, None)
        torch.testing.assert_close(model(x, t, cond), ref, rtol=0, atol=0)
        torch.testing.assert_close(model(x, t, other), ref, rtol=0, atol=0)
    assert sum(p.numel() for p in model.encoder.parameters()) == 0


def test_prior_category_embedding_is_learned_and_used():
    torch.manual_seed(0)
    model = activate(build_model(tiny(conditioning="none", num_categories=3))).eval()
    assert isinstance(model.category_embed, nn.Embedding) and model.category_embed.weight.requires_grad
    x, t, _ = batch()
    with torch.no_grad():
        a = model(x, t, Condition(category=torch.tensor([0, 0])))
        a2 = model(x, t, Condition(category=torch.tensor([0, 0])))
        b = model(x, t, Condition(category=torch.tensor([2, 2])))
    torch.testing.assert_close(a, a2, rtol=0, atol=0)     # no fresh random embedding per call
    assert (a - b).abs().max() > 1e-5


def test_image_conditioned_model_depends_on_image():
    torch.manual_seed(0)
    model = activate(build_model(tiny())).eval()
    x, t, cond = batch(images_seed=1)
    _, _, other = batch(images_seed=2)
    with torch.no_grad():
        assert (model(x, t, cond) - model(x, t, cond._replace(images=other.images))).abs().max() > 1e-5


def test_eval_mode_is_deterministic():
    torch.manual_seed(0)
    model = activate(build_model(tiny(token_order="hilbert"))).eval()
    x, t, cond = batch()
    with torch.no_grad():
        torch.testing.assert_close(model(x, t, cond), model(x, t, cond), rtol=0, atol=0)


@pytest.mark.parametrize("mixer", ["mamba"])
def test_reverse_sequence_really_reverses(mixer):
    """Both branches are causal scans: the forward branch's output at position 0 sees token 0 only; with
    reverse='sequence' the backward branch's output at 0 depends on the last token, with 'channel-input' not."""
    torch.manual_seed(0)
    h = torch.randn(1, 12, 16)
    h2 = h.clone()
    h2[:, -1] += 1.0
    for reverse, depends in (("sequence", True), ("channel-input", False)):
        ddsm = DDSM(16, directions=2, reverse=reverse, mixer=mixer, d_state=4)
        with torch.no_grad():
            fwd = ddsm.forward_branch(h)[:, 0] - ddsm.forward_branch(h2)[:, 0]
            bwd = ddsm.backward_output(h)[:, 0] - ddsm.backward_output(h2)[:, 0]
        assert fwd.abs().max() == 0
        assert (bwd.abs().max() > 1e-6) == depends, reverse


def test_mamba_mixer_is_causal():
    torch.manual_seed(0)
    mixer = MambaMixer(16, d_state=4)
    h = torch.randn(2, 10, 16)
    h2 = h.clone()
    h2[:, 6:] = torch.randn(2, 4, 16)
    with torch.no_grad():
        torch.testing.assert_close(mixer(h)[:, :6], mixer(h2)[:, :6], rtol=0, atol=1e-6)
        assert (mixer(h)[:, 6:] - mixer(h2)[:, 6:]).abs().max() > 1e-4


@pytest.mark.slow  # quick lane: pytest -m "not slow"
def test_overfits_one_batch():
    torch.manual_seed(0)
    model = build_model(tiny(dim=32, depth=2)).train()
    x, t, cond = batch()
    target = torch.randn(x.shape, generator=torch.Generator().manual_seed(1))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(100):
        loss = (model(x, t, cond) - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert min(losses[-10:]) < losses[0] / 10, (losses[0], losses[-10:])


@pytest.mark.parametrize("name", ["default", "no_hfinet", "attention", "prior_categories", "image_embedding", "group_norm", "reference_block"])
def test_gradient_reaches_every_trainable_parameter(name):
    torch.manual_seed(0)
    model = activate(build_model(tiny(**VARIANTS[name]))).train()
    x, t, cond = batch()
    model(x, t, cond).square().mean().backward()
    missing = [n for n, p in model.named_parameters()
               if p.requires_grad and (p.grad is None or p.grad.abs().max() == 0)]
    assert not missing


# ---------------------------------------------------------------------------------------------- parts
def test_k_norm_pool_matches_paper_equations():
    g = torch.Generator().manual_seed(0)
    F_ = torch.randn(2, 6, 5, generator=g, dtype=torch.float64)
    idx = torch.randint(0, 6, (2, 6, 3), generator=g)
    eps = 1e-5
    out = k_norm_pool(F_, idx, eps)
    for b, i in itertools.product(range(2), range(6)):
        nb = torch.stack([F_[b, j] for j in idx[b, i].tolist()])                   # (n, d)
        mu = nb.mean(0)
        sigma = torch.sqrt(((nb - mu) ** 2).mean(0))
        G = torch.cat([(nb - mu) / (sigma + eps), F_[b, i].expand(3, 5)], dim=1)   # (n, 2d)
        torch.testing.assert_close(out[b, i], G.max(0).values + G.mean(0), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("first_width", [12, 20])
def test_hfinet_split_head_equals_conv_over_concatenation(first_width):
    """The factored layers (tau's first layer on the tokens before the interpolation, the head's global half
    once per cloud) against the paper's form: interpolate, concatenate, convolve."""
    torch.manual_seed(0)
    # first_width 12 < M d = 16: tau's first layer runs on the tokens; 20 >= 16: in the plain order
    net = HFINet(8, 2, 5, fp_channels=(first_width, 10), head_channels=(6, 4)).eval()
    levels = [torch.randn(2, 7, 8) for _ in range(2)]
    centers, points, inputs = torch.randn(2, 7, 3), torch.randn(2, 20, 3), torch.randn(2, 20, 5)
    out = net(levels, centers, points, inputs)
    fused = torch.cat([n(h) for n, h in zip(net.norms, levels)], -1)
    from pdmcli.ops import three_nn_interpolate
    parts = [three_nn_interpolate(points, centers, fused), inputs]
    local = net.propagation(torch.cat(parts, -1).transpose(1, 2))
    glob = torch.cat([fused.amax(1), fused.mean(1)], -1)[:, :, None].expand(-1, -1, 20)
    conv = nn.Conv1d(10 + 32, 6, 1, bias=False)
    with torch.no_grad():
        conv.weight.copy_(torch.cat([net.head_local.weight, net.head_global.weight[:, :, None]], dim=1))
    expected = net.head(conv(torch.cat([local, glob], 1))).transpose(1, 2)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_patch_encoder_split_layer_equals_conv_over_concatenation(mode):
    """MiniPointNet's second MLP applies its first layer as W_p pooled + W_x x: the same output and gradients
    as Point-BERT's form (max-pool, broadcast to the k points, concatenate, one 1x1 conv)."""
    from pdmcli.models.tokenizer import MiniPointNet

    torch.manual_seed(0)
    net = getattr(MiniPointNet(5, 6, (4, 7, 9)), mode)()
    patches = torch.randn(2, 3, 8, 5, requires_grad=True)
    out = net(patches)
    (grad,) = torch.autograd.grad(out.square().sum(), patches)

    x = net.first(patches.reshape(6, 8, 5).transpose(1, 2))                 # (BS, c2, k)
    pooled = x.amax(dim=2, keepdim=True).expand(-1, -1, 8)
    expected = net.second(torch.cat([pooled, x], dim=1)).amax(dim=2).reshape(2, 3, 6)
    (expected_grad,) = torch.autograd.grad(expected.square().sum(), patches)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grad, expected_grad, rtol=1e-4, atol=1e-6)


def test_hilbert_curve_steps_to_face_neighbours():
    bits = 3
    cells = torch.tensor(list(itertools.product(range(1 << bits), repeat=3)))
    code = hilbert_code(cells, bits)
    assert sorted(code.tolist()) == list(range(1 << (3 * bits)))
    ordered = cells[torch.argsort(code)]
    assert ((ordered[1:] - ordered[:-1]).abs().sum(-1) == 1).all()


def test_morton_code_matches_bit_loop():
    cells = torch.randint(0, 1 << 5, (50, 3), generator=torch.Generator().manual_seed(0))
    code = morton_code(cells, 5)
    for c, (x, y, z) in zip(code.tolist(), cells.tolist()):
        expected = 0
        for b in range(5):
            expected |= ((x >> b) & 1) << (3 * b + 2) | ((y >> b) & 1) << (3 * b + 1) | ((z >> b) & 1) << (3 * b)
        assert c == expected


def test_curve_order_is_a_sorting_permutation():
    pts = torch.rand(2, 40, 3, generator=torch.Generator().manual_seed(0))
    order = curve_order(pts, "hilbert", bits=4)
    codes = hilbert_code(quantize(pts, 4), 4)
    assert (torch.sort(order, 1).values == torch.arange(40)).all()
    assert (codes.gather(1, order).diff(dim=1) >= 0).all()


def test_token_orders_are_permutations_of_the_fps_centres():
    torch.manual_seed(0)
    x, _, _ = batch()
    centres = {}
    for order in ("fps", "hilbert", "zorder"):
        tok = build_model(tiny(token_order=order, conditioning="none")).tokenizer
        centres[order] = tok(x, None).centers
    key = lambda c: sorted(map(tuple, c.tolist()))  # noqa: E731
    for order in ("hilbert", "zorder"):
        assert all(key(centres[order][b]) == key(centres["fps"][b]) for b in range(2))
        assert not torch.equal(centres[order], centres["fps"])


def test_distance_transform_matches_scipy():
    ndimage = pytest.importorskip("scipy.ndimage")
    fg = torch.rand(3, 17, 23, generator=torch.Generator().manual_seed(0)) > 0.97
    fg[2] = False
    fg[2, 5, 7] = True
    ours = distance_transform(fg)
    for b in range(3):
        expected = ndimage.distance_transform_edt(~fg[b].numpy())
        torch.testing.assert_close(ours[b].double(), torch.from_numpy(expected), rtol=1e-5, atol=1e-5)


def test_hidden_points_get_zero_image_channels():
    cfg = tiny()
    x, _, cond = batch(B=1)
    x = x.clone()
    x[0, 0] = torch.tensor([100.0, 0.0, 0.0])      # far outside the image
    image = torch.ones(1, 4, IMG, IMG)
    out = point_inputs(cfg, x, image, cond.camera)
    assert out.shape == (1, N_POINTS, 7)
    torch.testing.assert_close(out[..., :3], x)
    assert (out[0, 0, 3:] == 0).all() and (out[0, :, 3:].sum(-1) > 0).any()


def test_efficientnet_taps():
    pytest.importorskip("efficientnet_lite_pytorch")
    enc = EfficientNetLiteEncoder()
    assert enc.out_channels == 40 + 112 + 320


def test_sampling_computes_the_distance_transform_once(monkeypatch):
    # The mask's distance transform is image-only: one computation per image, not one per denoising step,
    # and the cloud is the same as when every step recomputes it.
    import pdmcli.models.conditioning as conditioning
    from pdmcli.diffusion.sampling import sample
    from pdmcli.diffusion.schedulers import DDIMScheduler

    torch.manual_seed(0)
    model = activate(build_model(tiny(use_mask=True, use_distance_transform=True))).eval()
    x, _, cond = batch()
    calls = []
    real = conditioning.distance_transform
    monkeypatch.setattr(conditioning, "distance_transform", lambda fg: calls.append(1) or real(fg))
    sched = DDIMScheduler()
    sched.set_timesteps(4)
    once = sample(model, sched, cond, N_POINTS, x_T=x).points
    assert len(calls) == 1
    with torch.no_grad():
        xt = x.clone()
        for t in sched.timesteps:
            xt = sched.step(model(xt, torch.full((2,), int(t)), cond), int(t), xt)
    assert len(calls) == 1 + 4
    torch.testing.assert_close(once, xt)


def test_image_embedding_makes_the_output_depend_on_the_silhouette():
    torch.manual_seed(0)
    model = activate(build_model(tiny(image_embedding=True, image_embedding_width=4, use_mask=True))).eval()
    x, t, cond = batch()
    with torch.no_grad():
        base = model(x, t, cond)
        emb = model.image_embed(cond.images, cond.mask)
        assert emb.shape == (2, 32)
        other = model.image_embed(cond.images, 1 - cond.mask)
        assert (emb - other).abs().max() > 1e-6
        # Silencing the embedding (a zero code) changes the predicted noise: it is used.
        model.image_embed.out.weight.zero_()
        model.image_embed.out.bias.zero_()
        plain = model(x, t, cond)
    assert (base - plain).abs().max() > 1e-6
    with pytest.raises(ValueError, match="mask"):
        model.image_embed(cond.images, None)


def test_group_norm_makes_each_cloud_independent_of_its_batch_mates():
    """With point_norm: group a cloud's predicted noise is the same alone or in a batch, in training mode too
    (BatchNorm's batch statistics couple the clouds of a batch; GroupNorm's per-cloud ones do not)."""
    torch.manual_seed(0)
    x, t, cond = batch()
    for kind, coupled in (("group", False), ("batch", True)):
        model = activate(build_model(tiny(point_norm=kind, encoder="none"))).train()   # the CNN has BN too
        both = model(x, t, cond)
        alone = model(x[:1], t[:1], Condition(images=cond.images[:1], camera=cond.camera[0:1], mask=cond.mask[:1],
                                              category=cond.category[:1]))
        assert torch.allclose(both[:1], alone, atol=1e-5) != coupled, kind


# ----------------------------------------------------------------------------------------------- drop path, dropout
def test_drop_path_rates_and_statistics():
    from pdmcli.models.blocks import DropPath, drop_path_rate

    assert [round(drop_path_rate(0.2, i, 12), 6) for i in (0, 11)] == [0.0, 0.2]
    assert drop_path_rate(0.2, 5, 11) == pytest.approx(0.1)
    dp = DropPath(0.25).train()
    x = torch.ones(4000, 3, 2)
    torch.manual_seed(0)
    y = dp(x)
    kept = (y[:, 0, 0] != 0).float()
    assert torch.isclose(y, torch.tensor(0.0)).logical_or(torch.isclose(y, torch.tensor(1 / 0.75))).all()
    assert (y == y[:, :1, :1]).all()                                        # one decision per sample
    assert abs(kept.mean().item() - 0.75) < 0.03 and abs(y.mean().item() - 1.0) < 0.05
    assert torch.equal(dp.eval()(x), x) and torch.equal(DropPath(0.0).train()(x), x)
    with pytest.raises(ValueError):
        DropPath(1.0)


def test_drop_path_and_dropout_act_in_training_only_and_keep_parameter_names():
    """The switches add no parameters (old checkpoints load), change nothing in eval mode, and do change the
    training forward."""
    base = dict(preset="custom", dim=32, depth=3, num_groups=16, group_size=8, num_points=128, lga_k=4,
                d_state=4, encoder="none", conditioning="none", hfinet_fp_channels=[32, 32],
                hfinet_head_channels=[32, 16])
    torch.manual_seed(0)
    plain = build_model(ModelConfig(**base))
    torch.manual_seed(0)
    noisy = build_model(ModelConfig(**base, drop_path=0.5, hfinet_dropout=0.5))
    assert list(plain.state_dict()) == list(noisy.state_dict())
    noisy.load_state_dict(plain.state_dict())
    # the adaLN gates start at zero (a fresh block is the identity): give them weight so drop path shows
    with torch.no_grad():
        for m in (plain, noisy):
            for block in m.blocks:
                block.modulation[-1].bias.fill_(0.5)
    x, t = torch.randn(2, 128, 3), torch.tensor([10, 500])
    plain.eval(), noisy.eval()
    assert torch.allclose(plain(x, t), noisy(x, t), atol=1e-6)
    plain.train(), noisy.train()
    torch.manual_seed(1)
    a = plain(x, t)
    torch.manual_seed(1)
    b = noisy(x, t)
    assert not torch.allclose(a, b, atol=1e-3)
    with pytest.raises(ConfigError):
        ModelConfig(**base, drop_path=1.0)
    with pytest.raises(ConfigError):
        ModelConfig(**base, hfinet_dropout=-0.1)


def test_a_saved_architecture_must_name_every_switch():
    """A checkpoint's saved ``model:`` mapping builds its ModelConfig exactly; one that lacks a switch (written
    by an older pdm: today's default need not be the network it trained) or has an unknown key is one
    ConfigError naming the keys."""
    import dataclasses

    from pdmcli.checkpoint import saved_arch

    cfg = ModelConfig(preset="custom", dim=32, depth=2, hfinet_point_input="xyz", drop_path=0.1)
    saved = dataclasses.asdict(cfg)
    assert saved_arch(saved) == cfg
    older = {k: v for k, v in saved.items() if k not in ("hfinet_dropout", "drop_path")}
    with pytest.raises(ConfigError, match=r"lacks model\.drop_path, model\.hfinet_dropout: it was written by an "
                                          r"older pdm$"):
        saved_arch(older)
    with pytest.raises(ConfigError, match=r"'model\.dims' is unknown"):
        saved_arch({**saved, "dims": 3})
