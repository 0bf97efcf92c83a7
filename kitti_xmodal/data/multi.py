"""Training items from several label stores at once (``xmodal-train --store a.zarr b.zarr``).

Item ``i`` is item ``i - offset[k]`` of store ``k``'s `XModalDataset` (stores in the order
given), so an item still depends on (seed, epoch, index) only. Sequences are named as each store
names them (``00``, ``kitti360/0000``; data_spec.md §1); a name selects that sequence in every
store that holds it, and must be found in at least one. Every store must hold the same stored
image and range sizes (the model records one pair of them).
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import StoreError, StoreInputError
from .config import DataConfig
from .dataset import XModalDataset, _open_store


def stores_sequences(stores: Sequence, seqs: Sequence[str] | None) -> Sequence[list[str] | None]:
    """Per opened store, the sequences of ``seqs`` it holds (None: all of them)."""
    if not seqs:
        return [None] * len(stores)
    paths = [Path(st.path) for st in stores]
    chosen: list[list[str]] = [[] for _ in stores]
    found = set()
    for k, st in enumerate(stores):
        for s in seqs:
            try:
                chosen[k].append(st.resolve(s))
                found.add(s)
            except StoreError:
                continue
    missing = [s for s in seqs if s not in found]
    if missing:
        raise StoreInputError(f"no store holds sequence(s) {missing} (stores: {', '.join(str(p) for p in paths)})")
    empty = [str(p) for p, c in zip(paths, chosen) if not c]
    if empty:
        raise StoreError(f"{empty[0]}: holds none of the sequences {list(seqs)}; name its sequences or leave it out")
    return chosen


class MultiStoreDataset(Dataset):
    """The concatenation of one `XModalDataset` per store, with the attributes training reads."""

    def __init__(
        self,
        stores: Sequence[str | Path | Any],
        config: DataConfig | None = None,
        seqs: Sequence[str] | None = None,
        *,
        image_size=None,
        range_size=None,
        distinct_sequences: bool = False,
    ):
        self.paths = [Path(s) if isinstance(s, (str, Path)) else Path(s.path) for s in stores]
        if len(set(p.resolve() for p in self.paths)) != len(self.paths):
            raise StoreError(f"a store is named twice: {[str(p) for p in self.paths]}")
        # Each store is opened once, here; its XModalDataset reads the same handle.
        opened = [_open_store(p) if isinstance(s, (str, Path)) else s for p, s in zip(self.paths, stores)]
        per_store = stores_sequences(opened, seqs)
        self.parts = [
            XModalDataset(
                st, config, s, image_size=image_size, range_size=range_size, distinct_sequences=distinct_sequences
            )
            for st, s in zip(opened, per_store)
        ]
        first = self.parts[0]
        for p in self.parts[1:]:
            if (p.stored_image_size, p.stored_range_size) != (first.stored_image_size, first.stored_range_size):
                raise StoreError(
                    f"{p.path}: stored image/range size {p.stored_image_size}/{p.stored_range_size} "
                    f"differ from {first.path}'s {first.stored_image_size}/{first.stored_range_size}"
                )
        self.offsets = np.cumsum([0] + [len(p) for p in self.parts]).tolist()
        self.seq_offsets = np.cumsum([0] + [len(p.seqs) for p in self.parts]).tolist()
        for name in (
            "config",
            "stored_image_size",
            "stored_range_size",
            "image_size",
            "range_size",
            "view_width",
            "view_stride",
            "model_view_width",
            "model_view_stride",
            "num_views",
        ):
            setattr(self, name, getattr(first, name))
        self.dropped_no_far = sum(p.dropped_no_far for p in self.parts)
        self.epoch = 0

    @property
    def seqs(self) -> list[str]:
        """Every sequence, as ``STORE_INDEX:NAME`` when there are several stores (``0:00``, ``1:kitti360/0000``)."""
        return [f"{k}:{s}" for k, p in enumerate(self.parts) for s in p.seqs]

    def locate(self, index: int) -> tuple[int, int]:
        """(store index, item index in that store) of item ``index``."""
        if not 0 <= index < len(self):
            raise IndexError(f"item {index} out of range for {len(self)} items")
        k = bisect_right(self.offsets, index) - 1
        return k, index - self.offsets[k]

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        for p in self.parts:
            p.set_epoch(epoch)

    def __len__(self) -> int:
        return self.offsets[-1]

    def __getitem__(self, index: int) -> dict[str, Any]:
        k, j = self.locate(int(index))
        item = self.parts[k][j]
        # Sequence ids count across the stores, so that two stores' "00" stay two places.
        off = self.seq_offsets[k]
        item["seq_id"] = item["seq_id"] + off
        item["piece_seq_id"] = torch.where(item["piece_seq_id"] >= 0, item["piece_seq_id"] + off, -1)
        return item

    def pair_view_sim(self, seq_id: int, t1: int, t2: int, roll: int = 0, mirrored: bool = False):
        """`XModalDataset.pair_view_sim` for a sequence id counted across the stores."""
        k = bisect_right(self.seq_offsets, seq_id) - 1
        return self.parts[k].pair_view_sim(seq_id - self.seq_offsets[k], t1, t2, roll, mirrored)
