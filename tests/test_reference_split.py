"""The published ShapeNet-R2N2 split and subsets read as the reference code reads them, and Pix3D's counts.

The reference (NWUzhouwei/PDM = mlpc-ucsd/BDM, ``experiments/dataset/shapenet_r2n2.py``) takes, per category,
``list(split[s][synset].keys())[: int(len(ids) * ratio)]`` in the split file's order, then skips the ids missing
from ``pc_dict_v2.json[s][synset]`` and reads each cloud from ``PC15k/<synset>/<pc_dict value>/<id>.npy``;
``reference_ids`` below is an independent twin of that rule, and every subset ``pdm preprocess`` makes is
compared with it id for id.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pdmcli.data import r2n2
from pdmcli.data.config import DataConfig
from pdmcli.data.dataset import load_index, select_rows
from pdmcli.data.preprocess import preprocess

from builders.r2n2_files import write_listed

CABINET = "02933112"
# An excerpt of the public id lists: NWUzhouwei/PDM @ 334cc208bb50fbba277d8e58bbbd6cdd1ff943ec,
# experiments/data/ShapeNet/pc_dict_v2.json, ["train"]["02933112"] (its first 20 ids, in the file's order, with
# the PC15k subfolder it names) and ["test"]["02933112"] (its first 4). The last train id is the cabinet that the
# public lists hold in train (position 1169 there) and in test (position 0).
TRAIN = [("1a1b62a38b2584874c62bee40dcdc539", "test"), ("1a2c199d7c8cb7f83d724fd1eb6db6b9", "val"),
         ("1a4ff09890565843c59350d819542ec7", "test"), ("1a7b9b946e797ce59f8c3d2002c77ddb", "train"),
         ("1a9a91aa5e3306ec5938fc2058ab2dbe", "val"), ("1a9fa73ca819aa994da5feafe6f1c8fc", "test"),
         ("1a51237c9515ad0a4da5feafe6f1c8fc", "test"), ("1a146144063c778cd0d447e37edd880d", "train"),
         ("1ad4c572e0fd6a576e1e9a13188ab4bb", "train"), ("1ae6d530ee86ee9a4d87481e09b681b3", "train"),
         ("1aeff9aef2610ee1c59350d819542ec7", "train"), ("1af4a1dfa4f94cd44da5feafe6f1c8fc", "train"),
         ("1b3d4f2291545e472dc6c96daf8fd5ea", "train"), ("1b6e680e76d452a097144612c70a9099", "train"),
         ("1b32d878eeb305e45588a2543ef0b0b4", "train"), ("1b92b53bdb962de337aa612844f43db0", "train"),
         ("1b212b67e5eb90f4da5feafe6f1c8fc", "test"), ("1b269019c7698355a8737fcf23389014", "train"),
         ("1c4e2879669e949e3fe047712e43e185", "test"), ("1c87c14a44982206df3a1b0d597ce76e", "train"),
         ("aff3488d05343a89e42b7a6468e7283f", "train")]
TEST = [("aff3488d05343a89e42b7a6468e7283f", "train"), ("b0f329dc43af0fbd4da5feafe6f1c8fc", "test"),
        ("b0f01584cbb37d2ff546596ce7364503", "test"), ("b1bb6113dcdc8a65ffa51bfffbc09ebb", "train")]
#: Split entries without a cloud (R2N2 lists some objects PC15k lacks): these train ids are left out of the cloud
#: list of the replica (the public cloud list holds only ids with a cloud, so which ones lack one is made up).
NO_CLOUD = {TRAIN[1][0], TRAIN[6][0], TRAIN[15][0]}


def reference_ids(split: dict, pc_dict: dict, part: str, synset: str, ratio: float = 1.0) -> list[str]:
    """The reference's slice, then its skip of the ids without a cloud (a twin of shapenet_r2n2.build_data)."""
    ids = list(split[part][synset].keys())
    ids = ids[: int(len(ids) * ratio)]
    return [i for i in ids if i in pc_dict[part][synset]]


def _write_excerpt(base: Path) -> tuple[Path, dict, dict]:
    """The downloaded layout: base/ShapeNetCore.R2N2/{ShapeNetRendering, R2N2_split.json, pc_dict_v2.json} and
    base/ShapeNetCore.v2.PC15k/ beside it."""
    root, pc15k = base / "ShapeNetCore.R2N2", base / "ShapeNetCore.v2.PC15k"
    views = list(range(24))
    split = {"train": {CABINET: {i: views for i, _ in TRAIN}}, "val": {CABINET: {}},
             "test": {CABINET: {i: views for i, _ in TEST}}}
    pc_dict = {"train": {CABINET: {i: s for i, s in TRAIN if i not in NO_CLOUD}},
               "test": {CABINET: dict(TEST)}}
    subs = {i: pc_dict["train"][CABINET].get(i) for i, _ in TRAIN} | dict(TEST)
    write_listed(root, pc15k, {CABINET: subs})
    root.joinpath("R2N2_split.json").write_text(json.dumps(split))
    root.joinpath("pc_dict_v2.json").write_text(json.dumps(pc_dict))
    return root, split, pc_dict


