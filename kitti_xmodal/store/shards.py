"""Writing one whole shard of a sharded array, or one whole chunk of a plain one, in one piece.

zarr encodes a shard inner chunk by inner chunk, each through its asynchronous codec pipeline
(a thread hop per codec per chunk): about 0.7 ms an inner chunk whatever the codecs, so a
correspondence block (256 one-row inner chunks of ~8 KB) cost ~0.2 s to write of which the
compression was a tenth (docs/performance.md). The store's sharded
arrays are written a whole shard at a time by one worker, so the shard is encoded here with the
array's own codec objects, synchronously, into the bytes zarr writes: the inner chunks in order
(bytes, then Blosc, then CRC-32C), then the index of (offset, length) uint64 pairs with its own
CRC-32C, at the end (data_spec.md §1). A plain array's chunk costs zarr ~3-5 ms a write for
the same reason (an event-loop hop per codec); `write_chunk` encodes it here too: the whole
chunk (an edge chunk padded with the fill value to the chunk shape, as zarr stores it), then
Blosc if the chain has it, then the CRC-32C. tests/test_shards.py checks the bytes against zarr's.
"""

from __future__ import annotations

from typing import Any

import numpy as np

_MAX_U64 = np.uint64(2**64 - 1)


def shard_codecs(arr):
    """The inner codecs after ``bytes`` of a sharded array whose layout this module (and
    `kitti_xmodal.store.rows`) handles, or None (then zarr writes or reads it)."""
    import zarr.codecs as zc

    codecs = list(arr.metadata.codecs)
    if len(codecs) != 1 or not isinstance(codecs[0], zc.ShardingCodec):
        return None
    sh = codecs[0]
    if sh.index_location.value != "end":
        return None
    inner = list(sh.codecs)
    index: list[Any] = list(sh.index_codecs)
    if (
        not inner
        or not isinstance(inner[0], zc.BytesCodec)
        or not all(isinstance(c, (zc.BloscCodec, zc.Crc32cCodec)) for c in inner[1:])
    ):
        return None
    if [type(c) for c in index] != [zc.BytesCodec, zc.Crc32cCodec] or index[0].endian.value != "little":
        return None
    if inner[0].endian is not None and inner[0].endian.value != "little":
        return None
    if np.dtype(arr.dtype).byteorder == ">":
        return None
    return inner[1:]


def _with_crc(buf: bytes) -> bytes:
    import google_crc32c

    return buf + np.uint32(google_crc32c.value(buf)).tobytes()


def encode_shard(arr, shard: int, rows: np.ndarray) -> bytes | None:
    """The stored bytes of shard ``shard`` of ``arr`` holding ``rows``, or None where the array's
    layout is not one handled here.

    Only arrays whose inner chunks are whole rows of the shard (chunk shape (c, *tail)) are
    handled: every inner chunk is then c contiguous rows. Inner chunks wholly beyond the array's
    length are not stored (index entry 2^64-1, as zarr leaves them); one that the array's end
    cuts is stored whole, padded with the fill value (as zarr pads it).
    """
    steps = shard_codecs(arr)
    shard_rows = arr.shards[0] if arr.shards else None
    if (
        steps is None
        or shard_rows is None
        or tuple(arr.chunks[1:]) != tuple(arr.shape[1:])
        or tuple(arr.shards[1:]) != tuple(arr.shape[1:])
    ):
        return None
    import zarr.codecs as zc

    rows = np.ascontiguousarray(rows, dtype=arr.dtype)
    inside = min(shard_rows, arr.shape[0] - int(shard) * shard_rows)
    if rows.shape != (inside, *arr.shape[1:]):
        raise ValueError(f"shard {shard} of {arr.path} holds {inside} rows of {arr.shape[1:]}, got {rows.shape}")
    c = int(arr.chunks[0])
    parts = []
    index = np.full((shard_rows // c, 2), _MAX_U64, np.uint64)
    offset = 0
    for i in range(-(-inside // c)):
        piece = rows[i * c : (i + 1) * c]
        if len(piece) < c:
            full = np.full((c, *arr.shape[1:]), arr.fill_value, dtype=arr.dtype)
            full[: len(piece)] = piece
            piece = full
        buf = piece.tobytes()
        for codec in steps:
            buf = (
                codec._blosc_codec.encode(np.frombuffer(buf, np.uint8))
                if isinstance(codec, zc.BloscCodec)
                else _with_crc(buf)
            )
            buf = bytes(buf)
        parts.append(buf)
        index[i] = (offset, len(buf))
        offset += len(buf)
    parts.append(_with_crc(index.astype("<u8").tobytes()))
    return b"".join(parts)


def write_shard(arr, shard: int, rows: np.ndarray) -> bool:
    """Store shard ``shard`` of ``arr`` from ``rows``; False (nothing written) where `encode_shard`
    does not handle the array's layout, so that the caller lets zarr write it."""
    data = encode_shard(arr, shard, rows)
    if data is None:
        return False
    _store(arr, (int(shard),) + (0,) * (arr.ndim - 1), data)
    return True


def _chain(arr):
    """The codecs after ``bytes`` of a plain array this module can encode, or None."""
    import zarr.codecs as zc

    codecs = list(arr.metadata.codecs)
    if not codecs or not isinstance(codecs[0], zc.BytesCodec) or arr.shards:
        return None
    if codecs[0].endian is not None and codecs[0].endian.value != "little":
        return None
    rest = codecs[1:]
    if not all(isinstance(c, (zc.BloscCodec, zc.Crc32cCodec)) for c in rest):
        return None
    if np.dtype(arr.dtype).byteorder == ">":
        return None
    return rest


def encode_chunk(arr, chunk: int, rows: np.ndarray) -> bytes | None:
    """The stored bytes of chunk ``chunk`` (along the first axis) of plain array ``arr`` holding
    ``rows``, or None where its layout is not one handled here (chunks split the first axis only)."""
    steps = _chain(arr)
    if steps is None or tuple(arr.chunks[1:]) != tuple(arr.shape[1:]):
        return None
    import zarr.codecs as zc

    n = arr.chunks[0]
    inside = min(n, arr.shape[0] - int(chunk) * n)
    rows = np.asarray(rows, dtype=arr.dtype)
    if rows.shape != (inside, *arr.shape[1:]):
        raise ValueError(f"chunk {chunk} of {arr.path} holds {inside} rows of {arr.shape[1:]}, got {rows.shape}")
    if inside < n:
        full = np.full((n, *arr.shape[1:]), arr.fill_value, dtype=arr.dtype)
        full[:inside] = rows
        rows = full
    buf = np.ascontiguousarray(rows).tobytes()
    for c in steps:
        buf = (
            bytes(c._blosc_codec.encode(np.frombuffer(buf, np.uint8)))
            if isinstance(c, zc.BloscCodec)
            else _with_crc(buf)
        )
    return buf


def write_chunk(arr, chunk: int, rows: np.ndarray) -> bool:
    """Store chunk ``chunk`` of plain array ``arr`` from ``rows``; False (nothing written) where
    `encode_chunk` does not handle the array's layout, so that the caller lets zarr write it."""
    data = encode_chunk(arr, chunk, rows)
    if data is None:
        return False
    _store(arr, (int(chunk),) + (0,) * (arr.ndim - 1), data)
    return True


def _store(arr, coords: tuple[int, ...], data: bytes) -> None:
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.sync import sync

    key = arr.metadata.encode_chunk_key(coords)
    path = f"{arr.path}/{key}" if arr.path else key
    sync(arr.store.set(path, default_buffer_prototype().buffer.from_bytes(data)))
