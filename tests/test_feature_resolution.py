"""``model.feature_resolution: native``: the encoder's map sampled at its own resolution instead of upsampled.

The identity behind it: bilinear upsampling (align_corners=False) gives each image pixel the coarse map's
bilinear value at that pixel's centre, which is what the projection's bilinear sampling of the coarse map reads
for a point projecting there. Away from pixel centres the two differ by less than the map varies over a pixel.
"""

import pytest
import torch
import torch.nn.functional as F

from pdmcli.errors import ConfigError
from pdmcli.geometry.cameras import Camera, camera_from_r2n2
from pdmcli.geometry.projection import project_features, project_features_naive
from pdmcli.models.config import ModelConfig
from pdmcli.models.pdm import build_model
from pdmcli.models.conditioning import Condition, conditioning_image, point_inputs

IMG, N_POINTS = 32, 64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _tiny(**kw):
    base = dict(preset="custom", dim=32, depth=2, num_groups=8, group_size=8, num_points=N_POINTS, d_state=4,
                encoder="cnn", encoder_channels=8, cnn_width=4, use_mask=True, hfinet_dropout=0.0, drop_path=0.0,
                patch_channels=[8, 16, 32], hfinet_fp_channels=[32], hfinet_head_channels=[16])
    base.update(kw)
    return ModelConfig(**base)


def _batch(seed=0, batch=2):
    g = _gen(seed)
    cams = Camera.stack([camera_from_r2n2(60.0 * i + 20, 25.0, 0.8, image_size=IMG) for i in range(batch)])
    images = torch.rand(batch, 3, IMG, IMG, generator=g)
    mask = (torch.rand(batch, 1, IMG, IMG, generator=g) > 0.4).float()
    x = torch.randn(batch, N_POINTS, 3, generator=g) * 0.3
    t = torch.tensor([5, 40][:batch])
    return x, t, Condition(images=images, camera=cams, mask=mask)


def _pixel_centre_points(size=16, f=20.0):
    """Identity-extrinsics camera and one point per pixel centre (j + 0.5, i + 0.5), each its own pixel."""
    K = torch.tensor([[[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]]])
    cam = Camera(torch.eye(3)[None], torch.zeros(1, 3), K, (size, size))
    i, j = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    z = 1.0 + 0.01 * (i * size + j).float()   # distinct depths; each point alone at its pixel anyway
    x = (j.float() + 0.5 - size / 2) / f * z
    y = (i.float() + 0.5 - size / 2) / f * z
    return cam, torch.stack([x, y, z], dim=-1).reshape(1, -1, 3)


