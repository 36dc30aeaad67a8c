"""``data.up_axis`` for ``--dataset meshes``: a z-up collection is turned y-up before it is rendered and sampled.

The same chair is written y-up and z-up (turned by hand). Preprocessed with the matching ``data.up_axis``, both
give the same records (points, image, mask, camera): the setting undoes exactly the turn. The z-up chair's
ground truth, projected by its record's camera, lands inside its rendered mask (render and cloud agree); read
as y-up (the default) the same files give another object: a chair lying on its back, whose points are far from
the upright one's. The data card records the axis; a bad value, or the setting for another dataset, is one line.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from pdmcli.data.config import DataConfig
from pdmcli.data.meshes import up_rotation
from pdmcli.data.preprocess import preprocess
from pdmcli.data.records import read_record
from pdmcli.errors import ConfigError
from pdmcli.rundir import DataDir

KEYS = ("image", "mask", "points", "R", "T", "K")


def _chair():
    from pdmcli.data.synth.shapes import make_object

    return make_object("chair", np.random.default_rng(3))


def _folder(root, mesh, turn=None):
    """``root/chair/a.obj``: ``mesh`` turned by ``turn`` (3, 3) (the file's frame)."""
    m = mesh.copy()
    if turn is not None:
        m.vertices = np.asarray(m.vertices) @ np.asarray(turn).T
    (root / "chair").mkdir(parents=True)
    m.export(root / "chair" / "a.obj")
    return root


def _records(data_dir):
    dd = DataDir(data_dir)
    index = json.loads(dd.index_path.read_text())
    return [read_record(dd.entry_path(o), KEYS) for o in index["objects"]]


def _inside_mask(rec) -> float:
    """Share of the ground-truth points whose projection by the record's camera falls on a mask pixel."""
    cam = rec["points"].astype(np.float64) @ rec["R"].T.astype(np.float64) + rec["T"].astype(np.float64)
    uv = cam @ rec["K"].T.astype(np.float64)
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    H, W = rec["mask"].shape
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (cam[:, 2] > 0)
    inside = np.zeros(len(u), bool)
    inside[ok] = rec["mask"][v[ok].astype(int), u[ok].astype(int)] > 0
    return float(inside.mean())


def test_up_rotation_turns_each_axis_up_without_mirroring():
    for axis, vec in (("+y", [0, 1, 0]), ("-y", [0, -1, 0]), ("+z", [0, 0, 1]), ("-z", [0, 0, -1]),
                      ("+x", [1, 0, 0]), ("-x", [-1, 0, 0])):
        R = up_rotation(axis)
        assert np.allclose(R @ np.asarray(vec, float), [0, 1, 0]), axis
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0), axis


def test_a_z_up_mesh_preprocessed_with_up_axis_z_is_the_y_up_mesh(tmp_path):
    chair = _chair()
    to_z_up = up_rotation("+z").T                          # the inverse turn: y-up -> z-up
    assert np.allclose(to_z_up @ [0, 1, 0], [0, 0, 1])
    y_root = _folder(tmp_path / "y", chair)
    z_root = _folder(tmp_path / "z", chair, to_z_up)
    cfg = dict(num_points=512, image_size=64, mesh_views=1)
    preprocess("meshes", y_root, tmp_path / "dy", cfg=DataConfig(**cfg))
    preprocess("meshes", z_root, tmp_path / "dz", cfg=DataConfig(**cfg, up_axis="z"))
    preprocess("meshes", z_root, tmp_path / "dwrong", cfg=DataConfig(**cfg))       # read as y-up
    (y,), (z,), (wrong,) = _records(tmp_path / "dy"), _records(tmp_path / "dz"), _records(tmp_path / "dwrong")

    # The setting undoes the turn: the same cloud (up to float rounding of the turn) and the same render.
    assert np.abs(z["points"] - y["points"]).max() < 1e-4
    assert np.abs(z["image"].astype(int) - y["image"].astype(int)).max() <= 1
    assert np.array_equal(z["mask"], y["mask"]) and np.allclose(z["R"], y["R"], atol=1e-6)
    # Render and cloud agree after preprocessing: the projected ground truth lies on the rendered object.
    assert _inside_mask(z) > 0.99, _inside_mask(z)
    # Read as y-up, the z-up files are another (lying) object: its points are far from the upright chair's.
    assert np.abs(wrong["points"] - y["points"]).max() > 0.5
    # The data card records the axis (config and notes).
    card = json.loads(DataDir(tmp_path / "dz").datacard_json.read_text())
    assert card["config"]["up_axis"] == "+z" and card["notes"]["up_axis"] == "+z"
    assert "+z" in DataDir(tmp_path / "dz").datacard_md.read_text()


@pytest.mark.parametrize("value,pattern", [
    ("w", r"data\.up_axis: 'w' is not one of y, z, x with an optional sign .* e\.g\. set data\.up_axis=z"),
    ("++z", r"data\.up_axis: '\+\+z' is not one of"),
])
def test_a_bad_up_axis_is_one_line(value, pattern):
    with pytest.raises(ConfigError, match=pattern):
        DataConfig(dataset="meshes", up_axis=value).validate()


def test_up_axis_spellings_and_other_datasets():
    assert DataConfig(up_axis="z").up_axis == "+z" and DataConfig(up_axis="Y").up_axis == "+y"
    DataConfig(dataset="meshes", up_axis="-z").validate()
    with pytest.raises(ConfigError, match=r"data\.up_axis: \+z applies to dataset meshes only"):
        DataConfig(dataset="r2n2", up_axis="z").validate()
