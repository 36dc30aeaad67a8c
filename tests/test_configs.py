"""The YAML presets in configs/: each starts with the command that uses it, validates, and default.yaml is
exactly the dataclass defaults (so the file and the code can't drift apart)."""

from __future__ import annotations

import re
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


def test_a_run_config_with_a_key_this_version_lacks_is_one_line_naming_it():
    """A run's saved config.yaml holding a key this version does not know (another pdm version wrote it, e.g. the
    former ``sample.dws``) is one ConfigError naming the run's config.yaml, the key and what to do; a --set of a
    valid key does not hide it, and the same key given by --set is the plain unknown-key error."""
    from pdmcli.config import resolve_config
    from pdmcli.errors import ConfigError

    with pytest.raises(ConfigError, match=r"^the run's config\.yaml: config key 'sample\.dws' is unknown.*correct "
                                          r"that key there, or start a new run directory$"):
        resolve_config([], ["sample.fusion=bdm"], base={"sample": {"dws": False}})
    with pytest.raises(ConfigError, match=r"^config key 'sample\.dws' is unknown"):
        resolve_config([], ["sample.dws=false"], base={"sample": {"fusion": "none"}})
    assert resolve_config([], [], base={"sample": {"fusion": "none"}}).sample.fusion == "none"
    # an invalid value that a later layer corrects is not the run's problem
    assert resolve_config([], ["train.lr=0.1"], base={"train": {"lr": "fast"}}).train.lr == 0.1


def test_demo_test_objects_is_the_synth_option_or_the_80_20_rule():
    from pdmcli.config import DemoConfig

    d = DemoConfig(per_category=220, test_per_category=20)
    assert d.test_objects() == 20 and d.test_objects(30) == 20
    assert d.test_objects(20) is None and d.test_objects(8) is None        # does not fit: the 80/20 rule
    assert DemoConfig(per_category=30).test_objects() is None               # 0: the 80/20 rule


#: A comment that quotes a measurement: a percentage, a CD / F1 / identification figure, a rate, a duration or
#: a speed-up factor. Figures belong in docs/ (results.md, benchmarks.md), which comments cite by section.
MEASURED = re.compile(r"\d\s*%|\b(?:CD|F1|ident\w*|identified)\s*(?:x1000\s*)?\d|it/s|\d\s*s/|\d\s*ms\b"
                      r"|\d(?:\.\d+)?\s*(?:s|sec|seconds|min|minutes|hours|CPU-\w+)\b|\b\d+(?:\.\d+)?x\b")


def measured_comment_lines(text: str) -> list[str]:
    """The comment parts (after ``#``) of the YAML lines of ``text`` that quote a measurement."""
    comments = [line.split("#", 1)[1] for line in text.splitlines() if "#" in line]
    return [c.strip() for c in comments if MEASURED.search(c)]


def test_measured_comment_rule_on_hand_made_lines():
    text = ("steps: 25   # DDIM-25 + guidance 2 CD 76.5 / ident 33 %\n"
            "threads: 1  # 5.4 it/s with 1 thread\n"
            "x: 2        # 0.37 s per object, 1.9x the step\n"
            "guidance: 2 # beats DDIM-50 at the same 50 network calls (docs/results.md, 'The shipped weights')\n"
            "eta: 1.0    # a 4-block, 64-wide PDM on 512 points, 28 x 28 maps, 10pct, 2026-12-16\n")
    assert len(measured_comment_lines(text)) == 3


def test_config_comments_cite_docs_instead_of_quoting_measurements():
    """At most 3 comment lines in all of configs/**/*.yaml quote a measurement (the rest say why, citing a
    docs section): an experiment log in a preset goes stale the day the figures move."""
    found = {str(p.relative_to(CONFIGS_DIR)): measured_comment_lines(p.read_text())
             for p in sorted(CONFIGS_DIR.rglob("*.yaml"))}
    quoted = [f"{name}: {c}" for name, lines in found.items() for c in lines]
    assert len(quoted) <= 3, "\n".join(quoted)