def _object_ids(rows: list[dict]) -> list[str]:
    return [r["source_id"].split("/")[2] for r in rows]


def test_public_excerpt_subsets_equal_the_reference_rule(tmp_path):
    root, split, pc_dict = _write_excerpt(tmp_path)
    report = preprocess("r2n2", root, tmp_path / "data", cfg=DataConfig(num_points=256, image_size=32))
    index = load_index(tmp_path / "data")
    for ratio, name in ((0.1, "10pct"), (0.5, "50pct"), (1.0, "100pct")):
        got = _object_ids(select_rows(index, "train", ratio, None))
        assert got == reference_ids(split, pc_dict, "train", CABINET, ratio), name
    assert _object_ids(select_rows(index, "test", 1.0, None)) == reference_ids(split, pc_dict, "test", CABINET)
    # int(21 x 0.1) = 2 listed ids, one without a cloud: one object (counting survivors and rounding up took 2)
    assert len(select_rows(index, "train", 0.1, None)) == 1
    # the cabinet listed in train and in test: one record in each split, counted in the datacard
    both = TEST[0][0]
    rows = [r for r in index["objects"] if both in r["source_id"]]
    assert sorted(r["split"] for r in rows) == ["test", "train"] and len({r["uid"] for r in rows}) == 2
    card = json.loads((tmp_path / "data" / "datacard.json").read_text())
    assert card["notes"]["in_train_and_test"] == {"cabinet": [both]}
    assert card["notes"]["split"] == "R2N2_split.json" and not report.warnings
    assert sorted(s.source.rsplit("/", 1)[1] for s in report.skipped) == sorted(NO_CLOUD)


def test_cloud_read_from_the_subfolder_pc_dict_names(tmp_path):
    root, _, pc_dict = _write_excerpt(tmp_path)
    oid = TRAIN[4][0]   # pc_dict: "val"; a decoy under "train" would be found first by a search of the subfolders
    decoy = tmp_path / "ShapeNetCore.v2.PC15k" / CABINET / "train" / f"{oid}.npy"
    decoy.parent.mkdir(parents=True, exist_ok=True)
    np.save(decoy, np.full((600, 3), 0.25, np.float32) + np.arange(600, dtype=np.float32)[:, None] * 1e-3)
    named = np.load(tmp_path / "ShapeNetCore.v2.PC15k" / CABINET / "val" / f"{oid}.npy")
    idx = r2n2.build_index(root, DataConfig())
    obj = next(o for o in idx.objects if o.info["id"] == oid)
    geo = r2n2.load_geometry(obj, root, DataConfig(num_points=64))
    np.testing.assert_allclose(geo.stat_sum, (named.astype(np.float64) @ r2n2.V2_TO_V1.T).sum(0), rtol=1e-9)


def test_pc15k_inside_beside_or_where_pc15k_root_says(tmp_path):
    root, _, _ = _write_excerpt(tmp_path)
    assert r2n2.pc15k_dir(root, DataConfig()) == tmp_path / "ShapeNetCore.v2.PC15k"   # beside ROOT
    moved = tmp_path / "elsewhere" / "clouds"
    moved.parent.mkdir()
    (tmp_path / "ShapeNetCore.v2.PC15k").rename(moved)
    with pytest.raises(r2n2.DataError, match="beside it"):
        r2n2.build_index(root, DataConfig())
    cfg = DataConfig(pc15k_root=str(moved))
    assert r2n2.pc15k_dir(root, cfg) == moved
    assert r2n2.build_index(root, cfg).entries
    moved.rename(root / "ShapeNetCore.v2.PC15k")   # inside ROOT
    assert r2n2.pc15k_dir(root, DataConfig()) == root / "ShapeNetCore.v2.PC15k"


