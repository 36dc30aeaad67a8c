"""A photo that is one of a run's own renders: the preprocessed object it shows.

``pdm reconstruct RUN_DATA_ROOT/ShapeNetRendering/<synset>/<id>/rendering/NN.png --run RUN`` is the photo of an
object the run already knows: ``RUN/data/index.json`` lists it (source ``ShapeNetRendering/<synset>/<id>/NN`` of
the dataset folder the datacard names). Such a photo is reconstructed as ``pdm sample`` reconstructs that object:
with its category (so the split's prior is fused, DWS), its split's normalisation and its sample-set seed; the
image, mask and camera come from the render and its metadata row through the one framing path
(:mod:`pdmcli.inference.framing`), which gives what preprocessing stored. Any other image is a photo like any
other.

    renders = RunRenders(RUN / "data")
    renders.find("runs/demo/data/ShapeNetRendering/03001627/abc/rendering/00.png")
    # KnownRender(uid='03001627_abc_00', category='chair', split='test')
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

#: The datasets whose records are renders on disk, one file each, found by their path.
RENDER_DATASETS = ("r2n2",)


class KnownRender(NamedTuple):
    """uid: the record's uid (its sample set's file stem and seed key); category: its category name; split:
    ``train`` or ``test``."""

    uid: str
    category: str
    split: str


class RunRenders:
    """The renders of the preprocessed data folder ``data_dir`` (``RUN/data``), read once on first use; empty
    when the folder has no readable index or datacard, or holds no render dataset."""

    def __init__(self, data_dir: str | Path) -> None:
        self.data_dir = Path(data_dir)
        self._by_source: dict[str, KnownRender] | None = None
        self._root: Path | None = None

    def _load(self) -> None:
        from ..rundir import DataDir

        self._by_source = {}
        dd = DataDir(self.data_dir)
        try:
            index = json.loads(dd.index_path.read_text(encoding="utf-8"))
            card = json.loads(dd.datacard_json.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            return
        if not (isinstance(index, dict) and isinstance(card, dict) and index.get("dataset") in RENDER_DATASETS
                and isinstance(card.get("root"), str) and isinstance(index.get("objects"), list)):
            return
        self._root = Path(card["root"]).resolve()
        for row in index["objects"]:
            if isinstance(row, dict) and all(isinstance(row.get(k), str) for k in ("uid", "category", "split",
                                                                                    "source_id")):
                # An object the split file lists in train and test has a record in each: the test one is the
                # one pdm sample draws.
                if row["split"] == "test" or row["source_id"] not in self._by_source:
                    self._by_source[row["source_id"]] = KnownRender(row["uid"], row["category"], row["split"])

    def find(self, image: Any) -> KnownRender | None:
        """The record ``image`` (a path; anything else: None) is the render of, or None. A render is matched by
        its place in the dataset folder: ``ShapeNetRendering/<synset>/<id>/rendering/NN.png`` under the root
        the datacard names (a copy elsewhere is a photo like any other)."""
        if not isinstance(image, (str, Path)):
            return None
        path = Path(image)
        if path.parent.name != "rendering" or not path.stem.isdigit():
            return None
        if self._by_source is None:
            self._load()
        if not self._by_source or self._root is None:
            return None
        try:
            rel = path.resolve().relative_to(self._root)
        except (OSError, ValueError):
            return None
        if len(rel.parts) != 5:
            return None
        renders, synset, oid = rel.parts[:3]
        return self._by_source.get(f"{renders}/{synset}/{oid}/{int(path.stem):02d}")
