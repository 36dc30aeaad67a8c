"""A tiny trained run, built once per test process and shared read-only; tests that write get a copy.

Layout of the build (and of every copy): ``ROOT/r2n2/`` (the synthetic R2N2 set it was made from: renders for
the image tests), ``ROOT/run/`` (``data/``, ``100pct/recon/`` and ``100pct/prior/``, each 6 training steps).
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

#: The small network and short schedule of the trained-run tests (``--set`` overrides, config.yaml keys).
TINY = ["device=cpu", "model.preset=custom", "model.dim=32", "model.depth=2", "model.num_points=256",
        "model.num_groups=16", "model.group_size=16", "model.encoder_channels=8", "model.lga_k=4",
        "train.steps=6", "train.batch_size=2", "train.warmup_steps=2", "train.checkpoint_every=3",
        "train.log_every=1", "train.val_every=3", "sample.batch_size=2", "sample.sampler=ddim", "sample.steps=10",
        # the small network these tests were written for, not the reference's (CNN encoder, narrow HFINet)
        "model.encoder=cnn", "model.hfinet_fp_channels=[512,256]", "model.hfinet_head_channels=[256,128]",
        "model.hfinet_point_input=all", "model.hfinet_dropout=0", "model.drop_path=0", "train.val_fraction=0.05"]


@functools.lru_cache(maxsize=None)
def build_trained_run() -> Path:
    """Once per test process: a preprocessed tiny synthetic R2N2 set (6 chairs: 4 train, 2 test; 512 points)
    and a run with a 6-step reconstruction model on 100pct and a 6-step prior of 100pct. Returns ``ROOT/run``;
    removed at exit. Shared by every test of the process: read it, or write into a :func:`copy_trained_run`
    copy (the ``trained_run`` fixture of ``conftest.py``); ``trained_run_source`` fails the session if it
    changed."""
    from pdmcli.data.config import DataConfig
    from pdmcli.data.preprocess import preprocess
    from pdmcli.data.synth import synthesize
    from pdmcli.runner import execute
    from pdmcli.stages.train import STAGE as TRAIN

    root = Path(tempfile.mkdtemp(prefix="pdm-test-run-"))
    atexit.register(shutil.rmtree, root, True)
    synthesize(root / "r2n2", "r2n2", categories=("chair",), per_category=6, seed=0, views=1)
    preprocess("r2n2", root / "r2n2", root / "data", cfg=DataConfig(num_points=512))
    run = root / "run"
    shutil.copytree(root / "data", run / "data")
    execute(TRAIN, run=run, overrides=TINY, key="train:100pct:recon", params={"split": "100pct", "prior": False})
    execute(TRAIN, run=run, overrides=TINY, key="train:prior:100pct", params={"split": "100pct", "prior": True})
    return run


def copy_trained_run(root: Path) -> Path:
    """A private copy of :func:`build_trained_run` under ``root`` (``root/run`` and ``root/r2n2``, the build's
    layout, so ``run.parent / "r2n2"`` finds the renders); returns ``root/run``. About 40 MB: milliseconds."""
    src = build_trained_run()
    shutil.copytree(src.parent / "r2n2", root / "r2n2")
    shutil.copytree(src, root / "run", ignore=shutil.ignore_patterns(".lock"))
    return root / "run"


def tree_state(root: Path) -> dict[str, tuple[int, int]]:
    """{relative path: (size, mtime_ns)} of every file and folder under ``root``: equal before and after iff
    nothing was written (a rewrite with the same bytes still moves the mtime; a new file, its folder's)."""
    return {p.relative_to(root).as_posix(): (p.stat().st_size if p.is_file() else 0, p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*"))}


@functools.lru_cache(maxsize=None)
def build_labelled_checkpoint() -> Path:
    """Once per test process: a weights-only ``100pct.pt`` (demo_weights.export's checkpoint) of a tiny model that
    embeds the category in the reconstruction (airplane, car, chair; 2 training steps on 2 objects each), for
    the rows about a model that needs ``--category``. The shipped demo weights no longer embed one (the photo
    decides), so these rows cannot use them. Removed at exit."""
    from pdmcli.checkpoint import list_checkpoints
    from pdmcli.data.config import DataConfig
    from pdmcli.data.preprocess import preprocess
    from pdmcli.data.synth import synthesize
    from pdmcli.inference.demo_weights import export
    from pdmcli.runner import execute
    from pdmcli.stages.train import STAGE as TRAIN

    root = Path(tempfile.mkdtemp(prefix="pdm-test-labelled-"))
    atexit.register(shutil.rmtree, root, True)
    synthesize(root / "r2n2", "r2n2", categories=("airplane", "car", "chair"), per_category=2, seed=0, views=1)
    preprocess("r2n2", root / "r2n2", root / "run" / "data", cfg=DataConfig(num_points=512))
    overrides = [*TINY, "train.steps=2", "train.checkpoint_every=2", "train.val_every=2", "model.num_categories=3",
                 "model.recon_categories=true"]
    execute(TRAIN, run=root / "run", overrides=overrides, key="train:100pct:recon",
            params={"split": "100pct", "prior": False})
    last = list_checkpoints(root / "run" / "100pct" / "recon" / "checkpoints")[-1]
    return export(last, root / "labelled" / "100pct.pt", {"built_by": "tests/builders/trained_run.py"})
