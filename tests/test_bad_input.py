"""Bad input through the real command line, one table: every refusal is one ``error:`` line matching its
pattern, exit code 2, and leaves the run directory (and the output folder) byte for byte as it was.

Each row names the command, the input it is given (prepared once per module in ``world``), the expected
message and the directory that must not change. Rows run in-process through :func:`pdmcli.cli.run_cli` (the
exact code the ``pdm`` script runs) unless marked ``subprocess``; those also prove the real exit status and
that nothing but the one line reaches stderr (no Python warnings, no traceback).

Below the table: inputs that must be *accepted* (a JPEG named .png, 16-bit, grayscale, CMYK, a stale lock,
the default ``skip`` mode recording its reason), and dataset errors that only show while preprocessing runs
(a NaN cloud, a mesh with no faces, ...): those stop with one line and exit 2, record the failure, keep the
run resumable, and the corrected dataset then completes without --force.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import re
import shutil
import struct
import subprocess
import sys
import zlib
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import numpy as np
import pytest
import torch
from PIL import Image

from pdmcli.cli import run_cli

REPO = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "250", "PYTHONPATH": str(REPO)}
#: Small, fast preprocessing for the dataset rows.
PRE_SETS = ["--set", "data.num_points=64", "--set", "data.image_size=32"]


# --------------------------------------------------------------------------------------------- helpers
def snapshot(*dirs: Path) -> dict[str, bytes | None]:
    """Every file under ``dirs`` with its bytes (None for a directory). ``.lock`` is left out: the lock file
    is created on first use and names its holder while one runs (the stale-lock test checks it)."""
    out: dict[str, bytes | None] = {}
    for d in dirs:
        if not d.exists():
            out[f"{d}"] = b"<absent>"
            continue
        for p in sorted(d.rglob("*")):
            if p.name == ".lock":
                continue
            out[str(p)] = p.read_bytes() if p.is_file() and not p.is_symlink() else None
    return out


def png_header_only(path: Path, width: int, height: int) -> None:
    """A PNG whose header claims width x height (8-bit RGB) with a few bytes of pixel data: what a
    decompression bomb looks like to a loader that trusts the header. Costs nothing to create."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))


class Payload:
    """Unpickling this creates ``marker``: the side effect a malicious checkpoint or YAML file would have."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    return n


@pytest.fixture(autouse=True)
def _threads():
    n = _one_thread()
    yield
    torch.set_num_threads(n)


# --------------------------------------------------------------------------------------------- the inputs
@pytest.fixture(scope="module")
def world(tmp_path_factory) -> SimpleNamespace:
    """Everything the rows use, prepared before any row runs."""
    from pdmcli.data.synth import synthesize

    from builders.trained_run import build_trained_run

    n = _one_thread()
    base = tmp_path_factory.mktemp("bad")
    w = SimpleNamespace(base=base, marker=base / "PWNED")
    # A trained run (tiny recon model + prior), copied so that this module owns its bytes.
    src = build_trained_run()
    torch.set_num_threads(n)
    w.run = base / "trained" / "run"
    shutil.copytree(src, w.run, ignore=shutil.ignore_patterns(".lock", "samples", "eval", "viz"))
    w.out = base / "out"
    w.out.mkdir()
    ck = sorted((w.run / "100pct" / "recon" / "checkpoints").glob("step-*.pt"))

    # Images.
    d = base / "img"
    d.mkdir()
    render = sorted((src.parent / "r2n2").rglob("rendering/00.png"))[0]
    Image.open(render).convert("RGBA").save(d / "render.png")  # RGBA: the alpha channel is the mask
    rgb = (np.random.default_rng(0).random((64, 64, 3)) * 255).astype(np.uint8)
    Image.fromarray(rgb).save(d / "rgb.png")
    raw = (d / "render.png").read_bytes()
    (d / "truncated.png").write_bytes(raw[: len(raw) // 2])
    (d / "text.png").write_text("this is not an image\n")
    Image.fromarray(rgb[:1, :1]).save(d / "1x1.png")
    png_header_only(d / "bomb-20000.png", 20000, 20000)  # over Pillow's own hard limit
    png_header_only(d / "bomb-9000.png", 9000, 9000)  # under Pillow's limit, over pdm's 64 Mpx guard
    (d / "folder.png").mkdir()
    Image.fromarray(rgb).save(d / "jpeg.png", format="JPEG")  # a JPEG with a .png name
    Image.fromarray((np.arange(64 * 64).reshape(64, 64) * 16).astype(np.uint16)).save(d / "gray16.png")
    Image.fromarray(rgb[..., 0]).save(d / "gray.png")
    Image.fromarray(rgb).convert("CMYK").save(d / "cmyk.jpg")
    Image.fromarray(np.zeros((64, 64), np.uint8)).save(d / "mask-empty.png")
    Image.fromarray(np.full((32, 48), 255, np.uint8)).save(d / "mask-32x48.png")
    (d / "camera.json").write_text('{"R": [[1, 0, 0]')
    w.img = d

    # Checkpoints.
    c = base / "ckpt"
    c.mkdir()
    torch.save({"format": "pdm-checkpoint-1", "model": Payload(w.marker)}, c / "payload.pt")
    (c / "payload.pkl").write_bytes(pickle.dumps({"model": Payload(w.marker)}, protocol=4))
    (c / "truncated.pt").write_bytes(ck[-1].read_bytes()[: ck[-1].stat().st_size // 3])
    state = torch.load(ck[-1], weights_only=True)
    state["arch"]["dim"] = 48  # weights of a 32-wide model under a 48-wide architecture
    torch.save(state, c / "misfit.pt")
    w.ckpt = c
    # A run whose checkpoints come from a 32-wide model (copied in, no manifest entry yet).
    w.archrun = base / "archrun" / "run"
    shutil.copytree(w.run, w.archrun, ignore=shutil.ignore_patterns("manifest.json", "prior"))

    # Datasets: pix3d (4 photos of 3 chairs) mutated per row; an r2n2 root for the layout mix-up.
    w.pix3d = base / "pix3d-clean"
    synthesize(w.pix3d, "pix3d", categories=("chair",), per_category=4, seed=0)
    w.r2n2 = base / "r2n2-clean"
    synthesize(w.r2n2, "r2n2", categories=("chair",), per_category=3, seed=0, views=1)
    w.datasets = base / "datasets"
    w.datasets.mkdir()
    w.fresh = base / "fresh"  # empty run directories, one per dataset/config row
    w.fresh.mkdir()

    # Configs.
    y = base / "yaml"
    y.mkdir()
    (y / "unknown.yaml").write_text("train:\n  lrr: 0.1\n")
    (y / "syntax.yaml").write_text("train: [1,\n")
    (y / "python-tag.yaml").write_text(f"train: !!python/object/apply:os.mkdir ['{w.marker}']\n")
    (y / "list.yaml").write_text("- train\n- model\n")
    w.yaml = y

    # Run directories.
    w.afile = base / "a-file"
    w.afile.write_text("not a directory\n")
    w.badmanifest = base / "badmanifest"
    w.badmanifest.mkdir()
    (w.badmanifest / "manifest.json").write_text('{"stages": {"preprocess": ')
    _prepare_user_path(w, ck[-1])
    return w


def _ply(path: Path, header: list[str], body: bytes) -> None:
    path.write_bytes(("\n".join(["ply", "format binary_little_endian 1.0", *header, "end_header"]) + "\n").encode()
                     + body)


def _alias_bomb(path: Path, key: str, levels: int = 8) -> None:
    """A few hundred bytes of YAML whose value at ``key`` (``section.key``) expands to 9**levels items through
    anchors and aliases: printed in full, it would be hundreds of megabytes."""
    expr = "&a0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"
    for i in range(1, levels):
        expr = f"&a{i} [" + ", ".join([expr] + [f"*a{i - 1}"] * 8) + "]"
    section, name = key.split(".")
    path.write_text(f"{section}:\n  {name}: {expr}\n")


def _prepare_user_path(w, checkpoint: Path) -> None:
    """The inputs of the rows for a new user's path (issue 25): outputs that are inputs, PLY headers numpy
    refuses, values float32 cannot hold, camera files a camera cannot be made of, checkpoints missing a field,
    values echoed back, the demo's output folder, a refused pickle inside a training folder."""
    u = w.base / "user"
    u.mkdir()
    pts = np.random.default_rng(1).normal(size=(64, 3)).astype(np.float32)
    np.save(u / "cloud.npy", pts)
    xyz = np.stack([pts[:, 0], pts[:, 0], pts[:, 1], pts[:, 2]], 1).astype("<f4")
    _ply(u / "dup-x.ply", ["element vertex 64", *[f"property float {n}" for n in ("x", "x", "y", "z")]],
         xyz.tobytes())
    _ply(u / "count-not-a-number.ply", ["element vertex ६४", "property float x", "property float y",
                                         "property float z"], pts.tobytes())
    np.save(u / "beyond-float32.npy", pts.astype(np.float64) * 1e39)
    Image.fromarray(np.zeros((64, 64), np.uint8) + 255).save(u / "m.preview.png")   # a mask named like a preview
    for name, cam in (("cam-nan.json", '{"azimuth": 30, "elevation": 25, "distance_ratio": NaN}'),
                      ("cam-zero-distance.json", '{"azimuth": 30, "elevation": 25, "distance_ratio": 0}'),
                      ("cam-behind.json", json.dumps({"R": np.eye(3).tolist(), "T": [0, 0, -2],
                                                      "K": [[200, 0, 32], [0, 200, 32], [0, 0, 1]]})),
                      ("cam-not-a-rotation.json", json.dumps({"R": (2 * np.eye(3)).tolist(), "T": [0, 0, 2],
                                                              "K": [[200, 0, 32], [0, 200, 32], [0, 0, 1]]}))):
        (u / name).write_text(cam)
    state = torch.load(checkpoint, weights_only=True)
    for name, change in (("no-step.pt", lambda s: s.pop("step")),
                         ("no-scale.pt", lambda s: s.__setitem__("normalization", {"mean": [0.0, 0.0, 0.0]})),
                         ("ema-without-shadow.pt", lambda s: s.__setitem__("ema", {"decay": 0.999})),
                         ("older-arch.pt", lambda s: s.__setitem__("arch", {k: v for k, v in s["arch"].items()
                                                                             if k != "drop_path"}))):
        broken = dict(state)
        change(broken)
        torch.save(broken, u / name)
    _alias_bomb(u / "bomb.yaml", "train.steps")
    (u / "a-file").write_text("not a folder\n")
    (u / "torn-demo").mkdir()
    (u / "torn-demo" / "demo.json").write_text('{"plan": {"preset": "con')
    refused = u / "refused-folder" / "checkpoints"
    refused.mkdir(parents=True)
    shutil.copy(w.ckpt / "payload.pt", refused / "step-00000006.pt")
    w.user = u


