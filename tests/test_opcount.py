"""bench/opcount.py's op counter on hand-countable functions, and one counted network call."""

from __future__ import annotations

import torch

from bench import opcount


def test_the_counter_counts_each_dispatched_op_by_name():
    x, w, b = torch.randn(4, 3), torch.randn(3, 2), torch.randn(2)
    with opcount.OpCounter() as c:
        y = torch.relu(x @ w + b).sum()                 # mm, add, relu, sum
        z = x.t()                                       # a view is an op too
        for _ in range(5):
            z.add_(1.0)                                 # five in-place adds
    assert dict(c.ops) == {"mm": 1, "add": 1, "relu": 1, "sum": 1, "t": 1, "add_": 5} and c.total == 10
    assert float(y) >= 0                                 # outside the block: not counted
    assert c.total == 10


def test_a_network_call_is_counted_on_both_paths():
    """The demo preset's call: the accelerator path issues fewer ops than the CPU path, and a second count of
    the same call gives the same number (the count does not depend on the data)."""
    model, inputs = opcount.build_call("pdmcli", "demo")
    fast = opcount.count_call("pdmcli", model, inputs, accelerator=True)
    again = opcount.count_call("pdmcli", model, inputs, accelerator=True)
    cpu = opcount.count_call("pdmcli", model, inputs, accelerator=False)
    assert fast.ops == again.ops and 0 < fast.total < cpu.total
    assert fast.ops["argmax"] == model.cfg.num_groups - 1  # FPS: one argmax per step after the first
