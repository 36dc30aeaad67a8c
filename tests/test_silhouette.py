"""The silhouette fit (pdmcli/geometry/silhouette.py) against its loop twins and by invariants, and the silhouette
guidance of the sampling loop."""

from __future__ import annotations

import pytest
import torch

from pdmcli.geometry.cameras import Camera, camera_from_r2n2
from pdmcli.geometry.silhouette import (default_cover_px, mask_samples, silhouette_iou, silhouette_iou_naive,
                                        silhouette_step, silhouette_step_naive)

IMG = 32


def _cams(batch=2):
    return Camera.stack([camera_from_r2n2(70.0 * i + 30, 20.0 + 5 * i, 0.8, image_size=IMG) for i in range(batch)])


def _mask_of(points, cams, grow=1):
    """The mask a cloud projects to: each point's pixel, dilated by ``grow`` pixels."""
    uv, _ = cams.project(points)
    B = points.shape[0]
    mask = torch.zeros(B, 1, IMG, IMG)
    col = uv[..., 0].floor().long().clamp(0, IMG - 1)
    row = uv[..., 1].floor().long().clamp(0, IMG - 1)
    for b in range(B):
        mask[b, 0, row[b], col[b]] = 1.0
    if grow:
        mask = (torch.nn.functional.max_pool2d(mask, 2 * grow + 1, stride=1, padding=grow) > 0).float()
    return mask


def _box(batch=2, n=200, seed=0, size=(0.3, 0.15, 0.2)):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(batch, n, 3, generator=g) - 0.5) * torch.tensor(size) * 2