def pix3d_variant(w, name: str, mutate: Callable[[list, Path], None]) -> Path:
    """A copy of the clean pix3d set with ``mutate(entries, root)`` applied to its pix3d.json."""
    root = w.datasets / name
    shutil.copytree(w.pix3d, root)
    entries = json.loads((root / "pix3d.json").read_text())
    mutate(entries, root)
    (root / "pix3d.json").write_text(json.dumps(entries))
    return root


def fresh_run(w, name: str) -> Path:
    run = w.fresh / name
    run.mkdir()
    return run


def _set(key, value):
    def mutate(entries, root):
        entries[0][key] = value
    return mutate


def _drop(key):
    def mutate(entries, root):
        del entries[0][key]
    return mutate


def _symlink_out(entries, root):
    outside = root.parent / "outside-model.obj"
    shutil.copy(root / entries[0]["model"], outside)
    (root / "model" / "link.obj").symlink_to(outside)
    entries[0]["model"] = "model/link.obj"


# --------------------------------------------------------------------------------------------- the table
@dataclass
class Case:
    id: str
    argv: Callable[[SimpleNamespace], list[str]]  # the command after ``pdm``
    pattern: str  # the whole error line after "error: " must match
    unchanged: Callable[[SimpleNamespace], list[Path]] = lambda w: [w.run, w.out]
    subprocess: bool = False
    setup: Callable[[SimpleNamespace], None] | None = None  # prepared right before the row (e.g. a lock)
    check: Callable[[SimpleNamespace], None] | None = None  # extra assertion after the row


def rec(image: str, *extra: str) -> Callable[[SimpleNamespace], list[str]]:
    return lambda w: ["reconstruct", str(w.img / image), "--run", str(w.run), "--split", "100pct", "--steps", "2",
                      "--out", str(w.out / "out.ply"), *extra]


def rec_ckpt(name: str) -> Callable[[SimpleNamespace], list[str]]:
    return lambda w: ["reconstruct", str(w.img / "render.png"), "--checkpoint", str(w.ckpt / name),
                      "--out", str(w.out / "out.ply")]


def no_side_effect(w) -> None:
    assert not w.marker.exists(), "the payload ran"


def pre_pix3d(name: str, mutate=None, mode: str = "fail"):
    """``pdm preprocess --dataset pix3d`` on a mutated copy, into a fresh run directory."""
    def argv(w):
        root = pix3d_variant(w, name, mutate) if mutate else w.datasets / name
        if name == "invalid-json":
            (root / "pix3d.json").write_text('[{"img": "img/chair/0001.jpg", ')
        return ["preprocess", "--run", str(fresh_run(w, name)), "--dataset", "pix3d", "--root", str(root),
                "--set", f"data.on_error={mode}", *PRE_SETS]
    return argv


def fresh(name: str):
    return lambda w: [w.fresh / name, w.datasets]


def train_on_trained(*extra: str) -> Callable[[SimpleNamespace], list[str]]:
    return lambda w: ["train", "--run", str(w.run), "--split", "100pct", *extra]


