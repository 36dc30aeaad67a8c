"""Config validation: unknown keys, wrong types, overrides, range checks — on small local dataclasses."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest

from pdmcli.configtools import deep_merge, from_dict, parse_override, stable_hash, to_dict
from pdmcli.errors import ConfigError


@dataclass
class Inner:
    lr: float = 1e-3
    steps: int = 10
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    mode: Literal["a", "b"] = "a"
    name: str = "x"
    on: bool = True

    def __post_init__(self):
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")


@dataclass
class Outer:
    seed: int = 0
    train: Inner = field(default_factory=Inner)


def test_roundtrip_defaults():
    cfg = from_dict(Outer, to_dict(Outer()))
    assert cfg == Outer()


def test_unknown_key_names_dotted_path_and_suggestion():
    with pytest.raises(ConfigError) as err:
        from_dict(Outer, {"train": {"lrr": 0.1}})
    msg = str(err.value)
    assert "'train.lrr' is unknown; did you mean 'train.lr'?" in msg
    assert "\n" not in msg


def test_unknown_top_level_key():
    with pytest.raises(ConfigError, match=r"'trian' is unknown; did you mean 'train'"):
        from_dict(Outer, {"trian": {}})


@pytest.mark.parametrize("section,value,expect", [
    ({"steps": "ten"}, None, "must be an integer"),
    ({"steps": 1.5}, None, "must be an integer"),
    ({"steps": True}, None, "must be an integer"),
    ({"lr": "fast"}, None, "must be a number"),
    ({"on": "yes"}, None, "must be true or false"),
    ({"mode": "c"}, None, "must be one of"),
    ({"betas": 0.9}, None, "must be a list"),
    ({"betas": [0.9, "x"]}, None, r"train.betas\[1\]"),
])
def test_wrong_types(section, value, expect):
    with pytest.raises(ConfigError, match=expect):
        from_dict(Outer, {"train": section})


def test_int_accepted_for_float_and_integral_float_for_int():
    cfg = from_dict(Outer, {"train": {"lr": 1, "steps": 20.0}})
    assert cfg.train.lr == 1.0 and isinstance(cfg.train.lr, float)
    assert cfg.train.steps == 20 and isinstance(cfg.train.steps, int)


def test_post_init_range_check_becomes_config_error():
    with pytest.raises(ConfigError, match=r"config section 'train': steps must be >= 0"):
        from_dict(Outer, {"train": {"steps": -1}})


@pytest.mark.parametrize("text,expected", [
    ("train.lr=3e-4", {"train": {"lr": 3e-4}}),
    ("train.lr=0.5", {"train": {"lr": 0.5}}),
    ("train.steps=7", {"train": {"steps": 7}}),
    ("train.on=false", {"train": {"on": False}}),
    ("train.betas=[0.5, 0.6]", {"train": {"betas": [0.5, 0.6]}}),
    ("train.name=hello world", {"train": {"name": "hello world"}}),
    ("seed=3", {"seed": 3}),
])
def test_parse_override(text, expected):
    assert parse_override(text) == expected


@pytest.mark.parametrize("bad", ["train.lr", "=3", "train..lr=3"])
def test_parse_override_rejects(bad):
    with pytest.raises(ConfigError):
        parse_override(bad)


def test_override_then_validate():
    merged = deep_merge(to_dict(Outer()), parse_override("train.lr=3e-4"))
    assert from_dict(Outer, merged).train.lr == pytest.approx(3e-4)
    assert merged["train"]["steps"] == 10  # untouched siblings survive the merge


def test_stable_hash_changes_with_values_only():
    a, b = Outer(), Outer()
    assert stable_hash(a) == stable_hash(b)
    b.train.lr = 0.5
    assert stable_hash(a) != stable_hash(b)
