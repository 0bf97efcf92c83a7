"""What a PNG file is before it is decoded: its size and colour type, and whether it is whole.

libpng prints its own line on stderr ("libpng error: IDAT: CRC error") before OpenCV returns
nothing, so a damaged image would show a line of libpng's ahead of ours. Walking the chunks
first (PNG specification §5: length, type, data, CRC-32 of type and data) finds a truncated or
damaged file, and a greyscale one, without calling libpng at all.

`decode_rgb` then decodes a whole file. An 8-bit RGB PNG (KITTI's and KITTI-360's camera images)
goes through libspng (the ``pyspng`` wheel) where it is installed: about 1.5 times faster than
OpenCV's libpng on KITTI-sized images, and the same pixels, which tests/test_png_decode.py checks
against OpenCV on real and synthetic images. Every other image (palette, 16-bit, another format)
and every platform without the wheel goes through OpenCV, as before.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

try:  # libspng; wheels exist for Linux x86-64, macOS arm64 and Windows (pyproject.toml)
    import pyspng as _spng
except ImportError:  # pragma: no cover - platforms without the wheel decode through OpenCV
    _spng = None

SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: IHDR colour types (PNG specification §11.2.2).
GREY, RGB, PALETTE, GREY_ALPHA, RGBA = 0, 2, 3, 4, 6


@dataclass(frozen=True)
class PngHeader:
    width: int
    height: int
    bit_depth: int
    colour_type: int


def is_png(data) -> bool:
    return bytes(data[:8]) == SIGNATURE


def _header(data, where: str) -> PngHeader:
    if len(data) < 33 or bytes(data[12:16]) != b"IHDR":
        raise ValueError(f"PNG {where}: no IHDR chunk after the signature")
    raw = bytes(data[16:29])
    return PngHeader(int.from_bytes(raw[0:4], "big"), int.from_bytes(raw[4:8], "big"), raw[8], raw[9])


def read_header(path: str | Path) -> PngHeader | None:
    """The IHDR of the PNG at ``path`` (33 bytes read), or None where it is not a readable PNG."""
    try:
        with open(path, "rb") as f:
            data = f.read(33)
    except OSError:
        return None
    if not is_png(data):
        return None
    try:
        return _header(data, "file")
    except ValueError:
        return None


def problem(data) -> str | None:
    """What is wrong with the PNG bytes ``data`` (a signature-checked PNG), or None if it is a
    whole colour PNG: truncated, a chunk whose CRC does not match, no IEND, or greyscale."""
    view = memoryview(data)
    n = len(view)
    try:
        head = _header(view, "file")
    except ValueError as exc:
        return str(exc)
    at = 8
    while True:
        if at + 12 > n:
            return f"truncated PNG: it ends at byte {n} without its IEND chunk"
        length = int.from_bytes(view[at : at + 4], "big")
        kind = bytes(view[at + 4 : at + 8])
        end = at + 12 + length
        if end > n:
            name = kind.decode("latin-1")
            return f"truncated PNG: its {name} chunk at byte {at} needs {end} bytes, the file has {n}"
        crc = int.from_bytes(view[end - 4 : end], "big")
        if zlib.crc32(view[at + 4 : end - 4]) != crc:
            return f"damaged PNG: the CRC of its {kind.decode('latin-1')} chunk at byte {at} does not match"
        if kind == b"IEND":
            break
        at = end
    if head.colour_type in (GREY, GREY_ALPHA):
        return (
            f"greyscale PNG ({head.width}x{head.height}, colour type {head.colour_type}); the camera "
            f"images must be colour (RGB), as KITTI's image_2 are"
        )
    return None


def is_rgb8(data) -> bool:
    """Whether the PNG bytes ``data`` (signature checked) declare 8-bit RGB (colour type 2, bit depth 8)."""
    try:
        head = _header(memoryview(data), "file")
    except ValueError:
        return False
    return head.colour_type == RGB and head.bit_depth == 8


def decode_rgb(data: np.ndarray, fast: bool = True) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB pixels of the encoded image ``data`` (a uint8 buffer), or None where
    it cannot be decoded. ``fast``: 8-bit RGB PNGs through libspng where installed (module
    docstring); False decodes every image through OpenCV."""
    import cv2

    if fast and _spng is not None and is_png(data) and is_rgb8(data):
        try:
            img = _spng.load(data.tobytes() if isinstance(data, np.ndarray) else bytes(data))
        except Exception:  # libspng's error for a stream it cannot decode; OpenCV says None
            return None
        if img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8:
            return img
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if len(data) else None
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
