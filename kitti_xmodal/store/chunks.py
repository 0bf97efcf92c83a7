"""Finding bad and missing chunks (``xmodal-info --check``, ``xmodal-prep --repair``).

Every chunk of a store is written, also when it holds only the fill value, and ends with a
CRC-32C (data_spec.md §1). So a chunk whose file is absent, or a shard whose index has no entry
for an inner chunk, was lost; a chunk that does not decode (checksum, blosc or shard index) is
bad. zarr itself reads an absent chunk as fill values without a word, which is why this scan
looks at the files as well as decoding them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from . import schema
from .inventory import position_problems, span

#: Offset and length of an inner chunk the shard index holds no bytes for (zarr v3 sharding).
_NO_CHUNK = np.iinfo(np.uint64).max
_CRC_BYTES = 4


@dataclass(frozen=True)
class ChunkProblem:
    array: str
    chunk: int  # index along the first axis of the stored chunks (for shards: the shard)
    rows: tuple[int, int]  # first and last row of the array that the chunk holds
    kind: str  # "missing" | "bad" | "misplaced"
    inner: int | None = None  # inner chunk within the shard, when only that one is affected
    detail: str = ""
    owner: tuple[str, int] | None = None  # (done-mask, block) of the block that writes the chunk
    inner_rows: int = 1  # rows per inner chunk (visible_columns: 64)

    def with_owner(self, mask: str, block: int) -> ChunkProblem:
        return ChunkProblem(
            self.array, self.chunk, self.rows, self.kind, self.inner, self.detail, (mask, int(block)), self.inner_rows
        )

    def __str__(self) -> str:
        where = f"{self.array} chunk {self.chunk} (rows {self.rows[0]}..{self.rows[1]})"
        if self.inner is not None:
            row = self.rows[0] + self.inner * self.inner_rows
            last = min(row + self.inner_rows - 1, self.rows[1])
            where += f", inner chunk {self.inner} " + (f"(row {row})" if last == row else f"(rows {row}..{last})")
        text = f"{where}: {self.kind}"
        return f"{text} ({self.detail})" if self.detail else text


def _shard_rows(arr: zarr.Array) -> int:
    """Rows per shard of a sharded array."""
    shards = arr.shards
    assert shards is not None, f"{arr.basename} is not sharded"
    return int(shards[0])


def _describe(exc: BaseException) -> str:
    msg = str(exc).splitlines()[0] if str(exc) else ""
    if "checksum" in msg.lower():
        return "checksum mismatch"
    return f"{type(exc).__name__}: {msg[:120]}" if msg else type(exc).__name__


def _sharding(arr: zarr.Array):
    metadata: Any = arr.metadata  # a v3 array's: the store is zarr v3 throughout
    codecs = list(metadata.codecs)
    if len(codecs) == 1 and isinstance(codecs[0], zarr.codecs.ShardingCodec):
        return codecs[0]
    return None


def scan_array(
    arr: zarr.Array, array_dir: Path, decode: bool = True, recorded: list | None = None
) -> list[ChunkProblem]:
    """Every missing or bad chunk of ``arr`` (stored at ``array_dir``), chunked along axis 0 only.

    ``decode=False`` only looks for absent chunk files (fast, no data read). ``recorded``: the
    array's entries of the chunk inventory; a chunk that decodes but is not the file recorded at
    its position (two shards swapped, a chunk copied from another store) is ``misplaced``.
    """
    out = _scan_files(arr, array_dir, decode)
    if recorded is not None:
        seen = {p.chunk for p in out}
        for c, detail in position_problems(arr, array_dir, recorded, full=decode).items():
            if c not in seen:
                out.append(ChunkProblem(arr.basename, c, span(arr, c), "misplaced", detail=detail))
        out.sort(key=lambda p: (p.chunk, -1 if p.inner is None else p.inner))
    return out


def _scan_files(arr: zarr.Array, array_dir: Path, decode: bool) -> list[ChunkProblem]:
    n = int(arr.shape[0]) if arr.ndim else 0
    if n == 0 or any(int(s) == 0 for s in arr.shape):
        return []
    sharding = _sharding(arr)
    rows = _shard_rows(arr) if sharding is not None else int(arr.chunks[0])
    tail = (0,) * (arr.ndim - 1)
    out: list[ChunkProblem] = []
    for c in range(-(-n // rows)):
        s, e = c * rows, min((c + 1) * rows, n)
        span = (s, e - 1)
        path = array_dir / arr.metadata.encode_chunk_key((c, *tail))
        if not path.is_file():
            out.append(ChunkProblem(arr.basename, c, span, "missing"))
            continue
        if not decode:
            continue
        if sharding is not None and path.stat().st_size < _index_size(arr, sharding):
            # Named for what it is (a write cut short, a full disk), before a decoder guesses.
            out.append(
                ChunkProblem(
                    arr.basename,
                    c,
                    span,
                    "bad",
                    detail=f"truncated: {path.stat().st_size} bytes, shorter than its index",
                )
            )
            continue
        try:
            arr[s:e]
        except Exception as exc:  # noqa: BLE001 - any decode failure is a bad chunk, never a traceback
            out.extend(narrow(arr, c, s, e, exc, sharding is not None))
            continue
        if sharding is not None:
            out.extend(_absent_inner(arr, sharding, path, c, s, e))
    return out


def narrow(arr: zarr.Array, c: int, s: int, e: int, exc: BaseException, sharded: bool) -> list[ChunkProblem]:
    """Which inner chunks of a shard that failed to decode are bad (the whole chunk, unsharded)."""
    span = (s, e - 1)
    if not sharded:
        return [ChunkProblem(arr.basename, c, span, "bad", detail=_describe(exc))]
    bad = []
    per = int(arr.chunks[0])  # rows per inner chunk
    n_inner = -(-(e - s) // per)
    for i in range(n_inner):
        try:
            arr[s + i * per : min(s + (i + 1) * per, e)]
        except Exception as inner_exc:  # noqa: BLE001
            bad.append(ChunkProblem(arr.basename, c, span, "bad", inner=i, detail=_describe(inner_exc), inner_rows=per))
    if len(bad) == n_inner and n_inner > 1:
        # Every inner chunk failing at once points at the shard index (or a truncated file).
        return [
            ChunkProblem(
                arr.basename, c, span, "bad", detail=f"no inner chunk decodes, shard index damaged? {_describe(exc)}"
            )
        ]
    return bad or [ChunkProblem(arr.basename, c, span, "bad", detail=_describe(exc))]


def _absent_inner(arr: zarr.Array, sharding, path: Path, c: int, s: int, e: int) -> list[ChunkProblem]:
    """Inner chunks (within the array's rows) that the shard index has no bytes for.

    Called only after the shard decoded, so its index passed its own checksum.
    """
    per_shard = _shard_rows(arr) // int(arr.chunks[0])
    index_bytes = _index_size(arr, sharding)
    with open(path, "rb") as f:
        if sharding.index_location.value == "start":
            raw = f.read(index_bytes)
        else:
            f.seek(-index_bytes, 2)
            raw = f.read(index_bytes)
    index = np.frombuffer(raw[: per_shard * 16], dtype="<u8").reshape(per_shard, 2)
    per = int(arr.chunks[0])  # rows per inner chunk
    out = []
    for i in range(min(per_shard, -(-(e - s) // per))):
        if index[i, 0] == _NO_CHUNK and index[i, 1] == _NO_CHUNK:
            out.append(ChunkProblem(arr.basename, c, (s, e - 1), "missing", inner=i, inner_rows=per))
    return out


def _index_size(arr: zarr.Array, sharding) -> int:
    per_shard = _shard_rows(arr) // int(arr.chunks[0])
    return per_shard * 16 + (_CRC_BYTES if _index_has_crc(sharding) else 0)


def _index_has_crc(sharding) -> bool:
    return any(isinstance(codec, zarr.codecs.Crc32cCodec) for codec in sharding.index_codecs)


def scan_group(g: zarr.Group, group_dir: Path, names, decode: bool = True) -> list[ChunkProblem]:
    """``scan_array`` for each array ``names`` of group ``g`` (stored at ``group_dir``)."""
    out: list[ChunkProblem] = []
    for name in names:
        out.extend(scan_array(schema.array_of(g, name), Path(group_dir) / name, decode))
    return out


def _done(mask: zarr.Array) -> np.ndarray:
    out = np.zeros(mask.shape[0], dtype=bool)
    for i in range(len(out)):
        try:
            out[i] = bool(mask[i])
        except Exception:  # noqa: BLE001 - an unreadable element is a block not done
            out[i] = False
    return out


def scan_sequence(
    g: zarr.Group,
    group_dir: Path,
    cfg,
    families=("frame", "pair", "corr"),
    decode: bool = True,
    inventory: dict | None = None,
) -> list[ChunkProblem]:
    """The bad or missing chunks of one sequence group among those that must be there.

    Those are every chunk of the driver-written arrays of ``families``, and the chunks of the
    worker-written ones whose block is marked done (a block not done yet has written nothing).
    A done-mask chunk that does not decode is reported too (its block reads as not done); an
    absent one is a block not written yet. Worker chunks come with their ``owner`` block.
    ``inventory``: the sequence's chunk inventory (``schema.INVENTORY_ATTR``), where it has one.
    """

    group_dir = Path(group_dir)
    out: list[ChunkProblem] = []
    done = {}
    for fam in families:
        mask = schema.DONE_MASK_OF[fam]
        if mask in done or mask not in g:
            continue
        done[mask] = _done(schema.array_of(g, mask))
        out.extend(p for p in scan_array(schema.array_of(g, mask), group_dir / mask, decode) if p.kind == "bad")
    corr_pair = None
    for spec in schema.ARRAYS:
        if spec.family not in families:
            continue
        recorded = None if inventory is None else inventory.get(spec.name)
        arr = schema.array_of(g, spec.name)
        found = scan_array(arr, group_dir / spec.name, decode, recorded)
        if spec.writer == "driver":
            out.extend(found)
            continue
        mask = schema.DONE_MASK_OF[spec.family]
        if mask not in done or not found:
            continue
        if spec.family == "corr" and corr_pair is None:
            try:
                corr_pair = np.asarray(schema.array_of(g, "corr_pair")[:])
            except Exception:  # noqa: BLE001 - reported as corr_pair's own bad chunk; owners unknown
                out.extend(found)
                continue
        owners = schema.chunk_owners(spec, cfg, -(-arr.shape[0] // _rows(arr)), corr_pair)
        out.extend(p.with_owner(mask, owners[p.chunk]) for p in found if done[mask][owners[p.chunk]])
    return out


def _rows(arr: zarr.Array) -> int:
    return _shard_rows(arr) if arr.shards is not None else int(arr.chunks[0])


def delete_chunk(arr: zarr.Array, array_dir: Path, chunk: int) -> None:
    """Remove the stored chunk (shard) ``chunk`` of ``arr``, so that its block is written afresh
    rather than merged into bytes that no longer decode."""
    tail = (0,) * (arr.ndim - 1)
    (Path(array_dir) / arr.metadata.encode_chunk_key((int(chunk), *tail))).unlink(missing_ok=True)