@pytest.mark.parametrize("stride,cover", [(1, 1.0), (2, 2.0), (3, None)])
def test_step_matches_the_loop_twin(stride, cover):
    cams = _cams()
    truth = _box(seed=1)
    mask = _mask_of(truth, cams)
    g = torch.Generator().manual_seed(2)
    points = truth[:, :30] * 0.8 + 0.1 * torch.randn(2, 30, 3, generator=g)  # partly outside, sparse
    fast = silhouette_step(points, cams, mask, stride=stride, cover_px=cover)
    slow = silhouette_step_naive(points, cams, mask, stride=stride, cover_px=cover)
    torch.testing.assert_close(fast.step, slow.step, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(fast.outside, slow.outside)
    torch.testing.assert_close(fast.uncovered, slow.uncovered)
    assert float(fast.outside.min()) > 0 and float(fast.uncovered.max()) > 0    # both terms are exercised


@pytest.mark.parametrize("stride", [1, 2])
def test_iou_matches_the_loop_twin(stride):
    cams = _cams()
    truth = _box(seed=3)
    mask = _mask_of(truth, cams)
    points = truth[:, :60] + torch.tensor([0.05, 0.0, 0.0])
    torch.testing.assert_close(silhouette_iou(points, cams, mask, stride=stride),
                               silhouette_iou_naive(points, cams, mask, stride=stride))
    torch.testing.assert_close(silhouette_iou(points, cams, mask, stride=stride, radius_px=2.0),
                               silhouette_iou_naive(points, cams, mask, stride=stride, radius_px=2.0))


def test_a_cloud_on_its_own_mask_is_left_alone():
    """The cloud that made the mask (each of its pixels holds a point, no dilation): nothing outside, nothing
    uncovered, so no step; its IoU beats the same cloud moved by a few pixels'."""
    cams = _cams()
    truth = _box(n=600, seed=4)
    mask = _mask_of(truth, cams, grow=0)
    fit = silhouette_step(truth, cams, mask, stride=1, cover_px=0.75)
    assert float(fit.outside.max()) == 0.0 and float(fit.uncovered.max()) == 0.0
    assert float(fit.step.abs().max()) == 0.0
    own = silhouette_iou(truth, cams, mask, stride=1)
    moved = silhouette_iou(truth + torch.tensor([0.0, 0.1, 0.0]), cams, mask, stride=1)
    assert bool((own > moved + 0.2).all()), (own, moved)


def test_the_step_moves_the_projection_by_the_asked_pixels():
    """An outside point alone (coverage off with a huge radius): to first order its projection moves onto its
    nearest mask sample and its depth stays."""
    cams = _cams(1)
    mask = torch.zeros(1, 1, IMG, IMG)
    mask[..., 10:20, 12:22] = 1.0
    g = torch.Generator().manual_seed(5)
    points = 0.2 * torch.randn(1, 30, 3, generator=g)
    fit = silhouette_step(points, cams, mask, stride=1, cover_px=1e4)
    uv, depth = cams.project(points)
    uv2, depth2 = cams.project(points + fit.step)
    coords, _ = mask_samples(mask, 1)
    nearest = coords[0][torch.cdist(uv[0], coords[0]).argmin(1)]
    inside = mask[0, 0][uv[0, :, 1].floor().long().clamp(0, IMG - 1), uv[0, :, 0].floor().long().clamp(0, IMG - 1)] > 0
    moved = ~inside & (uv[0, :, 0] >= 0) & (uv[0, :, 0] < IMG) | ~inside
    assert moved.any() and inside.any()
    torch.testing.assert_close(uv2[0][moved], nearest[moved], atol=0.35, rtol=0)     # first order
    torch.testing.assert_close(uv2[0][inside], uv[0][inside])
    torch.testing.assert_close(depth2, depth, atol=1e-5, rtol=0)                    # parallel to the image plane


def test_repeated_steps_fit_a_displaced_cloud_to_the_mask():
    """A cloud shrunk and shifted off its object's mask: a few full steps leave no point outside, cover the mask
    (the uncovered share from over a half to under 0.15) and raise the IoU."""
    cams = _cams()
    truth = _box(n=400, seed=6)
    mask = _mask_of(truth, cams)
    points = truth * 0.6 + torch.tensor([0.12, 0.05, 0.0])
    fit0 = silhouette_step(points, cams, mask, stride=1)
    iou0 = silhouette_iou(points, cams, mask, stride=1)
    for _ in range(8):
        points = points + silhouette_step(points, cams, mask, stride=1).step
    fit = silhouette_step(points, cams, mask, stride=1)
    iou = silhouette_iou(points, cams, mask, stride=1)
    assert float(fit0.uncovered.min()) > 0.5 and float(fit.uncovered.max()) < 0.15, (fit0, fit)
    assert float(fit.outside.max()) == 0.0
    assert bool((iou > iou0 + 0.08).all()), (iou0, iou)


def test_empty_mask_and_points_behind_the_camera_get_no_step():
    cams = _cams()
    points = _box(n=50, seed=7)
    mask = _mask_of(points, cams)
    mask[1] = 0.0
    behind = cams.to_camera_frame(points)[0, :, 2] * 0 - 1.0      # a point on the camera's far side
    pts = points.clone()
    R_inv = torch.linalg.inv(cams.R[0])
    pts[0, 0] = R_inv @ (torch.tensor([0.0, 0.0, float(behind[0])]) - cams.T[0])
    fit = silhouette_step(pts, cams, mask)
    assert float(fit.step[1].abs().max()) == 0.0
    assert float(fit.step[0, 0].abs().max()) == 0.0


def test_inputs_are_checked():
    cams = _cams()
    points = _box(n=10)
    mask = _mask_of(points, cams)
    with pytest.raises(ValueError, match="points must be"):
        silhouette_step(points[..., :2], cams, mask)
    with pytest.raises(ValueError, match="mask must be"):
        silhouette_step(points, cams, mask[:, 0])
    with pytest.raises(ValueError, match="image_size"):
        silhouette_step(points, cams, mask[..., :16, :16])
    with pytest.raises(ValueError, match="stride"):
        silhouette_iou(points, cams, mask, stride=0)


def test_default_cover_radius_is_twice_the_even_spacing():
    mask = torch.zeros(1, 1, IMG, IMG)
    mask[..., :16, :25] = 1.0           # 400 pixels
    torch.testing.assert_close(default_cover_px(mask, 100), torch.tensor([4.0]))


# ------------------------------------------------------------------------------------------ the sampling loop
class _Linear(torch.nn.Module):
    """eps = a x: a stand-in denoiser. a = 0.5 (``_Shrinking``) moves x̂_0 off the outline; a = 0 (``_Noise``)
    makes each draw's cloud its scaled noise, so draws of one object differ and fit the mask unequally."""

    def __init__(self, a: float):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))
        self.a = a

    def encode_image(self, images):
        return None

    def forward(self, x, t, cond):
        return self.a * x


def _Shrinking():
    return _Linear(0.5)


def _Noise():
    return _Linear(0.0)


def _loop_setup():
    from pdmcli.diffusion.schedulers import DDIMScheduler
    from pdmcli.models.conditioning import Condition

    cams = _cams()
    mask = _mask_of(_box(n=400, seed=8), cams)
    s = DDIMScheduler(eta=0.0)
    s.set_timesteps(4)
    cond = Condition(images=torch.zeros(2, 3, IMG, IMG), camera=cams, mask=mask)
    xT = 0.2 * torch.randn(2, 60, 3, generator=torch.Generator().manual_seed(9))
    return s, cond, xT


