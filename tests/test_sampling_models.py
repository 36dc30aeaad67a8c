"""``load_for_sampling``: the one loader (and the one set of checks) of a reconstruction model and its DWS
prior, shared by ``pdm sample`` and ``pdm reconstruct``; each check directly, and through both CLIs (exit 2,
one line, nothing written)."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import pytest

from pdmcli.errors import CheckpointError, UserError

from builders.trained_run import TINY


def _cfg():
    from pdmcli.config import resolve_config

    return resolve_config([], TINY)


def write_model(folder: Path, *, prior: bool = False, num_points: int = 256, categories: tuple[str, ...] = ("chair",),
                num_categories: int = 0, prediction: str = "epsilon", step: int = 6) -> Path:
    """A freshly initialised tiny model saved as ``pdm train`` saves one (``folder/checkpoints/step-*.pt``, the
    same keys), without training: the checks read only its architecture, diffusion and categories."""
    from pdmcli.checkpoint import save_checkpoint
    from pdmcli.configtools import to_dict
    from pdmcli.models.pdm import build_model

    cfg = _cfg()
    arch = dataclasses.replace(cfg.model, num_points=num_points, num_categories=num_categories,
                               conditioning="none" if prior else "image")
    diffusion = dataclasses.replace(cfg.diffusion, prediction=prediction)
    state = {"kind": "prior" if prior else "recon", "split": "100pct", "arch": to_dict(arch),
             "diffusion": to_dict(diffusion), "categories": list(categories), "normalization": None,
             "model": build_model(arch).state_dict()}
    return save_checkpoint(folder / "checkpoints", step, state)


def _load(recon, prior=None, **kw):
    from pdmcli.inference.loading import load_for_sampling

    return load_for_sampling(recon, prior, **kw)


def _one_line(err: pytest.ExceptionInfo) -> str:
    """The line the CLI prints for ``err`` (its options worded ``--no-dws``; ``str(err)`` names them neutrally)."""
    msg = err.value.cli_message
    assert "\n" not in msg and "\n" not in str(err.value) and isinstance(err.value, UserError)
    return msg


def test_matching_models_load_and_a_missing_prior_means_no_dws(tmp_path):
    r = write_model(tmp_path / "recon")
    p = write_model(tmp_path / "prior", prior=True)
    both = _load(tmp_path / "recon", tmp_path / "prior")
    assert both.recon.path == r and both.prior.path == p
    assert both.recon.arch.conditioning == "image" and both.prior.arch.conditioning == "none"
    assert _load(tmp_path / "recon").prior is None                    # DWS off: the prior is not even read
    (tmp_path / "untrained").mkdir()
    assert _load(tmp_path / "recon", tmp_path / "untrained").prior is None   # no prior trained: no DWS, no error
    assert _load(r).recon.path == r                                   # a checkpoint file works as well


@pytest.mark.parametrize("prior_kw,pattern", [
    ({"num_points": 128}, r"(\S+step-\d+\.pt) samples 128 points but \S+ 256; retrain the prior"),
    ({"prediction": "v"}, r"(\S+step-\d+\.pt) predicts v but \S+ epsilon; retrain the prior"),
    ({"prior": False}, r"(\S+step-\d+\.pt) is an image-conditioned model, not the unconditional prior; retrain"),
])
def test_a_prior_that_cannot_be_fused_is_refused_naming_it(tmp_path, prior_kw, pattern):
    write_model(tmp_path / "recon")
    bad = write_model(tmp_path / "prior", **{"prior": True, **prior_kw})
    with pytest.raises(CheckpointError) as err:
        _load(tmp_path / "recon", tmp_path / "prior")
    msg = _one_line(err)
    m = re.match(pattern, msg)
    assert m and m.group(1) == str(bad), msg
    assert msg.endswith("(pdm train --prior --split 100pct) on the same data and model settings, or pass --no-dws")


def test_category_lists_must_agree_when_both_models_embed_categories(tmp_path):
    write_model(tmp_path / "recon", categories=("car", "chair"), num_categories=2)
    write_model(tmp_path / "same", prior=True, categories=("car", "chair"), num_categories=2)
    assert _load(tmp_path / "recon", tmp_path / "same").prior.categories == ["car", "chair"]
    # The same names in another order: category id 0 would mean a car to one model and a chair to the other.
    write_model(tmp_path / "swapped", prior=True, categories=("chair", "car"), num_categories=2)
    with pytest.raises(CheckpointError) as err:
        _load(tmp_path / "recon", tmp_path / "swapped")
    assert re.fullmatch(r"\S+swapped/checkpoints/step-\d+\.pt and \S+recon/checkpoints/step-\d+\.pt were trained on "
                        r"different category lists \(chair, car vs car, chair\); retrain the prior .*, or pass "
                        r"--no-dws", _one_line(err))
    # A prior without a category embedding ignores categories: any list fuses.
    write_model(tmp_path / "plain", prior=True, categories=("sofa",), num_categories=0)
    assert _load(tmp_path / "recon", tmp_path / "plain").prior is not None


def test_a_prior_where_the_reconstruction_model_belongs_is_refused(tmp_path):
    p = write_model(tmp_path / "prior", prior=True)
    with pytest.raises(CheckpointError) as err:
        _load(tmp_path / "prior")
    assert _one_line(err) == (f"{p} is the unconditional prior (pdm train --prior), not a reconstruction model; "
                              "pass a checkpoint of pdm train without --prior")


def test_missing_model_names_the_folder_and_the_fix(tmp_path):
    fix = "run `pdm train --run R --split 10pct` first"
    for src in (tmp_path / "absent", tmp_path / "empty"):             # not there, and there but never trained
        (tmp_path / "empty").mkdir(exist_ok=True)
        with pytest.raises(CheckpointError) as err:
            _load(src, missing_fix=fix)
        assert _one_line(err) == f"no trained model in {src}; {fix}"
    # Without a fix (a --checkpoint FILE the user typed) the checkpoint loader's own message stands.
    with pytest.raises(CheckpointError, match=r"checkpoint \S+nope\.pt not found; pass an existing file"):
        _load(tmp_path / "nope.pt")


def _mismatched_prior(run: Path) -> Path:
    """Replace ``run``'s prior by one that samples 128 points (the recon samples 256); returns its file."""
    shutil.rmtree(run / "100pct" / "prior" / "checkpoints")
    return write_model(run / "100pct" / "prior", prior=True, num_points=128)


