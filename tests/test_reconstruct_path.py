"""One ``pdm reconstruct`` path (issue 42): the CLI calls the public ``Reconstructor.reconstruct`` a Python user
calls, and loading a Reconstructor resolves its config once and lists each checkpoint folder once.

``trained_run_source`` (conftest.py): the shared tiny trained run, read only (reconstruct writes only --out).
"""

from __future__ import annotations

import glob
from collections import Counter
from pathlib import Path

import numpy as np

from pdmcli.cli import run_cli
from pdmcli.geometry.pointcloud import read_cloud

FAST = ["--split", "100pct", "--sampler", "ddim", "--steps", "3"]


def _render(run: Path) -> Path:
    return Path(sorted(glob.glob(str(run.parent / "r2n2" / "**" / "rendering" / "00.png"), recursive=True))[0])


def test_the_cli_writes_the_cloud_of_the_public_reconstruct(trained_run_source, tmp_path, monkeypatch, capsys):
    """``pdm reconstruct IMAGE`` goes through ``Reconstructor.reconstruct`` once, with the CLI's options, and its
    .ply holds that call's points; the notes the call makes (here: the render's own camera row) reach stdout."""
    from pdmcli.inference.reconstructor import Reconstructor

    calls = []
    real = Reconstructor.reconstruct

    def recorded(self, image, **kw):
        res = real(self, image, **kw)
        calls.append((Path(image), kw, res.points.numpy().copy()))
        return res

    monkeypatch.setattr(Reconstructor, "reconstruct", recorded)
    render, out = _render(trained_run_source), tmp_path / "c.ply"
    capsys.readouterr()
    assert run_cli(["reconstruct", str(render), "--run", str(trained_run_source), *FAST, "--seed", "4",
                    "--out", str(out)]) == 0
    stdout = " ".join(capsys.readouterr().out.split())
    assert len(calls) == 1, calls
    image, kw, points = calls[0]
    assert image == render and kw["seed"] == 4 and kw["category"] is None
    assert np.array_equal(read_cloud(out), points)
    assert "camera: the render's own R2N2 row" in stdout


def test_loading_resolves_the_config_once_and_lists_each_checkpoint_folder_once(trained_run_source, monkeypatch):
    """``Reconstructor.from_run`` with ``--sampler`` / ``--steps``: one ``resolve_config`` call, whose config is
    the one resolving the sampler's overrides with the rest gives (the naive twin); the split's recon and prior
    folders are listed once each, and both models are loaded."""
    import pdmcli.checkpoint as checkpoint
    import pdmcli.inference.loading as loading
    import pdmcli.inference.reconstructor as reconstructor
    from pdmcli.config import resolve_config
    from pdmcli.rundir import RunDir

    resolved, listed = [], Counter()
    real_resolve, real_list = reconstructor.resolve_config, checkpoint.list_checkpoints

    def counting_resolve(*a, **kw):
        resolved.append(a)
        return real_resolve(*a, **kw)

    def counting_list(directory):
        listed[Path(directory).resolve()] += 1
        return real_list(directory)

    monkeypatch.setattr(reconstructor, "resolve_config", counting_resolve)
    monkeypatch.setattr(checkpoint, "list_checkpoints", counting_list)
    monkeypatch.setattr(loading, "list_checkpoints", counting_list)
    rd = RunDir(trained_run_source)
    rec = reconstructor.Reconstructor.from_run(trained_run_source, "100pct", overrides=["sample.eta=0.5"],
                                               sampler="dpm", steps=4)
    assert len(resolved) == 1, resolved
    twin = resolve_config([], ["sample.eta=0.5", "sample.sampler=dpm", "sample.steps=4"],
                          base=rd.saved_config())
    assert rec.sample_cfg == twin.sample and (rec.sample_cfg.sampler, rec.sample_cfg.steps) == ("dpm", 4)
    assert rec.prior is not None
    for folder in (rd.recon("100pct").checkpoints, rd.prior("100pct").checkpoints):
        assert listed[Path(folder).resolve()] == 1, (folder, listed)


def test_a_render_of_the_run_is_not_told_it_lacks_its_category(trained_run_source, tmp_path, monkeypatch):
    """Without ``category`` the model's note says what a missing one means (here: a prior needing one is not
    fused); a render of the run brings its own category, so that note is not said for it, and the render's
    line is. The same image copied elsewhere is a plain photo: the note is said."""
    import shutil

    from pdmcli.inference.reconstructor import Reconstructor

    missing = "no category: the prior (which needs one) is not fused"
    monkeypatch.setattr(Reconstructor, "category_note", lambda self, category: missing if category is None else None)
    rec = Reconstructor.from_run(trained_run_source, "100pct", sampler="ddim", steps=3)
    render = _render(trained_run_source)
    said: list[str] = []
    rec.reconstruct(render, note=said.append)
    assert missing not in said and any(line.startswith("this is the render of") for line in said), said
    copy = shutil.copy(render, tmp_path / "photo.png")
    said.clear()
    rec.reconstruct(copy, note=said.append)
    assert missing in said, said