def test_silhouette_guidance_steps_with_the_corrected_x0():
    """Each step of the loop equals the hand-made one: x̂_0 of the model's ε, plus s times the silhouette step,
    then the scheduler's step with the ε that corrected x̂_0 implies; s = 0 is the plain loop."""
    from pdmcli.diffusion.sampling import sample

    s, cond, xT = _loop_setup()
    model = _Shrinking()
    got = sample(model, s, cond, 60, x_T=xT, silhouette=0.4).points
    x = xT.clone()
    for t in s.timesteps.tolist():
        x0 = s.predict_x0(0.5 * x, t, x)
        x0 = x0 + 0.4 * silhouette_step(x0, cond.camera, cond.mask).step
        x = s.step(s.epsilon_from_x0(x0, t, x), t, x)
    torch.testing.assert_close(got, x)
    plain = sample(model, s, cond, 60, x_T=xT).points
    torch.testing.assert_close(sample(model, s, cond, 60, x_T=xT, silhouette=0.0).points, plain)
    assert not torch.allclose(got, plain)


def test_silhouette_guidance_brings_the_outline_onto_the_mask():
    from pdmcli.diffusion.sampling import sample

    s, cond, xT = _loop_setup()
    plain = sample(_Shrinking(), s, cond, 60, x_T=xT).points
    fitted = sample(_Shrinking(), s, cond, 60, x_T=xT, silhouette=1.0).points
    before = silhouette_step(plain, cond.camera, cond.mask)
    after = silhouette_step(fitted, cond.camera, cond.mask)
    assert bool((after.outside < before.outside).all()) and bool((after.uncovered <= before.uncovered).all())
    assert bool((silhouette_iou(fitted, cond.camera, cond.mask) > silhouette_iou(plain, cond.camera, cond.mask)
                 ).all())


def test_silhouette_guidance_needs_the_mask_and_a_sane_strength():
    from pdmcli.diffusion.sampling import sample

    s, cond, xT = _loop_setup()
    with pytest.raises(ValueError, match="mask and the camera"):
        sample(_Shrinking(), s, cond._replace(mask=None), 60, x_T=xT, silhouette=0.5)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        sample(_Shrinking(), s, cond, 60, x_T=xT, silhouette=1.5)


def test_silhouette_config_key_is_checked():
    from pdmcli.diffusion.config import SampleConfig

    assert SampleConfig(silhouette=0.5).silhouette == 0.5
    for bad in (-0.1, 2, True, "x"):
        with pytest.raises(ValueError, match="sample.silhouette"):
            SampleConfig(silhouette=bad)


# ------------------------------------------------------------------------------------------ candidates
def _pipe(candidates, mode="image"):
    from pdmcli.inference.pipeline import SamplingPipeline

    s, cond, _ = _loop_setup()
    return SamplingPipeline(_Noise(), s, 60, mode=mode, candidates=candidates), cond


def test_candidates_keep_the_draw_that_fits_the_mask_best():
    """K draws per object: the kept cloud is, per object, the draw with the highest silhouette IoU among the K
    made by hand (draw 0 from the object's generator, draw k from candidate_generator(generator, k)); K = 1 is
    the plain draw; the network calls of every draw are counted."""
    from pdmcli.diffusion.sampling import sample
    from pdmcli.inference.pipeline import candidate_generator

    pipe, cond = _pipe(4)
    gens = lambda: [torch.Generator().manual_seed(s) for s in (11, 12)]  # noqa: E731
    got = pipe.sample(cond, gens())
    draws = [sample(pipe.model, pipe.scheduler, cond, 60, generator=[candidate_generator(g, k) if k else g
                                                                     for g in gens()]).points for k in range(4)]
    ious = torch.stack([silhouette_iou(d, cond.camera, cond.mask) for d in draws])       # (K, B)
    best = ious.argmax(0)
    assert bool((ious.max(0).values > ious[0]).any())               # a later draw fits better: one is switched
    for b in range(2):
        torch.testing.assert_close(got.points[b], draws[int(best[b])][b])
    assert got.candidate.tolist() == best.tolist() and got.nfe == 4 * 4
    plain, _ = _pipe(1)
    one = plain.sample(cond, gens())
    torch.testing.assert_close(one.points, draws[0])
    assert one.candidate is None and one.nfe == 4
    # an object's draws do not depend on its batch-mates
    alone = pipe.sample(cond._replace(images=cond.images[1:], camera=cond.camera[1], mask=cond.mask[1:]),
                        gens()[1:])
    torch.testing.assert_close(alone.points[0], got.points[1])