def test_without_a_split_file_one_warning_and_the_split_named(tmp_path):
    root, _, _ = _write_excerpt(tmp_path)
    (root / "R2N2_split.json").unlink()
    report = preprocess("r2n2", root, tmp_path / "data", cfg=DataConfig(num_points=256, image_size=32))
    assert len(report.warnings) == 1
    # the 80/20 parts are not pc_dict_v2.json's: a cloud is found under whichever part lists the id
    assert sorted(s.source.rsplit("/", 1)[1] for s in report.skipped) == sorted(NO_CLOUD)
    line = report.warnings[0]
    assert "not the published split" in line and "R2N2_split.json" in line and "NWUzhouwei/PDM" in line
    index = load_index(tmp_path / "data")
    assert "not the published split" in index["split_source"]
    card = json.loads((tmp_path / "data" / "datacard.json").read_text())
    assert card["warnings"] == report.warnings and "not the published split" in card["notes"]["split"]
    from pdmcli.eval.tables import split_table_md

    md = split_table_md({"split": "10pct", "settings": {}, "data_split": index["split_source"]})
    assert "Train / test split: first 80% of the sorted ids per category (not the published split)" in md
    from pdmcli.rundir import DataDir
    from stages.eval import _data_split

    class Run:   # what pdm eval reads the split from: the run's data folder
        data = DataDir(tmp_path / "data")

    assert _data_split(Run()) == {"data_split": index["split_source"]}


def test_synthetic_downloaded_layout_through_the_cli(tmp_path):
    """`pdm synth --layout reference` writes the downloads' layout with their quirks; `pdm preprocess --root
    OUT/ShapeNetCore.R2N2` reads it (exit 0) and its subsets are the reference's, id for id."""
    from pdmcli.cli import run_cli

    out = tmp_path / "replica"
    assert run_cli(["synth", str(out), "--format", "pix3d", "--layout", "reference", "--quiet"]) == 2
    assert run_cli(["synth", str(out), "--layout", "downloads", "--quiet"]) == 2 and not out.exists()
    assert run_cli(["synth", str(out), "--format", "r2n2", "--categories", "chair,car", "--per-category", "12",
                    "--views", "1", "--layout", "reference", "--quiet"]) == 0
    root = out / "ShapeNetCore.R2N2"
    split = json.loads((root / "R2N2_split.json").read_text())
    pc_dict = json.loads((root / "pc_dict_v2.json").read_text())
    for syn in ("03001627", "02958343"):
        train, test = list(split["train"][syn]), list(split["test"][syn])
        assert train != sorted(train)                                    # the file's own order
        assert set(train) & set(test)                                    # an id in train and test
        assert set(train) - set(pc_dict["train"][syn])                   # split entries without a cloud
        subs = {(out / "ShapeNetCore.v2.PC15k" / syn / pc_dict["train"][syn][i] / f"{i}.npy").is_file()
                for i in pc_dict["train"][syn]}
        assert subs == {True}
    assert {p.parent.name for p in (out / "ShapeNetCore.v2.PC15k").glob("*/*/*.npy")} >= {"train", "test"}
    assert any(root.glob("ShapeNetCore.v1/*/*/model.obj")) and any(root.glob("ShapeNetCore.v2/*/*/models/*.obj"))
    run = tmp_path / "run"
    assert run_cli(["preprocess", "--run", str(run), "--config", "tiny", "--dataset", "r2n2", "--root", str(root),
                    "--quiet"]) == 0
    index = load_index(run / "data")
    names = {"03001627": "chair", "02958343": "car"}
    for ratio in (0.1, 0.5, 1.0):
        got = _object_ids(select_rows(index, "train", ratio, None))
        want = [i for syn in names for i in reference_ids(split, pc_dict, "train", syn, ratio)]
        assert sorted(got) == sorted(want) and len(got) == len(want), ratio
    got = _object_ids(select_rows(index, "test", 1.0, None))
    assert sorted(got) == sorted(i for syn in names for i in reference_ids(split, pc_dict, "test", syn))


def test_v2_meshes_map_to_the_v1_frame_of_the_clouds(tmp_path):
    """gt_source=mesh on the replica: a v2-layout mesh (v2 axes) is mapped back onto its PC15k cloud."""
    from pdmcli.data.synth import synthesize
    from pdmcli.ops.chamfer import chamfer_distance

    synthesize(tmp_path / "replica", "r2n2", ["chair"], per_category=4, views=1, layout="reference")
    root = tmp_path / "replica" / "ShapeNetCore.R2N2"
    v2 = {p.parent.parent.name for p in root.glob("ShapeNetCore.v2/*/*/models/model_normalized.obj")}
    idx = r2n2.build_index(root, DataConfig(gt_source="mesh"))
    checked = 0
    for obj in idx.objects:
        if obj.info["id"] not in v2:
            continue
        mesh = r2n2.load_geometry(obj, root, DataConfig(gt_source="mesh", num_points=2000)).points
        clouds = list((tmp_path / "replica" / "ShapeNetCore.v2.PC15k").glob(f"*/*/{obj.info['id']}.npy"))
        if not clouds:
            continue
        cloud = np.load(clouds[0]).astype(np.float64) @ r2n2.V2_TO_V1.T
        import torch

        cd = chamfer_distance(torch.as_tensor(mesh)[None], torch.as_tensor(cloud[:2000])[None])
        assert float(cd.reshape(-1)[0]) < 1e-3
        checked += 1
    assert checked >= 1
