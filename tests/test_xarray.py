"""kitti_xmodal.open_dataset: a store sequence as a labelled xarray Dataset (data_spec.md §8.3)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

import kitti_xmodal
from kitti_xmodal.config import PrepConfig
from kitti_xmodal.optional import MissingExtraError
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.store import schema
from kitti_xmodal.testing.fixtures import straight_route, write_sequence

xr = pytest.importorskip("xarray")
pytest.importorskip("dask.array")

CFG = PrepConfig(frames_per_block=4, pairs_per_block=16, corr_pairs_per_block=8)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    write_sequence(root, "00", n=10, poses_cam0=straight_route(10, step=2.0), seed=4, rays=(64, 300))
    # Frames 3..9: frame ids differ from rows, so a coordinate that were rows would be caught.
    return prepare(
        root, ["00"], tmp_path_factory.mktemp("st") / "s.zarr", config=CFG, options=PrepOptions(progress=False, start=3)
    ).store


def test_coordinates_select_by_frame_id_pair_endpoints_and_direction(store):
    ds = kitti_xmodal.open_dataset(store, "00")
    g = zarr.open_group(store, mode="r")["kitti/00"]
    fid = g["frame_id"][:]
    assert fid[0] == 3 and ds["frame"].values.tolist() == fid.tolist()
    np.testing.assert_array_equal(ds["range"].sel(frame=5).values, g["range"][2])  # frame 5 is row 2
    pairs, vis = g["pairs"][:], g["visible_columns"][:]
    k = int(np.flatnonzero((pairs[:, 0] == 1) & (pairs[:, 1] == 3))[0])  # rows 1, 3 = frames 4, 6
    np.testing.assert_array_equal(ds["visible_columns"].sel(t1=4, t2=6).values, vis[k])
    assert vis[k].sum() > 0
    of_image4 = ds["pair_distance"].sel(t1=4)
    assert sorted(of_image4["t2"].values.tolist()) == sorted(fid[pairs[pairs[:, 0] == 1, 1]].tolist())
    # Azimuth and elevation of the pixel centres (§3.2): column c at (2(c + ½)/W − 1)·180° clockwise
    # from forward, row r at fov_down + (1 − (r + ½)/H)(fov_up − fov_down).
    W, H = CFG.range.width, CFG.range.height
    assert float(ds["azimuth"][W // 2]) == pytest.approx(180.0 / W)
    assert float(ds["azimuth"][0]) == pytest.approx(-180.0 + 180.0 / W)
    assert float(ds["elevation"][0]) == pytest.approx(3.0 - 28.0 / (2 * H))
    assert float(ds["elevation"][H - 1]) == pytest.approx(-25.0 + 28.0 / (2 * H))
    ahead = ds["range"].sel(frame=5).sel(azimuth=0.0, elevation=-10.0, method="nearest")
    c, r = W // 2, int((1 - (-10.0 + 25.0) / 28.0) * H)
    assert float(ahead) == g["range"][2, r, c]
    assert ds["pairs"].sel(member="t2").values.tolist() == pairs[:, 1].tolist()


def test_units_bookkeeping_and_shard_sized_chunks(store):
    ds = kitti_xmodal.open_dataset(store, "00")
    assert ds["range"].attrs["units"] == "m" and ds["lidar_yaw"].attrs["units"] == "rad"
    assert ds["view_similarity"].attrs["units"] == "1" and "units" not in ds["pairs"].attrs
    assert ds["range"].attrs["long_name"] == schema.BY_NAME["range"].units
    assert ds["azimuth"].attrs["units"] == "degree" and ds.attrs["sequence"] == "00"
    for name in schema.ARRAYS:
        if name.name not in ("frame_id", "input_digest", "input_stat"):
            assert name.name in ds.data_vars
    for hidden in (*schema.DONE_ARRAYS, "input_digest", "input_stat", "frame_id"):
        assert hidden not in ds.data_vars
    assert set(schema.DONE_ARRAYS) <= set(kitti_xmodal.open_dataset(store, "00", bookkeeping=True).data_vars)
    n, p = ds.sizes["frame"], ds.sizes["pair"]
    assert ds["range"].chunks[0] == (4,) * (n // 4) + ((n % 4,) if n % 4 else ())  # one shard, not one frame
    assert ds["range"].chunks[1:] == ((CFG.range.height,), (CFG.range.width,))
    assert ds["visible_columns"].chunks[0][0] == min(16, p) and ds["corr_image_uv"].chunks[0][0] == min(
        8, ds.sizes["corr"]
    )
    # Plain xarray gives the same values under the same names, one frame per chunk.
    plain = xr.open_zarr(store, group="kitti/00")
    assert plain["range"].chunks[0] == (1,) * n
    np.testing.assert_array_equal(ds["range"].mean(("row", "col")).values, plain["range"].mean(("row", "col")).values)


def test_missing_xarray_names_the_extra(store, monkeypatch):
    monkeypatch.setitem(sys.modules, "xarray", None)  # import xarray now raises ImportError
    with pytest.raises(MissingExtraError, match=r"kitti-xmodal\[xarray\]"):
        kitti_xmodal.open_dataset(store, "00")


def test_data_spec_example_runs(store):
    import re

    text = (Path(__file__).resolve().parents[1] / "data_spec.md").read_text()
    body = text.split("### 8.3 xarray", 1)[1].split("\n## ", 1)[0]
    (code,) = re.findall(r"<!-- example -->\s*```python\n(.*?)```", body, re.S)
    ns: dict = {}
    exec(compile(code.replace('"kitti.zarr"', repr(str(store))), "data_spec §8.3 example", "exec"), ns)
    assert ns["ds"]["range"].sel(frame=5).shape == (CFG.range.height, CFG.range.width)
