"""The geometry a frame block computed, kept on disk for the pair blocks of the same run.

A pair block needs, of each frame it touches, what ``compute_frame`` made of its scan: the range
image, the point behind each range pixel, P'_t and its z-buffer (`FrameData`). Recomputing it
from the raw scan costs ~9 ms a frame (read, digest, two projections), and a pair block touches
each frame ~1.4 times on average (the tasks' working sets overlap), about a third of a prep's
time above its floor. So the frame block that computed a frame also writes its geometry here,
and the pair blocks read it back (~0.5 ms).

Where: ``STORE.scratch/<group path>/<block>.geo`` beside the store (as its lock file is: inside
it, zarr would warn about a directory that is not part of the hierarchy), one file a frame
block (unlinking a file costs ~1 ms here, so one a frame cost 4.5 s of a KITTI-00 run), read
back one frame at a time through the file's index. The prep runs the sequences one batch
after another (a long sequence alone, short ones together up to 1024 frames,
`kitti_xmodal.prep.run.sequence_batches`), and the driver removes a batch's scratch once its pair
blocks are done, so the scratch holds one batch at a time; all of it goes before the store is marked complete, so a
finished store never has one; a run cut
short leaves it for the resumed run, and a run that creates a store afresh removes any left
beside it first (data_spec.md §7).

What a file holds: a magic, the number of frames, an index of (row, offset, length), then one
record a frame. A record holds a magic, a JSON header (the FrameData's scalar fields, the scan's
``input_digest``, a tag of the settings that made it, and the dtype and shape of each array), then each array compressed with
Blosc-LZ4 at level 1 without shuffle (0.81 MB a KITTI frame against 1.16 MB raw; 0.9 ms to
encode and 0.4 ms to decode, where byte shuffle saves 0.13 MB for 0.6 ms more; measured in
docs/performance.md), then a CRC-32C of header and arrays. A file is written
under a temporary name and renamed, so a reader sees a whole file or none.

The scratch is a cache, never a source of truth: `load` returns None for a file that is missing,
torn, fails its checksum, was made under other settings, or from a scan whose digest is not
the one the store records for that row, and the pair block then recomputes the frame from the raw scan (which
also detects a scan edited since its frame block ran).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np

from ..atomic import replacing
from ..labels.frame import FrameData
from ..store import schema

SUFFIX = ".scratch"
_MAGIC = b"XMGEO\x01"
_BLOCK_MAGIC = b"XMGEB\x01"
_ENTRY = np.dtype([("row", "<u8"), ("offset", "<u8"), ("size", "<u8")])
#: FrameData fields that are arrays stored in the payload; every other field but ``image`` is a
#: scalar or a short tuple, stored in the header (K_net as exact float64 through JSON's repr).
_SKIP = ("image",)


def root(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.name + SUFFIX)


def settings_tag(config: dict) -> str:
    """What ties a file to the settings of its run: a CRC-32C of the settings' canonical JSON."""
    return f"{_crc(json.dumps(config, sort_keys=True).encode()):08x}"


def sequence_dir(out: str | Path, seq: str) -> Path:
    """Where the frames of store group ``seq`` (e.g. "00", "kitti360/0000") are kept."""
    return root(out) / schema.group_path(seq)


def block_path(directory: str | Path, block: int) -> Path:
    return Path(directory) / f"{int(block):06d}.geo"


def _codec():
    from numcodecs import Blosc

    return Blosc(cname="lz4", clevel=1, shuffle=Blosc.NOSHUFFLE)


def _crc(data: bytes) -> int:
    import google_crc32c

    return int(google_crc32c.value(data))


def encode(fd: FrameData, digest: int, tag: str) -> bytes:
    """The bytes of one frame's file (module docstring); ``tag``: `settings_tag` of the run."""
    codec = _codec()
    header: dict = {"digest": int(digest), "tag": tag, "arrays": [], "fields": {}}
    parts = []
    for f in dataclasses.fields(FrameData):
        if f.name in _SKIP:
            continue
        value = getattr(fd, f.name)
        if f.name != "K_net" and isinstance(value, np.ndarray):
            a = np.ascontiguousarray(value)
            enc = bytes(codec.encode(a))
            header["arrays"].append([f.name, a.dtype.str, list(a.shape), len(enc)])
            parts.append(enc)
        elif isinstance(value, np.ndarray):
            header["fields"][f.name] = np.asarray(value, np.float64).tolist()
        else:
            header["fields"][f.name] = list(value) if isinstance(value, tuple) else value
    head = json.dumps(header, separators=(",", ":")).encode()
    body = len(head).to_bytes(4, "little") + head + b"".join(parts)
    return _MAGIC + body + _crc(body).to_bytes(4, "little")