REFUSED = [
    # --- images (pdm reconstruct)
    Case("image-truncated-png", rec("truncated.png"),
         r"image \S+truncated\.png: truncated or corrupt pixel data \(.*\); re-export or re-download the file"),
    Case("image-text-file", rec("text.png"),
         r"image \S+text\.png: not an image file \(unrecognised content\); pass a PNG or JPEG"),
    Case("image-1x1", rec("1x1.png"),
         r"image \S+1x1\.png: 1x1 is too small \(each side must be >= 8 px\); pass the full-resolution image"),
    Case("image-bomb-20000x20000", rec("bomb-20000.png"),
         r"image \S+bomb-20000\.png: too many pixels \(over Pillow's hard limit\); downscale the image before use",
         subprocess=True),
    Case("image-bomb-9000x9000", rec("bomb-9000.png"),
         r"image \S+bomb-9000\.png: 9000x9000 = 81000000 pixels exceeds the limit of 64000000 "
         r"\(decompression-bomb guard\); downscale the image or raise max_pixels"),
    Case("image-missing", rec("nope.png"), r"image \S+nope\.png: file not found; check the path"),
    # a folder is a batch of its images (pdm reconstruct DIR); this one holds none
    Case("image-is-a-folder", rec("folder.png"),
         r"pdm reconstruct \S+folder\.png: no image matched \(png, jpg, jpeg, bmp, tif, tiff, webp\); check the "
         r"folder or the pattern \(quote a glob so the shell does not expand it\)"),
    # --- masks, boxes, cameras
    Case("mask-empty", rec("rgb.png", "--mask", "MASK:mask-empty.png"),
         r"mask \S+mask-empty\.png: empty \(no pixel >= 128\); use a mask that covers the object"),
    Case("mask-wrong-size", rec("rgb.png", "--mask", "MASK:mask-32x48.png"),
         r"mask \S+mask-32x48\.png: size 48x32 \(WxH\) does not match the image's 64x64; use the mask made for "
         r"this image"),
    Case("bbox-three-numbers", rec("rgb.png", "--bbox", "1,2,3"),
         r"--bbox '1,2,3': expected four numbers x0,y0,x1,y1 in pixels, e\.g\. --bbox 10,20,200,220"),
    Case("bbox-outside-image", rec("rgb.png", "--bbox", "100,100,200,200"),
         r"--bbox '100,100,200,200': empty inside the 64x64 image; give x0 < x1 and y0 < y1 within the image"),
    Case("camera-invalid-json", rec("render.png", "--camera", "IMG:camera.json"),
         r"--camera \S+camera\.json: not valid JSON \(JSONDecodeError\); fix the file"),
    # --- checkpoints
    Case("checkpoint-pickle-payload-zip", rec_ckpt("payload.pt"),
         r"checkpoint \S+payload\.pt contains pickled code or objects, which pdm refuses to load \(only plain "
         r"tensors and containers are allowed\); use a checkpoint written by pdm", check=no_side_effect),
    Case("checkpoint-pickle-payload-raw", rec_ckpt("payload.pkl"),
         r"checkpoint \S+payload\.pkl contains pickled code or objects, .*", subprocess=True, check=no_side_effect),
    Case("checkpoint-truncated", rec_ckpt("truncated.pt"),
         r"checkpoint \S+truncated\.pt is corrupt or truncated \(.*\); delete it to fall back to an older one"),
    Case("checkpoint-missing", rec_ckpt("nope.pt"),
         r"checkpoint \S+nope\.pt not found; pass an existing file or train first \(pdm train\)"),
    Case("checkpoint-weights-misfit-arch", rec_ckpt("misfit.pt"),
         r"checkpoint \S+misfit\.pt does not fit its own architecture \(.*\); retrain or use another checkpoint"),
    Case("checkpoint-other-architecture", lambda w: ["train", "--run", str(w.archrun), "--split", "100pct",
                                                     "--set", "model.dim=48"],
         r"\S+step-\d+\.pt was trained with another architecture: dim: 32 in \S+ vs 48 requested; use the "
         r"matching --config or another checkpoint", unchanged=lambda w: [w.archrun]),
    Case("encoder-vit-without-weights", lambda w: ["train", "--run", str(w.archrun), "--split", "100pct",
                                                   "--set", "model.encoder=vit"],
         r"model\.encoder_weights: encoder vit needs a local weights file; download MSN's \S+vits16_800ep\.pth\.tar "
         r"and give its path \(or use encoder: cnn / none\)", unchanged=lambda w: [w.archrun]),
    Case("reconstruct-run-without-model", lambda w: ["reconstruct", str(w.img / "render.png"), "--run",
                                                      str(w.run), "--split", "10pct", "--out", str(w.out / "o.ply")],
         r"no trained model in \S+/10pct/recon; run `pdm train --run \S+ --split 10pct` first or pass --checkpoint"),
    # --- datasets (pdm preprocess --set data.on_error=fail): refused while indexing, before any write
    Case("dataset-missing-root", lambda w: ["preprocess", "--run", str(fresh_run(w, "missing-root")), "--root",
                                            str(w.base / "no-such-dataset"), *PRE_SETS],
         r"dataset root \S+no-such-dataset: not found; pass --root pointing at the r2n2 folder",
         unchanged=fresh("missing-root")),
    Case("dataset-wrong-layout", lambda w: ["preprocess", "--run", str(fresh_run(w, "wrong-layout")),
                                            "--dataset", "r2n2", "--root", str(w.pix3d), *PRE_SETS],
         r"ShapeNetRendering/ not found under \S+; --dataset r2n2 expects ROOT/ShapeNetRendering/<synset>/<id>/"
         r"rendering/", unchanged=lambda w: [w.fresh / "wrong-layout", w.pix3d]),
    Case("dataset-pix3d-json-invalid", pre_pix3d("invalid-json", lambda e, r: None),
         r"\S+pix3d\.json: not valid JSON \(.*\); restore the original pix3d\.json", unchanged=fresh("invalid-json")),
    Case("dataset-pix3d-missing-field", pre_pix3d("missing-field", _drop("bbox")),
         r"img/chair/0001\.jpg: entry lacks bbox \(data\.on_error=fail; set data\.on_error=skip to leave bad "
         r"entries out\)", unchanged=fresh("missing-field")),
    Case("dataset-pix3d-wrong-type", pre_pix3d("wrong-type", _set("bbox", "55,216,204,434")),
         r"img/chair/0001\.jpg: bbox / img_size / rot_mat / trans_mat / focal_length are not finite numbers of "
         r"the expected lengths \(4 / 2 / 9 / 3 / 1\) \(data\.on_error=fail; .*\)", unchanged=fresh("wrong-type")),
    Case("dataset-pix3d-nan-focal", pre_pix3d("nan-focal", _set("focal_length", float("nan"))),
         r"img/chair/0001\.jpg: bbox / img_size / rot_mat / trans_mat / focal_length are not finite .*",
         unchanged=fresh("nan-focal")),
    Case("dataset-pix3d-dotdot-path", pre_pix3d("dotdot", _set("img", "../../../etc/passwd")),
         r"img '\.\./\.\./\.\./etc/passwd': path leaves the dataset root \(data\.on_error=fail; .*\)",
         unchanged=fresh("dotdot")),
    Case("dataset-pix3d-absolute-path", pre_pix3d("absolute", _set("model", "/etc/passwd")),
         r"img/chair/0001\.jpg: model '/etc/passwd': path leaves the dataset root \(data\.on_error=fail; .*\)",
         unchanged=fresh("absolute")),
    Case("dataset-pix3d-symlink-out", pre_pix3d("symlink", _symlink_out),
         r"img/chair/0001\.jpg: model 'model/link\.obj': path leaves the dataset root \(data\.on_error=fail; .*\)",
         unchanged=fresh("symlink")),
    Case("dataset-unknown-category", lambda w: ["preprocess", "--run", str(fresh_run(w, "category")),
                                                "--dataset", "pix3d", "--root", str(w.pix3d), "--categories",
                                                "sofa", *PRE_SETS],
         r"categories \['sofa'\] not in \S+pix3d\.json \(found: \['chair'\]\); pass one of those to --categories",
         unchanged=lambda w: [w.fresh / "category", w.pix3d]),
    # --- config
    Case("config-unknown-key", train_on_trained("--set", "train.lrr=0.1"),
         r"config key 'train\.lrr' is unknown; did you mean 'train\.lr'\? \(valid keys under 'train': .*\)"),
    Case("config-unknown-key-in-file", lambda w: ["train", "--run", str(w.run), "--config",
                                                  str(w.yaml / "unknown.yaml")],
         r"config key 'train\.lrr' is unknown; did you mean 'train\.lr'\? .*"),
    Case("config-wrong-type", train_on_trained("--set", "train.steps=abc"),
         r"config key 'train\.steps' must be an integer, got 'abc'"),
    Case("config-float-for-int", train_on_trained("--set", "train.batch_size=2.5"),
         r"config key 'train\.batch_size' must be an integer, got 2\.5"),
    Case("config-negative-batch", train_on_trained("--set", "train.batch_size=-4"),
         r"config section 'train': train\.batch_size must be >= 1, got -4"),
    Case("config-negative-points", train_on_trained("--set", "model.num_points=-5"),
         r"model\.num_points: -5 must be a positive integer; fix it in the config"),
    Case("config-negative-image-size", lambda w: ["preprocess", "--run", str(fresh_run(w, "image-size")), "--root",
                                                  str(w.r2n2), "--set", "data.image_size=-224"],
         r"data\.image_size: -224 is outside 8\.\.4096", unchanged=lambda w: [w.fresh / "image-size"]),
    Case("config-split-150pct", lambda w: ["train", "--run", str(w.run), "--split", "150pct"],
         r"--split '150pct': must be between 0pct \(exclusive\) and 100pct"),
    Case("config-split-garbage", lambda w: ["sample", "--run", str(w.run), "--split", "half"],
         r"--split 'half': not understood; write it like '10pct', '50pct' or '100pct'"),
    Case("config-set-without-equals", train_on_trained("--set", "train.lr"),
         r"--set 'train\.lr' must look like section\.key=value, e\.g\. --set train\.lr=3e-4"),
    Case("config-yaml-syntax", lambda w: ["train", "--run", str(w.run), "--config", str(w.yaml / "syntax.yaml")],
         r"config file \S+syntax\.yaml is not valid YAML at line 2; fix the syntax"),
    Case("config-yaml-python-tag", lambda w: ["train", "--run", str(w.run), "--config",
                                              str(w.yaml / "python-tag.yaml")],
         r"config file \S+python-tag\.yaml is not valid YAML at line 1; fix the syntax", check=no_side_effect),
    Case("config-yaml-not-a-mapping", lambda w: ["train", "--run", str(w.run), "--config", str(w.yaml / "list.yaml")],
         r"config file \S+list\.yaml must hold a mapping of sections \(data:, model:, \.\.\.\), got list"),
    Case("config-file-missing", lambda w: ["train", "--run", str(w.run), "--config", "no-such-preset"],
         r"config file no-such-preset not found; pass a YAML path or one of the presets: .*tiny.*"),
    Case("config-changed-without-force", train_on_trained("--set", "train.lr=0.5"),
         r"stage 'train:100pct:recon' in \S+ was run with another config \(changed: train\.lr\); rerun with "
         r"--force to start it afresh, or use another --run"),
    # --- run directories
    Case("rundir-locked-by-live-process", train_on_trained(),
         r"run directory \S+ is in use by pid \d+ \(pdm holder\); wait for it to finish or use another --run",
         setup=lambda w: _hold_lock(w.run)),
    Case("rundir-is-a-file", lambda w: ["train", "--run", str(w.afile), "--split", "100pct"],
         r"--run \S+a-file is a file, not a directory; choose another --run", unchanged=lambda w: [w.afile]),
    Case("rundir-corrupt-manifest", lambda w: ["preprocess", "--run", str(w.badmanifest), "--root", str(w.r2n2)],
         r"\S+manifest\.json is not valid JSON; restore it or start another --run",
         unchanged=lambda w: [w.badmanifest]),
    Case("sample-without-trained-model", lambda w: ["sample", "--run", str(w.archrun), "--split", "10pct"],
         r"no trained model in \S+/10pct/recon; run `pdm train --run \S+ --split 10pct` first",
         unchanged=lambda w: [w.archrun]),
    # --- unwritable output paths: refused before any work, nothing written
    Case("out-unwritable-proc", lambda w: rec("render.png")(w)[:-1] + ["/proc/x.ply"],
         r"--out /proc/x\.ply: cannot write in /proc \(No such file or directory\); choose a writable folder"),
    Case("out-under-a-file", lambda w: rec("render.png")(w)[:-1] + [str(w.afile / "x.ply")],
         r"--out \S+a-file/x\.ply: \S+a-file is not a directory; choose another path",
         unchanged=lambda w: [w.run, w.out, w.afile]),
    Case("out-is-a-directory", lambda w: rec("render.png")(w)[:-1] + [str(w.img / "folder.png")],
         r"--out \S+folder\.png is a directory; pass a file path", unchanged=lambda w: [w.run, w.img]),
    Case("eval-json-unwritable", lambda w: ["eval", "--pred", str(w.img), "--gt", str(w.img), "--json",
                                            "/proc/scores.json"],
         r"--json /proc/scores\.json: cannot write in /proc \(No such file or directory\); choose a writable "
         r"folder", unchanged=lambda w: [w.img]),
    # --- numeric options below their range: refused, not replaced by a default
    Case("sample-steps-zero", lambda w: ["sample", "--run", str(w.run), "--split", "100pct", "--steps", "0"],
         r"--steps 0 must be a positive number, e\.g\. --steps 50"),
    Case("sample-steps-negative", lambda w: ["sample", "--run", str(w.run), "--split", "100pct", "--steps", "-3"],
         r"--steps -3 must be a positive number, e\.g\. --steps 50"),
    Case("sample-limit-negative", lambda w: ["sample", "--run", str(w.run), "--split", "100pct", "--limit", "-1"],
         r"--limit -1 must be >= 0, e\.g\. --limit 10 \(0 = all\)"),
    Case("sample-candidates-zero", lambda w: ["sample", "--run", str(w.run), "--split", "100pct", "--candidates",
                                              "0"],
         r"--candidates 0 must be a positive number, e\.g\. --candidates 4"),
    Case("sample-draws-zero", lambda w: ["sample", "--run", str(w.run), "--split", "100pct", "--draws", "0"],
         r"--draws 0 must be a positive number, e\.g\. --draws 2"),
    Case("sample-draws-too-many", lambda w: ["sample", "--run", str(w.run), "--split", "100pct", "--draws", "65"],
         r"config section 'sample': sample\.draws must be an integer in \[1, 64\] \(1 = one draw per cloud\), "
         r"got 65"),
    Case("sample-silhouette-above-one", lambda w: ["sample", "--run", str(w.run), "--split", "100pct",
                                                   "--silhouette", "2"],
         r"config section 'sample': sample\.silhouette must be a number in \[0, 1\] \(0 = off\), got 2\.0"),
    Case("reconstruct-steps-zero", lambda w: rec("render.png")(w)[:-4] + ["--steps", "0", "--out",
                                                                          str(w.out / "out.ply")],
         r"--steps 0 must be a positive number, e\.g\. --steps 50"),
    Case("visualize-n-zero", lambda w: ["visualize", "--run", str(w.run), "--split", "100pct", "--n", "0"],
         r"--n 0 must be a positive number, e\.g\. --n 8"),
    Case("synth-per-category-zero", lambda w: ["synth", str(w.base / "synth-zero"), "--per-category", "0"],
         r"--per-category 0 must be a positive number, e\.g\. --per-category 20",
         unchanged=lambda w: [w.base / "synth-zero"]),
    Case("synth-views-zero", lambda w: ["synth", str(w.base / "synth-zero"), "--views", "0"],
         r"--views 0 must be a positive number, e\.g\. --views 24", unchanged=lambda w: [w.base / "synth-zero"]),
    Case("preprocess-workers-zero", lambda w: ["preprocess", "--run", str(fresh_run(w, "workers-zero")), "--root",
                                               str(w.r2n2), "--workers", "0"],
         r"--workers 0 must be a positive number, e\.g\. --workers 2", unchanged=fresh("workers-zero")),
    Case("demo-per-category-zero", lambda w: ["demo", "--out", str(w.base / "demo-zero"), "--per-category", "0"],
         r"--per-category 0 must be a positive number, e\.g\. --per-category 6",
         unchanged=lambda w: [w.base / "demo-zero"]),
    # --- sample sets
    Case("sample-name-invalid", lambda w: ["sample", "--run", str(w.run), "--split", "100pct", "--name", "../x"],
         r"--name '\.\./x' is not a sample-set name; use letters, digits, '\.', '_' or '-' \(at most 64, starting "
         r"with a letter or digit\), e\.g\. --name ddim50-dws"),
    Case("eval-name-missing", lambda w: ["eval", "--run", str(w.run), "--split", "100pct", "--name", "nope"],
         r"split 100pct of run \S+ has no sample set 'nope' \(sets: none\); run `pdm sample --run \S+ --split "
         r"100pct --name nope` first"),
    # --- an evaluation in which nothing could be scored: exit 2, no score cache or metrics left behind
    Case("eval-nothing-scored", lambda w: ["eval", "--run", str(w.unscorable), "--split", "100pct",
                                           "--set", "eval.baseline=false"],
         r"nothing could be scored in sample set broken of \S+/100pct: all 2 samples failed \(first: \S+: .*"
         r"\); resample with `pdm sample --run \S+ --split 100pct --name broken --force`",
         unchanged=lambda w: [w.unscorable], setup=lambda w: _unscorable_run(w)),
    # --- a new user's path (issue 25): an output that is an input
    Case("mesh-out-is-its-cloud", lambda w: ["mesh", str(w.user / "dup-x.ply"), "--out", str(w.user / "dup-x.ply")],
         r"--out \S+dup-x\.ply is the input CLOUD \S+dup-x\.ply; writing it would overwrite the input: choose "
         r"another output path", unchanged=lambda w: [w.user]),
    Case("reconstruct-preview-is-the-mask", lambda w: rec("rgb.png")(w)[:-1] + [str(w.user / "m.ply"), "--mask",
                                                                                  str(w.user / "m.preview.png")],
         r"--out \(its preview\) \S+m\.preview\.png is the input --mask \S+m\.preview\.png; writing it would "
         r"overwrite the input: choose another output path", unchanged=lambda w: [w.run, w.user]),
    Case("reconstruct-out-obj", lambda w: rec("render.png")(w)[:-1] + [str(w.out / "chair.obj")],
         r"--out \S+chair\.obj: a point cloud is written as \.ply, not \.obj; pass --out \S+chair\.ply; for an OBJ "
         r"mesh add --mesh --mesh-format obj"),
    Case("view-out-not-html", lambda w: ["view", str(w.user / "cloud.npy"), "--out", str(w.user / "cloud.ply"),
                                         "--no-open"],
         r"--out \S+cloud\.ply: pdm view writes an HTML page; pass a name ending in \.html, e\.g\. --out "
         r"\S+cloud\.html", unchanged=lambda w: [w.user]),
    # PLY headers numpy refuses, values float32 cannot hold
    Case("ply-duplicate-property", lambda w: ["view", str(w.user / "dup-x.ply"), "--out", str(w.out / "v.html"),
                                              "--no-open"],
         r"point cloud \S+dup-x\.ply: element 'vertex' declares the property 'x' twice; re-export it as a PLY/NPY "
         r"with an \(N, 3\) array of xyz", unchanged=lambda w: [w.user, w.out]),
    Case("ply-count-not-a-number", lambda w: ["mesh", str(w.user / "count-not-a-number.ply"), "--out",
                                              str(w.out / "m.ply")],
         r"point cloud \S+count-not-a-number\.ply: element 'vertex' has the count '\\\\xe0\\\\xa5\\\\xac.*', not a whole "
         r"number; .*",
         unchanged=lambda w: [w.user, w.out]),
    Case("cloud-beyond-float32", lambda w: ["view", str(w.user / "beyond-float32.npy"), "--out",
                                            str(w.out / "v.html"), "--no-open"],
         r"point cloud \S+beyond-float32\.npy: coordinates up to \d\.\d+e\+39 overflow float32 \(at most "
         r"3\.4e\+38\); rescale the cloud \(e\.g\. to metres\) and save it again", subprocess=True,
         unchanged=lambda w: [w.user, w.out]),
    # camera files no camera can be made of
    Case("camera-nan-distance", rec("render.png", "--camera", "USER:cam-nan.json"),
         r"--camera \S+cam-nan\.json: azimuth, elevation and distance_ratio must be finite numbers \(got 30, 25, "
         r"nan\); fix the file"),
    Case("camera-zero-distance", rec("render.png", "--camera", "USER:cam-zero-distance.json"),
         r"--camera \S+cam-zero-distance\.json: distance_ratio 0 must be positive \(.*\); fix the file"),
    Case("camera-object-behind", rec("render.png", "--camera", "USER:cam-behind.json"),
         r"--camera \S+cam-behind\.json: T puts the object at depth -2, not in front of the camera .*; fix the "
         r"file"),
    Case("camera-not-a-rotation", rec("render.png", "--camera", "USER:cam-not-a-rotation.json"),
         r"--camera \S+cam-not-a-rotation\.json: R is not a rotation matrix \(orthonormal, determinant \+1\); fix "
         r"the file"),
    # checkpoints missing a field; a refused pickle inside a training folder
    Case("checkpoint-without-step", lambda w: rec_ckpt("x")(w)[:2] + ["--checkpoint", str(w.user / "no-step.pt"),
                                                                     "--out", str(w.out / "o.ply")],
         r"checkpoint \S+no-step\.pt lacks its training 'step' \(a whole number\); use a checkpoint written by pdm "
         r"train \(or retrain\)"),
    Case("checkpoint-normalization-without-scale", lambda w: rec_ckpt("x")(w)[:2] + [
        "--checkpoint", str(w.user / "no-scale.pt"), "--out", str(w.out / "o.ply")],
         r"checkpoint \S+no-scale\.pt has a 'normalization' field without a finite mean \(3 numbers\) and a "
         r"positive scale \(for itself and each of its categories\); .*"),
    Case("checkpoint-ema-without-shadow", lambda w: rec_ckpt("x")(w)[:2] + [
        "--checkpoint", str(w.user / "ema-without-shadow.pt"), "--out", str(w.out / "o.ply")],
         r"checkpoint \S+ema-without-shadow\.pt has an 'ema' field without its 'shadow' weights; .*"),
    Case("checkpoint-of-an-older-pdm", lambda w: rec_ckpt("x")(w)[:2] + [
        "--checkpoint", str(w.user / "older-arch.pt"), "--out", str(w.out / "o.ply")],
         r"checkpoint \S+older-arch\.pt holds settings this version of pdm cannot build \(its architecture lacks "
         r"model\.drop_path: it was written by an older pdm\); use a checkpoint written by this version's pdm "
         r"train"),
    Case("checkpoint-folder-with-a-refused-pickle", lambda w: rec_ckpt("x")(w)[:2] + [
        "--checkpoint", str(w.user / "refused-folder"), "--out", str(w.out / "o.ply")],
         r"checkpoint \S+refused-folder/checkpoints/step-00000006\.pt contains pickled code or objects, which pdm "
         r"refuses to load .*", check=no_side_effect),
    # values echoed back: bounded
    Case("yaml-alias-bomb", lambda w: ["train", "--run", str(w.run), "--config", str(w.user / "bomb.yaml")],
         r"config key 'train\.steps' must be an integer, got \[\[\[.{0,80}"),
    Case("category-very-long", lambda w: rec("render.png")(w)[:1] + [str(w.img / "render.png"), "--checkpoint",
                                                                     str(_labelled_ckpt()), "--category", "c" * 100_000,
                                                                     "--out", str(w.out / "o.ply")],
         r"--category 'c{30,40}\.\.\.c{30,40}' is not one the model was trained on; choose one of airplane, car, chair, "
         r"e\.g\. --category airplane"),
    # the category of a model trained with categories: asked for before the photo is segmented
    Case("category-missing", lambda w: ["reconstruct", str(w.img / "rgb.png"), "--checkpoint", str(_labelled_ckpt()),
                                        "--out", str(w.out / "o.ply")],
         r"this model \(\S+100pct\.pt\) was trained with a category per object: pass the photo's category with "
         r"--category NAME \(one of airplane, car, chair\), e\.g\. --category airplane"),
    # pdm demo --out at a file, over a torn demo.json
    Case("demo-out-is-a-file", lambda w: ["demo", "--out", str(w.user / "a-file")],
         r"--out \S+a-file is a file, not a folder; pass a folder for the demo's data and run, e\.g\. --out "
         r"runs/demo", unchanged=lambda w: [w.user]),
    Case("demo-over-a-torn-plan", lambda w: ["demo", "--out", str(w.user / "torn-demo")],
         r"\S+torn-demo/demo\.json is not a demo plan \(torn or edited JSON\); delete it to rerun the demo in "
         r"\S+torn-demo \(finished steps are kept\), or choose another --out", unchanged=lambda w: [w.user]),
    Case("run-stage-at-the-demo-folder", lambda w: ["sample", "--run", str(_demo_folder(w)), "--split", "100pct"],
         r"--run \S+demo-folder is the folder of pdm demo, not a run; its run is \S+demo-folder/run: pass --run "
         r"\S+demo-folder/run", unchanged=lambda w: [w.base / "demo-folder"]),
    Case("eval-folders-nothing-scored", lambda w: ["eval", "--pred", str(w.base / "bad-pred"), "--gt",
                                                   str(w.base / "good-gt"), "--json", str(w.out / "s.json")],
         r"nothing could be scored: all 1 clouds matched between --pred \S+bad-pred and --gt \S+good-gt failed "
         r"\(first: x: .*\); fix the clouds", unchanged=lambda w: [w.out, w.base / "bad-pred"],
         setup=lambda w: _unscorable_folders(w)),
]


