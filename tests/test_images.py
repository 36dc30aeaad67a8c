"""Safe image loading: every malformed input gives one DataError line; every valid mode converts correctly."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from pdmcli.errors import DataError
from pdmcli.imaging.images import image_size, load_image, load_mask


def _rgb(h=16, w=20, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _one_line(err: pytest.ExceptionInfo) -> str:
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def _png16_rgb(a: np.ndarray) -> bytes:
    """A 16-bit-per-channel RGB PNG (Pillow cannot write one), a: (H, W, 3) uint16."""
    h, w, _ = a.shape
    raw = b"".join(b"\x00" + a[i].astype(">u2").tobytes() for i in range(h))
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(raw))
            + _png_chunk(b"IEND", b""))


def test_rgb_png_roundtrip(tmp_path):
    a = _rgb()
    Image.fromarray(a).save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    assert out.dtype == np.uint8 and out.shape == (16, 20, 3)
    np.testing.assert_array_equal(out, a)
    assert image_size(tmp_path / "a.png") == (20, 16)


def test_rgba_modes(tmp_path):
    a = np.dstack([_rgb(), np.full((16, 20), 77, np.uint8)])
    Image.fromarray(a, "RGBA").save(tmp_path / "a.png")
    np.testing.assert_array_equal(load_image(tmp_path / "a.png", mode="RGBA"), a)
    # alpha is dropped (not composited) for RGB, as the reference does
    np.testing.assert_array_equal(load_image(tmp_path / "a.png"), a[..., :3])
    # an RGB file asked for as RGBA gets opaque alpha
    Image.fromarray(a[..., :3]).save(tmp_path / "b.png")
    out = load_image(tmp_path / "b.png", mode="RGBA")
    assert (out[..., 3] == 255).all()


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="file not found") as e:
        load_image(tmp_path / "nope.png")
    assert "nope.png" in _one_line(e)


def test_directory_is_not_an_image(tmp_path):
    with pytest.raises(DataError, match="not a regular file"):
        load_image(tmp_path)


def test_text_file_is_not_an_image(tmp_path):
    p = tmp_path / "notes.png"
    p.write_text("this is not a picture\n")
    with pytest.raises(DataError, match="not an image") as e:
        load_image(p)
    _one_line(e)


def test_truncated_png(tmp_path):
    Image.fromarray(_rgb(64, 64)).save(tmp_path / "full.png")
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="truncated or corrupt") as e:
        load_image(tmp_path / "cut.png")
    _one_line(e)


def test_jpeg_named_png_decodes_by_content(tmp_path):
    a = np.full((32, 32, 3), (200, 40, 90), np.uint8)
    Image.fromarray(a).save(tmp_path / "photo.png", format="JPEG", quality=95)
    out = load_image(tmp_path / "photo.png")
    assert out.shape == (32, 32, 3)
    assert np.abs(out.astype(int) - a.astype(int)).max() <= 6  # JPEG is lossy but close on a flat colour


@pytest.mark.parametrize("size", [(1, 1), (7, 100), (100, 7)])
def test_too_small(tmp_path, size):
    Image.new("RGB", size).save(tmp_path / "s.png")
    with pytest.raises(DataError, match="too small"):
        load_image(tmp_path / "s.png")


def test_decompression_bomb_guard_per_call(tmp_path):
    Image.new("L", (100, 100)).save(tmp_path / "big.png")
    before = Image.MAX_IMAGE_PIXELS
    with pytest.raises(DataError, match="exceeds the limit of 9999"):
        load_image(tmp_path / "big.png", max_pixels=9999)
    assert Image.MAX_IMAGE_PIXELS == before  # no global mutation
    assert load_image(tmp_path / "big.png", max_pixels=10000).shape == (100, 100, 3)
    with pytest.raises(DataError, match="exceeds the limit"):
        image_size(tmp_path / "big.png", max_pixels=9999)


def test_bomb_header_rejected_before_decoding(tmp_path):
    # A PNG header claiming 30000 x 30000 pixels with almost no data: refused from the header alone.
    ihdr = struct.pack(">IIBBBBB", 30000, 30000, 8, 0, 0, 0, 0)
    data = (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 10))
            + _png_chunk(b"IEND", b""))
    (tmp_path / "bomb.png").write_bytes(data)
    with pytest.raises(DataError, match="pixels"):
        load_image(tmp_path / "bomb.png")


def test_16bit_gray_rescaled(tmp_path):
    a = (np.arange(16 * 16, dtype=np.uint32).reshape(16, 16) * 256 + 255).astype(np.uint16)
    Image.fromarray(a).save(tmp_path / "g16.png")
    assert Image.open(tmp_path / "g16.png").mode == "I;16"
    out = load_image(tmp_path / "g16.png", mode="L")
    np.testing.assert_array_equal(out, (a >> 8).astype(np.uint8))  # high byte, not clipped to 255
    rgb = load_image(tmp_path / "g16.png")
    np.testing.assert_array_equal(rgb, np.repeat(out[..., None], 3, axis=2))


def test_16bit_rgb(tmp_path):
    a = np.random.default_rng(1).integers(0, 65536, (9, 11, 3)).astype(np.uint16)
    (tmp_path / "c16.png").write_bytes(_png16_rgb(a))
    out = load_image(tmp_path / "c16.png")
    np.testing.assert_array_equal(out, (a >> 8).astype(np.uint8))


def test_grayscale_to_rgb(tmp_path):
    g = _rgb()[..., 0]
    Image.fromarray(g, "L").save(tmp_path / "g.png")
    out = load_image(tmp_path / "g.png")
    np.testing.assert_array_equal(out, np.repeat(g[..., None], 3, axis=2))
    np.testing.assert_array_equal(load_image(tmp_path / "g.png", mode="L"), g)


def test_cmyk_to_rgb(tmp_path):
    Image.new("CMYK", (10, 10), (0, 255, 255, 0)).save(tmp_path / "c.jpg", quality=100)
    out = load_image(tmp_path / "c.jpg")
    assert out.shape == (10, 10, 3)
    r, g, b = out.reshape(-1, 3).mean(0)
    assert r > 230 and g < 30 and b < 30  # C=0, M=Y=100 % is red


def test_palette_to_rgb_and_transparency(tmp_path):
    pal = Image.new("P", (12, 12), 1)
    pal.putpalette([0, 0, 0, 10, 200, 30] + [0] * (256 * 3 - 6))
    pal.info["transparency"] = 0
    pal.putpixel((0, 0), 0)
    pal.save(tmp_path / "p.png", transparency=0)
    rgb = load_image(tmp_path / "p.png")
    assert tuple(rgb[5, 5]) == (10, 200, 30)
    rgba = load_image(tmp_path / "p.png", mode="RGBA")
    assert rgba[0, 0, 3] == 0 and rgba[5, 5, 3] == 255


def test_bad_mode_argument(tmp_path):
    with pytest.raises(ValueError):
        load_image(tmp_path / "x.png", mode="CMYK")


def test_mask_ok_and_threshold(tmp_path):
    m = np.zeros((10, 12), np.uint8)
    m[2:5, 3:9] = 255
    m[8, 8] = 100  # below threshold: background
    Image.fromarray(m).save(tmp_path / "m.png")
    out = load_mask(tmp_path / "m.png", (10, 12))
    assert out.dtype == np.uint8 and set(np.unique(out)) == {0, 1}
    np.testing.assert_array_equal(out, (m >= 128).astype(np.uint8))


def test_mask_empty(tmp_path):
    Image.fromarray(np.zeros((10, 12), np.uint8)).save(tmp_path / "m.png")
    with pytest.raises(DataError, match="empty"):
        load_mask(tmp_path / "m.png", (10, 12))


def test_mask_wrong_size_names_both(tmp_path):
    Image.fromarray(np.full((10, 12), 255, np.uint8)).save(tmp_path / "m.png")
    with pytest.raises(DataError) as e:
        load_mask(tmp_path / "m.png", (20, 30))
    msg = _one_line(e)
    assert "12x10" in msg and "30x20" in msg
