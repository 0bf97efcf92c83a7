"""Has an input changed since the store recorded it? The check every resumed or rerun store gets.

Each frame block records what it read (``input_stat``: size and mtime; ``input_digest``: the
digest of the bytes it decoded). A rerun compares the inputs as they are now with that record
before it trusts any block (`check_inputs_unchanged`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..store import schema, writer
from .plan import Plan

#: The frame arrays that record what each frame block read: which frames loaded, and the size,
#: mtime and digest of their inputs. Every rerun reads them first (`check_inputs_unchanged`), so a
#: damaged chunk of one must not stop it: its rows are unknown, and its block is recomputed.
BOOKKEEPING_ARRAYS = ("frame_ok", "input_stat", "input_digest")


def _read_bookkeeping(g, group_dir: Path, done: np.ndarray) -> tuple[dict[str, np.ndarray], list]:
    """The bookkeeping arrays of one sequence group, and the absent or bad chunks among those of
    done frame blocks (`kitti_xmodal.store.chunks.ChunkProblem`, owner set; a chunk is a block).

    The rows of a chunk that does not decode read as the fill value. Cheap when nothing is wrong:
    one stat per chunk file and one read per array.
    """
    from ..store.chunks import scan_array

    values: dict[str, np.ndarray] = {}
    problems = []
    for name in BOOKKEEPING_ARRAYS:
        if name not in g:
            continue
        arr = g[name]
        found = scan_array(arr, group_dir / name, decode=False)
        try:
            values[name] = np.asarray(arr[:])
        except Exception:  # noqa: BLE001 - a chunk that does not decode: find which, read the others
            found = scan_array(arr, group_dir / name)
            bad = {p.chunk for p in found}
            out = np.full(arr.shape, arr.fill_value, dtype=arr.dtype)
            rows = int(arr.chunks[0])
            for c in range(schema.n_blocks(arr.shape[0], rows)):
                if c not in bad:
                    out[c * rows : (c + 1) * rows] = arr[c * rows : (c + 1) * rows]
            values[name] = out
        problems.extend(
            p.with_owner(schema.DONE_FRAMES, p.chunk) for p in found if p.chunk < len(done) and done[p.chunk]
        )
    return values, problems


def check_inputs_unchanged(plan: Plan, root_group, complete: bool = False) -> list[str]:
    """Refuse a resumed or finished store whose inputs changed since its frame blocks read them;
    return what of the store's own record could not be read (empty: all of it).

    The fingerprint sees names and sizes; this sees content, cheaply: a file whose size and
    mtime equal what its frame block recorded (``input_stat``) is taken as unchanged; any other
    is hashed again and compared with ``input_digest``. A finished store rerun on untouched
    inputs therefore costs one stat per file, as before.

    A bookkeeping chunk (`BOOKKEEPING_ARRAYS`) of a done block that is lost or does not decode
    leaves its rows unverified (their block is to be recomputed from the inputs as they are
    now), and is returned, one line each. So is, in a ``complete`` store, a done-mask element
    that does not read as done.
    """
    from ..readers import file_digest

    algorithm = (root_group.attrs.get("signature") or {}).get("input_digest", "crc32")
    damaged: list[str] = []
    for sp in plan.sequences:
        try:
            g = root_group[schema.group_path(sp.name)]
        except KeyError:
            continue
        if complete:
            for mask in schema.DONE_ARRAYS:
                if mask in g:
                    d = writer.done_blocks(g, mask)
                    damaged.extend(f"sequence {sp.name}: {mask} element {b}: not done" for b in np.flatnonzero(~d))
        if schema.DONE_FRAMES not in g or "input_digest" not in g:
            continue
        done = writer.done_blocks(g, schema.DONE_FRAMES)
        if not done.any():
            continue
        values, problems = _read_bookkeeping(g, plan.out / schema.group_path(sp.name), done)
        damaged.extend(f"sequence {sp.name}: {p}" for p in problems)
        known = np.repeat(done, plan.config.frames_per_block)[: sp.n_frames]
        for p in problems:
            known[p.rows[0] : p.rows[1] + 1] = False
        rows = np.flatnonzero(known & np.asarray(values["frame_ok"], dtype=bool))
        if not len(rows):
            continue
        recorded = values["input_stat"][rows]
        now = sp.reader.input_stats()[rows]
        suspects = np.argwhere((recorded != now).any(axis=2))
        if not len(suspects):
            continue
        digests = values["input_digest"]
        for j, k in suspects.tolist():
            row = int(rows[j])
            path = sp.reader.input_paths(row)[k]
            try:
                same = file_digest(path, algorithm) == int(digests[row, k])
            except OSError:
                same = False
            if not same:
                raise InputError(
                    path,
                    "content changed since this store was made from it (its digest differs "
                    "from the store's input_digest, though name and size agree); restore the "
                    "file, or rerun with --overwrite to prepare the store again",
                )
    return damaged