def test_native_sampling_equals_the_upsampled_map_at_pixel_centres():
    cam, pts = _pixel_centre_points()
    coarse = torch.randn(1, 5, 4, 4, generator=_gen(1))
    full = F.interpolate(coarse, size=(16, 16), mode="bilinear", align_corners=False)
    a = project_features(pts, cam, coarse)
    b = project_features(pts, cam, full)
    assert a.visible.all()
    torch.testing.assert_close(a.features, b.features, rtol=1e-5, atol=1e-6)
    # ... and both are the upsampled map's pixels, read back in raster order (by hand).
    torch.testing.assert_close(b.features[0], full[0].reshape(5, -1).T, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("mode", ["bilinear", "nearest", "zbuffer"])
def test_a_sequence_of_maps_is_each_map_projected_then_concatenated(mode):
    cams = Camera.stack([camera_from_r2n2(40.0 * i, 25.0, 0.8, image_size=16) for i in range(2)])
    pts = torch.randn(2, 150, 3, generator=_gen(1)) * 0.3
    maps = [torch.rand(2, 3, 16, 16, generator=_gen(2)), torch.rand(2, 4, 5, 5, generator=_gen(3)),
            torch.rand(2, 1, 16, 16, generator=_gen(4))]
    got = project_features(pts, cams, maps, mode=mode)
    twins = [project_features_naive(pts, cams, m, mode=mode) for m in maps]
    assert all(torch.equal(got.visible, tw.visible) for tw in twins)
    assert 0.1 < got.visible.float().mean() < 0.95
    torch.testing.assert_close(got.features, torch.cat([tw.features for tw in twins], dim=-1), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="features must be"):
        project_features(pts, cams, [maps[0], torch.rand(3, 4, 5, 5)])


def test_conditioning_maps_keep_the_channel_order_of_the_stack():
    x, _, cond = _batch()
    feats = torch.randn(2, 8, 4, 4, generator=_gen(5))
    native = conditioning_image(_tiny(feature_resolution="native"), cond, feats)
    assert [tuple(m.shape[1:]) for m in native] == [(3, IMG, IMG), (8, 4, 4), (1, IMG, IMG)]
    up = F.interpolate(feats, size=(IMG, IMG), mode="bilinear", align_corners=False)
    (stack,) = conditioning_image(_tiny(), cond, up)
    torch.testing.assert_close(stack[:, :3], native[0])
    torch.testing.assert_close(stack[:, 11:], native[2])
    # Projected: the same channels in the same order, near-equal where points fall between pixel centres
    # (the bilinear value of a bilinear upsampling vs of the coarse map).
    a = point_inputs(_tiny(feature_resolution="native"), x, native, cond.camera)
    b = point_inputs(_tiny(), x, (stack,), cond.camera)
    assert a.shape == b.shape == (2, N_POINTS, 3 + 3 + 8 + 1)
    torch.testing.assert_close(a[..., :6], b[..., :6])
    torch.testing.assert_close(a[..., 14:], b[..., 14:])
    gap = (a[..., 6:14] - b[..., 6:14]).abs().max()
    assert 0 < gap < 0.5 * feats.std()


def test_native_model_reads_the_photo_as_the_upsampling_one_does():
    torch.manual_seed(0)
    image_model = build_model(_tiny()).eval()
    native_model = build_model(_tiny(feature_resolution="native")).eval()
    native_model.load_state_dict(image_model.state_dict())      # the switch adds or removes no weight
    x, t, cond = _batch()
    feats = native_model.encode_image(cond.images)
    assert feats.shape == (2, 8, IMG // 8, IMG // 8)
    assert image_model.encode_image(cond.images).shape == (2, 8, IMG, IMG)
    with torch.no_grad():
        eps_native, eps_image = native_model(x, t, cond), image_model(x, t, cond)
        swapped = cond._replace(images=cond.images.flip(0), mask=cond.mask.flip(0))
        eps_swapped = image_model(x, t, swapped)
    # The switch moves the output far less than another photo does.
    assert (eps_native - eps_image).norm() < 0.2 * (eps_swapped - eps_image).norm()


def test_native_training_step_reaches_the_cnn():
    torch.manual_seed(0)
    model = build_model(_tiny(feature_resolution="native")).train()
    x, t, cond = _batch()
    model(x, t, cond).square().mean().backward()
    grads = [p.grad for p in model.encoder.parameters() if p.requires_grad]
    assert grads and all(g is not None and g.abs().sum() > 0 for g in grads)


def test_native_frozen_encoder_through_the_feature_cache():
    from pdmcli.train.feature_cache import FeatureCache, encode_batch_images

    model = build_model(_tiny(encoder="vit", encoder_size="tiny", encoder_patch_size=8, encoder_weights="random",
                              feature_resolution="native")).eval()
    _, _, cond = _batch()
    batch = {"image": cond.images}
    cache = FeatureCache(2**24)
    first = encode_batch_images(model, batch, cache)
    again = encode_batch_images(model, batch, cache)
    assert first.shape[-2:] == (IMG // 8, IMG // 8) and cache.hits == 2
    torch.testing.assert_close(first, model.encode_image(cond.images))
    torch.testing.assert_close(again, first)


def test_feature_resolution_config_checks():
    with pytest.raises(ConfigError, match="feature_resolution"):
        _tiny(feature_resolution="coarse")
    with pytest.raises(ConfigError, match="EfficientNet"):
        _tiny(encoder="efficientnet", feature_resolution="native")
