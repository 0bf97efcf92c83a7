"""What a PNG file is before it is decoded: its size and colour type, and whether it is whole.

libpng prints its own line on stderr ("libpng error: IDAT: CRC error") before OpenCV returns
nothing, so a damaged image would show a line of libpng's ahead of ours. Walking the chunks
first (PNG specification §5: length, type, data, CRC-32 of type and data) finds a truncated or
damaged file, and a greyscale one, without calling libpng at all; the pixels of a whole file are
still decoded by OpenCV, so they are what they always were.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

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
