"""The fast PNG path (libspng through pyspng) gives OpenCV's pixels, and the original ones.

PNG is lossless, so an image encoded here must decode to exactly the array it was made from,
whichever library decodes it; real KITTI camera images must decode alike through both.
"""

from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest

from kitti_xmodal.errors import InputError
from kitti_xmodal.readers import png
from kitti_xmodal.readers.kitti import read_image_record

needs_spng = pytest.mark.skipif(png._spng is None, reason="pyspng is not installed on this platform")


def _encode(rgb: np.ndarray, **params) -> np.ndarray:
    flags = []
    for k, v in params.items():
        flags += [getattr(cv2, k), v]
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), flags)
    assert ok
    return np.asarray(buf, np.uint8).reshape(-1)


@needs_spng
@pytest.mark.parametrize(
    "shape, params",
    [
        ((376, 1241, 3), {}),  # KITTI's camera size, default compression
        ((37, 101, 3), {"IMWRITE_PNG_COMPRESSION": 9}),  # odd sizes, strongest deflate
        ((64, 48, 3), {"IMWRITE_PNG_COMPRESSION": 0}),  # stored blocks
        ((120, 600, 3), {"IMWRITE_PNG_STRATEGY": cv2.IMWRITE_PNG_STRATEGY_RLE}),
    ],
)
def test_fast_path_gives_the_encoded_pixels(shape, params):
    rng = np.random.default_rng(sum(shape))
    # smooth areas and noise, so every PNG filter type is likely to be chosen somewhere
    base = np.linspace(0, 255, shape[1], dtype=np.float64)[None, :, None] * np.ones(shape)
    rgb = np.where(rng.random(shape) < 0.3, rng.integers(0, 256, shape), base).astype(np.uint8)
    buf = _encode(rgb, **params)
    assert png.is_rgb8(buf)
    fast, slow = png.decode_rgb(buf), png.decode_rgb(buf, fast=False)
    np.testing.assert_array_equal(fast, rgb)
    np.testing.assert_array_equal(slow, rgb)
    assert fast.dtype == np.uint8 and fast.flags.c_contiguous and fast.flags.writeable


def test_other_kinds_go_through_opencv(monkeypatch):
    """Greyscale, 16-bit and JPEG bytes never reach libspng, and decode as OpenCV decodes them."""
    calls = []
    if png._spng is not None:
        real = png._spng.load
        monkeypatch.setattr(png._spng, "load", lambda *a, **k: calls.append(1) or real(*a, **k))
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, (20, 30), dtype=np.uint8)
    deep = rng.integers(0, 65536, (20, 30, 3), dtype=np.uint16)
    for arr, ext in ((grey, ".png"), (deep, ".png"), (rng.integers(0, 256, (20, 30, 3), dtype=np.uint8), ".jpg")):
        ok, buf = cv2.imencode(ext, arr)
        assert ok
        buf = np.asarray(buf, np.uint8).reshape(-1)
        assert not png.is_rgb8(buf) or ext != ".png"
        want = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(png.decode_rgb(buf), want)
    assert not calls


def test_without_pyspng_the_pixels_are_the_same(monkeypatch):
    rgb = np.random.default_rng(3).integers(0, 256, (40, 70, 3), dtype=np.uint8)
    buf = _encode(rgb)
    monkeypatch.setattr(png, "_spng", None)
    np.testing.assert_array_equal(png.decode_rgb(buf), rgb)


def _recrc(buf: np.ndarray) -> np.ndarray:
    """The PNG with every chunk's CRC recomputed (so that only the zlib stream is wrong)."""
    data = bytearray(buf.tobytes())
    at = 8
    while at + 12 <= len(data):
        n = int.from_bytes(data[at : at + 4], "big")
        end = at + 12 + n
        data[end - 4 : end] = zlib.crc32(bytes(data[at + 4 : end - 4])).to_bytes(4, "big")
        if bytes(data[at + 4 : at + 8]) == b"IEND":
            break
        at = end
    return np.frombuffer(bytes(data), np.uint8).copy()


@pytest.mark.parametrize("fast", [True, False])
def test_a_broken_stream_with_whole_chunks_cannot_be_decoded(tmp_path, fast, monkeypatch):
    """Chunks whole and their CRCs right, the deflate stream garbage: both paths say so, and the
    reader names the file (exit 2 in the CLIs), never a traceback from libspng."""
    rgb = np.random.default_rng(5).integers(0, 256, (30, 40, 3), dtype=np.uint8)
    buf = _encode(rgb, IMWRITE_PNG_COMPRESSION=9).copy()
    idat = bytes(buf).find(b"IDAT")
    buf[idat + 4 : idat + 40] ^= 0x5A  # the zlib header and the first deflate bytes
    bad = _recrc(buf)
    assert png.problem(bad) is None  # the chunk walk finds nothing wrong
    assert png.decode_rgb(bad, fast=fast) is None
    if not fast:
        monkeypatch.setattr(png, "_spng", None)
    path = tmp_path / "000000.png"
    path.write_bytes(bad.tobytes())
    with pytest.raises(InputError, match="cannot be decoded"):
        read_image_record(path)


@needs_spng
def test_real_kitti_images_decode_alike(kitti_raw_drive):
    files = sorted((kitti_raw_drive / "image_02" / "data").glob("*.png"))
    assert files
    for f in files:
        buf = np.fromfile(f, np.uint8)
        assert png.is_rgb8(buf)
        np.testing.assert_array_equal(png.decode_rgb(buf), png.decode_rgb(buf, fast=False), err_msg=str(f))
        img, _ = read_image_record(f)
        np.testing.assert_array_equal(img, cv2.cvtColor(cv2.imread(str(f), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
