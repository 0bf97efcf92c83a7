"""xmodal-export hdf5: a netCDF-4 file that h5py, xarray (h5netcdf engine) and netCDF-C read with the
store's names, dimensions, values, attributes and units, every chunk checksummed."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from kitti_xmodal.config import PrepConfig
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.store import open_store, schema
from kitti_xmodal.store.export import read_h5_attrs
from kitti_xmodal.testing.fixtures import straight_route, write_sequence

h5py = pytest.importorskip("h5py")
REPO = Path(__file__).resolve().parents[1]
CFG = PrepConfig(frames_per_block=4, pairs_per_block=16, corr_pairs_per_block=8)
NAMES = (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS)
#: The CF units a netCDF user expects (UDUNITS), written out here rather than taken from the code.
UNITS = {"range": "m", "pair_distance": "m", "lidar_yaw": "rad", "view_similarity": "1", "visible_columns": "1"}


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "kitti_xmodal.cli.export", *map(str, args)], capture_output=True, text=True, env=env
    )


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("h5")
    write_sequence(tmp / "kitti", "00", n=6, poses_cam0=straight_route(6, step=1.0), seed=2, rays=(64, 300))
    store = prepare(tmp / "kitti", ["00"], tmp / "s.zarr", config=CFG, options=PrepOptions(progress=False)).store
    r = _cli("hdf5", store, tmp / "s.h5")
    assert r.returncode == 0, r.stderr
    assert not (tmp / "s.h5.partial").exists()
    return store, tmp / "s.h5"


def test_h5py_reads_every_array_and_attribute_each_chunk_checksummed(exported):
    store, h5 = exported
    s = open_store(store)
    with h5py.File(h5, "r") as f:
        assert read_h5_attrs(f) == dict(s.attrs)
        assert f.attrs["format"] == "kitti-xmodal" and f.attrs["format_version"] == 3  # scalars stay scalars
        g = f["kitti/00"]
        seq = s["00"]
        assert read_h5_attrs(g) == dict(seq.attrs)
        # Matrices are numeric attributes (netCDF-4 attributes are 1-D: row by row), not JSON text.
        assert g.attrs["K_net"].dtype == np.float64 and g.attrs["K_net"].shape == (9,)
        np.testing.assert_array_equal(g.attrs["K_net"].reshape(3, 3), seq.K_net)
        assert g.attrs["crop_box_raw_px"].dtype == np.int64
        for name in NAMES:
            z, d = seq.group[name], g[name]
            assert d.shape == z.shape and d.fletcher32 and d.compression == "gzip", name
            want = z[:]
            assert d.dtype == (np.int8 if want.dtype == bool else want.dtype)
            np.testing.assert_array_equal(d[...], want)
            # netCDF dimension scales: the store's dimension names, in order.
            assert [d.dims[k][0].name.rsplit("/", 1)[1] for k in range(d.ndim)] == list(z.metadata.dimension_names)


def test_xarray_h5netcdf_engine_gives_the_store_names_values_and_units(exported):
    xr = pytest.importorskip("xarray")
    pytest.importorskip("h5netcdf")
    store, h5 = exported
    g = zarr.open_group(store, mode="r")["kitti/00"]
    ds = xr.open_dataset(h5, engine="h5netcdf", group="kitti/00")
    assert set(ds.data_vars) == set(NAMES)
    assert not any(d.startswith("phony_dim") for d in ds.dims)
    for name in NAMES:
        assert ds[name].dims == tuple(g[name].metadata.dimension_names)
        np.testing.assert_array_equal(ds[name].values, g[name][:])  # bools decoded back to bool
        assert ds[name].dtype == g[name].dtype
    for name, unit in UNITS.items():
        assert ds[name].attrs["units"] == unit
    assert "units" not in ds["pairs"].attrs and "units" not in ds["frame_id"].attrs  # identifiers
    assert "radians in [-pi, pi]" in ds["lidar_yaw"].attrs["long_name"]  # as data_spec.md §2 says
    assert np.isnan(ds["lidar_yaw"].values).all()  # not masked: NaN is the store's own "not computed"
    assert (ds["range"].values == 0).any()  # 0 = no return stays 0 (no _FillValue masking)
    assert ds.attrs["sequence"] == "00" and ds.attrs["n_frames"] == 6


def test_netcdf_c_opens_it(exported):
    netCDF4 = pytest.importorskip("netCDF4")
    store, h5 = exported
    seq = open_store(store)["00"]
    with netCDF4.Dataset(h5) as nc:
        g = nc["kitti/00"]
        assert list(g["range"].dimensions) == ["frame", "row", "col"]
        assert g.dimensions["col"].size == CFG.range.width
        assert g["range"].filters()["fletcher32"] and g["range"].units == "m"
        g.set_auto_mask(False)
        np.testing.assert_array_equal(g["range"][2], seq["range"][2])
        np.testing.assert_array_equal(np.asarray(g.getncattr("T_L_C2")).reshape(4, 4), seq.T_L_C2)


def test_a_flipped_byte_fails_the_read(exported, tmp_path):
    _, h5 = exported
    bad = tmp_path / "bad.h5"
    bad.write_bytes(h5.read_bytes())
    with h5py.File(bad, "r") as f:
        info = f["kitti/00/range"].id.get_chunk_info(1)  # frame 1's chunk
    raw = bytearray(bad.read_bytes())
    raw[info.byte_offset + info.size // 2] ^= 0xFF
    bad.write_bytes(bytes(raw))
    with h5py.File(bad, "r") as f:
        f["kitti/00/range"][0]  # other chunks still read
        with pytest.raises(OSError):
            f["kitti/00/range"][1]


def test_hdf5_export_of_no_store_is_one_line_exit_2(tmp_path):
    r = _cli("hdf5", tmp_path / "nothing.zarr", tmp_path / "x.h5")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "nothing.zarr" in r.stderr
    assert not (tmp_path / "x.h5").exists()
