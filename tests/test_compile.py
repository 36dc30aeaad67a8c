"""``train.compile``: the compiled forward trains to the eager losses (skipped where torch.compile cannot run)."""

from __future__ import annotations

import pytest
import torch

from pdmcli.atomic import read_jsonl

from builders.stub_trainer import CloudSet, make_trainer


def _compile_works() -> bool:
    try:
        return bool(torch.compile(lambda x: x * 2 + 1)(torch.ones(2)).eq(3).all())
    except Exception:  # no C compiler, an unsupported Python, a backend that fails to build
        return False


@pytest.mark.slow  # builds C++ kernels (quick lane: pytest -m "not slow")
def test_compiled_training_matches_eager(tmp_path):
    if not _compile_works():
        pytest.skip("torch.compile is unavailable here")
    losses = {}
    for name in ("eager", "compiled"):
        torch._dynamo.reset()
        trainer = make_trainer(tmp_path / name, CloudSet(), total=4, log_every=1, val_fraction=0.0,
                               checkpoint_every=100, compile=name == "compiled")
        trainer.fit()
        if name == "compiled":
            assert hasattr(trainer.model, "_compiled_call_impl") and trainer.model._compiled_call_impl is not None
        losses[name] = [r["loss"] for r in read_jsonl(trainer.metrics_path)]
    assert len(losses["eager"]) == 4
    torch.testing.assert_close(torch.tensor(losses["compiled"]), torch.tensor(losses["eager"]), rtol=1e-4,
                               atol=1e-6)
    # State dict names are those of the plain module (checkpoints stay loadable without compile).
    assert all(not k.startswith("_orig_mod") for k in trainer.model.state_dict())
