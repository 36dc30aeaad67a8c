"""Instance metrics (identification, own/other CD, between instances) against naive twins and hand-computed
matrices; withheld images and categories in the model and in training; image guidance in the sampling loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pdmcli.diffusion.sampling import sample
from pdmcli.diffusion.schedulers import DDIMScheduler
from pdmcli.eval.instance import (between_instances, cross_cd, cross_cd_naive, instance_scores, pick_objects,
                                  summarize_instances)
from pdmcli.eval.metrics import score_clouds
from pdmcli.geometry.cameras import Camera, camera_from_r2n2
from pdmcli.models.conditioning import Condition
from pdmcli.models.config import ModelConfig
from pdmcli.models.pdm import build_model
from pdmcli.models.conditioning import condition_from_batch
from pdmcli.train.batches import draw_condition_drops, draw_training_noise

from builders.guided import Guided as GuidedStub


def clouds(n, pts, seed):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(pts, 3)) * rng.uniform(0.2, 1.0, size=3) for _ in range(n)]


def test_cross_cd_matches_the_naive_twin_and_the_scorer_on_its_diagonal():
    preds, gts = clouds(4, 40, 0), clouds(4, 55, 1)
    fast = cross_cd(preds, gts)
    np.testing.assert_allclose(fast, cross_cd_naive(preds, gts), rtol=1e-10)
    assert fast.shape == (4, 4)
    for i in range(4):   # C[i, j] = CD(pred_j, gt_i): the diagonal is each object's own score
        assert fast[i, i] == pytest.approx(score_clouds(preds[i], gts[i]).cd, rel=1e-10)
    assert fast[0, 2] == pytest.approx(score_clouds(preds[2], gts[0]).cd, rel=1e-10)


def test_instance_scores_hand_computed():
    c = np.array([[1.0, 2.0, 3.0],
                  [5.0, 4.0, 6.0],
                  [9.0, 7.0, 7.0]])   # object 2 ties with object 1's reconstruction: not identified
    s = instance_scores(c)
    assert s.n == 3 and s.identification == pytest.approx(2 / 3) and s.chance == pytest.approx(1 / 3)
    assert s.own_cd == pytest.approx(4.0)
    assert s.other_cd == pytest.approx((2 + 3 + 5 + 6 + 9 + 7) / 6)
    assert s.ratio == pytest.approx(4.0 / (32 / 6))
    with pytest.raises(ValueError):
        instance_scores(np.ones((1, 1)))
    with pytest.raises(ValueError):
        instance_scores(np.ones((2, 3)))


def test_one_cloud_for_every_object_identifies_nothing():
    gts = clouds(5, 30, 2)
    same = [gts[0]] * 5     # e.g. the mean shape: whatever the photo, the same prediction
    s = instance_scores(cross_cd(same, gts))
    assert s.identification == 0.0 and s.ratio == pytest.approx(1.0)
    # and the ground truths themselves identify every object
    assert instance_scores(cross_cd(gts, gts)).identification == 1.0


def test_between_instances_are_the_mean_and_the_nearest_off_diagonal_cd_of_the_ground_truths():
    gts = clouds(4, 50, 3)
    pair = {(i, j): score_clouds(gts[j], gts[i]).cd for i in range(4) for j in range(4) if i != j}
    got = between_instances(gts, None)
    assert got.mean == pytest.approx(np.mean(list(pair.values())), rel=1e-10)
    want_nearest = np.mean([min(pair[i, j] for j in range(4) if j != i) for i in range(4)])
    assert got.nearest == pytest.approx(want_nearest, rel=1e-10)
    assert got.nearest < got.mean
    assert all(math.isnan(v) for v in between_instances(gts[:1], None))


def test_pick_objects_and_summary():
    picked = pick_objects({"b": ["x", "y", "z"], "a": ["u"], "c": ["p", "q"]}, 2)
    assert picked == {"b": ["x", "y"], "c": ["p", "q"]}
    s1 = instance_scores(np.array([[1.0, 2.0], [1.0, 2.0]]))   # 1 of 2 identified
    s2 = instance_scores(np.array([[1.0, 2.0], [3.0, 1.0]]))   # 2 of 2
    rec = summarize_instances({"a": s1, "b": s2}, {"a": 10.0, "b": 20.0}, {"a": 4.0, "b": 6.0})
    assert rec["class_mean"]["identification"] == pytest.approx(0.75)
    assert rec["class_mean"]["between_cd"] == pytest.approx(15.0)
    assert rec["class_mean"]["nearest_cd"] == pytest.approx(5.0)
    assert rec["per_category"]["a"]["between_cd"] == 10.0 and rec["class_mean"]["n"] == 4
    assert rec["per_category"]["b"]["nearest_cd"] == 6.0
    assert summarize_instances({"a": s1})["class_mean"]["nearest_cd"] is None


# ------------------------------------------------------------------------------------------ withheld inputs
IMG, N = 32, 64


def tiny_model(**kw):
    cfg = ModelConfig(preset="custom", dim=32, depth=2, num_groups=8, group_size=8, num_points=N, d_state=4,
                      encoder="none", use_mask=True, hfinet_fp_channels=[64, 64], hfinet_head_channels=[64, 32],
                      hfinet_point_input="all", hfinet_dropout=0.0, drop_path=0.0, **kw)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    with torch.no_grad():   # zero-initialised gates would hide the conditioning: give every weight a value
        for p in model.parameters():
            if p.ndim >= 1 and float(p.abs().sum()) == 0.0:
                p.normal_(0, 0.05)
    return model


def cond_for(B, seed, category=None):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, 3, IMG, IMG, generator=g)
    mask = (torch.rand(B, 1, IMG, IMG, generator=g) > 0.3).float()
    camera = Camera.stack([camera_from_r2n2(30.0 + 40 * i, 20.0, 1.0, image_size=IMG) for i in range(B)])
    return Condition(images=images, camera=camera, mask=mask, category=category)


def test_a_withheld_image_does_not_reach_the_network():
    model = tiny_model()
    x = torch.randn(2, N, 3, generator=torch.Generator().manual_seed(1)) * 0.4
    t = torch.tensor([10, 500])
    a, b = cond_for(2, 0), cond_for(2, 1)
    with torch.no_grad():
        assert not torch.allclose(model(x, t, a), model(x, t, b))              # the image matters
        off = torch.tensor([False, True])
        oa, ob = model(x, t, a._replace(keep_image=off)), model(x, t, b._replace(keep_image=off))
        torch.testing.assert_close(oa[0], ob[0])                                # withheld: photo-independent
        assert not torch.allclose(oa[1], ob[1])                                 # kept: still the photo's
        torch.testing.assert_close(model(x, t, a._replace(keep_image=torch.ones(2, dtype=torch.bool))),
                                   model(x, t, a))


def test_a_withheld_category_is_a_zero_embedding():
    model = tiny_model(num_categories=3)
    x = torch.randn(2, N, 3, generator=torch.Generator().manual_seed(2)) * 0.4
    t = torch.tensor([10, 500])
    with torch.no_grad():
        out = {c: model(x, t, cond_for(2, 0, torch.tensor([c, c]))) for c in (-1, 0, 1)}
        assert not torch.allclose(out[0], out[1])
        model.category_embed.weight.zero_()
        torch.testing.assert_close(model(x, t, cond_for(2, 0, torch.tensor([0, 1]))), out[-1])


def test_condition_drops_are_seeded_independent_of_the_noise_and_near_their_rates():
    assert draw_condition_drops([0, 1], 3, 7, 0.0, 0.0) is None
    a = draw_condition_drops(list(range(4000)), 3, 7, 0.1, 0.5)
    b = draw_condition_drops(list(range(4000)), 3, 7, 0.1, 0.5)
    assert torch.equal(a.keep_image, b.keep_image) and torch.equal(a.keep_category, b.keep_category)
    assert 1 - a.keep_image.float().mean() == pytest.approx(0.1, abs=0.02)
    assert 1 - a.keep_category.float().mean() == pytest.approx(0.5, abs=0.03)
    sub = draw_condition_drops([5, 17], 3, 7, 0.1, 0.5)      # a sample's draw depends only on its position
    assert sub.keep_image.tolist() == [a.keep_image[5].item(), a.keep_image[17].item()]
    pts = torch.randn(2, 10, 3)
    n1 = draw_training_noise(pts, [0, 1], 3, 7, 1000, 10)
    n2 = draw_training_noise(pts, [0, 1], 3, 7, 1000, 10)   # drops have their own stream: noise unchanged
    assert torch.equal(n1.noise, n2.noise) and torch.equal(n1.t, n2.t)
    batch = {"image": torch.zeros(2, 3, 4, 4), "camera": None, "category": torch.tensor([2, 1])}
    drops = draw_condition_drops([0, 1], 0, 0, 0.5, 0.99)
    cond = condition_from_batch(batch, conditioning="image", use_category=True, drops=drops)
    assert cond.category.tolist() == [c if k else -1 for c, k in zip([2, 1], drops.keep_category.tolist())]
    assert torch.equal(cond.keep_image, drops.keep_image)


def Guided():
    """eps = 0.3 x + 0.2 with the image, 0.1 x - 0.4 without; counts calls."""
    return GuidedStub(lambda x, t: 0.3 * x + 0.2, lambda x, t: 0.1 * x - 0.4)


class Combined(torch.nn.Module):
    def __init__(self, w):
        super().__init__()
        self.p = torch.nn.Parameter(torch.zeros(()))
        self.scale = w

    def encode_image(self, images):
        return None

    def forward(self, x, t, cond):
        c, u = 0.3 * x + 0.2, 0.1 * x - 0.4
        return u + self.scale * (c - u)


def test_image_guidance_combines_the_two_predictions_in_every_step():
    s = DDIMScheduler(eta=0.0)
    s.set_timesteps(8)
    cond = Condition(images=torch.zeros(2, 3, 4, 4))
    xT = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(0))
    model = Guided()
    res = sample(model, s, cond, 5, x_T=xT, guidance=2.5)
    want = sample(Combined(2.5), s, cond, 5, x_T=xT)
    torch.testing.assert_close(res.points, want.points)
    assert res.nfe == 16 and model.calls == 16
    plain = sample(Guided(), s, cond, 5, x_T=xT, guidance=1.0)
    torch.testing.assert_close(plain.points, sample(Combined(1.0), s, cond, 5, x_T=xT).points)
    assert plain.nfe == 8
    with pytest.raises(ValueError):
        sample(Guided(), s, None, 5, x_T=xT, guidance=2.0)


# ------------------------------------------------------------------------------------------ pdm eval
def test_eval_reports_identification_and_a_photo_blind_set_scores_zero(tmp_path):
    import json

    from pdmcli.data.records import read_record
    from pdmcli.geometry.pointcloud import read_cloud, write_ply

    from builders.eval_run import invoke_eval, make_run

    run = make_run(tmp_path / "a", n_test=4, noise=0.005)
    invoke_eval(["--run", str(run)])
    rec = json.loads((run / "10pct" / "eval" / "metrics.json").read_text())
    inst = rec["instance"]
    # samples = ground truth + small noise: every object is nearest to its own reconstruction
    assert inst["per_category"]["chair"]["identification"] == 1.0
    assert inst["per_category"]["chair"]["chance"] == pytest.approx(0.25)
    assert inst["class_mean"]["ratio"] < 0.5
    gts = [read_record(run / "data" / "objects" / f"chair_test_{i}.npz", ("points",))["points"] for i in range(4)]
    want = np.mean([score_clouds(gts[j], gts[i]).cd for i in range(4) for j in range(4) if i != j])
    assert inst["per_category"]["chair"]["between_cd"] == pytest.approx(want, rel=1e-6)
    # the mean shape predicts one cloud for every object: it identifies none
    assert rec["baseline"]["instance"]["class_mean"]["identification"] == 0.0
    assert rec["baseline"]["instance"]["class_mean"]["ratio"] == pytest.approx(1.0)
    table = (run / "10pct" / "eval" / "table.md").read_text()
    assert "identified↑" in table and "100%" in table

    # the same cloud for every chair (a reconstruction that ignores the photo): identification 0, ratio 1
    same = read_cloud(run / "10pct" / "samples" / "default" / "chair_test_0.ply")
    for i in range(1, 4):
        write_ply(run / "10pct" / "samples" / "default" / f"chair_test_{i}.ply", same)
    invoke_eval(["--run", str(run), "--force"])
    rec = json.loads((run / "10pct" / "eval" / "metrics.json").read_text())
    assert rec["instance"]["per_category"]["chair"]["identification"] == 0.0
    assert rec["instance"]["per_category"]["chair"]["ratio"] == pytest.approx(1.0)
    assert rec["instance"]["per_category"]["car"]["identification"] == 1.0


# ------------------------------------------------------------------------------------------ the image decides
def test_recon_categories_false_builds_the_reconstruction_model_without_a_label():
    from pdmcli.models.config import for_role

    cfg = ModelConfig(preset="custom", dim=32, depth=2, num_groups=8, group_size=8, num_points=N, d_state=4,
                      encoder="none", num_categories=3, recon_categories=False)
    assert for_role(cfg, prior=False).num_categories == 0
    assert for_role(cfg, prior=True).num_categories == 3 and for_role(cfg, prior=True).conditioning == "none"
    kept = ModelConfig(preset="custom", dim=32, depth=2, num_groups=8, group_size=8, num_points=N, d_state=4,
                       encoder="none", num_categories=3)
    assert for_role(kept, prior=False).num_categories == 3


def test_only_the_prior_with_categories_needs_no_label():
    from types import SimpleNamespace as NS

    from pdmcli.errors import UserError
    from pdmcli.inference.reconstructor import category_index

    def model(n):
        return NS(arch=NS(num_categories=n), categories=["airplane", "car", "chair"][:n] if n else [], path="m.pt")

    assert category_index(None, model(0), model(3)) is None          # the photo alone; no DWS then
    assert category_index("car", model(0), model(3)) == 1             # a label given: the prior can be fused
    with pytest.raises(UserError, match="category"):
        category_index("lamp", model(0), model(3))
    with pytest.raises(UserError, match="category NAME"):
        category_index(None, model(3), model(3))                      # a reconstruction model with labels
    assert category_index("car", model(0), None) is None
