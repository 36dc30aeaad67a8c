"""The root configuration and how a run's config is resolved.

Resolution order (later wins): the dataclass defaults (= ``configs/default.yaml``), the run directory's
``config.yaml`` when it exists (so later stages inherit what earlier ones used), each ``--config FILE`` in
order, then each ``--set section.key=value``. The result is validated into :class:`Config`.

Config files can be named by path or by the name of a preset (``--config tiny``): the YAML files of the
repository's ``configs/``, installed as the package data of ``pdmcli.presets`` (see :func:`presets_dir`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Sequence

from .configtools import deep_merge, from_dict, load_yaml, parse_override, to_dict
from .data.config import DataConfig
from .diffusion.config import DiffusionConfig, SampleConfig
from .errors import ConfigError
from .eval.config import EvalConfig
from .viz.config import VizConfig
from .models.config import ModelConfig
from .train.config import TrainConfig
from .atomic import write_text

#: The package whose data files are the YAML presets: the repository's top-level ``configs/``, mapped to this
#: name by ``package-dir`` in pyproject.toml.
PRESETS_PACKAGE = "pdmcli.presets"


@dataclass
class DemoConfig:
    """What ``pdm demo`` builds; read by the demo only. ``minutes`` is the budget the steps were sized for:
    ``pdm demo --minutes M`` scales the training steps by M / minutes. ``recon_steps``: the reconstruction
    model's training steps, one value per entry of ``splits`` (or a single value for all of them);
    ``prior_steps``: the training steps of each split's own prior. ``test_per_category``: the test objects per
    category of the synthetic split (``pdm synth --test-per-category``; 0 = the 80/20 rule)."""

    categories: list[str] = field(default_factory=lambda: ["chair", "airplane", "car"])
    per_category: int = 30
    test_per_category: int = 0
    views: int = 1
    splits: list[str] = field(default_factory=lambda: ["10pct", "100pct"])
    recon_steps: list[int] = field(default_factory=lambda: [300])
    prior_steps: int = 300
    minutes: float = 10.0

    def __post_init__(self) -> None:
        for name in ("per_category", "views", "prior_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"demo.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.test_per_category < self.per_category:
            raise ValueError(f"demo.test_per_category must be in [0, per_category) (0 = the 80/20 split), got "
                             f"{self.test_per_category}")
        if len(self.recon_steps) not in (1, len(self.splits)) or any(n < 1 for n in self.recon_steps):
            raise ValueError(f"demo.recon_steps must be one positive number, or one per split ({self.splits}), "
                             f"got {self.recon_steps}")
        if not 1 <= self.views <= 24:
            raise ValueError(f"demo.views must be in 1..24 (R2N2 renders 24 views), got {self.views}")
        if self.minutes <= 0:
            raise ValueError(f"demo.minutes must be > 0, got {self.minutes}")

    def test_objects(self, per_category: int | None = None) -> int | None:
        """``pdm synth --test-per-category`` for ``per_category`` objects per category (default
        ``self.per_category``): ``test_per_category``, or None (the 80/20 rule) when it is 0 or does not fit."""
        n = self.per_category if per_category is None else per_category
        return self.test_per_category if 0 < self.test_per_category < n else None

    def split_steps(self) -> dict[str, int]:
        """{split: reconstruction training steps} before the --minutes scaling."""
        steps = self.recon_steps * len(self.splits) if len(self.recon_steps) == 1 else self.recon_steps
        return dict(zip(self.splits, steps))


@dataclass
class Config:
    """Everything a run needs. Sections are owned by their packages (``pdmcli/<pkg>/config.py``)."""

    seed: int = 42
    device: str = "auto"  # "auto" (cuda when available), "cpu", "cuda", "cuda:1", ...
    # torch CPU threads for a stage (0: torch's default, one per core). Small models run faster on one: their
    # ops are below torch's parallel grain, so a second thread mostly adds wake-up latency (docs/benchmarks.md,
    # "CPU threads for small models"); not part of any stage's config hash.
    threads: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    sample: SampleConfig = field(default_factory=SampleConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    viz: VizConfig = field(default_factory=VizConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.threads, int) or isinstance(self.threads, bool) or self.threads < 0:
            raise ValueError(f"threads must be an integer >= 0 (0 = torch's default), got {self.threads!r}")


def presets_dir() -> Path:
    """The folder of the installed presets, found with :mod:`importlib.resources`: the checkout's ``configs/``
    in an editable install, ``pdmcli/presets/`` in site-packages in a wheel install."""

    try:
        root = resources.files(PRESETS_PACKAGE)
    except ModuleNotFoundError as err:  # an install made before configs/ became pdmcli.presets
        raise ConfigError(f"the presets package {PRESETS_PACKAGE} is not installed; reinstall pdm "
                          "(in a checkout: make setup)") from err
    # pip installs packages unpacked, so this is a real folder; only a zip import would give another
    # Traversable, and callers (the demo's plan, --config) need a path that outlives the call.
    if not isinstance(root, Path):
        raise ConfigError(f"the presets ({root}) are not a folder on disk; install pdm with pip")
    return root


def find_config_file(name: str | Path) -> Path:
    """A path, or the name of a preset (with or without ``.yaml``)."""
    p = Path(name)
    if p.is_file():
        return p
    root = presets_dir()
    for cand in (root / f"{name}", root / f"{name}.yaml"):
        if cand.is_file() and cand.suffix == ".yaml":  # not the package's __init__.py
            return cand
    presets = sorted(f.stem for f in root.glob("*.yaml"))
    raise ConfigError(f"config file {name} not found; pass a YAML path or one of the presets: "
                      f"{', '.join(presets) or '(none installed)'}")


def resolve_config(files: Sequence[str | Path] = (), overrides: Sequence[str] = (),
                   base: dict | None = None) -> Config:
    """Defaults <- ``base`` (a run's saved config) <- files <- ``--set`` overrides, validated. A key of
    ``base`` this version does not know (a run directory of another pdm version) is a ConfigError that names
    the run's config.yaml."""
    defaults = to_dict(Config())
    merged = deep_merge(defaults, base or {})
    for f in files:
        path = find_config_file(f)
        merged = deep_merge(merged, load_yaml(str(path)))
    for text in overrides:
        merged = deep_merge(merged, parse_override(text))
    try:
        return from_dict(Config, merged)
    except ConfigError as err:
        if base and _problem(deep_merge(defaults, base)) == str(err):
            raise ConfigError(f"the run's config.yaml: {err}; the run was made by another version of pdm or "
                              "edited by hand: correct that key there, or start a new run directory") from None
        raise


def _problem(tree: dict) -> str | None:
    """The ConfigError message of validating ``tree`` as a Config, or None when it is valid."""
    try:
        from_dict(Config, tree)
    except ConfigError as err:
        return str(err)
    return None


def diff_keys(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested dicts."""
    out: list[str] = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        path = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += diff_keys(a, b, path)
        elif a != b:
            out.append(path)
    return out


def dump_config(cfg: Config, header: str = "") -> str:
    """YAML text of a config, with an optional comment header."""
    import yaml

    class _Dumper(yaml.SafeDumper):
        pass

    # Lists inline ([3, 7, 11]), mappings as blocks: readable and diff-friendly.
    _Dumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))
    body = yaml.dump(to_dict(cfg), Dumper=_Dumper, sort_keys=False, default_flow_style=False, width=110)
    head = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines()) if header else ""
    return head + body


DEFAULT_HEADER = ("pdm train --run runs/shapenet-chair --split 10pct --config default "
                  "--set model.encoder_weights=PATH/vits16_800ep.pth.tar\n"
                  "The resolved defaults: the paper's method on the reference code's sizes and recipe, with the "
                  "reference's defects fixed\n(PDM-B with the frozen MSN ViT-S/16, HFINet 1536/1024 + 1024/256 with "
                  "dropout 0.5, LGA k 4 in every block,\ndrop path 0.2, DWS; DDPM 1000 steps, AdamW 1e-3, each "
                  "split's own prior, no validation hold-out; 63.36 M parameters).\nconfigs/reference.yaml: the "
                  "network and recipe as the reference code runs them (56.34 M, the paper's count);\n"
                  "configs/paper.yaml: the paper's text where it is explicit. Every difference, row by row: "
                  "docs/fidelity.md.\nEvery other preset overrides some of these; tests check that this file "
                  "equals the code's defaults.\nRegenerate: python -c 'from pdmcli.config import "
                  "write_default_yaml; write_default_yaml()'")


def write_default_yaml(path: Path | None = None) -> Path:
    """Write ``configs/default.yaml`` from the dataclass defaults (the preset folder of :func:`presets_dir`,
    which is the checkout's ``configs/`` in the editable install ``make setup`` makes), or ``path``."""

    target = path or presets_dir() / "default.yaml"
    write_text(target, dump_config(Config(), header=DEFAULT_HEADER))
    return target
