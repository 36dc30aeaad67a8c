"""The sampling pipeline gives bit-identical clouds to the sampling loop called directly, the way ``pdm sample``
and ``pdm reconstruct`` called it before the pipeline existed: the twins below are those call sites, written out
(the condition built by hand, the scheduler and the fusion plan from the sample config, one generator per
object). ``torch.equal`` / ``np.array_equal``: not a tolerance, the same bits."""

from __future__ import annotations

import glob
import json

import numpy as np
import pytest
import torch

from pdmcli.geometry.pointcloud import read_cloud
from pdmcli.runner import execute

from builders.trained_run import TINY


def _direct_stage_clouds(run, extra) -> dict[str, np.ndarray]:
    """The clouds of ``pdm sample`` on ``run`` (split 100pct) with the overrides ``extra``, computed by calling
    :func:`pdmcli.diffusion.sampling.sample` directly as the stage did before the pipeline."""
    from pdmcli.config import resolve_config
    from pdmcli.data.dataset import PointCloudDataset, collate
    from pdmcli.diffusion.fusion import fusion_plan
    from pdmcli.diffusion.sampling import sample, scheduler_for
    from pdmcli.diffusion.seeding import generator_for
    from pdmcli.models.conditioning import condition_from_batch
    from pdmcli.data.dataset import batch_to
    from pdmcli.inference.loading import load_trained

    sc = resolve_config([], TINY + list(extra)).sample
    recon = load_trained(run / "100pct" / "recon")
    alone = sc.condition == "none"
    prior = load_trained(run / "100pct" / "prior") if (sc.fusion != "none" or alone) else None
    scheduler = scheduler_for(recon.diffusion, sc)
    plan = fusion_plan(sc) if prior is not None and not alone else None
    dataset = PointCloudDataset(run / "data", "test")
    out = {}
    for lo in range(0, len(dataset), sc.batch_size):
        batch = batch_to(collate([dataset[i] for i in range(lo, min(lo + sc.batch_size, len(dataset)))]), "cpu")
        cond = condition_from_batch(batch, conditioning="image", use_category=recon.arch.num_categories > 0)
        pcond = (condition_from_batch(batch, conditioning="none", use_category=True)
                 if prior is not None and prior.arch.num_categories > 0 else None)
        gens = [generator_for(sc.seed, u) for u in batch["uid"]]
        if alone:
            res = sample(prior.model, scheduler, pcond, prior.arch.num_points, generator=gens,
                         center_noise=sc.center_noise)
        else:
            res = sample(recon.model, scheduler, cond, recon.arch.num_points,
                         prior=prior.model if plan is not None else None, prior_cond=pcond, fusion=plan,
                         generator=gens, center_noise=sc.center_noise, guidance=sc.guidance,
                         silhouette=sc.silhouette)
        for b, uid in enumerate(batch["uid"]):
            out[uid] = res.points[b].float().cpu().numpy()
    return out


@pytest.mark.parametrize("extra", [
    [],                                                          # DWS, the default
    ["sample.fusion=bdm", "sample.center_noise=true"],
    ["sample.fusion=none", "sample.guidance=2.0"],
    ["sample.silhouette=0.5"],                                   # silhouette guidance, DWS
    ["sample.condition=none"],                                   # the split's prior alone
])
def test_pdm_sample_writes_the_clouds_of_the_direct_sampling_loop(trained_run, extra):
    from pdmcli.stages.sample import STAGE as SAMPLE

    execute(SAMPLE, run=trained_run, overrides=TINY + extra, key="sample:100pct:t",
            params={"split": "100pct", "name": "t"}, clean=["100pct/samples/t"])
    d = trained_run / "100pct" / "samples" / "t"
    rows = json.loads((d / "index.json").read_text())["objects"]
    expected = _direct_stage_clouds(trained_run, extra)
    assert sorted(r["uid"] for r in rows) == sorted(expected) and len(expected) == 2
    for r in rows:
        assert np.array_equal(read_cloud(d / r["file"]), expected[r["uid"]]), r["uid"]


