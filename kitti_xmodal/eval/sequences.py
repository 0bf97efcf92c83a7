"""The sequences an evaluation reads: usable frames, their positions, the lengths evaluated, and
lazy row views of the image and range arrays."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import StoreError
from .models import LoadedModel, check_compatible, views_for
from .recall import one_percent_n

#: Recall@N is reported for N = 1 .. CURVE_N, and every query keeps at least this many results.
CURVE_N = 50


class Rows:
    """Rows ``rows`` of a zarr array, read in contiguous runs (slices) when they are contiguous."""

    def __init__(self, arr, rows: np.ndarray):
        self.arr, self.rows = arr, rows
        self.contiguous = bool(len(rows)) and bool(np.all(np.diff(rows) == 1))
        self.shape = (len(rows),) + tuple(arr.shape[1:])

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, i):
        if isinstance(i, slice):
            sel = self.rows[i]
            if self.contiguous and len(sel):
                return np.asarray(self.arr[int(sel[0]) : int(sel[-1]) + 1])
            return np.asarray(self.arr.get_orthogonal_selection((sel,)))
        return np.asarray(self.arr[int(self.rows[int(i)])])


@dataclass
class SequenceData:
    """One sequence's usable frames (``frame_ok``), their positions, and lazy row views of its arrays."""

    name: str
    store: Any  # the sequence group
    rows: np.ndarray  # store rows of the usable frames
    fid: np.ndarray  # their frame ids
    q_pos: np.ndarray  # (n, 3) camera centres: where queries are
    db_pos: np.ndarray  # (n, 3) LiDAR origins: where clouds are
    width: int  # stored range columns
    images: Rows
    ranges: Rows
    store_key: dict  # what the descriptor cache is keyed by, besides the model
    k: int  # results kept per query


def open_sequences(store, seq: str | Sequence[str]):
    from ..store import open_store

    st = open_store(store) if isinstance(store, (str, Path)) else store
    seqs = [seq] if isinstance(seq, str) else list(seq)
    for s in seqs:
        st[s]  # raises StoreError naming the sequences the store holds
    return st, seqs


def _split_name(name: str) -> tuple[str, str]:
    """(dataset group, sequence) of a store name."""
    from ..store.schema import split_name

    return split_name(name)


def length_key(seq: str, length: str) -> str:
    """The results key of a sequence at a length: ``00`` (full), ``kitti360/0000@third``."""
    return seq if length == "full" else f"{seq}@{length}"


def length_rows(n_frames: int, length: str) -> np.ndarray:
    """Store rows a length keeps: every row (``full``), or the first third in recording order
    (``third``: rows 0 .. ceil(N/3) - 1, the frames with the smallest frame numbers; database and
    queries alike). A prefix, not a seeded sample: the shorter drive is a drive, with its own
    revisits and its own stretch of road, and anyone can rebuild it from the frame ids."""
    if length == "full":
        return np.arange(n_frames)
    if length == "third":
        return np.arange((n_frames + 2) // 3)
    raise ValueError(f"unknown length {length!r}")


def read_sequence(st, s: str, loaded: list[LoadedModel], view_stride: int, length: str = "full") -> SequenceData:
    ss = st[s]
    for lm in loaded:
        check_compatible(lm, ss, *views_for(lm, ss, view_stride))
    ok = np.asarray(ss["frame_ok"][:], dtype=bool)
    keep = np.zeros(len(ok), bool)
    keep[length_rows(len(ok), length)] = True
    rows = np.flatnonzero(ok & keep)
    if len(rows) < 2:
        raise StoreError(f"{st.path}: sequence {s} has {len(rows)} usable frames ({length} length); need at least 2")
    fid = np.asarray(ss["frame_id"][:])[rows]
    pose = np.asarray(ss["pose"][:])[rows]
    T_C2_L = np.linalg.inv(ss.T_L_C2)
    store_key = {
        "store": str(Path(st.path).resolve()),
        "seq": s,
        "fingerprint": ss.attrs.get("fingerprint"),
        "config": ss.attrs.get("config"),
        "rows": hashlib.sha256(rows.tobytes()).hexdigest(),
    }
    return SequenceData(
        length_key(s, length),
        ss,
        rows,
        fid,
        pose[:, :3, 3],
        (pose @ T_C2_L)[:, :3, 3],
        int(ss["range"].shape[2]),
        Rows(ss["image"], rows),
        Rows(ss["range"], rows),
        store_key,
        max(CURVE_N, one_percent_n(len(rows))),
    )
