"""HDF5 copy of a finished store, for tools that do not read zarr.

Same groups, names, dtypes, shapes and chunking; attributes become JSON strings (HDF5 has no
nested attributes). Copied chunk by chunk, so memory stays at one chunk.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import schema
from .reader import open_store


def export_h5(store_path: str | Path, h5_path: str | Path, compression: str | None = "lzf") -> Path:
    import h5py

    store = open_store(store_path)
    h5_path = Path(h5_path)
    with h5py.File(h5_path, "w") as f:
        f.attrs["json"] = json.dumps(store.attrs)
        for seq in store:
            grp = f.create_group(schema.group_path(seq.name))
            grp.attrs["json"] = json.dumps(seq.attrs)
            for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS):
                a = seq.group[name]
                chunks = tuple(max(1, min(c, s)) for c, s in zip(a.chunks, a.shape)) if a.size else None
                d = grp.create_dataset(name, shape=a.shape, dtype=np.dtype(a.dtype), chunks=chunks,
                                       compression=compression if a.size else None)
                step = (a.shards or a.chunks)[0]  # copy a whole block at a time
                for s in range(0, a.shape[0], step):
                    d[s:s + step] = a[s:s + step]
    return h5_path