PRIOR_REFUSED = (r"error: (\S+step-\d+\.pt) samples 128 points but \S+100pct/recon/checkpoints/step-\d+\.pt 256; "
                 r"retrain the prior \(pdm train --prior --split 100pct\) on the same data and model settings, or "
                 r"pass --no-dws")


def _sampling_argv(command: str, run: Path, out: Path) -> list[str]:
    """``pdm sample`` (set ``x`` of 100pct) or ``pdm reconstruct`` of one of the run's renders (to ``out``)."""
    render = sorted((run.parent / "r2n2").rglob("00.png"))[0]
    return {"sample": ["sample", "--run", str(run), "--split", "100pct", "--name", "x"],
            "reconstruct": ["reconstruct", str(render), "--run", str(run), "--split", "100pct",
                            "--out", str(out)]}[command]


@pytest.mark.parametrize("command", ["sample", "reconstruct"])
def test_both_clis_refuse_a_mismatched_prior_with_one_line_exit_2(trained_run, tmp_path, capsys, command):
    from pdmcli.cli import run_cli

    bad = _mismatched_prior(trained_run)
    out = tmp_path / "out" / "r.ply"
    argv = _sampling_argv(command, trained_run, out)
    capsys.readouterr()
    code = run_cli(argv)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1, lines
    m = re.fullmatch(PRIOR_REFUSED, lines[0])
    assert m and m.group(1) == str(bad), lines[0]
    assert not (trained_run / "100pct" / "samples" / "x").exists() and not out.parent.exists()
    # --no-dws (the fix the message names) leaves the prior out, so the same command then succeeds.
    assert run_cli(argv + ["--no-dws"]) == 0


@pytest.mark.parametrize("command", ["sample", "reconstruct"])
def test_a_run_with_the_old_shared_prior_gets_one_line_naming_the_split_prior_to_train(trained_run, tmp_path,
                                                                                      capsys, command):
    """A run trained before per-split priors keeps its one prior in RUN/prior: sampling with DWS is refused
    (exit 2, one line, nothing written) with the command that trains the split's own; --no-dws still works;
    after that command the split's prior is the one fused."""
    from pdmcli.cli import run_cli
    from pdmcli.rundir import RunDir

    rd = RunDir(trained_run)
    shutil.move(rd.prior("100pct").path, rd.shared_prior.path)
    out = tmp_path / "out" / "r.ply"
    argv = _sampling_argv(command, trained_run, out)
    capsys.readouterr()
    assert run_cli(argv) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert lines == [f"error: {rd.shared_prior.path} is one prior shared by every split (an older pdm); the split's "
                     f"own prior is used now: run `pdm train --run {trained_run} --prior --split 100pct` (or sample "
                     "without fusion, --no-dws)"]
    assert not rd.samples_dir("100pct", "x").exists() and not out.parent.exists()
    assert run_cli(argv + ["--no-dws"]) == 0
    # The split's own prior (here: the old one moved where the split's belongs) is then fused.
    shutil.move(rd.shared_prior.path, rd.prior("100pct").path)
    if command == "sample":
        assert run_cli(argv[:-2] + ["--name", "y", "--dws", "--quiet"]) == 0
        index = json.loads(rd.sample_index_path("100pct", "y").read_text())
        assert index["dws"] and index["prior_checkpoint"].startswith("100pct/prior/checkpoints/")