def test_candidates_encode_the_photo_once():
    from pdmcli.inference.pipeline import SamplingPipeline

    class Counting(_Linear):
        calls = 0

        def encode_image(self, images):
            Counting.calls += 1
            return torch.zeros(images.shape[0], 1, 4, 4)

    s, cond, _ = _loop_setup()
    pipe = SamplingPipeline(Counting(0.0), s, 60, candidates=3)
    res = pipe.sample(cond, [torch.Generator().manual_seed(k) for k in (1, 2)])
    assert Counting.calls == 1 and res.candidate is not None and res.nfe == 3 * 4


def test_candidates_are_one_draw_without_the_photo():
    pipe, _ = _pipe(4, mode="withheld")
    assert pipe.candidates == 1
    with pytest.raises(ValueError, match="candidates"):
        _pipe(0)


def test_candidates_config_key_and_set_name():
    from pdmcli.diffusion.config import SampleConfig
    from pdmcli.samplesets.names import default_name

    assert default_name(SampleConfig(sampler="ddim", steps=25, silhouette=1.0, candidates=4), 1000,
                        has_prior=False) == "ddim25-sil1-best4"
    for bad in (0, 65, 2.5, True):
        with pytest.raises(ValueError, match="sample.candidates"):
            SampleConfig(candidates=bad)


# ------------------------------------------------------------------------------------------ draws per cloud
def test_draws_join_independent_draws_into_one_cloud():
    """D draws per cloud: (B, D x N, 3), block 0 the one-draw cloud, block d the plain draw from
    derived_generator(generator, "draw", d), made by hand; every network call counted; an object's cloud does
    not depend on its batch-mates."""
    from pdmcli.diffusion.sampling import sample
    from pdmcli.inference.pipeline import SamplingPipeline, derived_generator

    s, cond, _ = _loop_setup()
    gens = lambda: [torch.Generator().manual_seed(k) for k in (21, 22)]  # noqa: E731
    pipe = SamplingPipeline(_Noise(), s, 60, draws=3)
    got = pipe.sample(cond, gens())
    assert got.points.shape == (2, 180, 3) and got.nfe == 3 * 4 and got.candidate is None
    for d in range(3):
        by_hand = sample(pipe.model, s, cond, 60, generator=[derived_generator(g, "draw", d) if d else g
                                                             for g in gens()]).points
        torch.testing.assert_close(got.points[:, 60 * d:60 * (d + 1)], by_hand)
    one = SamplingPipeline(_Noise(), s, 60).sample(cond, gens())
    torch.testing.assert_close(got.points[:, :60], one.points)
    assert not torch.allclose(got.points[:, :60], got.points[:, 60:120])      # independent noise per draw
    alone = pipe.sample(cond._replace(images=cond.images[1:], camera=cond.camera[1], mask=cond.mask[1:]),
                        gens()[1:])
    torch.testing.assert_close(alone.points[0], got.points[1])


def test_each_draw_is_the_best_of_its_candidates():
    """draws x candidates: draw d is what the candidates pipeline keeps from draw d's generator."""
    from pdmcli.inference.pipeline import SamplingPipeline, derived_generator

    s, cond, _ = _loop_setup()
    gens = lambda: [torch.Generator().manual_seed(k) for k in (31, 32)]  # noqa: E731
    got = SamplingPipeline(_Noise(), s, 60, candidates=3, draws=2).sample(cond, gens())
    best = SamplingPipeline(_Noise(), s, 60, candidates=3)
    for d in range(2):
        want = best.sample(cond, [derived_generator(g, "draw", d) if d else g for g in gens()])
        torch.testing.assert_close(got.points[:, 60 * d:60 * (d + 1)], want.points)
        assert got.candidate[:, d].tolist() == want.candidate.tolist()
    assert got.candidate.shape == (2, 2) and got.nfe == 2 * 3 * 4


def test_draws_hold_in_every_mode_and_are_checked():
    """The reference rows without a photo join as many draws (so every row's clouds are as dense), while
    they still draw one candidate; draws < 1 and a bad config value are refused."""
    from pdmcli.diffusion.config import SampleConfig
    from pdmcli.inference.pipeline import SamplingPipeline

    s, cond, _ = _loop_setup()
    for mode in ("withheld", "prior"):
        pipe = SamplingPipeline(_Noise(), s, 60, mode=mode, candidates=4, draws=2)
        assert pipe.candidates == 1 and pipe.draws == 2
        res = pipe.sample(cond if mode == "withheld" else None, [torch.Generator().manual_seed(k) for k in (1, 2)])
        assert res.points.shape == (2, 120, 3) and res.nfe == 2 * 4
    with pytest.raises(ValueError, match="draws"):
        SamplingPipeline(_Noise(), s, 60, draws=0)
    assert SampleConfig(draws=8).draws == 8
    for bad in (0, 65, True, 2.0, "2"):
        with pytest.raises(ValueError, match="sample.draws"):
            SampleConfig(draws=bad)
