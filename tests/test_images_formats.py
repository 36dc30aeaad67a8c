"""Every photo format `pdm reconstruct` meets, written with Pillow from one known RGB image and read back with
:func:`pdmcli.imaging.images.load_photo`: exact for lossless files, a stated tolerance for JPEG; alpha reported where the
file has one; EXIF orientation applied (and *not* by :func:`load_image`, whose dataset callers need the stored
grid)."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from pdmcli.errors import DataError
from pdmcli.imaging.images import load_image, load_photo

H, W = 48, 64  # not square: a rotation shows in the shape


def _known() -> np.ndarray:
    """(H, W, 3) uint8: smooth gradients and a few flat blocks (JPEG keeps them within a few levels)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.stack([40 + 180 * xx / (W - 1), 30 + 190 * yy / (H - 1), 200 - 120 * (xx + yy) / (W + H - 2)], -1)
    img[8:24, 8:24] = (230, 40, 40)
    img[28:44, 40:60] = (20, 20, 120)
    return np.round(img).astype(np.uint8)


def _grey() -> np.ndarray:
    return np.asarray(Image.fromarray(_known()).convert("L"))


def _save(path, im: Image.Image, **kw):
    im.save(path, **kw)
    return path


def _png16(a: np.ndarray, colour_type: int) -> bytes:
    """A 16-bit PNG (Pillow writes none with colour): a (H, W, C) uint16, colour type 0 / 2 / 4 / 6."""
    h, w = a.shape[:2]
    raw = b"".join(b"\x00" + a[i].astype(">u2").tobytes() for i in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, colour_type, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def _jpeg_error(a: np.ndarray, b: np.ndarray) -> tuple[float, int]:
    d = np.abs(a.astype(np.int16) - b.astype(np.int16))
    return float(d.mean()), int(d.max())


# Measured at quality 95 on _known() without chroma subsampling (4:4:4, ``subsampling=0``): mean |error| 0.62
# levels, max 10 (RGB); CMYK 0.09 / 3; grey 0.17 / 3. With Pillow's default 4:2:0 the saturated blocks' edges
# reach 83 levels, the mean 2.8. An unconverted CMYK (Adobe-inverted) or channel-swapped image is off by ~100.
JPEG_MEAN, JPEG_MAX = 2.0, 16
JPEG_420_MEAN = 4.0
Q = {"quality": 95, "subsampling": 0}


def test_png_rgb_exact_and_no_alpha(tmp_path):
    p = load_photo(_save(tmp_path / "a.png", Image.fromarray(_known())))
    np.testing.assert_array_equal(p.rgb, _known())
    assert p.alpha is None and p.orientation == 1
    assert (p.rgba[..., 3] == 255).all()
    np.testing.assert_array_equal(p.rgba[..., :3], _known())


def test_jpeg_rgb_within_tolerance(tmp_path):
    p = load_photo(_save(tmp_path / "a.jpg", Image.fromarray(_known()), **Q))
    assert p.rgb.shape == (H, W, 3) and p.alpha is None
    mean, mx = _jpeg_error(p.rgb, _known())
    assert mean <= JPEG_MEAN and mx <= JPEG_MAX
    q = load_photo(_save(tmp_path / "b.jpg", Image.fromarray(_known()), quality=95))  # 4:2:0, as cameras write
    assert _jpeg_error(q.rgb, _known())[0] <= JPEG_420_MEAN


def test_cmyk_jpeg_within_tolerance(tmp_path):
    path = _save(tmp_path / "c.jpg", Image.fromarray(_known()).convert("CMYK"), **Q)
    assert Image.open(path).mode == "CMYK"
    p = load_photo(path)
    mean, mx = _jpeg_error(p.rgb, _known())
    assert mean <= JPEG_MEAN and mx <= JPEG_MAX and p.alpha is None


def test_rgba_png_reports_its_alpha_exactly(tmp_path):
    alpha = np.zeros((H, W), np.uint8)
    alpha[10:40, 12:50] = 255
    alpha[20:30, 20:30] = 77
    p = load_photo(_save(tmp_path / "a.png", Image.fromarray(np.dstack([_known(), alpha]), "RGBA")))
    np.testing.assert_array_equal(p.rgb, _known())  # straight colour, not composited
    np.testing.assert_array_equal(p.alpha, alpha)
    # An RGBA file that is fully opaque still *has* alpha: reported, all 255 (the caller decides what it means).
    q = load_photo(_save(tmp_path / "o.png", Image.fromarray(np.dstack([_known(), np.full((H, W), 255, np.uint8)]))))
    assert q.alpha is not None and (q.alpha == 255).all()


def test_grey_and_grey_alpha(tmp_path):
    g = _grey()
    p = load_photo(_save(tmp_path / "g.png", Image.fromarray(g, "L")))
    np.testing.assert_array_equal(p.rgb, np.repeat(g[..., None], 3, axis=2))
    assert p.alpha is None
    a = (np.arange(H * W) % 256).astype(np.uint8).reshape(H, W)
    q = load_photo(_save(tmp_path / "la.png", Image.fromarray(np.dstack([g, a]), "LA")))
    np.testing.assert_array_equal(q.rgb, np.repeat(g[..., None], 3, axis=2))
    np.testing.assert_array_equal(q.alpha, a)
    # A grey JPEG: within the JPEG tolerance of the grey image.
    r = load_photo(_save(tmp_path / "g.jpg", Image.fromarray(g, "L"), **Q))
    mean, mx = _jpeg_error(r.rgb, np.repeat(g[..., None], 3, axis=2))
    assert mean <= JPEG_MEAN and mx <= JPEG_MAX


def test_16bit_grey_scaled_not_clipped(tmp_path):
    g = _grey()
    low = np.random.default_rng(0).integers(0, 256, (H, W)).astype(np.uint16)
    g16 = (g.astype(np.uint16) << 8) | low  # the high byte is the known grey, the low byte noise
    path = _save(tmp_path / "g16.png", Image.fromarray(g16))
    assert Image.open(path).mode == "I;16"
    p = load_photo(path)
    np.testing.assert_array_equal(p.rgb, np.repeat(g[..., None], 3, axis=2))
    # The naive conversion clips at 255 instead: almost white, nothing like the image.
    naive = np.asarray(Image.open(path).convert("L"))
    assert (naive == 255).mean() > 0.9
    # Mode "I" (32-bit integer, here a TIFF holding 16-bit values): the same rule.
    ipath = _save(tmp_path / "g32.tif", Image.fromarray(g16.astype(np.int32)))
    assert Image.open(ipath).mode == "I"
    np.testing.assert_array_equal(load_photo(ipath).rgb, p.rgb)


@pytest.mark.parametrize("colour_type", [2, 4, 6])
def test_16bit_colour_and_alpha_pngs(tmp_path, colour_type):
    rgb16 = _known().astype(np.uint16) * 257  # v * 257: the high byte is v
    a16 = np.tile(np.linspace(0, 65535, W).astype(np.uint16), (H, 1))
    grey16 = _grey().astype(np.uint16) * 257
    arr = {2: rgb16, 4: np.dstack([grey16, a16]), 6: np.dstack([rgb16, a16])}[colour_type]
    (tmp_path / "x.png").write_bytes(_png16(arr, colour_type))
    p = load_photo(tmp_path / "x.png")
    want = _known() if colour_type != 4 else np.repeat(_grey()[..., None], 3, axis=2)
    np.testing.assert_array_equal(p.rgb, want)
    if colour_type == 2:
        assert p.alpha is None
    else:
        np.testing.assert_array_equal(p.alpha, (a16 >> 8).astype(np.uint8))


def test_palette_with_and_without_transparency(tmp_path):
    idx = (np.arange(H * W).reshape(H, W) // 7 % 3).astype(np.uint8)
    colours = np.array([[0, 0, 0], [10, 200, 30], [250, 128, 5]], np.uint8)
    pal = Image.fromarray(idx, "P")
    pal.putpalette(colours.ravel().tolist() + [0] * (256 * 3 - 9))
    p = load_photo(_save(tmp_path / "p.png", pal))
    np.testing.assert_array_equal(p.rgb, colours[idx])
    assert p.alpha is None
    q = load_photo(_save(tmp_path / "pt.png", pal, transparency=0))
    np.testing.assert_array_equal(q.rgb[idx != 0], colours[idx][idx != 0])
    np.testing.assert_array_equal(q.alpha, np.where(idx == 0, 0, 255).astype(np.uint8))


def test_rgb_colour_key_is_alpha(tmp_path):
    img = _known()
    key = tuple(int(v) for v in img[10, 10])  # the red block's colour
    p = load_photo(_save(tmp_path / "k.png", Image.fromarray(img), transparency=key))
    assert p.alpha is not None
    np.testing.assert_array_equal(p.alpha == 0, (img == np.array(key, np.uint8)).all(-1))


def _exif(orientation: int) -> Image.Exif:
    ex = Image.Exif()
    ex[0x0112] = orientation
    return ex


@pytest.mark.parametrize("orientation, turn", [(1, lambda a: a), (3, lambda a: np.rot90(a, 2)),
                                               (6, lambda a: np.rot90(a, -1)), (8, lambda a: np.rot90(a, 1))])
def test_exif_orientation_applied(tmp_path, orientation, turn):
    # 6: the camera was turned clockwise, a viewer turns the stored pixels 90 degrees clockwise; 8: the other way.
    path = _save(tmp_path / "r.jpg", Image.fromarray(_known()), **Q, exif=_exif(orientation))
    p = load_photo(path)
    want = turn(_known())
    assert p.orientation == orientation and p.rgb.shape == want.shape
    mean, mx = _jpeg_error(p.rgb, want)
    assert mean <= JPEG_MEAN and mx <= JPEG_MAX
    # load_image (datasets: annotations refer to the stored grid) leaves the pixels as stored.
    stored = load_image(path)
    assert stored.shape == (H, W, 3) and _jpeg_error(stored, _known())[0] <= JPEG_MEAN


def test_exif_orientation_of_png_with_alpha_turns_the_alpha_too(tmp_path):
    alpha = np.zeros((H, W), np.uint8)
    alpha[:10, :20] = 255  # top-left corner
    path = _save(tmp_path / "r.png", Image.fromarray(np.dstack([_known(), alpha]), "RGBA"), exif=_exif(6))
    p = load_photo(path)
    np.testing.assert_array_equal(p.rgb, np.rot90(_known(), -1))
    np.testing.assert_array_equal(p.alpha, np.rot90(alpha, -1))  # now top-right


def test_bad_exif_orientation_is_ignored(tmp_path):
    path = _save(tmp_path / "r.jpg", Image.fromarray(_known()), **Q, exif=_exif(42))
    p = load_photo(path)
    assert p.orientation == 1 and p.rgb.shape == (H, W, 3)


def test_load_photo_refuses_what_load_image_refuses(tmp_path):
    (tmp_path / "t.png").write_text("not an image")
    with pytest.raises(DataError) as err:
        load_photo(tmp_path / "t.png")
    assert "\n" not in str(err.value) and "not an image" in str(err.value)
    Image.fromarray(_known()).save(tmp_path / "a.png")
    raw = (tmp_path / "a.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match="truncated"):
        load_photo(tmp_path / "cut.png")