def _unscorable_run(w) -> None:
    """``w.unscorable``: the trained run's data with one sample set, ``broken``, whose clouds are text."""
    w.unscorable = w.base / "unscorable" / "run"
    shutil.copytree(w.run / "data", w.unscorable / "data")
    test = [o for o in json.loads((w.run / "data" / "index.json").read_text())["objects"] if o["split"] == "test"]
    d = w.unscorable / "100pct" / "samples" / "broken"
    d.mkdir(parents=True)
    for o in test:
        (d / f"{o['uid']}.ply").write_text("not a cloud\n")
    (d / "index.json").write_text(json.dumps({"name": "broken", "objects": [
        {"uid": o["uid"], "category": o["category"], "file": f"{o['uid']}.ply"} for o in test]}))


def _unscorable_folders(w) -> None:
    (w.base / "bad-pred").mkdir()
    (w.base / "good-gt").mkdir()
    (w.base / "bad-pred" / "x.ply").write_text("not a cloud\n")
    np.save(w.base / "good-gt" / "x.npy", np.zeros((16, 3), np.float32))

_HOLDERS: list[subprocess.Popen] = []
#: The lock files the holders took: a killed holder leaves its lock behind, and a later row would meet it as a
#: stale lock (one more warning line), so the row that took it removes it.
_HELD_LOCKS: list[Path] = []


