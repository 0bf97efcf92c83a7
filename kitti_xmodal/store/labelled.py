"""One sequence of a store as a labelled xarray Dataset (`open_dataset`, data_spec.md §8.3).

Plain ``xarray.open_zarr`` already gives the store's dimension names (§2), but no coordinates
(``sel(frame=5)`` would pick row 5, not frame 5), no units, the prep's bookkeeping among the
data, and Dask chunks of one inner chunk (one frame), because xarray takes zarr's inner chunk
shape as the preferred one: a per-frame mean over a sequence then runs one task per frame.
`open_dataset` opens the same arrays, lazily, and adds what a user would otherwise write.
xarray and Dask are optional (the ``xarray`` extra).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..optional import require
from . import cf, schema
from .reader import open_store
from .writer import quiet_consolidated

#: The prep's own records: left out of the Dataset unless ``bookkeeping=True``.
BOOKKEEPING = (*schema.DONE_ARRAYS, "input_digest", "input_stat")
#: Labels of the short axes, as coordinates.
AXIS_LABELS = {
    "member": ["t1", "t2"],
    "channel": ["R", "G", "B"],
    "uv": ["u", "v"],
    "rc": ["row", "col"],
    "input_file": ["scan", "image"],
    "stat": ["size", "mtime_ns"],
}


def shard_chunks(cfg) -> dict[str, int]:
    """Dask chunks of one block (one shard, or one plain chunk) along each first axis."""
    return {"frame": cfg.frames_per_block, "pair": cfg.pairs_per_block, "corr": cfg.corr_pairs_per_block}


def open_dataset(store: str | Path, seq: str, *, bookkeeping: bool = False):
    """Sequence ``seq`` of the finished store ``store`` as an ``xarray.Dataset``, read lazily.

    - Coordinates: ``frame`` holds the frame ids (KITTI frame numbers), so ``ds.sel(frame=5)``
      is frame 5; the ``pair`` dimension is indexed by its endpoints' frame ids ``t1`` (image)
      and ``t2`` (cloud) (a pandas MultiIndex: ``ds.sel(t1=5)`` every pair of image 5,
      ``ds.sel(t1=5, t2=7)`` one pair); ``azimuth`` (along ``col``) and ``elevation`` (along
      ``row``), degrees, the directions of the range pixels' centres (`cf`), each indexed
      (``ds.sel(azimuth=0, method="nearest")``); labels of the short axes (``member``,
      ``channel``, ``uv``, ``rc``, ...). ``frame_id`` becomes the ``frame`` coordinate; the
      other arrays keep their names, ``pairs`` its frame rows.
    - Attributes: CF ``units`` and a ``long_name`` on every variable (`cf.cf_attrs`); the
      sequence group's attributes on the Dataset.
    - The done-masks and the input record (``input_digest``, ``input_stat``) are left out unless
      ``bookkeeping``.
    - Dask chunks of one block along ``frame``, ``pair`` and ``corr`` (one shard of the sharded
      arrays, one chunk of the others), each axis after the first whole.

    Values are the store's: fill values are not turned into NaN (``range`` is 0 where there is
    no return), and every read verifies the chunks' checksums. Raises ``StoreError`` as
    `open_store` does, and ``MissingExtraError`` naming the extra when xarray or Dask is missing.
    """
    xr = require("xarray", "kitti_xmodal.open_dataset")
    require("xarray", "kitti_xmodal.open_dataset (Dask arrays)", module="dask.array")
    sq = open_store(store)[seq]
    cfg = sq.config
    with quiet_consolidated():
        ds = xr.open_zarr(
            Path(store),
            group=schema.group_path(sq.name),
            chunks=shard_chunks(cfg),
            use_zarr_fill_value_as_mask=False,
        )
    if not bookkeeping:
        ds = ds.drop_vars([n for n in BOOKKEEPING if n in ds])
    for name in ds.data_vars:
        ds[name].attrs.update(cf.cf_attrs(name))
    frame_id = np.asarray(sq["frame_id"][:], np.int64)
    pairs = np.asarray(sq["pairs"][:], np.int64)
    H, W = (int(v) for v in sq["range"].shape[1:])
    ds = ds.drop_vars("frame_id").assign_coords(
        frame=("frame", frame_id, cf.cf_attrs("frame_id")),
        t1=("pair", frame_id[pairs[:, 0]], {"long_name": "frame id of the pair's image t1"}),
        t2=("pair", frame_id[pairs[:, 1]], {"long_name": "frame id of the pair's cloud t2"}),
        azimuth=(
            "col",
            cf.column_azimuth_deg(W),
            {"units": "degree", "long_name": "azimuth of the range column's centre, clockwise from forward (+x)"},
        ),
        elevation=(
            "row",
            cf.row_elevation_deg(H, cfg.range.fov_up_deg, cfg.range.fov_down_deg),
            {"units": "degree", "long_name": "elevation of the range row's centre above the LiDAR's horizon"},
        ),
        **{dim: (dim, labels) for dim, labels in AXIS_LABELS.items() if dim in ds.dims},
    )
    ds = ds.set_index(pair=["t1", "t2"]).set_xindex("azimuth").set_xindex("elevation")
    ds.attrs.update(store=str(store), sequence=sq.name)
    return ds