def decode(data: bytes, digest: int, tag: str) -> FrameData | None:
    """The FrameData of a file's bytes (``image`` None), or None where they are not a whole,
    intact file made under settings ``tag`` from a scan of digest ``digest``."""
    m = len(_MAGIC)
    if len(data) < m + 8 or data[:m] != _MAGIC:
        return None
    body = data[m:-4]
    if _crc(body) != int.from_bytes(data[-4:], "little"):
        return None
    try:
        n = int.from_bytes(body[:4], "little")
        header = json.loads(body[4 : 4 + n])
        if int(header["digest"]) != int(digest) or header["tag"] != tag:
            return None
        codec = _codec()
        values: dict = {}
        at = 4 + n
        for name, dtype, shape, size in header["arrays"]:
            # Decoded into a writable array of its own: the kernels are compiled for writable
            # arrays, and a read-only one would be compiled afresh.
            out = np.empty(shape, np.dtype(dtype))
            codec.decode(body[at : at + size], out=out)
            values[name] = out
            at += size
        fields = header["fields"]
        values["K_net"] = np.asarray(fields.pop("K_net"), np.float64)
        for name, value in fields.items():
            values[name] = tuple(value) if isinstance(value, list) else value
        return FrameData(image=None, **values)
    except (KeyError, TypeError, ValueError, RuntimeError):
        return None


def save_block(directory: str | Path, block: int, records: list[tuple[int, bytes]]) -> None:
    """Keep the frames of frame block ``block`` for the pair blocks: ``(row, record)`` each, the
    record made by `encode` as the frame was computed (a frame that did not load is left out)."""
    index = np.zeros(len(records), _ENTRY)
    at = len(_BLOCK_MAGIC) + 4 + index.nbytes
    for i, (row, rec) in enumerate(records):
        index[i] = (row, at, len(rec))
        at += len(rec)
    path = block_path(directory, block)
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as tmp:  # a part written before a full disk goes, so it takes no space
        try:
            with open(tmp, "wb") as f:
                f.write(_BLOCK_MAGIC + len(records).to_bytes(4, "little") + index.tobytes())
                for _, rec in records:
                    f.write(rec)
        except OSError as exc:
            from ..store.writer import write_failed

            raise write_failed(path, exc) from None


#: Index of each block file this process has read, by (path, size, mtime): a pair block reads a
#: few frames of each of many blocks.
_INDEXES: dict[tuple[str, int, int], dict[int, tuple[int, int]]] = {}


def locate(directory: str | Path, row: int, frames_per_block: int) -> tuple[Path, int, int] | None:
    """(file, offset, length) of the record of ``row``, or None where there is none."""
    path = block_path(directory, int(row) // int(frames_per_block))
    try:
        st = os.stat(path)
        key = (str(path), st.st_size, st.st_mtime_ns)
        index = _INDEXES.get(key)
        if index is None:
            with open(path, "rb") as f:
                head = f.read(len(_BLOCK_MAGIC) + 4)
                if len(head) < len(_BLOCK_MAGIC) + 4 or head[: len(_BLOCK_MAGIC)] != _BLOCK_MAGIC:
                    return None
                n = int.from_bytes(head[len(_BLOCK_MAGIC) :], "little")
                raw = f.read(n * _ENTRY.itemsize)
            if len(raw) != n * _ENTRY.itemsize:
                return None
            entries = np.frombuffer(raw, _ENTRY)
            if len(entries) != n or (n and int(entries["offset"][-1] + entries["size"][-1]) > st.st_size):
                return None
            index = {int(e["row"]): (int(e["offset"]), int(e["size"])) for e in entries}
            if len(_INDEXES) > 4096:
                _INDEXES.clear()
            _INDEXES[key] = index
    except OSError:
        return None
    span = index.get(int(row))
    return None if span is None else (path, span[0], span[1])


def load(directory: str | Path, row: int, digest: int, tag: str, frames_per_block: int) -> FrameData | None:
    """The kept FrameData of ``row``, or None (module docstring: then recompute it)."""
    where = locate(directory, row, frames_per_block)
    if where is None:
        return None
    path, offset, size = where
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read(size)
    except OSError:
        return None
    return decode(data, digest, tag)


def remove(out: str | Path, seq: str | None = None) -> None:
    """Remove the scratch of store ``out``: of sequence ``seq`` once its pair blocks are done, or
    the whole of it (the driver: before the store is marked complete, and before it creates a
    store afresh)."""
    shutil.rmtree(root(out) if seq is None else sequence_dir(out, seq), ignore_errors=True)
