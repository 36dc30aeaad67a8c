"""``configs/reference.yaml`` builds the reference code's network: counted module by module against the
parameter shapes of its source (NWUzhouwei/PDM: experiments/model/mamba3d/models/Mamba3D.py and
bimamba_ssm/modules/mamba_simple.py, the frozen ViT of feature_model.py), its total is the paper's 56.34 M, and
``pdm eval``'s efficiency table shows it. The default and the reference's flip alone are counted too (the
figures docs/fidelity.md quotes)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from pdmcli.config import resolve_config
from pdmcli.models.encoders import RANDOM_WEIGHTS
from pdmcli.models.pdm import build_model, count_parameters

# ---------------------------------------------------------------------------------------------- the reference
# Parameter shapes written down from the reference's source (trans_dim 384, depth 12, encoder_dims 384,
# group_size 32, num_group 128, k 4, bimamba "v4" with d_state 16, d_conv 4, expand 2, dt_rank ceil(384/16) =
# 24; per-point input 3 xyz + 3 RGB + 384 ViT features = 390, use_mask false; HFINet on blocks 3, 7, 11).
D, INNER, RANK, STATE = 384, 768, 24, 16
VIT_BLOCK = [(D,), (D,), (3 * D, D), (3 * D,), (D, D), (D,), (D,), (D,), (4 * D, D), (4 * D,), (D, 4 * D), (D,)]
REFERENCE: dict[str, list[tuple[int, ...]]] = {
    # FeatureModel: timm VisionTransformer(img_size=224, patch_size=16, embed_dim=384, depth=12, num_heads=6,
    # num_classes=0): patch_embed.proj, cls_token, pos_embed, blocks (norm1, attn.qkv, attn.proj, norm2,
    # mlp.fc1, mlp.fc2), norm; the MSN head "fc." is dropped and fc is an Identity.
    "image encoder": [(D, 3, 16, 16), (D,), (1, 1, D), (1, 197, D)] + VIT_BLOCK * 12 + [(D,), (D,)],
    # Encoder: first_conv Conv1d(390, 128) BN(128) Conv1d(128, 256); second_conv Conv1d(512, 512) BN(512)
    # Conv1d(512, 384)
    "patch encoder": [(128, 390, 1), (128,), (128,), (128,), (256, 128, 1), (256,),
                      (512, 512, 1), (512,), (512,), (512,), (D, 512, 1), (D,)],
    "centre position embedding": [(128, 3), (128,), (D, 128), (D,)],               # pos_embed
    "timestep embedding": [(D, D), (D,), (D, D), (D,)],                            # embedf
    # Mamba3DBlock: adaLN_modulation Linear(384, 6 * 384)
    "block adaLN": [(6 * D, D), (6 * D,)],
    "block norms": [(D,), (D,), (D,), (D,)],                                       # norm1, norm2 (affine)
    # LNPBlock: K_Norm affine_alpha_feat / affine_beta_feat (1, 1, 1, 2C), pre_norm_ft LayerNorm(2C),
    # Post_ShareMLP Conv1d(2C, C)
    "block LGA": [(1, 1, 1, 2 * D), (1, 1, 1, 2 * D), (2 * D,), (2 * D,), (D, 2 * D, 1), (D,)],
    # Mamba(bimamba_type="v4"): in_proj (no bias), conv1d, x_proj, dt_proj, A_log, D, then the _b copies of
    # A_log, conv1d, x_proj, dt_proj, D; out_proj (no bias)
    "block mixer": [(2 * INNER, D),
                    (INNER, 1, 4), (INNER,), (RANK + 2 * STATE, INNER), (INNER, RANK), (INNER,), (INNER, STATE),
                    (INNER,),
                    (INNER, STATE), (INNER, 1, 4), (INNER,), (RANK + 2 * STATE, INNER), (INNER, RANK), (INNER,),
                    (INNER,),
                    (D, INNER)],
    "HFINet norm": [(D,), (D,)],                                                   # norm, shared by the levels
    # PointNetFeaturePropagation(in_channel=1152 + 3, mlp=[1536, 1024]): Conv1d + BN per layer
    "HFINet propagation": [(1536, 1155, 1), (1536,), (1536,), (1536,), (1024, 1536, 1), (1024,), (1024,), (1024,)],
    # convs1 Conv1d(3328, 1024), bns1, convs2 Conv1d(1024, 256), bns2, convs3 Conv1d(256, 3)
    "HFINet head": [(1024, 3328, 1), (1024,), (1024,), (1024,), (256, 1024, 1), (256,), (256,), (256,),
                    (3, 256, 1), (3,)],
}
PER_BLOCK = ("block adaLN", "block norms", "block LGA", "block mixer")
PAPER_M = 56.34


def reference_count(group: str) -> int:
    n = sum(math.prod(s) for s in REFERENCE[group])
    return n * 12 if group in PER_BLOCK else n


def _model(preset=None, overrides=()):
    cfg = resolve_config([preset] if preset else [], list(overrides))
    return build_model(dataclasses.replace(cfg.model, encoder_weights=RANDOM_WEIGHTS))


def _count(modules) -> int:
    return sum(p.numel() for m in modules for p in m.parameters())


def pdm_groups(model) -> dict[str, int]:
    """pdm's parameters in the reference's groups (the module each group corresponds to)."""
    blocks = list(model.blocks)
    dec = model.decoder
    return {
        "image encoder": _count([model.encoder]),
        "patch encoder": _count([model.tokenizer.patch_embed]),
        "centre position embedding": _count([model.tokenizer.pos_embed]),
        "timestep embedding": _count([model.time_embed]),
        "block adaLN": _count([b.modulation for b in blocks]),
        "block norms": _count([b.norm for b in blocks] + [b.norm_lga for b in blocks if hasattr(b, "norm_lga")]),
        "block LGA": _count([b.lga for b in blocks if b.lga is not None]),
        "block mixer": _count([b.ddsm for b in blocks]),
        "HFINet norm": _count([dec.norms]),
        "HFINet propagation": _count([dec.propagation]),
        "HFINet head": _count([dec.head_local, dec.head_global, dec.head]),
    }


@pytest.fixture(scope="module")
def reference_model():
    return _model("reference")


def test_reference_preset_counts_as_the_reference_module_by_module(reference_model):
    got = pdm_groups(reference_model)
    want = {g: reference_count(g) for g in REFERENCE}
    assert got == want
    # nothing of pdm's left outside the groups (no category / image embedding, no extra decoder layer)
    assert sum(got.values()) == count_parameters(reference_model)


def test_reference_preset_is_the_paper_s_56_34_m(reference_model):
    total = count_parameters(reference_model)
    assert total == sum(reference_count(g) for g in REFERENCE) == 56_344_067
    assert abs(total / 1e6 - PAPER_M) <= 0.001 * PAPER_M
    assert count_parameters(reference_model, include_encoder=False) == 34_678_403


def test_the_default_and_the_flip_alone_count_what_fidelity_md_says():
    """docs/fidelity.md's figures: the default 63.36 M, the reference's flip alone 52.74 M (its adaLN and LGA
    are pdm's there), the paper preset 63.95 M, each block's difference from the reference's 2.23 M."""
    default = _model()
    assert round(count_parameters(default) / 1e6, 2) == 63.36
    assert round(count_parameters(_model(overrides=["model.reverse=reference"])) / 1e6, 2) == 52.74
    # configs/paper.yaml: eta with its own projections on the channel-flipped H, tau fed the 387 image channels
    paper = _model("paper")
    assert (paper.cfg.reverse, paper.cfg.hfinet_point_input) == ("channel-input", "all")
    assert count_parameters(paper) - count_parameters(default) == 387 * 1536 == 594_432
    per_block = sum(reference_count(g) for g in PER_BLOCK) // 12
    assert per_block == 2_229_888
    assert sum(p.numel() for p in default.blocks[0].parameters()) == 2_814_336


def test_pdm_eval_s_efficiency_table_shows_56_34(reference_model):
    from pdmcli.eval.efficiency import ParameterCounts, efficiency_report, efficiency_table_md
    from pdmcli.samplesets.index import parse_sample_index

    total = count_parameters(reference_model)
    counts = ParameterCounts(total, total - count_parameters(reference_model, include_encoder=False))
    index = parse_sample_index({"objects": [{"uid": "a", "sampler": "ddpm", "steps": 1000, "nfe": 1080,
                                             "seconds": 1.0}], "fusion": "bdm"})
    table = efficiency_table_md(efficiency_report(index, counts).to_record())
    assert "| parameters (M) | 56.34 | 56.34 |" in table
    assert "| sampler | ddpm + BDM |" in table


@pytest.mark.slow  # one PDM-B training step, one sample, one eval through the CLI (about 20 CPU-seconds)
def test_pdm_eval_of_a_run_trained_with_the_reference_preset_shows_56_34(trained_run_source, tmp_path, capsys):
    import json
    import shutil

    from pdmcli.cli import run_cli
    from pdmcli.rundir import RunDir

    run = tmp_path / "run"
    shutil.copytree(trained_run_source / "data", run / "data")
    # random encoder weights (no MSN file here) and the tiny data's 512 points: neither changes the count
    small = ["--set", "model.encoder_weights=random", "--set", "model.num_points=512", "--set", "device=cpu"]
    assert run_cli(["train", "--run", str(run), "--split", "100pct", "--config", "reference", *small,
                    "--set", "train.steps=1", "--set", "train.batch_size=2", "--set", "train.warmup_steps=1",
                    "--quiet"]) == 0
    assert run_cli(["sample", "--run", str(run), "--split", "100pct", "--sampler", "ddim", "--steps", "1",
                    "--limit", "1", "--no-dws", "--quiet"]) == 0
    capsys.readouterr()
    assert run_cli(["eval", "--run", str(run), "--split", "100pct", "--set", "eval.baseline=false"]) == 0
    out = capsys.readouterr().out
    assert any("parameters (M)" in line and line.count("56.34") == 2 for line in out.splitlines()), out
    metrics = json.loads(RunDir(run).eval_files("100pct", "ddim1").metrics.read_text())
    assert metrics["efficiency"]["parameters_m"] == 56.344
