"""``encoder: vit`` (the reference's frozen ViT read from MSN / timm checkpoints) and the training feature cache.

The ViT is checked against a naive twin written here from the state dict (explicit LayerNorm, softmax
attention, erf GELU, patch dot products), the position-embedding resampling against a hand-built bicubic
(antialiased, PIL-style) interpolation matrix, and the cache against the uncached computation, bit for bit.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from pdmcli.errors import CheckpointError, ConfigError, UserError
from pdmcli.geometry.cameras import camera_from_r2n2
from pdmcli.models.config import ModelConfig
from pdmcli.models.encoders import SmallCNNEncoder, ViTEncoder, build_encoder
from pdmcli.models.vit import ViT, ViTSpec, build_vit, resample_pos_embed
from pdmcli.train.feature_cache import (KEY_FIELD, FeatureCache, build_feature_cache, encode_batch_images, image_keys,
                                        keyed_collate)

SPEC = ViTSpec(embed_dim=32, depth=2, num_heads=2, patch_size=8, grid=(4, 4))
IMG = 32
MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def random_vit(spec: ViTSpec = SPEC, seed: int = 0, scale: float = 0.2) -> ViT:
    """A ViT whose every parameter (LayerNorm gains included) is random, so each one shows in the output.
    ``scale`` 0.2: large attention logits (the attention scale shows); 0.02 (ViT's init): a residual stream of
    small variance (LayerNorm's eps shows)."""
    torch.manual_seed(seed)
    net = ViT(spec)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in net.named_parameters():
            base = 1.0 if name.endswith("weight") and "norm" in name else 0.0
            p.copy_(base + scale * torch.randn(p.shape, generator=g))
    return net.eval()


def images(B: int = 3, H: int = IMG, W: int = IMG, seed: int = 1) -> torch.Tensor:
    return torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(seed))


def save_msn(path, state: dict[str, torch.Tensor]) -> None:
    """MSN's release layout: the EMA target network under ``target_encoder`` with DDP's ``module.`` prefix and
    its projection head ``fc.``, next to the online encoder, prototypes and training counters."""
    target = {f"module.{k}": v for k, v in state.items()}
    target["module.fc.0.weight"] = torch.randn(64, state["norm.weight"].shape[0])
    target["module.fc.0.bias"] = torch.randn(64)
    target["module.fc.1.running_mean"] = torch.zeros(64)
    torch.save({"encoder": {k: v.clone() for k, v in target.items()}, "target_encoder": target,
                "prototypes": torch.randn(10, 64), "epoch": 800, "lr": 0.001}, path)


# ------------------------------------------------------------------------------------------- naive twin
def _layer_norm(x, w, b, eps=1e-6):
    mu = x.mean(-1, keepdim=True)
    var = ((x - mu) ** 2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + eps) * w + b


def aa_bicubic_matrix(n_in: int, n_out: int) -> torch.Tensor:
    """(n_out, n_in) weights of antialiased bicubic resizing (PIL's kernel, a = -0.5, renormalised taps)."""
    def cubic(t, a=-0.5):
        t = abs(t)
        if t < 1:
            return ((a + 2) * t - (a + 3)) * t * t + 1
        return (((t - 5) * t + 8) * t - 4) * a if t < 2 else 0.0

    scale = n_in / n_out
    support, inv = 2.0 * max(scale, 1.0), 1.0 / max(scale, 1.0)
    m = torch.zeros(n_out, n_in, dtype=torch.float64)
    for i in range(n_out):
        centre = scale * (i + 0.5)
        lo, hi = max(int(centre - support + 0.5), 0), min(int(centre + support + 0.5), n_in)
        w = [cubic((j - centre + 0.5) * inv) for j in range(lo, hi)]
        for j, wj in zip(range(lo, hi), w):
            m[i, j] = wj / sum(w)
    return m


def naive_pos(pos: torch.Tensor, old: tuple[int, int], new: tuple[int, int]) -> torch.Tensor:
    """pos (1, 1 + h*w, C) -> (1, 1 + H*W, C) through the hand-built matrices (the class token kept)."""
    C = pos.shape[-1]
    grid = pos[0, 1:].double().reshape(old[0], old[1], C)
    out = torch.einsum("oh,hwc,pw->opc", aa_bicubic_matrix(old[0], new[0]), grid, aa_bicubic_matrix(old[1], new[1]))
    return torch.cat([pos[:, :1].double(), out.reshape(1, -1, C)], dim=1)


def naive_features(state: dict[str, torch.Tensor], x: torch.Tensor, spec: ViTSpec) -> torch.Tensor:
    """The reference feature pipeline from a timm-named state dict, in float64: images (B, 3, H, W) in [0, 1]
    -> ImageNet-normalised -> ViT tokens after the final norm -> cls dropped -> (B, C, h, w) -> bilinear to
    (H, W)."""
    s = {k: v.double() for k, v in state.items()}
    x = x.double()
    mean, std = (torch.tensor(v, dtype=torch.float64)[:, None, None] for v in (MEAN, STD))
    x = (x - mean) / std
    B, _, H, W = x.shape
    p, C, heads = spec.patch_size, spec.embed_dim, spec.num_heads
    h, w = H // p, W // p
    patches = x.reshape(B, 3, h, p, w, p).permute(0, 2, 4, 1, 3, 5).reshape(B, h * w, 3 * p * p)
    tok = patches @ s["patch_embed.proj.weight"].reshape(C, -1).T + s["patch_embed.proj.bias"]
    pos = s["pos_embed"] if (h, w) == spec.grid else naive_pos(s["pos_embed"], spec.grid, (h, w))
    tok = torch.cat([s["cls_token"].expand(B, 1, C), tok], 1) + pos
    for i in range(spec.depth):
        b = f"blocks.{i}."
        y = _layer_norm(tok, s[b + "norm1.weight"], s[b + "norm1.bias"])
        q, k, v = (y @ s[b + "attn.qkv.weight"].T + s[b + "attn.qkv.bias"]).chunk(3, dim=-1)
        split = lambda t: t.reshape(B, -1, heads, C // heads).transpose(1, 2)   # noqa: E731
        att = torch.softmax(split(q) @ split(k).transpose(-1, -2) / math.sqrt(C // heads), dim=-1)
        y = (att @ split(v)).transpose(1, 2).reshape(B, -1, C)
        tok = tok + y @ s[b + "attn.proj.weight"].T + s[b + "attn.proj.bias"]
        y = _layer_norm(tok, s[b + "norm2.weight"], s[b + "norm2.bias"])
        y = y @ s[b + "mlp.fc1.weight"].T + s[b + "mlp.fc1.bias"]
        y = 0.5 * y * (1 + torch.erf(y / math.sqrt(2)))
        tok = tok + y @ s[b + "mlp.fc2.weight"].T + s[b + "mlp.fc2.bias"]
    tok = _layer_norm(tok, s["norm.weight"], s["norm.bias"])
    fmap = tok[:, 1:].transpose(1, 2).reshape(B, C, h, w)
    return F.interpolate(fmap, size=(H, W), mode="bilinear", align_corners=False)


@pytest.fixture(scope="module")
def net() -> ViT:
    return random_vit()


@pytest.fixture(scope="module")
def msn_file(tmp_path_factory, net):
    path = tmp_path_factory.mktemp("vit") / "vits16_800ep.pth.tar"
    save_msn(path, net.state_dict())
    return path


# ------------------------------------------------------------------------------------------- loading
@pytest.mark.parametrize("scale", [0.2, 0.02])
def test_msn_checkpoint_loads_and_gives_the_source_models_features(tmp_path, scale):
    net = random_vit(scale=scale)
    save_msn(tmp_path / "msn.pth.tar", net.state_dict())
    enc = ViTEncoder(str(tmp_path / "msn.pth.tar"), spec=SPEC, backend="ours")
    x = images()
    with torch.no_grad():
        got = enc(x)
    assert got.shape == (3, 32, IMG, IMG) and enc.out_channels == 32
    want = naive_features(net.state_dict(), x, SPEC)
    assert torch.allclose(got.double(), want, atol=1e-5), (got.double() - want).abs().max()
    for k, v in net.state_dict().items():                # the target encoder's weights, not the online copy's
        assert torch.equal(enc.backbone.state_dict()[k], v), k


def test_timm_layout_files_load_the_same(tmp_path, msn_file, net):
    from safetensors.torch import save_file

    state = {**net.state_dict(), "head.weight": torch.randn(10, 32), "head.bias": torch.randn(10)}
    torch.save(state, tmp_path / "vit.pth")
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / "vit.safetensors"))
    x = images(seed=5)
    with torch.no_grad():
        ref = ViTEncoder(str(msn_file), spec=SPEC, backend="ours")(x)
        for name in ("vit.pth", "vit.safetensors"):
            assert torch.equal(ViTEncoder(str(tmp_path / name), spec=SPEC, backend="ours")(x), ref), name


def test_config_builds_the_named_size_and_names_the_size_a_file_holds(tmp_path):
    tiny = random_vit(ViTSpec.named("tiny"), seed=3)
    path = tmp_path / "vitt16.pth"
    save_msn(path, tiny.state_dict())
    cfg = ModelConfig(encoder="vit", encoder_size="tiny", encoder_weights=str(path))
    enc = build_encoder(cfg)
    assert isinstance(enc, ViTEncoder) and enc.out_channels == 192 and enc.spec.num_heads == 3
    x = images(B=2, seed=2)
    with torch.no_grad():
        # float32 through 12 blocks against the float64 twin: features up to ~4, errors up to ~2e-5 (the
        # BLAS kernel, so the CPU, decides the last bits)
        assert torch.allclose(enc(x).double(), naive_features(tiny.state_dict(), x, ViTSpec.named("tiny")), atol=1e-4)
    with pytest.raises(CheckpointError, match="set model.encoder_size: tiny") as err:
        build_encoder(ModelConfig(encoder="vit", encoder_size="small", encoder_weights=str(path)))
    assert "\n" not in str(err.value) and str(path) in str(err.value)
    with pytest.raises(ConfigError, match="encoder_weights"):
        build_encoder(ModelConfig(encoder="vit"))          # the config is valid; building needs the file
    with pytest.raises(ConfigError, match="encoder_size"):
        ModelConfig(encoder="vit", encoder_size="huge", encoder_weights=str(path))
    assert ModelConfig().encoder_name == "vit_small_patch16_224"   # timm's name (no "_msn" model exists)


def test_pos_embed_resampling_against_a_hand_built_bicubic():
    g = torch.Generator().manual_seed(0)
    pos = torch.randn(1, 1 + 3 * 4, 5, generator=g)
    for new in ((5, 6), (2, 2), (3, 7)):               # up, down, mixed
        got = resample_pos_embed(pos, new, old_grid=(3, 4))
        assert got.shape == (1, 1 + new[0] * new[1], 5)
        assert torch.allclose(got.double(), naive_pos(pos, (3, 4), new), atol=1e-6), new
        assert torch.equal(got[:, 0], pos[:, 0])      # the class token untouched
    assert resample_pos_embed(pos, (3, 4), old_grid=(3, 4)) is pos
    square = torch.randn(1, 1 + 16, 5, generator=g)
    assert torch.allclose(resample_pos_embed(square, (6, 6)).double(), naive_pos(square, (4, 4), (6, 6)), atol=1e-6)


def test_images_of_another_grid_use_the_resampled_pos_embed(msn_file, net):
    enc = ViTEncoder(str(msn_file), spec=SPEC, backend="ours")
    x = images(B=2, H=48, W=40, seed=4)                # a 6 x 5 grid against the file's 4 x 4
    with torch.no_grad():
        got = enc(x)
    assert got.shape == (2, 32, 48, 40)
    assert torch.allclose(got.double(), naive_features(net.state_dict(), x, SPEC), atol=1e-5)


def _one_line(err: pytest.ExceptionInfo, path) -> None:
    assert isinstance(err.value, UserError)
    assert "\n" not in str(err.value) and str(path) in str(err.value), str(err.value)


def test_bad_weight_files_are_one_line_errors(tmp_path, msn_file, net):
    data = msn_file.read_bytes()
    cut = tmp_path / "truncated.pth.tar"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated") as err:
        ViTEncoder(str(cut), spec=SPEC)
    _one_line(err, cut)

    wrong = tmp_path / "resnet.pth"
    torch.save({"conv1.weight": torch.randn(4, 3, 3, 3), "fc.weight": torch.randn(2, 4)}, wrong)
    with pytest.raises(CheckpointError, match="not a ViT checkpoint") as err:
        ViTEncoder(str(wrong), spec=SPEC)
    _one_line(err, wrong)

    state = dict(net.state_dict())
    del state["blocks.1.mlp.fc2.weight"]
    partial = tmp_path / "partial.pth"
    torch.save(state, partial)
    with pytest.raises(CheckpointError, match="lacks 1 weights") as err:
        ViTEncoder(str(partial), spec=SPEC)
    _one_line(err, partial)

    extra = tmp_path / "extra.pth"
    torch.save({**net.state_dict(), "blocks.0.attn.rel_pos": torch.zeros(3)}, extra)
    with pytest.raises(CheckpointError, match="unknown entries") as err:
        ViTEncoder(str(extra), spec=SPEC)
    _one_line(err, extra)

    with pytest.raises(CheckpointError, match="width 32, depth 2") as err:     # another ViT than configured
        ViTEncoder(str(msn_file), spec=ViTSpec(64, 2, 2, 8))
    _one_line(err, msn_file)

    with pytest.raises(ConfigError, match="is not a file") as err:
        ViTEncoder(str(tmp_path / "missing.pth"), spec=SPEC)
    _one_line(err, tmp_path / "missing.pth")


def test_frozen_no_grads_and_eval_mode_kept(msn_file):
    enc = ViTEncoder(str(msn_file), spec=SPEC, backend="ours")
    assert enc.frozen and all(not p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.training and not any(m.training for m in enc.modules())
    x = images(B=2).requires_grad_(True)
    enc(x).sum().backward()                             # gradients reach the input, never the weights
    assert x.grad is not None and all(p.grad is None for p in enc.parameters())


def test_timm_and_our_vit_agree(net):
    try:
        import timm  # noqa: F401
    except Exception:  # noqa: BLE001 -- not installed, or its torchvision import failing against this torch
        pytest.skip("timm is not importable")
    theirs = build_vit(SPEC, "timm")
    assert type(theirs).__module__.startswith("timm")
    theirs.load_state_dict(net.state_dict())
    ours = build_vit(SPEC, "ours")
    ours.load_state_dict(net.state_dict())
    theirs.eval()
    with torch.no_grad():
        for H, W in ((32, 32), (48, 40)):
            x = images(B=2, H=H, W=W)
            assert torch.allclose(theirs.forward_features(x), ours.forward_features(x), atol=1e-5), (H, W)


# ------------------------------------------------------------------------------------------- feature cache
def test_image_keys_identify_content():
    x = images(B=2)
    same = x.clone()
    assert image_keys(x) == image_keys(same) and image_keys(x)[0] != image_keys(x)[1]
    same[1, 2, 5, 7] += 1e-6
    assert image_keys(same)[0] == image_keys(x)[0] and image_keys(same)[1] != image_keys(x)[1]
    assert image_keys(x.double())[0] != image_keys(x)[0]
    assert image_keys(x.reshape(2, 3, 16, 64))[0] != image_keys(x)[0]


def test_keyed_collate_adds_content_keys_only_with_a_cache():
    from pdmcli.data.dataset import collate

    data = ImageClouds()
    items = [data[i] for i in (2, 0)]
    assert keyed_collate(collate, None) is collate
    batch = keyed_collate(collate, FeatureCache(2**20))(items)
    assert batch[KEY_FIELD] == image_keys(torch.stack([data.images[2], data.images[0]]))
    assert torch.equal(batch["image"], collate(items)["image"])


def test_cached_features_equal_uncached_and_skip_the_encoder(msn_file, monkeypatch):
    enc = ViTEncoder(str(msn_file), spec=SPEC, backend="ours")
    pool = images(B=6, seed=9)
    cache = FeatureCache(max_bytes=2**20)
    calls = []
    compact = enc.encode_compact
    monkeypatch.setattr(enc, "encode_compact", lambda x: calls.append(x.shape[0]) or compact(x))
    for rows in ([0, 1, 2], [0, 1, 2], [2, 3, 1, 4], [5, 5, 0]):      # misses, hits, mixed, a repeat
        x = pool[rows]
        with torch.no_grad():
            want = enc.expand(compact(x), (IMG, IMG))
        assert torch.equal(cache.encode(enc, x), want), rows
    assert calls == [3, 2, 1]                      # only the images not seen yet, each once
    assert (cache.misses, cache.hits, len(cache)) == (6, 7, 6)


def test_cache_respects_its_byte_budget_lru(msn_file):
    enc = ViTEncoder(str(msn_file), spec=SPEC, backend="ours")
    per_image = 32 * 4 * 4 * 4                     # one (32, 4, 4) fp32 patch map
    cache = FeatureCache(max_bytes=3 * per_image + per_image // 2)
    pool = images(B=5, seed=3)
    keys = image_keys(pool)
    for i in range(3):
        cache.encode(enc, pool[i:i + 1], keys[i:i + 1])
    cache.encode(enc, pool[0:1], keys[0:1])          # image 0 used again: image 1 is now the oldest
    cache.encode(enc, pool[3:5], keys[3:5])          # two more: evicts 1 and 2
    assert len(cache) == 3 and cache.nbytes == 3 * per_image <= cache.max_bytes
    held = [any(k == key for _, k in cache._entries) for key in keys]
    assert held == [True, False, False, True, True]
    small = FeatureCache(max_bytes=per_image // 2)  # an entry larger than the budget is never stored
    small.encode(enc, pool[:2])
    assert len(small) == 0 and small.nbytes == 0


def test_trainable_encoders_are_never_cached(msn_file):
    class Model(torch.nn.Module):
        conditional = True

        def __init__(self, encoder):
            super().__init__()
            self.encoder = encoder

    cnn = SmallCNNEncoder(8, 4)
    assert build_feature_cache(Model(cnn), 64) is None
    with pytest.raises(ValueError, match="frozen"):
        FeatureCache(2**20).encode(cnn, images(B=1))
    vit = Model(ViTEncoder(str(msn_file), spec=SPEC, backend="ours"))
    assert isinstance(build_feature_cache(vit, 64), FeatureCache)
    assert build_feature_cache(vit, 0) is None
    vit.conditional = False                          # the prior never looks at an image
    assert build_feature_cache(vit, 64) is None


# ------------------------------------------------------------------------------------------- in training
class ImageClouds(torch.utils.data.Dataset):
    """n items with a fixed random image, mask, camera and cloud each (as PointCloudDataset's items)."""

    def __init__(self, n: int = 6, points: int = 128):
        g = torch.Generator().manual_seed(0)
        self.images = torch.rand(n, 3, IMG, IMG, generator=g)
        self.clouds = torch.randn(n, points, 3, generator=g) * 0.3
        self.cams = [camera_from_r2n2(40.0 * i, 20.0, 1.0, image_size=IMG) for i in range(n)]

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        cam = self.cams[i]
        return {"image": self.images[i], "mask": (self.images[i, :1] > 0.5).float(), "points": self.clouds[i],
                "R": cam.R[0], "T": cam.T[0], "K": cam.K[0], "category": torch.tensor(0), "uid": f"o{i}"}


def _pdm_with_vit(msn_file, monkeypatch):
    import pdmcli.models.pdm as pdm

    monkeypatch.setattr(pdm, "build_encoder", lambda cfg: ViTEncoder(cfg.encoder_weights, spec=SPEC, backend="ours"))
    cfg = ModelConfig(preset="custom", dim=32, depth=2, num_groups=16, group_size=8, num_points=128, lga_k=4,
                      d_state=4, encoder="vit", encoder_weights=str(msn_file))
    torch.manual_seed(0)
    return pdm.build_model(cfg)


def test_cached_objective_gives_exactly_the_uncached_loss(msn_file, monkeypatch):
    from pdmcli.data.dataset import collate
    from pdmcli.diffusion.schedulers import DDPMScheduler
    from pdmcli.train.trainer import DenoisingObjective

    model = _pdm_with_vit(msn_file, monkeypatch).eval()
    data = ImageClouds()
    cache = build_feature_cache(model, 16)
    plain = DenoisingObjective(model, DDPMScheduler(), "image", False)
    cached = DenoisingObjective(model, DDPMScheduler(), "image", False, cache)
    g = torch.Generator().manual_seed(2)
    for rows in ([0, 1, 2], [0, 1, 2], [3, 1, 4, 0]):
        batch = collate([data[i] for i in rows])
        x0 = batch["points"]
        t = torch.randint(0, 1000, (len(rows),), generator=g)
        noise = torch.randn(x0.shape, generator=g)
        with torch.no_grad():
            assert torch.equal(cached(x0, t, noise, batch), plain(x0, t, noise, batch)), rows
            assert torch.equal(encode_batch_images(model, batch, cache), model.encode_image(batch["image"]))
    assert cache.hits > 0 and len(cache) == 5


def test_training_with_the_cache_gives_the_same_weights(tmp_path, msn_file, monkeypatch):
    from pdmcli.data.dataset import collate
    from pdmcli.diffusion.schedulers import DDPMScheduler
    from pdmcli.train.config import TrainConfig
    from pdmcli.train.trainer import Trainer

    finals, caches = {}, {}
    for mb in (0, 16):
        model = _pdm_with_vit(msn_file, monkeypatch)
        cfg = TrainConfig(lr=1e-3, warmup_steps=1, batch_size=4, val_fraction=0.0, log_every=1,
                          checkpoint_every=100, feature_cache_mb=mb)
        tr = Trainer(model, ImageClouds(), collate, cfg=cfg, scheduler=DDPMScheduler(), total_steps=3, seed=7,
                     out_dir=tmp_path / f"mb{mb}", conditioning="image", use_category=False, num_points=128)
        tr.fit()
        finals[mb] = {k: v.clone() for k, v in tr.model.state_dict().items()}
        caches[mb] = tr.feature_cache
    assert caches[0] is None and caches[16].hits > 0   # 3 steps x 4 of 6 images: some recur
    assert len(caches[16]) == 6                          # keyed by content: one entry per distinct image
    for k, v in finals[0].items():
        assert torch.equal(v, finals[16][k]), k


def test_a_trained_checkpoint_loads_without_the_encoder_file(tmp_path):
    """A pdm checkpoint holds the frozen ViT's weights: load_trained rebuilds it from them after the MSN file is
    gone, and the reloaded model computes what the saved one did. ``encoder_weights: random`` builds the same
    skeleton with untrained weights."""
    import dataclasses

    from pdmcli.checkpoint import save_checkpoint
    from pdmcli.models.conditioning import Condition
    from pdmcli.models.pdm import build_model
    from pdmcli.inference.loading import load_trained

    weights = tmp_path / "vitt.pth.tar"
    save_msn(weights, random_vit(ViTSpec.named("tiny", 16, grid=(2, 2)), scale=0.02).state_dict())
    cfg = ModelConfig(preset="custom", dim=32, depth=2, num_groups=16, group_size=8, num_points=128, lga_k=4,
                      d_state=4, encoder="vit", encoder_size="tiny", encoder_weights=str(weights),
                      hfinet_fp_channels=[32, 32], hfinet_head_channels=[32, 16])
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    save_checkpoint(tmp_path / "ckpt", 1, {"arch": dataclasses.asdict(cfg), "model": model.state_dict()})
    weights.unlink()
    loaded = load_trained(tmp_path / "ckpt")
    assert loaded.arch.encoder_weights == str(weights)          # the config still names the original file
    cam = camera_from_r2n2(30.0, 20.0, 1.0, image_size=IMG)
    cond = Condition(images=images(1), camera=cam)
    x, t = torch.randn(1, 128, 3), torch.tensor([100])
    with torch.no_grad():
        assert torch.equal(model(x, t, cond), loaded.model(x, t, cond))
    skeleton = build_encoder(dataclasses.replace(cfg, encoder_weights="random"))
    assert skeleton.frozen and skeleton.out_channels == 192
    def count(m):          # pos_embed's size follows the file's patch grid (here 2 x 2, the skeleton's 14 x 14)
        return sum(p.numel() for n, p in m.named_parameters() if "pos_embed" not in n)

    assert count(skeleton) == count(model.encoder) > 5_000_000
