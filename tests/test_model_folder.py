"""Weights as this field ships them (issue 40): a model folder (safetensors + config.json) written by ``pdm
export`` / ``Reconstructor.save_pretrained`` and loaded by ``from_pretrained`` / ``pdm reconstruct --checkpoint
DIR`` to the same clouds as the run, nothing unpickled, every bad folder refused in one line; the shipped demo
weights by ``from_pretrained("demo")``; and the package's light public API."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pdmcli.cli import run_cli
from pdmcli.inference import demo_weights

FAST = ["sample.steps=3"]


def _photo(run: Path, tmp_path: Path) -> Path:
    """A render of the run copied out of its dataset folder: a photo like any other (not one of the run's)."""
    src = sorted((run.parent / "r2n2").rglob("rendering/00.png"))[0]
    dst = tmp_path / "photo" / "rendering" / "00.png"
    dst.parent.mkdir(parents=True)
    shutil.copy(src, dst)
    shutil.copy(src.parent / "rendering_metadata.txt", dst.parent)
    return dst


def test_save_pretrained_then_from_pretrained_gives_the_runs_cloud(trained_run_source, tmp_path):
    from pdmcli.inference.model_folder import load_model_folder
    from pdmcli.inference.reconstructor import Reconstructor

    rec = Reconstructor.from_run(trained_run_source, "100pct", overrides=FAST)
    folder = rec.save_pretrained(tmp_path / "model")
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors", "prior.safetensors"]
    config = json.loads((folder / "config.json").read_text())
    assert config["sample"]["steps"] == 3 and config["models"]["recon"]["arch"]["num_points"] == 256
    assert config["normalization"] == rec.normalization
    back = Reconstructor.from_pretrained(folder)
    assert back.steps == 3 and back.prior is not None and back.normalization == rec.normalization
    photo = _photo(trained_run_source, tmp_path)
    a, b = rec.reconstruct(photo, seed=4), back.reconstruct(photo, seed=4)
    assert torch.equal(a.points, b.points) and a.dws and b.dws
    for x, y in zip(rec.recon.model.state_dict().values(), load_model_folder(folder).models.recon.model.state_dict()
                    .values()):
        assert torch.equal(x, y)


@pytest.mark.slow   # two reconstructions through the CLI
def test_pdm_export_then_reconstruct_with_the_folder(trained_run_source, tmp_path, capsys):
    photo = _photo(trained_run_source, tmp_path)
    assert run_cli(["export", "--run", str(trained_run_source), "--out", str(tmp_path / "m")]) == 0
    assert "exported" in capsys.readouterr().out
    common = [str(photo), "--seed", "2", "--set", "sample.steps=3"]
    assert run_cli(["reconstruct", *common, "--run", str(trained_run_source), "--out", str(tmp_path / "a.ply")]) == 0
    assert run_cli(["reconstruct", *common, "--checkpoint", str(tmp_path / "m"), "--out", str(tmp_path / "b.ply")]) == 0
    from pdmcli.geometry.pointcloud import read_cloud

    assert np.array_equal(read_cloud(tmp_path / "a.ply"), read_cloud(tmp_path / "b.ply"))


def _break(folder: Path, how: str) -> None:
    config = json.loads((folder / "config.json").read_text())
    if how == "weights":
        data = bytearray((folder / "model.safetensors").read_bytes())
        data[-1] ^= 1
        (folder / "model.safetensors").write_bytes(bytes(data))
    elif how == "version":
        config["pdm_version"] = "0.0.1"
    elif how == "arch":
        config["models"]["recon"]["arch"]["dim"] = 48       # a tampered config: the weights do not fit it
        config["models"]["recon"]["sha256"] = config["models"]["recon"]["sha256"]
    elif how == "torn":
        (folder / "config.json").write_text("{\"format\": ")
        return
    elif how == "no-prior":
        (folder / "prior.safetensors").unlink()
    (folder / "config.json").write_text(json.dumps(config))


@pytest.mark.parametrize("how,match", [
    ("weights", r"model\.safetensors: its contents are not the ones config\.json records"),
    ("version", r"written by pdm 0\.0\.1, this is pdm"),
    ("arch", r"does not fit its own architecture"),
    ("torn", r"config\.json: not valid JSON"),
    ("no-prior", r"prior\.safetensors: not found, though config\.json lists it"),
])
def test_a_bad_folder_is_refused_in_one_line(trained_run_source, tmp_path, capsys, how, match):
    import re

    from pdmcli.inference.reconstructor import Reconstructor

    folder = Reconstructor.from_run(trained_run_source, "100pct", overrides=FAST).save_pretrained(tmp_path / "m")
    _break(folder, how)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    capsys.readouterr()
    code = run_cli(["reconstruct", str(_photo(trained_run_source, tmp_path)), "--checkpoint", str(folder),
                    "--out", str(tmp_path / "o.ply")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and re.search(match, err[0]), err
    assert not (tmp_path / "o.ply").exists() and before == {p.name: p.read_bytes() for p in folder.iterdir()}


def test_export_refuses_an_out_inside_the_run_or_over_other_files(trained_run_source, tmp_path, capsys):
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    for out, match in ((trained_run_source / "m", "inside the run"), (other, "holding other files")):
        capsys.readouterr()
        assert run_cli(["export", "--run", str(trained_run_source), "--out", str(out)]) == 2
        assert match in capsys.readouterr().err
    assert not (trained_run_source / "m").exists() and [p.name for p in other.iterdir()] == ["notes.txt"]


@pytest.mark.skipif(demo_weights.card() is None, reason="this checkout ships no demo weights")
def test_from_pretrained_demo_loads_the_shipped_weights(trained_run_source, tmp_path):
    from pdmcli.errors import UserError
    from pdmcli.inference.reconstructor import Reconstructor

    rec = Reconstructor.from_pretrained("demo", overrides=["sample.steps=2"])
    assert rec.recon.step == demo_weights.card()["models"]["100pct"]["step"] and rec.prior is not None
    assert rec.steps == 2 and rec.sample_cfg.guidance == 2.0           # the demo preset's sampler, overridden
    shipped = json.loads((Path(demo_weights.__file__).parent.parent / "assets" / "demo" / "100pct" / "config.json")
                         .read_text())
    assert rec.photo_normalization("chair") == shipped["normalization"]["categories"]["chair"]
    assert set(shipped["normalization"]["categories"]) == {"airplane", "car", "chair"}
    res = rec.reconstruct(_photo(trained_run_source, tmp_path), category="chair", seed=0)
    assert tuple(res.points.shape) == (512, 3) and torch.isfinite(res.points).all() and res.dws
    assert Reconstructor.from_pretrained("demo", "10pct").recon.split == "10pct"
    with pytest.raises(UserError, match="not '50pct'"):
        Reconstructor.from_pretrained("demo", "50pct")


def test_import_pdmcli_is_light_and_offers_the_api():
    code = ("import sys, pdmcli; light = 'torch' not in sys.modules; names = set(dir(pdmcli)); "
            "from pdmcli import Reconstructor, Reconstruction, read_cloud, write_ply, score_clouds; "
            "print(light, {'Reconstructor', 'Reconstruction', 'read_cloud', 'write_ply', 'score_clouds'} <= names, "
            "Reconstructor.__name__, score_clouds.__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True", "True", "Reconstructor", "pdmcli.eval.metrics"]
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        import pdmcli

        pdmcli.nothing
