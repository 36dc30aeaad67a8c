"""The YAML presets in configs/: each starts with the command that uses it, validates, and default.yaml is
exactly the dataclass defaults (so the file and the code can't drift apart)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from pdmcli.config import Config, find_config_file, presets_dir, resolve_config
from pdmcli.configtools import to_dict
from pdmcli.errors import ConfigError

CONFIGS_DIR = Path(__file__).resolve().parents[1] / "configs"  # the checkout's presets (installed: presets_dir())
PRESETS = sorted(CONFIGS_DIR.glob("*.yaml"))


def test_presets_exist():
    names = {p.stem for p in PRESETS}
    assert {"default", "tiny"} <= names


@pytest.mark.parametrize("path", PRESETS, ids=lambda p: p.stem)
def test_preset_header_shows_a_command_and_validates(path: Path):
    first = path.read_text().splitlines()[0]
    assert first.startswith("# ") and ("pdm " in first or "python -m pdmcli" in first), first
    resolve_config([path])


def test_default_yaml_equals_dataclass_defaults():
    data = yaml.safe_load((CONFIGS_DIR / "default.yaml").read_text())
    assert data == to_dict(Config()), "regenerate: python -c 'from pdmcli.config import write_default_yaml; write_default_yaml()'"


def test_preset_by_name_and_unknown_preset():
    assert find_config_file("tiny") == presets_dir() / "tiny.yaml"
    with pytest.raises(ConfigError, match="presets: .*tiny"):
        find_config_file("no-such-preset")


def test_layering_run_config_then_file_then_set(tmp_path):
    extra = tmp_path / "x.yaml"
    extra.write_text("train:\n  lr: 0.5\n  batch_size: 3\n")
    cfg = resolve_config([extra], ["train.lr=0.25"], base={"train": {"batch_size": 7, "grad_clip": 1.0}})
    assert cfg.train.lr == 0.25 and cfg.train.batch_size == 3 and cfg.train.grad_clip == 1.0


def test_the_former_sample_dws_key_reads_as_sample_fusion(tmp_path):
    """``sample.dws: true|false`` (configs and --set of older versions, a run's saved config.yaml) is read as
    ``sample.fusion: dws|none``; giving both in one layer, or a non-boolean, is one clear error."""
    from pdmcli.config import resolve_config
    from pdmcli.errors import ConfigError

    assert resolve_config([], ["sample.dws=false"]).sample.fusion == "none"
    assert resolve_config([], ["sample.dws=true"]).sample.fusion == "dws"
    assert resolve_config([], ["sample.fusion=bdm"]).sample.fusion == "bdm"
    assert resolve_config([], ["sample.fusion=bdm"], base={"sample": {"dws": False}}).sample.fusion == "bdm"
    assert resolve_config([], [], base={"sample": {"dws": False}}).sample.fusion == "none"
    f = tmp_path / "both.yaml"
    f.write_text("sample:\n  dws: true\n  fusion: bdm\n")
    with pytest.raises(ConfigError, match=r"both\.yaml sets both sample\.dws \(its former name\) and sample\.fusion"):
        resolve_config([f])
    with pytest.raises(ConfigError, match=r"sample\.dws must be one of true, false"):
        resolve_config([], ["sample.dws=3"])


def test_demo_test_objects_is_the_synth_option_or_the_80_20_rule():
    from pdmcli.config import DemoConfig

    d = DemoConfig(per_category=220, test_per_category=20)
    assert d.test_objects() == 20 and d.test_objects(30) == 20
    assert d.test_objects(20) is None and d.test_objects(8) is None        # does not fit: the 80/20 rule
    assert DemoConfig(per_category=30).test_objects() is None               # 0: the 80/20 rule
