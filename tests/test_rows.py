"""Row reads straight from the shard files (kitti_xmodal.store.rows) and the version 3 layout of
visible_columns: the same values as zarr's reads, damage reported by row, never fill values."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from kitti_xmodal.errors import StoreError
from kitti_xmodal.store import open_store, schema
from kitti_xmodal.store.chunks import scan_array
from kitti_xmodal.store.rows import RowReader

sys.path.insert(0, str(Path(__file__).parent))
from test_dataset import make_tiny_store  # noqa: E402
from test_train import SMALL  # noqa: E402

SHARDED = [a.name for a in schema.ARRAYS if a.sharded]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = tmp_path_factory.mktemp("rows") / "s.zarr"
    truth = make_tiny_store(path, n=24, cfg=SMALL, seed=2)
    return path, truth


def test_visible_columns_layout_is_a_shard_per_block_of_64_row_chunks(small):
    path, truth = small
    a = open_store(path)["00"]["visible_columns"]
    assert a.shards == (SMALL.pairs_per_block, SMALL.range.width) and a.chunks == (64, SMALL.range.width)
    assert len(truth["pairs"]) % 64 != 0  # the last inner chunk is cut by the array's end
    np.testing.assert_array_equal(a[:], truth["vis"])


@pytest.mark.parametrize("name", SHARDED)
def test_rows_equal_zarrs_reads(small, name):
    path, _ = small
    arr = open_store(path)["00"][name]
    reader = RowReader(arr, str(path))
    assert reader.direct
    rows = np.random.default_rng(0).permutation(arr.shape[0])[:40].tolist() + [arr.shape[0] - 1, 0, 1]
    for r in rows:
        got = reader(r)
        assert got.dtype == arr.dtype and got.flags.writeable
        np.testing.assert_array_equal(got, arr[r])
    with pytest.raises(IndexError):
        reader(arr.shape[0])


def test_other_layouts_are_read_through_zarr(small):
    path, truth = small
    arr = open_store(path)["00"]["pair_distance"]  # a plain chunked array
    reader = RowReader(arr, str(path))
    assert not reader.direct and float(reader(7)) == float(truth["dist"][7])


def _shard_file(path: Path, name: str, shard: int) -> Path:
    arr = zarr.open_group(path, mode="r")[f"kitti/00/{name}"]
    return path / "kitti" / "00" / name / arr.metadata.encode_chunk_key((shard,) + (0,) * (arr.ndim - 1))


def _scan(store: Path, name: str):
    return scan_array(zarr.open_group(store, mode="r")[f"kitti/00/{name}"], store / "kitti" / "00" / name)


def test_a_rotten_inner_chunk_is_an_error_naming_the_row(small, tmp_path):
    import shutil

    path, _ = small
    out = tmp_path / "rot.zarr"
    shutil.copytree(path, out)
    arr = zarr.open_array(out / "kitti" / "00" / "visible_columns", mode="r")
    f = _shard_file(out, "visible_columns", 0)
    raw = bytearray(f.read_bytes())
    per = SMALL.pairs_per_block // 64
    index = np.frombuffer(bytes(raw[-(16 * per + 4) : -4]), "<u8").reshape(per, 2)
    off, length = (int(v) for v in index[2])  # inner chunk 2: rows 128..191
    raw[off + length // 2] ^= 0xFF
    f.write_bytes(bytes(raw))
    reader = RowReader(open_store(out)["00"]["visible_columns"], str(out))
    with pytest.raises(StoreError, match=r"visible_columns row 130: bad chunk in shard 0 \(checksum mismatch\)"):
        reader(130)
    np.testing.assert_array_equal(reader(200), arr[200])  # the other inner chunks still read
    problems = [str(p) for p in _scan(out, "visible_columns")]  # what --check and --repair see
    assert problems == ["visible_columns chunk 0 (rows 0..255), inner chunk 2 (rows 128..191): bad (checksum mismatch)"]


def test_a_lost_inner_chunk_is_an_error_not_fill_values(small, tmp_path):
    import shutil

    import google_crc32c

    path, _ = small
    out = tmp_path / "lost.zarr"
    shutil.copytree(path, out)
    f = _shard_file(out, "visible_columns", 0)
    raw = bytearray(f.read_bytes())
    per = SMALL.pairs_per_block // 64
    index = np.frombuffer(bytes(raw[-(16 * per + 4) : -4]), "<u8").reshape(per, 2).copy()
    index[1] = np.iinfo(np.uint64).max  # the index says inner chunk 1 (rows 64..127) was never written
    body = index.astype("<u8").tobytes()
    raw[-(16 * per + 4) :] = body + np.uint32(google_crc32c.value(body)).tobytes()
    f.write_bytes(bytes(raw))
    with pytest.raises(StoreError, match="visible_columns rows 0..255 \\(chunk 0\\) not the chunk recorded"):
        open_store(out)  # the inventory refuses the store first; the row reader is the second line of defence
    reader = RowReader(open_store(out, require_complete=False)["00"]["visible_columns"], str(out))
    with pytest.raises(StoreError, match="row 70: missing from shard 0"):
        reader(70)
    assert [str(p) for p in _scan(out, "visible_columns")] == [
        "visible_columns chunk 0 (rows 0..255), inner chunk 1 (rows 64..127): missing"
    ]
    _shard_file(out, "range", 0).unlink()
    with pytest.raises(StoreError, match="range row 3: shard file .* is missing"):
        RowReader(open_store(out, require_complete=False)["00"]["range"], str(out))(3)
