"""PointCloudDataset / collate / parse_fraction on a hand-written data folder (no preprocessing needed)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from pdmcli.data.dataset import PointCloudDataset, collate, parse_fraction, select_rows
from pdmcli.data.preprocess import npz_bytes
from pdmcli.errors import DataError, UserError
from pdmcli.geometry.cameras import Camera

S, N = 16, 32


def write_data(tmp_path, train_objects: dict[str, int], test_objects: dict[str, int], views: int = 1,
               val_fraction: float = 0.0):
    """A data folder with the given number of objects per category and split (tiny arrays)."""
    rng = np.random.default_rng(0)
    rows = []
    cats = list(train_objects)
    (tmp_path / "objects").mkdir(parents=True, exist_ok=True)
    for cat in cats:
        for split, n in (("train", train_objects[cat]), ("test", test_objects.get(cat, 0))):
            for order in range(n):
                for v in range(views):
                    uid = f"{cat}_{split}_{order:03d}_{v}"
                    arrays = {"image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
                              "mask": (rng.random((S, S)) > 0.5).astype(np.uint8),
                              "points": rng.normal(size=(N, 3)).astype(np.float32),
                              "R": np.eye(3, dtype=np.float32), "T": np.array([0, 0, 3], np.float32),
                              "K": np.array([[20, 0, 8], [0, 20, 8], [0, 0, 1]], np.float32),
                              "norm_mean": np.zeros(3, np.float32), "norm_scale": np.float32(1),
                              "category": np.array(cat), "uid": np.array(uid), "source_id": np.array(uid)}
                    (tmp_path / "objects" / f"{uid}.npz").write_bytes(npz_bytes(arrays))
                    rows.append({"uid": uid, "category": cat, "split": split, "order": order,
                                 "file": f"objects/{uid}.npz", "source_id": uid, "view": v})
    (tmp_path / "index.json").write_text(json.dumps({"dataset": "r2n2", "categories": cats, "image_size": S,
                                                     "num_points": N, "val_fraction": val_fraction,
                                                     "objects": rows}))
    return tmp_path


@pytest.mark.parametrize("text, value", [("10pct", 0.1), ("50pct", 0.5), ("100pct", 1.0), ("2.5pct", 0.025),
                                         (" 25pct ", 0.25), ("10 pct", 0.1), ("007pct", 0.07), (0.3, 0.3),
                                         (1, 1.0)])
def test_parse_fraction(text, value):
    assert parse_fraction(text) == pytest.approx(value)
    assert parse_fraction(text, "--split") == parse_fraction(text)  # the option only changes the error text


# The one rule (also for `pdm eval/visualize --split` and a run's split folders, which once had a looser twin):
# lower-case pct after plain decimal digits; no other case, exponent, sign, underscore or bare decimal point.
@pytest.mark.parametrize("text", ["150pct", "abc", "0pct", "10", "-5pct", 1.5, 0.0, "10 %", "10PCT", "10Pct",
                                  "1e1pct", "+10pct", "1_0pct", ".5pct", "5.pct", "nanpct", "infpct", "pct", "",
                                  True, "100.001pct"])
def test_parse_fraction_rejects(text):
    with pytest.raises(UserError) as err:
        parse_fraction(text)
    assert "\n" not in str(err.value)
    assert str(err.value).startswith(f"fraction {text!r}: ")


@pytest.mark.parametrize("text, reason", [("half", "not understood; write it like '10pct', '50pct' or '100pct'"),
                                          ("150pct", "must be between 0pct (exclusive) and 100pct"),
                                          (2.0, "must be in (0, 1] or written like '10pct'")])
def test_parse_fraction_error_names_the_option(text, reason):
    with pytest.raises(UserError) as err:
        parse_fraction(text, "--split")
    assert str(err.value) == f"--split {text!r}: {reason}"


@pytest.mark.parametrize("fraction", ["10pct", "50pct", "100pct", "1pct", "33pct"])
def test_subset_sizes_per_category(tmp_path, fraction):
    sizes = {"a": 1, "b": 7, "c": 30}
    d = write_data(tmp_path, sizes, {"a": 2, "b": 3, "c": 4})
    ds = PointCloudDataset(d, "train", fraction)
    f = parse_fraction(fraction)
    for cat, n in sizes.items():
        got = sorted(int(r["order"]) for r in ds.rows if r["category"] == cat)
        k = max(1, math.ceil(round(n * f, 9)))  # the rule by hand: ceil, at least one
        assert got == list(range(min(k, n))), (cat, got)  # the first ones in the fixed order
    test = PointCloudDataset(d, "test", fraction)
    assert len(test) == 9  # the test set is always whole


def test_subset_known_values(tmp_path):
    d = write_data(tmp_path, {"a": 1, "b": 7, "c": 30}, {})
    counts = {fr: {c: sum(r["category"] == c for r in PointCloudDataset(d, "train", fr).rows) for c in "abc"}
              for fr in ("10pct", "50pct", "100pct")}
    assert counts == {"10pct": {"a": 1, "b": 1, "c": 3}, "50pct": {"a": 1, "b": 4, "c": 15},
                      "100pct": {"a": 1, "b": 7, "c": 30}}


def test_views_of_an_object_stay_together(tmp_path):
    d = write_data(tmp_path, {"a": 10}, {"a": 2}, views=3)
    ds = PointCloudDataset(d, "train", "20pct")
    assert len(ds) == 2 * 3 and {r["order"] for r in ds.rows} == {0, 1}


def test_val_split_from_the_end_of_train(tmp_path):
    d = write_data(tmp_path, {"a": 10, "b": 2}, {"a": 1}, val_fraction=0.2)
    val = PointCloudDataset(d, "val")
    train = PointCloudDataset(d, "train")
    assert sorted((r["category"], r["order"]) for r in val.rows) == [("a", 8), ("a", 9), ("b", 1)]
    assert not set(val.uids) & set(train.uids)
    assert len(train) == 8 + 1
    assert len(PointCloudDataset(d, "train", "50pct")) == 4 + 1  # subsets taken from what val leaves


def test_items_and_collate(tmp_path):
    d = write_data(tmp_path, {"a": 2, "b": 1}, {"b": 1})
    ds = PointCloudDataset(d, "train", categories=["b", "a"])
    item = ds[0]
    z = np.load(d / ds.rows[0]["file"])
    assert item["image"].shape == (3, S, S) and item["image"].dtype == torch.float32
    torch.testing.assert_close(item["image"], torch.from_numpy(z["image"]).permute(2, 0, 1).float() / 255)
    assert item["mask"].shape == (1, S, S) and set(item["mask"].unique().tolist()) <= {0.0, 1.0}
    torch.testing.assert_close(item["points"], torch.from_numpy(z["points"]))
    assert item["category"].dtype == torch.int64 and item["category"].item() == 0  # index into categories
    assert ds[2]["category"].item() == 1 and ds[-1]["uid"] == ds.rows[-1]["uid"]
    batch = collate([ds[i] for i in range(len(ds))])
    assert batch["image"].shape == (3, 3, S, S) and batch["points"].shape == (3, N, 3)
    assert batch["uid"] == ds.uids
    cam = batch["camera"]
    assert isinstance(cam, Camera) and cam.batch_size == 3 and cam.image_size == (S, S)
    uv = cam.project(batch["points"]).uv
    ref = Camera.from_numpy(z["R"], z["T"], z["K"], (S, S)).project(batch["points"][:1]).uv
    torch.testing.assert_close(uv[:1], ref)
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_cache_returns_equal_items(tmp_path):
    d = write_data(tmp_path, {"a": 3}, {})
    ds = PointCloudDataset(d, cache=True)
    a, b = ds[1], ds[1]
    torch.testing.assert_close(a["points"], b["points"])
    (d / ds.rows[1]["file"]).unlink()  # served from memory now
    torch.testing.assert_close(ds[1]["image"], a["image"])
    with pytest.raises(DataError, match="missing although index.json lists it"):
        PointCloudDataset(d)[1]


def test_errors(tmp_path):
    with pytest.raises(DataError, match="run `pdm preprocess`"):
        PointCloudDataset(tmp_path)
    d = write_data(tmp_path, {"a": 2}, {})
    with pytest.raises(DataError, match=r"categories \['zzz'\] are not in the preprocessed data"):
        PointCloudDataset(d, categories=["zzz"])
    with pytest.raises(UserError):
        PointCloudDataset(d, fraction="150pct")
    with pytest.raises(ValueError):
        select_rows(json.loads((d / "index.json").read_text()), "dev", 1.0, None)
