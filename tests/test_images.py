"""Image loading: RGB out, EXIF orientation applied, bad files rejected with the file named."""

import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from conftest import PHOTOS
from wiltfit import WiltfitError
from wiltfit.images import load_image


def _png_with_header(width: int, height: int) -> bytes:
    """A PNG whose header claims the given size, with no real pixel data."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 16)) + chunk(b"IEND", b"")


def test_jpeg_loads_as_uint8_rgb():
    img = load_image(PHOTOS / "lobed_leaves_white_bg_pliman.jpg")
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape[:2] == (284, 759)


def test_exif_orientation_is_applied(tmp_path):
    a = np.zeros((40, 80, 3), np.uint8)
    a[:, :40] = (255, 0, 0)  # left half red
    a[:, 40:] = (0, 0, 255)
    im = Image.fromarray(a)
    exif = im.getexif()
    exif[274] = 6  # the viewer must turn it 90 degrees clockwise
    p = tmp_path / "rotated.jpg"
    im.save(p, exif=exif, quality=95)
    out = load_image(p)
    assert out.shape == (80, 40, 3)
    # turned clockwise, the red left half is now on top
    assert out[:30, :, 0].mean() > 200 and out[:30, :, 2].mean() < 60
    assert out[-30:, :, 2].mean() > 200


def test_grey_alpha_and_16_bit_files_become_rgb(tmp_path):
    Image.fromarray(np.full((5, 6), 77, np.uint8)).save(tmp_path / "g.png")
    g = load_image(tmp_path / "g.png")
    assert g.shape == (5, 6, 3) and np.all(g == 77)
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., 1] = 200
    rgba[:2, :, 3] = 255  # top opaque green, bottom transparent
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    a = load_image(tmp_path / "a.png")
    assert np.all(a[:2] == (0, 200, 0)) and np.all(a[2:] == 255)
    Image.fromarray(np.full((3, 4), 40000, np.uint16)).save(tmp_path / "w.png")
    w = load_image(tmp_path / "w.png")
    assert w.dtype == np.uint8 and w.shape == (3, 4, 3)


def test_arrays_pass_through_checked():
    a = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert load_image(a).shape == (3, 4, 3)
    f = np.full((3, 4, 3), 0.5)
    assert np.all(load_image(f) == 128)
    rgba = np.zeros((3, 4, 4), np.uint8)
    assert load_image(rgba).shape == (3, 4, 3)
    with pytest.raises(WiltfitError, match="ndim"):
        load_image(np.zeros((2, 2, 2, 3), np.uint8))
    with pytest.raises(WiltfitError, match="channels"):
        load_image(np.zeros((3, 3, 2), np.uint8))
    with pytest.raises(WiltfitError, match="dtype"):
        load_image(np.zeros((3, 3, 3), np.int32))
    with pytest.raises(WiltfitError, match=r"\[0, 1\]"):
        load_image(np.full((3, 3, 3), 2.0))
    with pytest.raises(WiltfitError, match="1x1"):
        load_image(np.zeros((1, 1, 3), np.uint8))
    with pytest.raises(WiltfitError, match="path"):
        load_image(42)


def test_bad_files_are_rejected_naming_the_file(tmp_path):
    txt = tmp_path / "notes.jpg"
    txt.write_text("not an image at all")
    with pytest.raises(WiltfitError, match="notes.jpg.*not a readable image"):
        load_image(txt)

    src = (PHOTOS / "leaf_with_shadow_pliman.jpg").read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(src[: len(src) // 2])
    with pytest.raises(WiltfitError, match="cut.jpg.*truncated"):
        load_image(cut)

    tiny = tmp_path / "tiny.png"
    Image.new("RGB", (1, 1)).save(tiny)
    with pytest.raises(WiltfitError, match="tiny.png.*1x1"):
        load_image(tiny)

    with pytest.raises(WiltfitError, match="missing.png.*does not exist"):
        load_image(tmp_path / "missing.png")
    with pytest.raises(WiltfitError, match="directory"):
        load_image(tmp_path)


def test_decompression_bomb_is_refused_before_decoding(tmp_path):
    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(_png_with_header(100_000, 100_000))
    with pytest.raises(WiltfitError, match=r"bomb.png.*(100000x100000|10000000000).*refusing"):
        load_image(bomb)
    big = tmp_path / "big.png"
    big.write_bytes(_png_with_header(12_000, 12_000))  # over our cap, under Pillow's own
    with pytest.raises(WiltfitError, match=r"big.png.*12000x12000.*refusing"):
        load_image(big)
    # the cap is a parameter
    small = tmp_path / "small.png"
    Image.new("RGB", (30, 20)).save(small)
    with pytest.raises(WiltfitError, match="limit"):
        load_image(small, max_pixels=100)
