"""The sample index (``pdmcli/samplesets/index.py``) and the stored npz records (``pdmcli/data/records.py``): the
one writer and reader of each, round trips against hand-built files, one-line errors naming the file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pdmcli.errors import DataError
from pdmcli.samplesets.index import SampleRow, parse_sample_index, read_sample_index, write_sample_index

HEADER = {"name": "ddim10", "split": "10pct", "sampler": "ddim", "steps": 10, "dws": False, "checkpoint": "x.pt",
          "prior_checkpoint": None, "settings": {"seed": 0}, "batch_size": 2, "device": "cpu"}


def test_writer_and_reader_round_trip_and_the_file_is_the_documented_json(tmp_path):
    rows = [SampleRow("b", "b.ply", "chair", 7, "ddim", 10, 10, 0.25), SampleRow("a", "a.ply", "car", 3)]
    path = tmp_path / "index.json"
    write_sample_index(path, HEADER, rows)
    # The bytes a hand-written naive twin expects: the header, then the rows in the given order.
    assert json.loads(path.read_text()) == {**HEADER, "objects": [
        {"uid": "b", "category": "chair", "seed": 7, "sampler": "ddim", "steps": 10, "nfe": 10, "seconds": 0.25,
         "file": "b.ply"},
        {"uid": "a", "category": "car", "seed": 3, "sampler": None, "steps": None, "nfe": None, "seconds": None,
         "file": "a.ply"}]}
    idx = read_sample_index(path, fix="resample")
    assert idx.rows == rows and idx.header == HEADER and idx.dws is False
    assert idx.cloud_path(idx.rows[0]) == tmp_path / "b.ply" and idx.get("steps") == 10


def test_a_minimal_index_reads_with_defaults():
    idx = parse_sample_index({"objects": [{"uid": "u1"}, {"uid": "u2", "file": "other.ply", "category": "c"}]})
    assert [(r.uid, r.file, r.category) for r in idx.rows] == [("u1", "u1.ply", None), ("u2", "other.ply", "c")]
    assert idx.header == {} and not idx.dws


@pytest.mark.parametrize("objects, where", [
    ([{"uid": "a", "seed": "x"}], "objects[0].seed"),
    ([{"uid": "a"}, {"uid": "b", "seconds": "fast"}], "objects[1].seconds"),
    ([{"uid": "a", "steps": True}], "objects[0].steps"),          # a bool is not a step count
    ([{"uid": ""}], "objects[0].uid"),
    ([{"file": "a.ply"}], "objects[0].uid"),
    ([{"uid": "a", "file": "../../etc/passwd"}], "objects[0].file"),
    ([{"uid": "a", "file": "/abs.ply"}], "objects[0].file"),
    (["a"], "objects[0]"),
])
def test_a_wrong_field_is_one_line_naming_the_file_and_the_field(tmp_path, objects, where):
    path = tmp_path / "index.json"
    path.write_text(json.dumps({"objects": objects}))
    with pytest.raises(DataError) as err:
        read_sample_index(path, fix="rerun pdm sample --force")
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg and where in msg and msg.endswith("rerun pdm sample --force")


@pytest.mark.parametrize("data, what", [
    ([{"uid": "a"}], "the top level"),                           # a bare list: no writer makes one
    ({"samples": [{"uid": "a"}]}, '"objects"'),                  # nor a "samples" key
    ({"dws": "yes", "objects": []}, '"dws"'),
    ({"objects": [{"uid": "a"}, {"uid": "a"}]}, "uid 'a' a second time"),
])
def test_shapes_nothing_writes_are_refused(tmp_path, data, what):
    path = tmp_path / "index.json"
    path.write_text(json.dumps(data))
    with pytest.raises(DataError, match="sample index") as err:
        read_sample_index(path, fix="fix it")
    assert what in str(err.value) and str(path) in str(err.value)


def test_missing_and_broken_files_name_the_file(tmp_path):
    with pytest.raises(DataError, match=f"sample index {tmp_path / 'none.json'} not found; do X"):
        read_sample_index(tmp_path / "none.json", fix="do X")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(DataError, match="is not valid JSON; do X"):
        read_sample_index(tmp_path / "bad.json", fix="do X")


def test_pdm_eval_of_an_index_with_a_wrong_field_exits_2_with_one_line(tmp_path, capsys):
    from builders.eval_run import make_run

    from pdmcli.cli import run_cli

    run = make_run(tmp_path, n_test=1, n_train=1)
    index = run / "10pct" / "samples" / "default" / "index.json"
    data = json.loads(index.read_text())
    data["objects"][0]["nfe"] = "fifty"
    index.write_text(json.dumps(data))
    assert run_cli(["eval", "--run", str(run), "--split", "10pct", "--set", "eval.baseline=false"]) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and "objects[0].nfe is 'fifty', expected an integer" in err
    assert str(index) in " ".join(err.split())


# ------------------------------------------------------------------------------------------ npz records
def test_record_writer_is_reproducible_and_reader_takes_what_is_asked(tmp_path):
    from pdmcli.data.records import read_record, write_record

    arrays = {"points": np.arange(12, dtype=np.float32).reshape(4, 3), "uid": np.array("u")}
    write_record(tmp_path / "a.npz", arrays)
    write_record(tmp_path / "b.npz", arrays)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()  # fixed zip timestamps
    with np.load(tmp_path / "a.npz") as z:                                          # numpy's own reader agrees
        assert np.array_equal(z["points"], arrays["points"])
    got = read_record(tmp_path / "a.npz", ("points",), optional=("image", "uid"))
    assert set(got) == {"points", "uid"} and np.array_equal(got["points"], arrays["points"])


def test_record_reader_errors_are_one_line_and_never_unpickle(tmp_path):
    from pdmcli.data.records import RecordError, read_record

    with pytest.raises(RecordError, match="missing although index.json lists it") as err:
        read_record(tmp_path / "none.npz", ("points",))
    assert err.value.missing
    np.savez(tmp_path / "nopts.npz", image=np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(RecordError, match="has no array 'points'") as err:
        read_record(tmp_path / "nopts.npz", ("points",))
    assert not err.value.missing
    np.savez(tmp_path / "pickled.npz", points=np.array([{"x": 1}], dtype=object))
    with pytest.raises(RecordError, match="unreadable") as err:
        read_record(tmp_path / "pickled.npz", ("points",))
    assert "\n" not in str(err.value)
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(RecordError, match="unreadable"):
        read_record(tmp_path / "text.npz", ("points",))


def test_only_records_py_opens_or_writes_npz_files():
    """The npz records have one reader/writer: no other module of the package, the stages or bench calls
    ``np.load`` / ``np.savez`` on them (``read_cloud`` reads any user's cloud file, not a record)."""
    root = Path(__file__).resolve().parents[1]
    allowed = {"pdmcli/data/records.py", "pdmcli/geometry/pointcloud.py", "pdmcli/data/r2n2.py"}
    offenders = []
    for folder in ("pdmcli", "stages", "bench"):
        for p in (root / folder).rglob("*.py"):
            rel = p.relative_to(root).as_posix()
            text = p.read_text(encoding="utf-8")
            if rel not in allowed and any(s in text for s in ("np.load(", "np.savez", "numpy.load(")):
                offenders.append(rel)
    assert offenders == []
