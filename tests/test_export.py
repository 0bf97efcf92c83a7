"""xmodal-export (HDF5, OverlapNet), the LiDAR overlap in a prepared store, and xarray over the store.

Each export is read back the way its consumer reads it: HDF5 with h5py, OverlapNet's files with
the reading steps of its training loader (re-implemented here from its documented layout).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from kitti_xmodal.config import PrepConfig
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.readers import KittiOdometrySequence
from kitti_xmodal.store import open_store, schema
from kitti_xmodal.store.check import check_store
from kitti_xmodal.testing import overlap_reference as oref
from kitti_xmodal.testing.fixtures import straight_route, write_sequence

REPO = Path(__file__).resolve().parents[1]
CFG = PrepConfig(frames_per_block=4, pairs_per_block=16, corr_pairs_per_block=8).with_overrides(
    ["pair.lidar_overlap=true"]
)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    r = tmp_path_factory.mktemp("kitti")
    write_sequence(r, "00", n=8, poses_cam0=straight_route(8, step=2.0), seed=3, rays=(64, 300))
    return r


@pytest.fixture(scope="module")
def store(root, tmp_path_factory) -> Path:
    return prepare(
        root, ["00"], tmp_path_factory.mktemp("st") / "s.zarr", config=CFG, options=PrepOptions(progress=False)
    ).store


def _cli(*args, cwd=None):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "kitti_xmodal.cli.export", *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
    )


# ------------------------------------------------------------------------ overlap in the store
def test_store_overlap_equals_the_reference_on_the_raw_scans(store, root):
    from kitti_xmodal.labels import compute_frame

    q = open_store(store)["00"]
    assert check_store(store) == []
    reader = KittiOdometrySequence(root, "00")
    frames = [compute_frame(reader.load_scan(i), reader.load_image(i), reader.calib, CFG) for i in range(q.n_frames)]
    pairs, ov, yaw = q["pairs"][:], q["lidar_overlap"][:], q["lidar_yaw"][:]
    assert len(pairs) > 20 and np.isfinite(ov).all()
    T_L_C2 = reader.calib.T_L_C2
    rc = CFG.range
    for i, (a, b) in enumerate(pairs):
        T_W_L = [reader.poses[a] @ np.linalg.inv(T_L_C2), reader.poses[b] @ np.linalg.inv(T_L_C2)]
        T = np.linalg.inv(T_W_L[0]) @ T_W_L[1]
        m, v = oref.scan_overlap(
            frames[a].range,
            frames[b].range_xyz,
            frames[b].range,
            T,
            rc.fov_up_deg,
            rc.fov_down_deg,
            rc.min_range,
            rc.max_range,
            1.0,
        )
        assert ov[i] == np.float32(m / v)
        assert yaw[i] == pytest.approx(oref.relative_yaw(T), abs=1e-6)
    # The route is straight, out and back: yaw 0 between frames driving the same way, π between
    # the others; and the overlap falls with distance from t1.
    np.testing.assert_allclose(np.sin(yaw), 0, atol=1e-6)
    same_way = np.abs(yaw) < 1e-6
    assert same_way.any() and (~same_way).any() and np.allclose(np.abs(yaw[~same_way]), np.pi)
    d = q["pair_distance"][:]
    assert ov[d == 0].min() > ov[d > 6].max()


def test_overlap_is_off_by_default_and_stored_as_nan(root, tmp_path):
    cfg = PrepConfig(frames_per_block=4, pairs_per_block=16, corr_pairs_per_block=8)
    assert cfg.pair.lidar_overlap is False
    out = prepare(root, ["00"], tmp_path / "off.zarr", config=cfg, options=PrepOptions(progress=False, stop=3)).store
    q = open_store(out)["00"]
    assert np.isnan(q["lidar_overlap"][:]).all() and np.isnan(q["lidar_yaw"][:]).all()
    assert check_store(out) == []
    r = _cli("overlapnet", out, "--seq", "00", "--out", tmp_path / "on")
    assert r.returncode == 2 and "pair.lidar_overlap=true" in r.stderr and "Traceback" not in r.stderr


# ---------------------------------------------------------------------------------- OverlapNet
def _overlapnet_read(data_root: Path, npz: Path, height: int, width: int, bins: int = 360):
    """The reading steps of OverlapNet's training: the npz's ``overlaps`` / ``seq`` arrays, file
    names as %06d of the first two columns, depth/<name>.npy under <data_root>/<seq>/, and a
    target vector with the overlap at the yaw bin."""
    h = np.load(npz, allow_pickle=True)
    imgf1 = np.char.mod("%06d", h["overlaps"][:, 0]).tolist()
    imgf2 = np.char.mod("%06d", h["overlaps"][:, 1]).tolist()
    overlap, orientation = h["overlaps"][:, 2], h["overlaps"][:, 3]
    dir1, dir2 = h["seq"][:, 0].tolist(), h["seq"][:, 1].tolist()
    x1 = np.zeros((len(imgf1), height, width, 1))
    x2 = np.zeros((len(imgf1), height, width, 1))
    y = np.zeros((len(imgf1), bins))
    for i in range(len(imgf1)):
        x1[i, :, :, 0] = np.load(os.path.join(data_root, dir1[i], "depth", imgf1[i] + ".npy"))
        x2[i, :, :, 0] = np.load(os.path.join(data_root, dir2[i], "depth", imgf2[i] + ".npy"))
        y[i, int(orientation[i])] = overlap[i]
    return imgf1, imgf2, overlap, orientation, x1, x2, y


def test_overlapnet_export_reads_back_as_its_loader_reads_it(store, tmp_path):
    r = _cli("overlapnet", store, "--seq", "00", "--out", tmp_path / "data")
    assert r.returncode == 0, r.stderr
    q = open_store(store)["00"]
    H, W = q["range"].shape[1:]
    gt = tmp_path / "data" / "00" / "ground_truth"
    fid = q["frame_id"][:]
    pairs, ov, yaw = q["pairs"][:], q["lidar_overlap"][:], q["lidar_yaw"][:]
    by_pair = {(int(fid[a]), int(fid[b])): k for k, (a, b) in enumerate(pairs)}
    seen = 0
    for name in ("train_set", "validation_set", "ground_truth_overlap_yaw"):
        f1, f2, o, yb, x1, x2, y = _overlapnet_read(tmp_path / "data", gt / f"{name}.npz", H, W)
        for i in range(len(f1)):
            k = by_pair[(int(f1[i]), int(f2[i]))]
            assert o[i] == ov[k]
            assert yb[i] == oref.overlapnet_yaw_index(float(yaw[k]))
            t1 = int(pairs[k, 0])
            want = np.where(q["range"][t1] > 0, q["range"][t1], -1.0)
            np.testing.assert_array_equal(x1[i, :, :, 0], want)
            assert y[i].sum() == pytest.approx(o[i])
        seen += len(f1)
        if name == "ground_truth_overlap_yaw":
            assert len(f1) == len(pairs)
    assert seen == 2 * len(pairs)  # train + validation = every pair, once
    assert "inputShape" in r.stderr  # the store's 48-row images need OverlapNet's config to say so


def test_overlapnet_export_with_root_is_refused_twice_without_overwrite(store, root, tmp_path):
    """--root (OverlapNet's own ground truth, tests/test_export_overlapnet.py) writes one folder,
    kept unless --overwrite."""
    r = _cli("overlapnet", store, "--seq", "00", "--out", tmp_path / "d", "--root", root)
    assert r.returncode == 0, r.stderr
    q = open_store(store)["00"]
    assert q.n_frames == len(list((tmp_path / "d/00/depth").glob("*.npy")))
    again = _cli("overlapnet", store, "--seq", "00", "--out", tmp_path / "d", "--root", root)
    assert again.returncode == 2 and "--overwrite" in again.stderr
    assert (
        _cli("overlapnet", store, "--seq", "00", "--out", tmp_path / "d", "--root", root, "--overwrite").returncode == 0
    )


def test_overlapnet_yaw_bins_follow_its_formula():
    from kitti_xmodal.store.export import overlapnet_yaw_index

    yaws = np.array([0.0, 1e-3, -1e-3, math.pi / 2, -math.pi / 2, math.pi, -math.pi, 2.0, -3.0])
    assert overlapnet_yaw_index(yaws).tolist() == [oref.overlapnet_yaw_index(v) for v in yaws]


# -------------------------------------------------------------------------------------- xarray
def test_xarray_opens_a_sequence_as_a_labelled_dataset(store):
    xr = pytest.importorskip("xarray")
    ds = xr.open_zarr(store, group="kitti/00")  # as a user types it: zarr fill values are not masked
    g = zarr.open_group(store, mode="r")["kitti/00"]
    for spec in schema.ARRAYS:
        assert ds[spec.name].dims == spec.dims
        assert len(spec.dims) == g[spec.name].ndim
    assert ds["done_pair_blocks"].dims == ("pair_block",)
    assert ds.sizes["row"] == CFG.range.height and ds.sizes["col"] == CFG.range.width
    assert ds.sizes["frame"] == g["frame_id"].shape[0] and ds.sizes["pair"] == g["pairs"].shape[0]
    np.testing.assert_array_equal(ds["range"].isel(frame=3).values, g["range"][3])
    np.testing.assert_array_equal(ds["lidar_overlap"].values, g["lidar_overlap"][:])
    np.testing.assert_array_equal(ds["corr_image_uv"].isel(corr=0).values, g["corr_image_uv"][0])
    # Labelled selection: the visible columns of the pairs of image row 0, summed over columns.
    of_row0 = (ds["pairs"].isel(member=0) == 0).compute()
    first = ds["visible_columns"].isel(pair=of_row0.values).sum("col")
    np.testing.assert_array_equal(first.values, g["visible_columns"][:][g["pairs"][:, 0] == 0].sum(1))


def test_a_lost_overlap_chunk_is_found_and_repaired(store, root, tmp_path):
    import shutil

    from kitti_xmodal.prep import PrepOptions
    from kitti_xmodal.prep import prepare as _prepare

    out = tmp_path / "d.zarr"
    shutil.copytree(store, out)
    chunk = out / "kitti" / "00" / "lidar_overlap" / "c" / "1"
    assert chunk.is_file()
    raw = bytearray((out / "kitti" / "00" / "lidar_yaw" / "c" / "2").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (out / "kitti" / "00" / "lidar_yaw" / "c" / "2").write_bytes(bytes(raw))
    chunk.unlink()
    problems = check_store(out)
    assert any("lidar_overlap chunk 1" in p and "missing" in p for p in problems)
    assert any("lidar_yaw chunk 2" in p for p in problems)
    _prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True))
    assert check_store(out) == []
    a, b = open_store(store)["00"], open_store(out)["00"]
    for name in ("lidar_overlap", "lidar_yaw", "visible_columns"):
        np.testing.assert_array_equal(a[name][:], b[name][:])
