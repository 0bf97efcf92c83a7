"""The chunk inventory: which file belongs at each chunk position, recorded at finalisation.

A chunk's own CRC-32C proves its bytes are whole, not that they sit where they were written: two
valid shards swapped, or a chunk copied in from another store, decode without a word. So the
finalisation records, per array and per chunk position, the chunk file's size, its last four
bytes and the CRC-32C of the whole file (``schema.INVENTORY_ATTR``, data_spec.md §7).

Two uses, at two costs:

- `verify_open` (every reader, through ``open_store``): each recorded file is there, of its size
  and with its last four bytes, and every array of the schema is in every group. That is one
  ``stat`` and one 4-byte read per chunk file (~1500 files for KITTI-00). The last four bytes of
  a plain chunk are its CRC-32C, of a shard the CRC-32C of its index: a chunk of other content
  in its place differs there unless its checksum collides.
- `position_problems` (``--check``, ``--repair``): the CRC-32C of every whole file, which also
  tells apart two shards with one index but other inner chunks.
"""

from __future__ import annotations

import os
from pathlib import Path

import google_crc32c
import numpy as np
import zarr

from ..errors import DamagedStoreError
from . import schema

#: What every refusal of a damaged store tells the user to run.
REPAIR_HINT = "run `xmodal-info --check {store}`, then `xmodal-prep … --repair` (the command that made the store)"


def chunk_rows(arr: zarr.Array) -> int:
    """Rows of the first axis that one stored chunk (for sharded arrays: one shard) holds."""
    return int(arr.shards[0]) if arr.shards is not None else int(arr.chunks[0])


def n_chunk_files(arr: zarr.Array) -> int:
    return 0 if arr.ndim == 0 or any(int(s) == 0 for s in arr.shape) else -(-int(arr.shape[0]) // chunk_rows(arr))


def chunk_path(arr: zarr.Array, array_dir: Path, chunk: int) -> Path:
    """The file of stored chunk ``chunk`` (along the first axis) of ``arr``."""
    return Path(array_dir) / arr.metadata.encode_chunk_key((int(chunk),) + (0,) * (arr.ndim - 1))


def _tail(path: Path) -> int:
    with open(path, "rb") as f:
        f.seek(-4, os.SEEK_END)
        return int(np.frombuffer(f.read(4), "<u4")[0])


def file_entry(path: Path) -> list[int]:
    """[size, last 4 bytes as little-endian uint32, CRC-32C of the whole file] of a chunk file."""
    raw = Path(path).read_bytes()
    tail = int(np.frombuffer(raw[-4:], "<u4")[0]) if len(raw) >= 4 else -1
    return [len(raw), tail, int(google_crc32c.value(raw))]


def record(g: zarr.Group, group_dir: Path) -> dict[str, list[list[int] | None]]:
    """The inventory of one sequence group as stored (every chunk file of every array)."""
    out: dict[str, list[list[int] | None]] = {}
    for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS):
        arr = schema.array_of(g, name)
        files = (chunk_path(arr, Path(group_dir) / name, c) for c in range(n_chunk_files(arr)))
        # None: a chunk no writer stored (a tool that leaves the input record out, say).
        out[name] = [file_entry(f) if f.is_file() else None for f in files]
    return out


def span(arr: zarr.Array, chunk: int) -> tuple[int, int]:
    rows = chunk_rows(arr)
    return chunk * rows, min((chunk + 1) * rows, int(arr.shape[0])) - 1


def position_problems(arr: zarr.Array, array_dir: Path, recorded: list | None, full: bool = True) -> dict[int, str]:
    """Chunk -> what differs from the inventory, for the chunks of ``arr`` that are there but are
    not the file recorded at their position (a lost chunk is `chunks.scan_array`'s to report).

    ``full=False`` compares sizes and last four bytes only (`verify_open`'s test), reading no chunk whole.
    """
    if recorded is None:
        return {}
    n = n_chunk_files(arr)
    if not isinstance(recorded, list) or len(recorded) != n:
        got = len(recorded) if isinstance(recorded, list) else 0
        return {c: f"the inventory records {got} chunks, the array has {n}" for c in range(n)}
    out = {}
    for c, want in enumerate(recorded):
        path = chunk_path(arr, array_dir, c)
        if want is None or not path.is_file():
            continue
        differs = file_entry(path) != list(want) if full else bool(_cheap_difference(path, want))
        if differs:
            out[c] = "not the chunk recorded at this position: moved or replaced"
    return out


def verify_open(store_path: Path, seq: str, g: zarr.Group) -> None:
    """Refuse, in one line, a finished sequence group whose chunks are not those recorded.

    Cheap enough for every open (module docstring): sizes and last four bytes, not contents.
    """
    group_dir = Path(store_path) / schema.group_path(seq)
    where = f"{store_path}: sequence {seq}"
    hint = REPAIR_HINT.format(store=store_path)
    bad = _metadata_problems(group_dir, g)
    if bad:
        raise DamagedStoreError(f"{where}: {'; '.join(bad)}; {hint}")
    inventory = g.attrs.get(schema.INVENTORY_ATTR)
    if not isinstance(inventory, dict):
        raise DamagedStoreError(
            f"{where}: the chunk inventory (attribute {schema.INVENTORY_ATTR!r}) is missing; {hint}"
        )
    found = []
    for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS):
        arr = schema.array_of(g, name)
        recorded = inventory.get(name)
        n = n_chunk_files(arr)
        if not isinstance(recorded, list) or len(recorded) != n:
            found.append(f"{name} (the inventory does not list its {n} chunks)")
            continue
        for c, want in enumerate(recorded):
            problem = want is not None and _cheap_difference(chunk_path(arr, group_dir / name, c), want)
            if problem:
                a, b = span(arr, c)
                found.append(f"{name} rows {a}..{b} (chunk {c}) {problem}")
    if found:
        more = f" and {len(found) - 3} more" if len(found) > 3 else ""
        raise DamagedStoreError(f"{where}: {'; '.join(found[:3])}{more}; {hint}")


def _metadata_problems(group_dir: Path, g: zarr.Group) -> list[str]:
    """The group's and its arrays' zarr.json files themselves, not the consolidated copy: what a
    plain zarr reader would find (a few small reads)."""
    from .metadata import read_node

    out = []
    _, problem = read_node(group_dir)
    if problem:
        out.append(f"group zarr.json {problem}")
    members = set(g.array_keys())
    lost, garbled = [], []
    for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS):
        _, problem = read_node(group_dir / name) if name in members else (None, "missing (metadata lost)")
        if problem.startswith("missing"):
            lost.append(name)
        elif problem:
            garbled.append(f"{name}/zarr.json {problem}")
    if lost:
        out.append(f"array(s) {', '.join(lost)} missing (metadata lost)")
    return out + garbled


def _cheap_difference(path: Path, want) -> str:
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return "missing"
    if size != int(want[0]):
        return f"of {size} bytes, {int(want[0])} recorded"
    if size >= 4 and _tail(path) != int(want[1]):
        return "not the chunk recorded at this position"
    return ""