def _direct_reconstruct(rec, framed, seeds):
    """``Reconstructor._sample_batch`` as it was before the pipeline: the Condition built by hand from the framed
    photos (no categories in the tiny run), the prior fused by the sample config's plan."""
    from pdmcli.diffusion.fusion import fusion_plan
    from pdmcli.diffusion.sampling import sample, scheduler_for
    from pdmcli.diffusion.seeding import generator_for
    from pdmcli.geometry.cameras import Camera
    from pdmcli.models.conditioning import Condition

    recon, prior = rec.recon, rec.prior
    norm = recon.normalization or {"mean": [0.0, 0.0, 0.0], "scale": 1.0}
    cams = []
    for f in framed:
        c = f.camera.fold_normalization(norm["mean"], norm["scale"])
        cams.append(Camera(c.R, c.T, c.K, c.image_size))
    images = torch.stack([torch.from_numpy(f.crop_rgb.copy()).permute(2, 0, 1).float().div(255.0) for f in framed])
    masks = torch.stack([torch.from_numpy(f.crop_mask.astype("float32"))[None] for f in framed])
    cond = Condition(images=images, features=None, camera=Camera.stack(cams), mask=masks, category=None)
    res = sample(recon.model, scheduler_for(recon.diffusion, rec.sample_cfg), cond, recon.arch.num_points,
                 prior=prior.model, prior_cond=None, fusion=fusion_plan(rec.sample_cfg),
                 generator=[generator_for("reconstruct", s) for s in seeds],
                 center_noise=rec.sample_cfg.center_noise, guidance=rec.sample_cfg.guidance,
                 silhouette=rec.sample_cfg.silhouette)
    return res.points.float().cpu()


@pytest.mark.parametrize("extra", [[], ["sample.silhouette=1.0"]])
def test_reconstructor_gives_the_clouds_of_the_direct_sampling_loop(trained_run, extra):
    from pdmcli.inference.reconstructor import Reconstructor

    renders = sorted(glob.glob(str(trained_run.parent / "r2n2" / "**" / "rendering" / "00.png"), recursive=True))
    rec = Reconstructor.from_run(trained_run, "100pct", overrides=["sample.sampler=ddim", "sample.steps=5", *extra])
    assert rec.sample_cfg.silhouette == (1.0 if extra else 0.0)
    assert rec.prior is not None
    framed = [rec.frame(p, segment=False) for p in renders[:3]]
    got = rec.reconstruct_many(framed, seeds=[3, 4, 5], batch_size=2)
    want = torch.cat([_direct_reconstruct(rec, framed[:2], [3, 4]), _direct_reconstruct(rec, framed[2:], [5])])
    assert all(r.dws for r in got)
    for b, r in enumerate(got):
        assert torch.equal(r.points, want[b]), b


def _tiny_models():
    """A freshly initialised tiny reconstruction model with a category embedding and its prior (the TINY network),
    wrapped as the loader returns them; a collated batch of two random photos."""
    import dataclasses
    from types import SimpleNamespace

    from pdmcli.config import resolve_config
    from pdmcli.geometry.cameras import Camera, camera_from_r2n2
    from pdmcli.models.pdm import build_model

    cfg = resolve_config([], TINY + ["sample.steps=4"])
    arch = dataclasses.replace(cfg.model, num_categories=2)
    torch.manual_seed(0)
    recon = build_model(arch).eval()
    prior = build_model(dataclasses.replace(arch, conditioning="none")).eval()
    wrap = lambda m, a: SimpleNamespace(model=m, arch=a, diffusion=cfg.diffusion)  # noqa: E731
    g = torch.Generator().manual_seed(1)
    batch = {"image": torch.rand(2, 3, 224, 224, generator=g), "mask": torch.ones(2, 1, 224, 224),
             "camera": Camera.stack([camera_from_r2n2(30.0, 25.0, 0.8, image_size=224)] * 2),
             "category": torch.tensor([0, 1])}
    return cfg, wrap(recon, arch), wrap(prior, dataclasses.replace(arch, conditioning="none")), batch


