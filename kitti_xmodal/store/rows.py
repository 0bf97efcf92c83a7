"""Reading one row of a sharded store array straight from its shard file.

zarr reads one inner chunk of a shard through its asynchronous codec pipeline: an event-loop
hop per codec and per read, about 1-2 ms whatever the chunk's size, where the decoding of a
one-row chunk costs tens of microseconds. A Dataset item reads four or five such rows (image,
range, visible columns, correspondences), so the hops were most of its cost.

`RowReader` reads the same bytes as zarr does, by the layout of data_spec.md §1: the shard's
index (the last 16·n + 4 bytes of the shard file: n (offset, length) uint64 pairs and their
CRC-32C), kept per shard once its checksum is verified, then the byte range of the inner chunk
holding the row, whose CRC-32C is verified before Blosc decodes it (the last multi-row chunk
decoded is kept, so that neighbouring rows cost no second read). A checksum that does not match, a shard file that
is absent and an inner chunk the index has no bytes for are errors naming the array and the
row, never fill values. Arrays of another layout, and stores that are not a local directory,
are read through zarr.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import StoreError
from .shards import shard_codecs

_MAX_U64 = np.uint64(2**64 - 1)


def _crc32c_ok(buf: bytes) -> bool:
    import google_crc32c

    return len(buf) >= 4 and google_crc32c.value(buf[:-4]) == int.from_bytes(buf[-4:], "little")


def _local_dir(arr) -> Path | None:
    """The directory of ``arr`` on the local disk, or None (another kind of store)."""
    from zarr.storage import LocalStore

    store = arr.store
    return Path(store.root) / arr.path if isinstance(store, LocalStore) else None


class RowReader:
    """Rows ``arr[i]`` of one zarr array, read as described above (the module docstring).

    ``where`` names the array in error messages (e.g. the store path and the sequence). Holds
    the decoded shard indices it has read; make one per process (the DataLoader workers each
    build their own, as the Datasets open their own store handles).
    """

    def __init__(self, arr, where: str):
        self.arr = arr
        self.where = where
        self.tail = tuple(int(v) for v in arr.shape[1:])
        self.dtype = np.dtype(arr.dtype)
        steps = shard_codecs(arr)
        directory = _local_dir(arr) if steps is not None else None
        fast = (
            directory is not None
            and tuple(arr.chunks[1:]) == self.tail
            and tuple(arr.shards[1:]) == self.tail
            and [type(c).__name__ for c in steps] == ["BloscCodec", "Crc32cCodec"]
        )
        self.directory = directory if fast else None
        self._blosc: Any = steps[0]._blosc_codec if fast else None
        self.shard_rows = int(arr.shards[0]) if fast else 0
        self.chunk_rows = int(arr.chunks[0])
        self._index: dict[int, np.ndarray] = {}
        self._last: tuple[int, np.ndarray] | None = None  # (first row, rows) of the chunk decoded last

    @property
    def direct(self) -> bool:
        """True when rows are read from the shard files, False when through zarr."""
        return self.directory is not None

    def _shard_file(self, shard: int) -> Path:
        key = self.arr.metadata.encode_chunk_key((shard,) + (0,) * len(self.tail))
        return self.directory / key

    def _problem(self, row: int, what: str) -> StoreError:
        return StoreError(f"{self.where}: {self.arr.basename} row {row}: {what}")

    def _shard_index(self, shard: int, fd: int, row: int) -> np.ndarray:
        index = self._index.get(shard)
        if index is None:
            n = 16 * (self.shard_rows // self.chunk_rows) + 4
            size = os.fstat(fd).st_size
            raw = os.pread(fd, n, size - n) if size >= n else b""
            if not _crc32c_ok(raw):
                raise self._problem(row, f"shard {shard}'s index is bad (checksum mismatch or truncated file)")
            per_shard = self.shard_rows // self.chunk_rows
            index = self._index[shard] = np.frombuffer(raw[:-4], "<u8").reshape(per_shard, 2)
        return index

    def __call__(self, row: int) -> np.ndarray:
        row = int(row)
        if not 0 <= row < self.arr.shape[0]:
            raise IndexError(f"row {row} out of range for {self.arr.basename} of {self.arr.shape[0]} rows")
        if self.directory is None:
            return np.asarray(self.arr[row])
        first = row - row % self.chunk_rows
        if self._last is not None and self._last[0] == first:  # neighbours share a multi-row chunk
            return self._last[1][row - first].copy()
        shard, in_shard = divmod(row, self.shard_rows)
        inner = in_shard // self.chunk_rows
        path = self._shard_file(shard)
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            raise self._problem(row, f"shard file {path} is missing (a lost chunk)") from None
        try:
            offset, length = self._shard_index(shard, fd, row)[inner]
            if offset == _MAX_U64 and length == _MAX_U64:
                raise self._problem(row, f"missing from shard {shard} (a lost chunk)")
            data = os.pread(fd, int(length), int(offset))
        finally:
            os.close(fd)
        if len(data) != int(length) or not _crc32c_ok(data):
            raise self._problem(row, f"bad chunk in shard {shard} (checksum mismatch)")
        out = np.empty((self.chunk_rows, *self.tail), self.dtype)
        self._blosc.decode(data[:-4], out=out)
        if self.chunk_rows == 1:
            return out[0]
        self._last = (first, out)
        return out[row - first].copy()
