"""Whole-shard writes (kitti_xmodal.store.shards) store exactly the bytes zarr stores."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr

from kitti_xmodal.config import PrepConfig
from kitti_xmodal.store import schema, shards

SHARDED = [a.name for a in schema.ARRAYS if a.sharded]
PLAIN = [a.name for a in schema.ARRAYS if not a.sharded and a.writer == "worker"]


def _files(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("name", SHARDED)
def test_shard_bytes_equal_zarrs(tmp_path, name):
    # Small blocks keep it fast; 2.5 blocks, so the last shard is partial (its out-of-range
    # rows must be left out of the index, as zarr leaves them). Pair blocks of 96 rows give
    # visible_columns inner chunks of 32 rows, and the array's end cuts the last one in half
    # (stored whole, padded with the fill value).
    cfg = PrepConfig().with_overrides(["frames_per_block=4", "corr_pairs_per_block=8", "pairs_per_block=96"])
    spec = schema.BY_NAME[name]
    block = schema.block_size(cfg, spec.family)
    shape = (block * 2 + block // 2, *spec.tail(cfg))
    rng = np.random.default_rng(3)
    data = (rng.random(shape) * 80).astype(spec.dtype)
    data[1] = spec.fill  # a row of fill values is stored too (write_empty_chunks)
    g = zarr.open_group(tmp_path / "s.zarr", mode="w")
    ref = g.create_array(
        "ref", shape=shape, dtype=spec.dtype, fill_value=spec.fill, **schema.storage_codecs(spec, cfg)
    ).with_config({"write_empty_chunks": True})
    new = g.create_array("new", shape=shape, dtype=spec.dtype, fill_value=spec.fill, **schema.storage_codecs(spec, cfg))
    for b, s in enumerate(range(0, shape[0], block)):
        ref[s : s + block] = data[s : s + block]
        assert shards.write_shard(new, b, data[s : s + block])
    a, b = _files(tmp_path / "s.zarr" / "ref" / "c"), _files(tmp_path / "s.zarr" / "new" / "c")
    assert a.keys() == b.keys() and len(a) == 3
    assert all(a[k] == b[k] for k in a)
    assert np.array_equal(zarr.open_array(tmp_path / "s.zarr" / "new")[:], data)


def test_wrong_rows_refused(tmp_path):
    cfg = PrepConfig()
    spec = schema.BY_NAME["range"]
    arr = zarr.create_array(
        tmp_path / "r.zarr",
        shape=(70, *spec.tail(cfg)),
        dtype=spec.dtype,
        fill_value=0.0,
        **schema.storage_codecs(spec, cfg),
    )
    with pytest.raises(ValueError, match="holds 6 rows"):
        shards.write_shard(arr, 1, np.zeros((5, *spec.tail(cfg)), np.float32))


@pytest.mark.parametrize("name", [*PLAIN, schema.DONE_PAIRS])
def test_chunk_bytes_equal_zarrs(tmp_path, name):
    cfg = PrepConfig().with_overrides(["frames_per_block=4", "pairs_per_block=6", "corr_pairs_per_block=8"])
    g = zarr.open_group(tmp_path / "s.zarr", mode="w")
    if name == schema.DONE_PAIRS:
        dtype, fill, block, shape, kw = (
            "bool",
            False,
            1,
            (3,),
            {"chunks": (1,), "compressors": schema.done_mask_compressors()},
        )
    else:
        spec = schema.BY_NAME[name]
        dtype, fill, block = spec.dtype, spec.fill, schema.block_size(cfg, spec.family)
        shape, kw = (block * 2 + block // 2, *spec.tail(cfg)), schema.storage_codecs(spec, cfg)
    data = (np.random.default_rng(4).random(shape) * 60).astype(dtype)
    ref = g.create_array("ref", shape=shape, dtype=dtype, fill_value=fill, **kw).with_config(
        {"write_empty_chunks": True}
    )
    new = g.create_array("new", shape=shape, dtype=dtype, fill_value=fill, **kw)
    for c, s in enumerate(range(0, shape[0], block)):
        ref[s : s + block] = data[s : s + block]
        assert shards.write_chunk(new, c, data[s : s + block])
    a, b = _files(tmp_path / "s.zarr" / "ref" / "c"), _files(tmp_path / "s.zarr" / "new" / "c")
    assert a.keys() == b.keys() and len(a) == 3
    assert all(a[k] == b[k] for k in a)  # the last chunk, partial, padded as zarr pads it
    assert np.array_equal(zarr.open_array(tmp_path / "s.zarr" / "new")[:], data)
    with pytest.raises(ValueError, match="holds"):
        shards.write_chunk(new, 0, data[:1] if block > 1 else data[:0])


def _array(tmp_path, name: str, length: int):
    spec, cfg = schema.BY_NAME[name], PrepConfig()
    arr = zarr.create_array(
        tmp_path / f"{name}.zarr",
        shape=(length, *spec.tail(cfg)),
        dtype=spec.dtype,
        fill_value=spec.fill,
        **schema.storage_codecs(spec, cfg),
    )
    return arr, np.zeros((min(length, schema.block_size(cfg, spec.family)), *spec.tail(cfg)), spec.dtype)


def test_sharded_array_is_no_plain_chunk(tmp_path):
    arr, rows = _array(tmp_path, "range", 70)
    assert shards.write_chunk(arr, 0, rows) is False


def test_plain_array_left_to_zarr(tmp_path):
    arr, rows = _array(tmp_path, "view_similarity", 10)
    assert shards.write_shard(arr, 0, rows) is False


def test_prep_store_equals_zarrs_own_writes(prep_store, synth_root, tmp_path, monkeypatch):
    """The store prepared with whole-shard and whole-chunk writes equals, file for file, one that
    zarr wrote."""
    from kitti_xmodal.prep import PrepOptions, prepare

    monkeypatch.setattr(shards, "write_shard", lambda arr, shard, rows: False)
    monkeypatch.setattr(shards, "write_chunk", lambda arr, chunk, rows: False)
    out = tmp_path / "zarr_writes.zarr"
    prepare(synth_root, seqs=["00"], out=out, config=PrepConfig(), options=PrepOptions(workers=1, progress=False))
    for name in (*SHARDED, *PLAIN, *schema.DONE_ARRAYS):
        a = _files(prep_store / "kitti" / "00" / name / "c")
        b = _files(out / "kitti" / "00" / name / "c")
        assert a.keys() == b.keys() and all(a[k] == b[k] for k in a), name