@pytest.mark.parametrize("condition", ["image", "none"])
def test_pipeline_modes_match_the_direct_loop_for_a_model_with_categories(condition):
    """The withheld-image reference (no prior) and the image mode without fusion (``fuse=False``) as the old call
    sites wrote them, and the pipeline's own refusal of a prior without a plan."""
    from pdmcli.diffusion.sampling import sample, scheduler_for
    from pdmcli.inference.pipeline import SamplingPipeline
    from pdmcli.models.conditioning import Condition

    cfg, recon, prior, batch = _tiny_models()
    gens = lambda: [torch.Generator().manual_seed(s) for s in (7, 8)]  # noqa: E731
    sched = scheduler_for(recon.diffusion, cfg.sample)
    cond = Condition(images=batch["image"], camera=batch["camera"], mask=batch["mask"], category=batch["category"])
    if condition == "none":
        pipe = SamplingPipeline.from_models(recon, None, cfg.sample, condition="none")
        got = pipe.sample(*pipe.conditions(batch)[:1], gens())
        want = sample(recon.model, sched, cond._replace(keep_image=torch.zeros(2, dtype=torch.bool)), 256,
                      generator=gens())
    else:
        pipe = SamplingPipeline.from_models(recon, prior, cfg.sample)
        c, pc = pipe.conditions(batch)
        assert torch.equal(pc.category, batch["category"]) and pipe.fused
        got = pipe.sample(c, gens(), prior_cond=pc, fuse=False)
        want = sample(recon.model, sched, cond, 256, generator=gens(), guidance=cfg.sample.guidance)
        fused = pipe.sample(c, gens(), prior_cond=pc)
        assert fused.nfe > got.nfe and not torch.equal(fused.points, got.points)
    assert torch.equal(got.points, want.points) and got.nfe == want.nfe
    with pytest.raises(ValueError, match="both a prior network and a fusion plan"):
        SamplingPipeline(recon.model, sched, 256, prior=prior.model)


class _StubPipeline:
    """A pipeline whose cloud of an object is 4 points drawn from the object's generator (what the real one's
    noise is drawn from): the set's bookkeeping, without a network."""

    steps = 3

    def __init__(self):
        self.calls = []

    def conditions(self, batch):
        return None, None

    def sample(self, cond, generators, *, prior_cond=None):
        from pdmcli.diffusion.sampling import SampleResult

        self.calls.append(len(generators))
        return SampleResult(torch.stack([torch.randn(4, 3, generator=g) for g in generators]), 7)


def test_write_sample_set_resumes_batches_and_writes_each_objects_own_cloud(trained_run_source, tmp_path):
    from pdmcli.data.dataset import PointCloudDataset
    from pdmcli.diffusion.seeding import derive_seed, generator_for
    from pdmcli.inference.dataset_sampling import write_sample_set
    from pdmcli.samplesets.index import read_sample_index

    ds = PointCloudDataset(trained_run_source / "data", "test")
    out, index = tmp_path / "set", tmp_path / "set" / "index.json"
    header = {"name": "t", "settings": {"seed": 5}}
    run = lambda pipe, **kw: write_sample_set(pipe, ds, out, index, header, seed=5, sampler="ddim",  # noqa: E731
                                              batch_size=kw.pop("batch_size", 2), device="cpu", **kw)
    first = _StubPipeline()
    assert run(first, limit=1) == (1, 1, 7) and first.calls == [1]
    mtime = (out / f"{ds.uids[0]}.ply").stat().st_mtime_ns
    rest = _StubPipeline()
    assert run(rest) == (2, 1, 7) and rest.calls == [1]           # the finished object is kept
    assert (out / f"{ds.uids[0]}.ply").stat().st_mtime_ns == mtime
    idx = read_sample_index(index, fix="-")
    assert [r.uid for r in idx.rows] == ds.uids and idx.get("batch_size") == 2 and idx.get("device")
    for r in idx.rows:
        assert r.seed == derive_seed(5, r.uid) and (r.nfe, r.steps, r.sampler) == (7, 3, "ddim")
        want = torch.randn(4, 3, generator=generator_for(5, r.uid)).numpy()
        assert np.array_equal(read_cloud(idx.cloud_path(r)), want)
    again = _StubPipeline()
    header["settings"] = {"seed": 6}                               # another setting: everything again
    assert run(again, batch_size=1) == (2, 2, 7) and again.calls == [1, 1]
    nothing = _StubPipeline()
    assert run(nothing) == (2, 0, None) and nothing.calls == []