def _hold_lock(run: Path) -> None:
    from pdmcli.rundir import RunDir

    code = (f"from pdmcli.rundir import RunDir\nimport sys, time\nwith RunDir({str(run)!r}).lock('pdm holder'):\n"
            "    print('locked', flush=True)\n    time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], env=ENV, stdout=subprocess.PIPE)
    assert proc.stdout.readline().strip() == b"locked"
    _HOLDERS.append(proc)
    _HELD_LOCKS.append(RunDir(run).lock_path)


def _resolve(argv: list[str], w) -> list[str]:
    """``MASK:``/``IMG:`` placeholders -> files of the image folder, ``USER:`` -> files of the user folder."""
    return [str(w.img / a.split(":", 1)[1]) if a.startswith(("MASK:", "IMG:"))
            else str(w.user / a.split(":", 1)[1]) if a.startswith("USER:") else a for a in argv]


def _labelled_ckpt() -> Path:
    """A tiny model that embeds the category (airplane, car, chair; built once): the rows about a model that
    needs --category (the shipped demo weights let the photo decide)."""
    from builders.trained_run import build_labelled_checkpoint

    return build_labelled_checkpoint()


def _demo_folder(w) -> Path:
    """A folder laid out as ``pdm demo --out`` leaves it: demo.json and the run in ``run/`` (the trained run's
    config and manifest, enough to be told apart from a run)."""
    d = w.base / "demo-folder"
    if not d.exists():
        (d / "run").mkdir(parents=True)
        (d / "demo.json").write_text('{"plan": {}}')
        shutil.copy(w.run / "manifest.json", d / "run" / "manifest.json")
    return d


# --------------------------------------------------------------------------------------------- issue 39
# Nothing lost, nothing followed: a refused --force, outputs onto inputs or a run's own files, the lock, corrupt
# run state, numbers that are not finite or out of range, explicit options that cannot be honoured.
def _run_copy(w, name: str, *, drop: tuple[str, ...] = ()) -> Path:
    """A private copy of the trained run (``w.base/issue39/<name>/run``) without the paths ``drop``."""
    run = w.base / "issue39" / name / "run"
    if not run.exists():
        shutil.copytree(w.run, run, ignore=shutil.ignore_patterns(".lock"))
        for rel in drop:
            target = run / rel
            shutil.rmtree(target) if target.is_dir() else target.unlink()
    return run


def _sampled_copy(w, name: str) -> Path:
    """A run copy holding one sample set (``ddim2``, one object), then its data index removed."""
    run = w.base / "issue39" / name / "run"
    if not run.exists():
        _run_copy(w, name)
        assert run_cli(["sample", "--run", str(run), "--split", "100pct", "--steps", "2", "--limit", "1",
                        "--no-dws", "--quiet"]) == 0
        (run / "data" / "index.json").unlink()
    return run


def _edited_json(w, name: str, rel: str, edit: Callable[[dict], object]) -> Path:
    """A run copy whose JSON file ``rel`` got ``edit`` (the edit's return value replaces it when not None)."""
    run = _run_copy(w, name)
    data = json.loads((run / rel).read_text())
    new = edit(data)
    (run / rel).write_text(json.dumps(data if new is None else new))
    return run


def _planted_lock(w, name: str, plant: Callable[[Path], None]) -> Path:
    run = w.fresh / name
    if not run.exists():
        run.mkdir()
        w.victim = w.base / "issue39-victim.txt"
        w.victim.write_text("precious\n")
        plant(run / ".lock")
    return run


def _gt_folders(w) -> tuple[Path, Path]:
    pred, gt = w.base / "issue39-pred", w.base / "issue39-gt"
    if not gt.exists():
        for d in (pred, gt):
            d.mkdir()
            np.save(d / "x.npy", np.random.default_rng(0).random((32, 3)).astype(np.float32))
    return pred, gt


def _render_with_row(w, name: str, row: str) -> Path:
    """A copy of a render as ``<name>/rendering/00.png`` with ``row`` as its rendering_metadata.txt row 0."""
    d = w.base / "issue39-meta" / name / "rendering"
    if not d.exists():
        d.mkdir(parents=True)
        shutil.copy(w.img / "render.png", d / "00.png")
        (d / "rendering_metadata.txt").write_text(row + "\n")
    return d / "00.png"


def _user_file(w, name: str, text: str) -> Path:
    (w.user / name).write_text(text)
    return w.user / name


def _victim_intact(w) -> None:
    assert w.victim.read_text() == "precious\n", "the lock wrote through a planted link"


_CAM = {"R": np.eye(3).tolist(), "T": [0, 0, 2], "K": [[200, 0, 32], [0, 200, 32], [0, 0, 1]]}
_MANIFEST_FIX = r"restore it \(pdm writes it, it is not edited by hand\) or start another --run"
_INDEX_FIX = r"rerun `pdm preprocess --force` \(pdm writes it, it is not edited by hand\)"

REFUSED += [
    # (1) --force refused before it could run: the old outputs are all still there, byte for byte
    Case("force-train-without-data-index",
         lambda w: ["train", "--run", str(_run_copy(w, "force-train", drop=("data/index.json",))), "--split",
                    "100pct", "--force"],
         r"\S+/data/index\.json: not found; run `pdm preprocess` for this run first .*",
         unchanged=lambda w: [_run_copy(w, "force-train")]),
    Case("force-sample-without-data-index",
         lambda w: ["sample", "--run", str(_sampled_copy(w, "force-sample")), "--split", "100pct", "--steps", "2",
                    "--limit", "1", "--no-dws", "--force"],
         r"\S+/data/index\.json: not found; run `pdm preprocess` for this run first .*",
         unchanged=lambda w: [_sampled_copy(w, "force-sample")]),
    # (2) one output guard: never an input folder's file, a run's own file; set names that shadow none
    Case("eval-json-onto-a-gt-cloud", lambda w: ["eval", "--pred", str(_gt_folders(w)[0]), "--gt",
                                                 str(_gt_folders(w)[1]), "--json", str(_gt_folders(w)[1] / "x.npy")],
         r"--json \S+x\.npy is inside the input folder --gt \S+issue39-gt; writing there would change what is "
         r"read: choose an output path outside it", unchanged=lambda w: list(_gt_folders(w))),
    Case("eval-json-onto-a-runs-manifest", lambda w: ["eval", "--pred", str(_gt_folders(w)[0]), "--gt",
                                                      str(_gt_folders(w)[1]), "--json", str(w.run / "manifest.json")],
         r"--json \S+manifest\.json is a file of run directory \S+, which its stages write; choose an output path "
         r"outside it", unchanged=lambda w: [w.run, *_gt_folders(w)]),
    Case("eval-compare-json-into-a-compared-run", lambda w: ["eval", "--compare", str(w.run), "--json",
                                                             str(w.run / "100pct" / "eval" / "metrics.json")],
         r"--json \S+metrics\.json is inside the input folder RUN \S+; writing there would change what is read: "
         r"choose an output path outside it"),
    Case("sample-name-shadows-the-split-summary", lambda w: ["sample", "--run", str(w.run), "--split", "100pct",
                                                             "--name", "metrics.json"],
         r"--name 'metrics\.json' is the name of one of the split's own files \(its eval summary, scores or "
         r"index\); choose another name, e\.g\. --name ddim50-dws"),
    # (3) the lock: never followed, a regular file only, nothing left behind by a refusal
    Case("lock-is-a-link", lambda w: ["preprocess", "--run", str(_planted_lock(
        w, "lock-link", lambda p: p.symlink_to(w.victim))), "--root", str(w.r2n2), *PRE_SETS],
         r"\S+/\.lock is not a regular file \(a link, a folder or a device was found there\); remove it and rerun "
         r"\(pdm makes it itself\)", unchanged=lambda w: [w.fresh / "lock-link", w.victim], check=_victim_intact),
    Case("lock-is-a-hard-link", lambda w: ["preprocess", "--run", str(_planted_lock(
        w, "lock-hard-link", lambda p: os.link(w.victim, p))), "--root", str(w.r2n2), *PRE_SETS],
         r"\S+/\.lock is not a regular file .*", unchanged=lambda w: [w.fresh / "lock-hard-link", w.victim],
         check=_victim_intact),
    Case("lock-is-a-folder", lambda w: ["preprocess", "--run", str(_planted_lock(
        w, "lock-folder", lambda p: p.mkdir())), "--root", str(w.r2n2), *PRE_SETS],
         r"\S+/\.lock is not a regular file .*", unchanged=lambda w: [w.fresh / "lock-folder"]),
    Case("refusal-on-a-new-run-leaves-no-lock", lambda w: ["train", "--run", str(w.fresh / "new-run"), "--split",
                                                           "100pct"],
         r"\S+new-run/data/index\.json: not found; .*", unchanged=lambda w: [w.fresh / "new-run"],
         check=lambda w: not (w.fresh / "new-run").exists() or pytest.fail("the refused command left its run")),
    # (4) run state of the wrong JSON types: one line naming the file, in pdm status and the stages
    Case("manifest-stages-a-list-status", lambda w: ["status", "--run", str(_edited_json(
        w, "man-list", "manifest.json", lambda d: {"stages": []}))],
         r"\S+manifest\.json: stages is \[\], expected an object; " + _MANIFEST_FIX,
         unchanged=lambda w: [_run_copy(w, "man-list")]),
    Case("manifest-entry-a-string-train", lambda w: ["train", "--run", str(_edited_json(
        w, "man-str", "manifest.json", lambda d: d["stages"].__setitem__("train:100pct:recon", "done"))),
        "--split", "100pct"],
         r"\S+manifest\.json: stages\.train:100pct:recon is 'done', expected an object; " + _MANIFEST_FIX,
         unchanged=lambda w: [_run_copy(w, "man-str")]),
    Case("manifest-extended-a-string-status", lambda w: ["status", "--run", str(_edited_json(
        w, "man-ext", "manifest.json", lambda d: d["stages"]["train:100pct:recon"].__setitem__("extended", "x")))],
         r"\S+manifest\.json: stages\.train:100pct:recon\.extended is 'x', expected a list; " + _MANIFEST_FIX,
         unchanged=lambda w: [_run_copy(w, "man-ext")]),
    Case("manifest-of-another-stage-sample", lambda w: ["sample", "--run", str(_edited_json(
        w, "man-other", "manifest.json", lambda d: d["stages"]["train:prior:100pct"].__setitem__("outputs", [1]))),
        "--split", "100pct"],
         r"\S+manifest\.json: stages\.train:prior:100pct\.outputs is \[1\], expected an object or null; "
         + _MANIFEST_FIX, unchanged=lambda w: [_run_copy(w, "man-other")]),
    Case("data-index-order-a-string-sample", lambda w: ["sample", "--run", str(_edited_json(
        w, "idx-order", "data/index.json", lambda d: d["objects"][0].__setitem__("order", "a"))), "--split", "100pct",
        "--steps", "2"],
         r"\S+data/index\.json: objects\[0\]\.order is 'a', expected a whole number; " + _INDEX_FIX,
         unchanged=lambda w: [_run_copy(w, "idx-order")]),
    Case("data-index-row-a-string-train", lambda w: ["train", "--run", str(_edited_json(
        w, "idx-row", "data/index.json", lambda d: d["objects"].__setitem__(0, "x"))), "--split", "100pct",
        "--set", "train.steps=7"],
         r"\S+data/index\.json: objects\[0\] is 'x', expected an object; " + _INDEX_FIX,
         unchanged=lambda w: [_run_copy(w, "idx-row")]),
    # (5) numbers from the user: finite and in range where they enter
    Case("bbox-nan", rec("rgb.png", "--bbox", "nan,0,10,10"),
         r"--bbox 'nan,0,10,10': the numbers must be finite pixels \(no nan or inf\), e\.g\. --bbox 10,20,200,220"),
    Case("bbox-beyond-float", rec("rgb.png", "--bbox", "0,0,1e400,10"),
         r"--bbox '0,0,1e400,10': the numbers must be finite pixels .*"),
    Case("camera-focal-beyond-float32", lambda w: rec("render.png", "--camera", str(_user_file(
        w, "cam-huge-k.json", json.dumps({**_CAM, "K": [[1e300, 0, 32], [0, 1e300, 32], [0, 0, 1]]}))))(w),
         r"--camera \S+cam-huge-k\.json: T and K must hold values within \+-1e\+07 \(got up to 1e\+300\); fix the "
         r"file", subprocess=True),
    Case("camera-row-far-away", lambda w: rec("render.png", "--camera", str(_user_file(
        w, "cam-far.json", '{"azimuth": 30, "elevation": 25, "distance_ratio": 1e300}')))(w),
         r"--camera \S+cam-far\.json: azimuth 30 must be within -360\.\.360 degrees and distance_ratio 1e\+300 at "
         r"most 100; fix the file", subprocess=True),
    Case("camera-true-for-a-number", lambda w: rec("render.png", "--camera", str(_user_file(
        w, "cam-bool.json", json.dumps({**_CAM, "R": [[True, 0, 0], [0, 1, 0], [0, 0, 1]]}))))(w),
         r"--camera \S+cam-bool\.json: R, T and K must hold numbers, not true/false; fix the file"),
    Case("render-metadata-row-nan", lambda w: ["reconstruct", str(_render_with_row(w, "nan", "nan 25 0 0.8 25")),
                                               "--run", str(w.run), "--split", "100pct", "--steps", "2", "--out",
                                               str(w.out / "meta.ply")],
         r"\S+rendering_metadata\.txt: row 0 is not 'azimuth elevation in-plane distance-ratio fov' numbers: "
         r"'nan 25 0 0\.8 25'; fix the row, or pass --camera", subprocess=True),
    Case("render-metadata-row-far-away", lambda w: ["reconstruct", str(_render_with_row(w, "far", "30 25 0 1e300 25")),
                                                    "--run", str(w.run), "--split", "100pct", "--steps", "2",
                                                    "--out", str(w.out / "meta.ply")],
         r"\S+rendering_metadata\.txt row 0: azimuth 30 must be within -360\.\.360 degrees and distance_ratio "
         r"1e\+300 at most 100; fix the file", subprocess=True),
    Case("mesh-beyond-float32", lambda w: ["view", str(_user_file(w, "huge.obj", "v 1e300 0 0\nv 0 1e300 0\n"
                                                                              "v 0 0 1e300\nf 1 2 3\n")),
                                           "--out", str(w.out / "huge.html"), "--no-open"],
         r"mesh \S+huge\.obj: coordinates up to 1e\+300 overflow float32 \(at most 3\.4e\+38\); rescale the mesh "
         r"\(e\.g\. to metres\) and save it again", subprocess=True, unchanged=lambda w: [w.out]),
    # (7) an explicit option that cannot be honoured is refused; the split that was asked for is named
    Case("reconstruct-run-whose-training-never-finished", lambda w: ["reconstruct", str(w.img / "render.png"),
                                                                     "--run", str(_edited_json(
        w, "unfinished", "manifest.json", lambda d: d["stages"]["train:100pct:recon"].__setitem__("status",
                                                                                               "interrupted"))),
        "--steps", "2", "--out", str(w.out / "unfinished.ply")],
         r"no finished model in \S+: the training of split 100pct has not finished; rerun `pdm train --run \S+ "
         r"--split 100pct` to resume it \(or pass --split 100pct to use its last checkpoint anyway\)",
         unchanged=lambda w: [_run_copy(w, "unfinished"), w.out]),
    Case("sample-dws-without-a-prior", lambda w: ["sample", "--run", str(_run_copy(w, "no-prior", drop=(
        "100pct/prior",))), "--split", "100pct", "--steps", "2", "--dws"],
         r"--dws needs the split's prior, and \S+100pct/prior holds none; run `pdm train --run \S+ --prior --split "
         r"100pct` first, or sample without it \(--no-dws\)", unchanged=lambda w: [_run_copy(w, "no-prior")]),
    Case("sample-fusion-bdm-without-a-prior", lambda w: ["sample", "--run", str(_run_copy(w, "no-prior")), "--split",
                                                         "100pct", "--steps", "2", "--fusion", "bdm"],
         r"--fusion bdm needs the split's prior, .*", unchanged=lambda w: [_run_copy(w, "no-prior")]),
    Case("reconstruct-dws-without-a-prior", lambda w: ["reconstruct", str(w.img / "render.png"), "--run",
                                                       str(_run_copy(w, "no-prior")), "--split", "100pct", "--steps",
                                                       "2", "--dws", "--out", str(w.out / "dws.ply")],
         r"--dws needs the split's prior, and none is there \(pdm train --prior\); train it first, or reconstruct "
         r"without it \(--no-dws\)", unchanged=lambda w: [_run_copy(w, "no-prior"), w.out]),
]


def run_row(case: Case, w, capsys) -> tuple[int, str]:
    argv = _resolve(case.argv(w), w)
    if case.subprocess:
        r = subprocess.run([sys.executable, "-m", "pdmcli", *argv], env=ENV, capture_output=True, text=True,
                           timeout=120)
        return r.returncode, r.stderr
    capsys.readouterr()
    code = run_cli(argv)
    return code, capsys.readouterr().err


def test_at_least_25_refusals():
    assert len(REFUSED) >= 25 and len({c.id for c in REFUSED}) == len(REFUSED)


@pytest.mark.parametrize("case", REFUSED, ids=[c.id for c in REFUSED])
def test_refused_with_one_line_exit_2_and_nothing_changed(case: Case, world, capsys):
    w = world
    if case.setup:
        case.setup(w)
    try:
        argv = case.argv  # build (and so prepare) the row's input before the snapshot
        built = argv(w)
        case = Case(case.id, lambda _w: built, case.pattern, case.unchanged, case.subprocess, None, case.check)
        watched = case.unchanged(w)
        before = snapshot(*watched)
        code, err = run_row(case, w, capsys)
        after = snapshot(*watched)
    finally:
        for proc in _HOLDERS:
            proc.kill()
            proc.wait()
        _HOLDERS.clear()
        for lock in _HELD_LOCKS:
            lock.unlink(missing_ok=True)
        _HELD_LOCKS.clear()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, f"exit {code}: {err}"
    assert len(lines) == 1 and lines[0].startswith("error: "), f"not one error line:\n{err}"
    assert re.fullmatch(case.pattern, lines[0][len("error: "):]), lines[0]
    assert after == before, f"changed: {sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))}"
    if case.check:
        case.check(w)


def test_read_only_run_directory_is_refused(world, capsys, monkeypatch):
    """Root ignores permission bits, so the kernel's answer for a read-only mount is simulated in-process
    (the lock file is the first thing any stage opens for writing)."""
    run = world.run
    before = snapshot(run)
    real_open = os.open

    def read_only(path, flags, *args, **kwargs):
        if str(path).startswith(str(run)) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", read_only)
    capsys.readouterr()
    assert run_cli(["sample", "--run", str(run), "--split", "100pct", "--force"]) == 2
    err = capsys.readouterr().err.strip()
    assert re.fullmatch(r"error: run directory \S+ is not writable \(Read-only file system\); make it writable "
                        r"or choose another --run", err), err
    monkeypatch.undo()
    assert snapshot(run) == before


# --------------------------------------------------------------------------------------------- accepted
@pytest.mark.parametrize("image,mode", [("jpeg.png", "RGB"), ("gray16.png", "I;16"), ("gray.png", "L"),
                                        ("cmyk.jpg", "CMYK")])
def test_accepted_image_kinds_reconstruct(world, capsys, image, mode):
    """A JPEG named .png is accepted by content (pixels matter, extensions lie); 16-bit, grayscale and CMYK
    are converted. Each gives a finite cloud and a preview whose left panel is the converted crop. The pixels
    are noise with a whole-frame --bbox, nothing to segment: --no-segment takes the box as the mask (automatic
    masks of each kind: tests/test_reconstruct_photo.py)."""
    from pdmcli.geometry.pointcloud import read_cloud

    assert Image.open(world.img / image).mode == mode
    out = world.out / "accepted" / f"{Path(image).stem}.ply"
    before = snapshot(world.run)
    assert run_cli(["reconstruct", str(world.img / image), "--run", str(world.run), "--split", "100pct",
                    "--steps", "2", "--bbox", "0,0,64,64", "--no-segment", "--out", str(out)]) == 0
    pts = read_cloud(out)
    assert pts.shape == (256, 3) and np.isfinite(pts).all()
    preview = np.asarray(Image.open(out.with_suffix(".preview.png")))
    assert preview.shape[0] == 224 and preview.shape[2] == 3 and preview[:, :224].std() > 0
    if mode in ("L", "I;16"):  # gray in, gray crop out: the three channels agree
        crop = preview[:, :224].astype(int)
        assert (crop[..., 0] == crop[..., 1]).all() and (crop[..., 1] == crop[..., 2]).all()
    assert snapshot(world.run) == before  # reconstruct writes only its --out files
    capsys.readouterr()


def test_stale_lock_is_taken_over_not_refused(world, capsys):
    """A lock file naming a dead pid (the process was killed) does not block the next command: it is taken
    over, with a warning naming the dead pid."""
    run = world.fresh / "stale"
    run.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (run / ".lock").write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename, "what": "pdm old"}))
    capsys.readouterr()
    assert run_cli(["preprocess", "--run", str(run), "--root", str(world.r2n2), *PRE_SETS]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert f"took over a stale lock left by pid {dead.pid} (pdm old)" in err
    assert json.loads((run / "manifest.json").read_text())["stages"]["preprocess"]["status"] == "done"
    assert (run / ".lock").stat().st_size == 0  # released


@pytest.mark.parametrize("name,mutate,reason", [
    ("skip-missing-field", _drop("mask"), "entry lacks mask"),
    ("skip-dotdot", _set("mask", "../secret.png"), "mask '../secret.png': path leaves the dataset root"),
    ("skip-bbox-outside", _set("bbox", [900, 900, 1000, 1000]), "lies entirely outside the"),
], ids=["missing-field", "dotdot", "bbox-outside"])
def test_skip_mode_records_the_reason_and_keeps_the_rest(world, capsys, name, mutate, reason):
    """The default data.on_error=skip: the bad entry is left out with its reason in the datacard, the other
    photos are preprocessed."""
    root = pix3d_variant(world, name, mutate)
    run = fresh_run(world, name)
    assert run_cli(["preprocess", "--run", str(run), "--dataset", "pix3d", "--root", str(root), *PRE_SETS]) == 0
    card = json.loads((run / "data" / "datacard.json").read_text())
    assert [s["source"] for s in card["skipped"]] and reason in card["skipped"][0]["reason"]
    assert len(card["skipped"]) == 1 and card["total_samples"] == 3  # 4 photos, one left out
    assert reason in (run / "data" / "datacard.md").read_text()
    capsys.readouterr()


# --------------------------------------------------------------------------------------------- mid-run
def _nan_cloud(root: Path) -> Callable[[], None]:
    npy = sorted((root / "ShapeNetCore.v2.PC15k").rglob("*.npy"))[0]
    good = npy.read_bytes()
    c = np.load(npy)
    c[5] = np.nan
    np.save(npy, c)
    return lambda: npy.write_bytes(good)


def _inf_cloud(root: Path) -> Callable[[], None]:
    npy = sorted((root / "ShapeNetCore.v2.PC15k").rglob("*.npy"))[0]
    good = npy.read_bytes()
    c = np.load(npy)
    c[0, 1] = np.inf
    np.save(npy, c)
    return lambda: npy.write_bytes(good)


def _empty_cloud(root: Path) -> Callable[[], None]:
    npy = sorted((root / "ShapeNetCore.v2.PC15k").rglob("*.npy"))[0]
    good = npy.read_bytes()
    np.save(npy, np.zeros((0, 3), np.float32))
    return lambda: npy.write_bytes(good)


def _faceless_mesh(root: Path) -> Callable[[], None]:
    obj = sorted((root / "model").rglob("model.obj"))[0]
    good = obj.read_bytes()
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    return lambda: obj.write_bytes(good)


def _bbox_outside(root: Path) -> Callable[[], None]:
    good = (root / "pix3d.json").read_bytes()
    entries = json.loads(good)
    entries[0]["bbox"] = [900, 900, 1000, 1000]
    (root / "pix3d.json").write_text(json.dumps(entries))
    return lambda: (root / "pix3d.json").write_bytes(good)


def _renderings_escape(root: Path) -> Callable[[], None]:
    listing = sorted((root / "ShapeNetRendering").rglob("rendering"))[0] / "renderings.txt"
    listing.write_text("../../../../../outside.png\n")
    return lambda: listing.unlink()


@pytest.mark.parametrize("name,dataset,damage,pattern", [
    ("nan-cloud", "r2n2", _nan_cloud, r"ShapeNetCore\.v2\.PC15k/\S+\.npy: ground truth contains NaN or inf"),
    ("inf-cloud", "r2n2", _inf_cloud, r"ShapeNetCore\.v2\.PC15k/\S+\.npy: ground truth contains NaN or inf"),
    ("empty-cloud", "r2n2", _empty_cloud,
     r"ShapeNetCore\.v2\.PC15k/\S+\.npy: ground truth has shape \(0, 3\), expected \(N, 3\) with N > 0"),
    ("faceless-mesh", "pix3d", _faceless_mesh, r"mesh model/chair/\S+/model\.obj: has no faces"),
    ("bbox-outside", "pix3d", _bbox_outside,
     r"bbox \[900\.0, 900\.0, 1000\.0, 1000\.0\]: lies entirely outside the \d+x\d+ image"),
    ("renderings-leave-root", "r2n2", _renderings_escape,
     r"\S+renderings\.txt: '\.\./\.\./\.\./\.\./\.\./outside\.png' is not a file name in this folder \(path "
     r"leaves the dataset root\); list the view files by name, e\.g\. 00\.png"),
], ids=["nan-cloud", "inf-cloud", "empty-cloud", "faceless-mesh", "bbox-outside", "renderings-leave-root"])
def test_dataset_errors_found_while_preprocessing(world, capsys, name, dataset, damage, pattern):
    """Found only when the object is read (pass 2/4): one line, exit 2, the failure recorded, no index.json
    (the data is not marked complete); with the dataset fixed the same command resumes, no --force needed.
    In skip mode the same entry is left out with the reason in the datacard."""
    root = world.datasets / f"mid-{name}"
    shutil.copytree(world.r2n2 if dataset == "r2n2" else world.pix3d, root)
    repair = damage(root)
    run = fresh_run(world, f"mid-{name}")
    argv = ["preprocess", "--run", str(run), "--dataset", dataset, "--root", str(root), *PRE_SETS]
    capsys.readouterr()
    assert run_cli(argv + ["--set", "data.on_error=fail"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(pattern, err) and "data.on_error=fail" in err, err
    entry = json.loads((run / "manifest.json").read_text())["stages"]["preprocess"]
    assert entry["status"] == "failed" and re.search(pattern, entry["error"])
    assert not (run / "data" / "index.json").exists()

    skip = fresh_run(world, f"mid-{name}-skip")
    assert run_cli(["preprocess", "--run", str(skip), "--dataset", dataset, "--root", str(root), *PRE_SETS]) == 0
    card = json.loads((skip / "data" / "datacard.json").read_text())
    assert len(card["skipped"]) >= 1 and re.search(pattern, card["skipped"][0]["reason"])

    repair()
    assert run_cli(argv + ["--set", "data.on_error=fail"]) == 0  # same command, dataset fixed: resumes
    out = " ".join(capsys.readouterr().out.split())
    assert "resume preprocess" in out and "0 skipped" in out


#: The CLI's own modules (its options are theirs to name: None) and, per module, the starts of the strings that
#: land in a file as a command line (config.yaml's header).
CLI_TEXT = {"pdmcli/cli.py": None, "pdmcli/stage.py": None,
            "pdmcli/config.py": ('"pdm train --run runs/shapenet-chair', '"--set model.encoder_weights'),
            "pdmcli/runner.py": ('f"{stage.name}.\\nEdit with --set/--config',)}


def _option_texts(path: Path) -> list[tuple[int, str]]:
    """(line, string) of each string literal of ``path`` (not a docstring) naming a ``--option`` outside a
    command (```pdm train --run R``` or ``pdm train --prior`` up to a ``;`` or ``)``: a command is the same
    for every caller)."""
    import io
    import tokenize

    found, tick = [], False
    for tok in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
        if tok.type == tokenize.NEWLINE:
            tick = False
        if tok.type != tokenize.STRING:
            continue
        quote = re.match(r"[rRbBfFuU]*('''|\"\"\"|'|\")", tok.string)
        if len(quote.group(1)) == 3:
            continue
        for k, part in enumerate(tok.string[quote.end():-len(quote.group(1))].split("`")):
            tick = tick != (k > 0)
            if not tick and re.search(r"(?<![\w-])--[a-z]", re.sub(r"\bpdm [a-z]+[^;)]*", "", part)):
                found.append((tok.start[0], tok.string))
    return found


def test_library_messages_name_arguments_and_the_cli_words_them_as_options(capsys):
    """A library error names what the caller gives as its argument (``str(err)``: ``bbox``, ``mesh_format``),
    the CLI as its option (``--bbox``, ``--mesh-format``): the error line, a wrapping error and the UI's
    warnings; and no library message spells a CLI option itself (the CLI's own modules aside)."""
    from pdmcli.console import UI
    from pdmcli.errors import DataError, UserError, Worded, marked, option
    from pdmcli.inference.framing import parse_bbox

    with pytest.raises(UserError) as caught:
        parse_bbox("abc", 100, 80)
    assert str(caught.value).startswith("bbox 'abc': expected four numbers") and "e.g. bbox 10,20" in str(caught.value)
    assert caught.value.cli_message.startswith("--bbox 'abc': expected four numbers")
    err = DataError(f"no mask; pass {option('mask')} or {option('mesh_format')}")
    assert str(err) == "no mask; pass mask or mesh_format"
    assert UserError(f"{err.message} (first photo)").cli_message == "no mask; pass --mask or --mesh-format (first photo)"
    note = Worded(err)                             # a note or warning the library hands its caller
    assert note == "no mask; pass mask or mesh_format" and isinstance(note, str)
    UI().warn(note)
    assert capsys.readouterr().err.strip() == "warning: no mask; pass --mask or --mesh-format"
    assert UserError(f"{marked(note)} (first photo)").cli_message.endswith("--mesh-format (first photo)")
    with pytest.raises(ValueError):
        option("--mask")
    root = Path(__file__).resolve().parent.parent
    spelled = [f"{p.relative_to(root)}:{line}: {text[:80]}" for p in sorted((root / "pdmcli").rglob("*.py"))
               if CLI_TEXT.get(p.relative_to(root).as_posix(), ()) is not None
               for line, text in _option_texts(p) if not text.startswith(CLI_TEXT.get(p.relative_to(root).as_posix(), ()))]
    assert not spelled, "library messages that spell a CLI option (use errors.option):\n" + "\n".join(spelled)
