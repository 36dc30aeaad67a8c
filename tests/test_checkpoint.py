"""Checkpoints: RNG round trip, safe loading (a pickle payload never runs), keep_last, corrupt fallback."""

from __future__ import annotations

import pickle
import random

import numpy as np
import pytest
import torch

from pdmcli.checkpoint import (capture_rng, check_architecture, export_safetensors, list_checkpoints,
                               load_checkpoint, load_latest, restore_rng, save_checkpoint)
from pdmcli.errors import CheckpointError


def _draws():
    return (random.random(), float(np.random.rand()), float(torch.rand(1)), float(np.random.randn()))


def test_rng_states_round_trip_through_a_checkpoint(tmp_path):
    random.seed(1); np.random.seed(2); torch.manual_seed(3)
    _draws()
    np.random.randn()  # leave a cached gaussian in numpy's state
    save_checkpoint(tmp_path, 5, {"rng": capture_rng()})
    expected = _draws()
    _draws(); _draws()  # move every generator on
    restore_rng(load_checkpoint(list_checkpoints(tmp_path)[-1])["rng"])
    assert _draws() == expected


def test_a_checkpoint_mapped_to_a_device_keeps_its_rng_states_on_the_host(tmp_path, monkeypatch):
    """A CUDA run resumes with ``map_location=device``: the weights go there, the RNG states must not
    (``torch.set_rng_state`` takes CPU byte tensors only). ``meta`` stands in for the GPU; the checkpoint also
    holds the CUDA generators' states as a CUDA run writes them, restored through a stand-in of
    ``torch.cuda.set_rng_state_all`` that, like the real one, wants host byte tensors."""
    torch.manual_seed(3)
    model = torch.nn.Linear(4, 3)
    rng = capture_rng()
    rng["cuda"] = [torch.get_rng_state().clone()]
    save_checkpoint(tmp_path, 1, {"model": model.state_dict(), "rng": rng})
    expected = _draws()
    data = load_checkpoint(list_checkpoints(tmp_path)[-1], map_location="meta")
    assert {t.device.type for t in data["model"].values()} == {"meta"}
    assert data["rng"]["torch"].device.type == "cpu" and data["rng"]["cuda"][0].device.type == "cpu"
    restored = []

    def set_rng_state_all(states):
        assert all(s.device.type == "cpu" and s.dtype == torch.uint8 for s in states)
        restored.extend(states)

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", set_rng_state_all)
    _draws()
    restore_rng(data["rng"])
    assert _draws() == expected and len(restored) == 1


def test_model_and_optimizer_round_trip(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(4, 3)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    model(torch.randn(8, 4)).sum().backward()
    opt.step()
    path = save_checkpoint(tmp_path, 1, {"model": model.state_dict(), "optimizer": opt.state_dict(),
                                         "config": {"model": {"dim": 4}}, "extra": {"epoch": 0, "pos": 3}})
    data = load_checkpoint(path)
    m2 = torch.nn.Linear(4, 3)
    m2.load_state_dict(data["model"])
    o2 = torch.optim.AdamW(m2.parameters(), lr=1e-2)
    o2.load_state_dict(data["optimizer"])
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), m2.state_dict().values()))
    assert torch.equal(opt.state_dict()["state"][0]["exp_avg"], o2.state_dict()["state"][0]["exp_avg"])
    assert data["step"] == 1 and data["extra"] == {"epoch": 0, "pos": 3}


class _Payload:
    def __reduce__(self):
        import os
        return (os.system, ("touch PAYLOAD_RAN",))


def test_pickle_payload_is_refused_without_running(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    evil = tmp_path / "step-00000001.pt"
    torch.save({"format": "pdm-checkpoint-1", "model": _Payload()}, evil)
    with pytest.raises(CheckpointError, match="pickled code or objects"):
        load_checkpoint(evil)
    assert not (tmp_path / "PAYLOAD_RAN").exists()
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps(_Payload()))
    with pytest.raises(CheckpointError):
        load_checkpoint(raw)
    assert not (tmp_path / "PAYLOAD_RAN").exists()


def test_keep_last_prunes_old_checkpoints(tmp_path):
    for step in (10, 20, 30, 40):
        save_checkpoint(tmp_path, step, {"v": torch.tensor(step)}, keep_last=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step-00000030.pt", "step-00000040.pt"]


def test_truncated_latest_falls_back_to_previous_and_says_so(tmp_path):
    save_checkpoint(tmp_path, 1, {"v": torch.tensor(1)})
    p2 = save_checkpoint(tmp_path, 2, {"v": torch.tensor(2)})
    p2.write_bytes(p2.read_bytes()[: len(p2.read_bytes()) // 2])
    warnings: list[str] = []
    data, path = load_latest(tmp_path, warn=warnings.append)
    assert int(data["v"]) == 1 and path.name == "step-00000001.pt"
    assert len(warnings) == 1 and "step-00000002.pt" in warnings[0] and "falling back to step-00000001.pt" in warnings[0]


def test_missing_and_foreign_files(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(1)}, other)
    with pytest.raises(CheckpointError, match="not a pdm checkpoint"):
        load_checkpoint(other)
    assert load_latest(tmp_path / "empty") is None


def test_architecture_mismatch_lists_the_keys():
    check_architecture({"dim": 32, "depth": 2}, {"dim": 32, "depth": 2})
    with pytest.raises(CheckpointError) as err:
        check_architecture({"dim": 32, "depth": 2, "lga": True}, {"dim": 64, "depth": 2, "lga": False})
    msg = str(err.value)
    assert "dim: 32" in msg and "64 requested" in msg and "lga" in msg and "depth" not in msg


def test_safetensors_export_round_trip(tmp_path):
    sd = {"a": torch.randn(3, 2), "b": torch.arange(4)}
    export_safetensors(sd, tmp_path / "model.safetensors", {"arch": "tiny"})
    from safetensors import safe_open

    with safe_open(str(tmp_path / "model.safetensors"), framework="pt") as fh:   # what any reader of it runs
        back, meta = {k: fh.get_tensor(k) for k in fh.keys()}, fh.metadata()
    assert torch.equal(back["a"], sd["a"]) and torch.equal(back["b"], sd["b"]) and meta == {"arch": "tiny"}
