"""FrameDataset and PairDataset (kitti_xmodal.data.adapters): the camera's columns, the sparse depth
image, the items against the stored arrays, and data_spec.md's examples run as written."""

from __future__ import annotations

import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from kitti_xmodal.data import FrameDataset, PairDataset, camera_columns
from kitti_xmodal.data.adapters import OPTIONAL_PAIR_ARRAYS
from kitti_xmodal.errors import StoreError
from kitti_xmodal.geometry.camera_view import range_pixel_directions, sparse_depth_image
from kitti_xmodal.store import open_store

sys.path.insert(0, str(Path(__file__).parent))
from test_dataset import make_tiny_store  # noqa: E402
from test_train import SMALL  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# KITTI 00's camera 2 (calib.txt: fx 718.856, cx 607.1928, 1241 px wide) in the 600-wide network
# image (full width kept: s_x = 600/1241, cx' = (cx + ½)·s_x − ½), and the LiDAR -> camera axes
# (x_L = z_C, y_L = −x_C, z_L = −y_C) with KITTI's offset of camera 2 from the LiDAR.
_SX = 600 / 1241
K_KITTI = np.array([[718.856 * _SX, 0.0, (607.1928 + 0.5) * _SX - 0.5], [0.0, 718.856 * 120 / 248, 60.0], [0, 0, 1]])
T_L_C2_KITTI = np.array([[0.0, 0.0, 1.0, 0.27], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, -0.08], [0, 0, 0, 1]])


def calib_attrs(K=K_KITTI, T=T_L_C2_KITTI) -> dict:
    return {"K_net": np.asarray(K).tolist(), "T_L_C2": np.asarray(T).tolist()}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = tmp_path_factory.mktemp("adapters") / "s.zarr"
    truth = make_tiny_store(path, n=24, cfg=SMALL, seed=5, attrs=calib_attrs())
    return path, truth


# ------------------------------------------------------------------ the camera's columns
def test_camera_columns_closed_form_on_kitti_camera_2():
    """Edge rays u = −½ and w − ½ look atan((cx + ½)/fx) left and atan((w − ½ − cx)/fx) right of
    +x; column = W/2 ∓ W·angle/(2π), floored / ceiled: 349..553 (inclusive) of 900."""
    fx, cx = K_KITTI[0, 0], K_KITTI[0, 2]
    left = 450 - 900 * math.atan((cx + 0.5) / fx) / (2 * math.pi)
    right = 450 + 900 * math.atan((600 - 0.5 - cx) / fx) / (2 * math.pi)
    c0, c1 = camera_columns(K_KITTI, T_L_C2_KITTI, 600, 900)
    assert (c0, c1) == (math.floor(left), math.ceil(right)) == (349, 554)
    # The raw image gives the same span: the crop keeps the full width and K_net follows it.
    K_raw = np.array([[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]])
    assert camera_columns(K_raw, T_L_C2_KITTI, 1241, 900) == (349, 554)
    # A camera turned 90° to the right (looking along −y) sees the columns around 3W/4.
    R = np.eye(4)
    R[:3, :3] = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]  # LiDAR frame rotated −90° about z
    c0, c1 = camera_columns(K_KITTI, R @ T_L_C2_KITTI, 600, 900)
    assert (c0, c1) == (349 + 225, 554 + 225)


def test_camera_columns_on_the_real_kitti_calibration(kitti_odometry):
    from kitti_xmodal.readers.calib import load_odometry_calib

    c = load_odometry_calib(kitti_odometry / "sequences" / "00" / "calib.txt")
    assert camera_columns(c.K, c.T_L_C2, 1241, 900) == (349, 554)


def test_camera_columns_that_wrap_past_the_last_column():
    R = np.eye(4)
    R[:3, :3] = [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]  # looking backward: the span straddles column 0
    c0, c1 = camera_columns(K_KITTI, R @ T_L_C2_KITTI, 600, 900)
    assert c1 > 900 > c0 and c1 - c0 == 554 - 349


# ------------------------------------------------------------------ the sparse depth image
def _depth_reference(rng, K, T_C_L, h, w, fov_up, fov_down):
    """Point by point: pixel centre direction, into the camera, project, round, keep the nearest."""
    H, W = rng.shape
    out = np.zeros((h, w))
    for r in range(H):
        for c in range(W):
            if rng[r, c] <= 0:
                continue
            yaw = (2 * (c + 0.5) / W - 1) * math.pi
            pitch = math.radians(fov_down + (1 - (r + 0.5) / H) * (fov_up - fov_down))
            p = rng[r, c] * np.array(
                [math.cos(pitch) * math.cos(yaw), -math.cos(pitch) * math.sin(yaw), math.sin(pitch)]
            )
            q = T_C_L[:3, :3] @ p + T_C_L[:3, 3]
            if q[2] <= 0:
                continue
            u, v = K[0, 0] * q[0] / q[2] + K[0, 2], K[1, 1] * q[1] / q[2] + K[1, 2]
            if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
                continue
            i, j = math.floor(v + 0.5), math.floor(u + 0.5)
            if out[i, j] == 0 or q[2] < out[i, j]:
                out[i, j] = q[2]
    return out


def test_range_pixel_directions_invert_the_projection():
    from kitti_xmodal.geometry import spherical

    d = range_pixel_directions(48, 900, 3.0, -25.0)
    rows, cols, _ = spherical.spherical_project(d.reshape(-1, 3) * 10.0, 48, 900, 3.0, -25.0)
    np.testing.assert_array_equal(rows.reshape(48, 900), np.repeat(np.arange(48)[:, None], 900, 1))
    np.testing.assert_array_equal(cols.reshape(48, 900), np.repeat(np.arange(900)[None], 48, 0))


def test_sparse_depth_image_matches_a_point_by_point_reference():
    rng = np.random.default_rng(0).uniform(2, 40, (16, 90)).astype(np.float32)
    rng[np.random.default_rng(1).random(rng.shape) < 0.3] = 0
    K = np.array([[30.0, 0, 29.5], [0, 30.0, 6.0], [0, 0, 1]])
    T_C_L = np.linalg.inv(T_L_C2_KITTI)
    got = sparse_depth_image(rng, range_pixel_directions(16, 90, 3.0, -25.0), T_C_L, K, 12, 60)
    want = _depth_reference(rng, K, T_C_L, 12, 60, 3.0, -25.0)
    assert (want > 0).sum() > 50  # the test sees many returns
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_sparse_depth_image_nearest_return_wins():
    """Two returns on the same camera ray, 10 m and 20 m away: the pixel holds the nearer depth."""
    rng = np.zeros((16, 90), np.float32)
    rng[10, 45] = 20.0
    rng[10, 44] = 10.0
    K = np.array([[1.0, 0, 0.0], [0, 1.0, 0.0], [0, 0, 1]])  # one pixel for every forward ray
    d = sparse_depth_image(rng, range_pixel_directions(16, 90, 3.0, -25.0), np.linalg.inv(T_L_C2_KITTI), K, 1, 1)
    dirs = range_pixel_directions(16, 90, 3.0, -25.0)
    z10 = (np.linalg.inv(T_L_C2_KITTI)[:3, :3] @ (10.0 * dirs[10, 44]) + np.linalg.inv(T_L_C2_KITTI)[:3, 3])[2]
    assert d.shape == (1, 1) and d[0, 0] == pytest.approx(z10, rel=1e-6)


# ------------------------------------------------------------------ the datasets
def test_frame_dataset_items(small):
    path, truth = small
    ds = FrameDataset(path, "00", crop_to_camera=True, depth_image=True)
    assert len(ds) == 24 and ds.camera_columns == (349, 554)
    it = ds[3]
    np.testing.assert_array_equal(it["image"].numpy(), truth["images"][3].transpose(2, 0, 1) / np.float32(255.0))
    np.testing.assert_array_equal(it["range"][0].numpy(), truth["range"][3])
    np.testing.assert_array_equal(it["range_crop"][0].numpy(), truth["range"][3][:, 349:554])
    np.testing.assert_array_equal(it["pose"].numpy(), truth["pose"][3])
    assert int(it["frame_id"]) == 3 and int(it["row"]) == 3
    want = sparse_depth_image(
        truth["range"][3], range_pixel_directions(48, 900, 3.0, -25.0), np.linalg.inv(T_L_C2_KITTI), K_KITTI, 120, 600
    )
    np.testing.assert_array_equal(it["depth"][0].numpy(), want)
    assert (want > 0).sum() > 1000
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["range_crop"].shape == (4, 1, 48, 205) and batch["depth"].shape == (4, 1, 120, 600)


def test_frame_dataset_leaves_out_skipped_frames(tmp_path):
    path = tmp_path / "s.zarr"
    make_tiny_store(path, n=24, cfg=SMALL, seed=5, bad_frames=(2, 7), attrs=calib_attrs())
    ds = FrameDataset(path, "00")
    assert len(ds) == 22 and 2 not in ds.rows and 7 not in ds.rows


def test_pair_dataset_items_and_other_view_settings(small):
    path, truth = small
    ds = PairDataset(path, "00", view_width=200, view_stride=30, crop_to_camera=True)
    q = open_store(path)["00"]
    assert len(ds) == q.n_pairs
    i = int(np.flatnonzero(truth["dist"] == 2)[0])  # a pair with correspondences
    it = ds[i]
    t1, t2 = truth["pairs"][i]
    assert (int(it["row0"]), int(it["row1"])) == (t1, t2)
    np.testing.assert_array_equal(it["range1"][0].numpy(), truth["range"][t2])
    np.testing.assert_array_equal(it["image0"].numpy(), truth["images"][t1].transpose(2, 0, 1) / np.float32(255.0))
    np.testing.assert_array_equal(it["range1_crop"][0].numpy(), truth["range"][t2][:, 349:554])
    assert float(it["distance"]) == 2.0
    np.testing.assert_allclose(it["view_similarity"].numpy(), q.views([i], 200, 30)[0], rtol=1e-6)
    # Eq. 9 by hand for view 3 (columns 90..289).
    assert float(it["view_similarity"][3]) == pytest.approx(truth["vis"][i, 90:290].sum() / truth["cam"][t1], rel=1e-6)
    qi = list(truth["corr_pair"]).index(i)
    n = int(truth["counts"][qi])
    assert int(it["corr_count"]) == n and int(it["corr_valid"].sum()) == n
    np.testing.assert_array_equal(it["corr_uv0"][:n].numpy(), truth["uv"][qi, :n])
    np.testing.assert_array_equal(it["corr_rc1"][:n].numpy(), truth["rc"][qi, :n])
    assert (it["corr_rc1"][n:] == -1).all()
    far = ds[int(np.flatnonzero(truth["dist"] == 10)[0])]
    assert int(far["corr_count"]) == 0 and not far["corr_valid"].any()
    group = q.group
    for name in OPTIONAL_PAIR_ARRAYS:  # present exactly where the store holds the array (NaN = not computed)
        if name in group:
            np.testing.assert_array_equal(it[name].numpy(), np.float32(group[name][i]))
        else:
            assert name not in it
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=3)))
    assert batch["view_similarity"].shape == (3, 30) and batch["corr_uv0"].shape == (3, 96, 2)


def test_pair_dataset_max_distance_and_errors(small):
    path, truth = small
    ds = PairDataset(path, "00", max_distance=3.0)
    assert len(ds) == int((truth["dist"] <= 3).sum())
    with pytest.raises(ValueError, match="does not divide"):
        PairDataset(path, "00", view_stride=7)
    with pytest.raises(ValueError, match="max_distance"):
        PairDataset(path, "00", max_distance=-1)
    with pytest.raises(StoreError, match="no sequence"):
        FrameDataset(path, "05")


def test_pair_dataset_reads_lidar_overlap_and_yaw_where_the_store_has_them(small, tmp_path):
    """A store with the optional pair arrays (values written here by hand with zarr) gives them per item."""
    import shutil

    import zarr

    path, truth = small
    copy = tmp_path / "with_overlap.zarr"
    shutil.copytree(path, copy)
    g = zarr.open_group(copy / "kitti" / "00", mode="a")
    P = len(truth["pairs"])
    overlap = np.linspace(0, 1, P, dtype=np.float32)
    for name, values in (("lidar_overlap", overlap), ("lidar_yaw", -overlap)):
        if name not in g:  # a store written before these arrays existed: add them
            g.create_array(name, shape=(P,), dtype="float32")
        g[name][:] = values
    from kitti_xmodal.store import writer

    writer.finalise(copy, {"00": {}})  # records the chunks written by hand, then consolidates
    it = PairDataset(copy, "00")[5]
    assert float(it["lidar_overlap"]) == pytest.approx(overlap[5]) and float(it["lidar_yaw"]) == pytest.approx(
        -overlap[5]
    )


def test_datasets_pickle_without_a_store_handle(small):
    import pickle

    path, _ = small
    ds = PairDataset(path, "00")
    ds[0]
    again = pickle.loads(pickle.dumps(ds))
    assert again._sq is None
    np.testing.assert_array_equal(again[0]["range1"].numpy(), ds[0]["range1"].numpy())


def _double_range(item):  # module level: a transform must pickle into DataLoader workers
    return {"twice": item["range"] * 2, "row": item["row"]}


def test_transform_hook_makes_the_item(small):
    path, truth = small
    ds = FrameDataset(path, "00", transform=_double_range)
    it = ds[4]
    assert set(it) == {"twice", "row"}
    np.testing.assert_array_equal(it["twice"][0].numpy(), truth["range"][4] * 2)
    pairs = PairDataset(path, "00", transform=lambda item: (item["row0"], item["row1"]))
    assert tuple(int(v) for v in pairs[7]) == tuple(truth["pairs"][7])
    with pytest.raises(TypeError, match="transform must be callable"):
        FrameDataset(path, "00", transform="flip")


def test_positive_negative_split_by_distance_and_by_view_similarity(small):
    path, truth = small
    ds = PairDataset(path, "00", view_width=200, view_stride=30, max_distance=15.0)
    dist = truth["dist"][ds.rows]
    pos, neg = ds.positive_negative("distance")
    np.testing.assert_array_equal(pos, np.flatnonzero(dist <= 3.0))
    np.testing.assert_array_equal(neg, np.flatnonzero(dist >= 10.0))
    # The best view's S by hand (Eq. 9, views of 200 columns every 30, wrapping) for L, Δ other than the store's.
    vis = truth["vis"][ds.rows].astype(np.int64)
    cam = truth["cam"][truth["pairs"][ds.rows, 0]]
    cols = (np.arange(30)[:, None] * 30 + np.arange(200)[None]) % 900
    best = (vis[:, cols].sum(-1) / cam[:, None]).max(1)
    np.testing.assert_allclose(ds.best_view_similarity(), best, rtol=1e-6)
    lo, hi = np.quantile(best, [0.3, 0.7])
    pos, neg = ds.positive_negative("view_similarity", positive=hi, negative=lo)
    np.testing.assert_array_equal(pos, np.flatnonzero(best >= hi))
    np.testing.assert_array_equal(neg, np.flatnonzero(best <= lo))
    with pytest.raises(ValueError, match="overlap"):
        ds.positive_negative("distance", positive=12.0, negative=5.0)
    with pytest.raises(ValueError, match="choose one of"):
        ds.positive_negative("colour")
    with pytest.raises(StoreError, match="pair.lidar_overlap=true"):  # the tiny store's overlap is NaN
        ds.positive_negative("lidar_overlap")


def test_positive_negative_sampler_draws_its_share_reproducibly(small):
    from kitti_xmodal.data import PositiveNegativeSampler

    path, truth = small
    ds = PairDataset(path, "00")
    sampler = ds.sampler(by="distance", positive_fraction=0.25, num_samples=200, seed=3)
    pos, neg = ds.positive_negative("distance")
    order = np.array(list(sampler))
    assert len(order) == len(sampler) == 200
    assert np.isin(order, pos).sum() == 50 and np.isin(order, neg).sum() == 150
    assert len(np.unique(order[np.isin(order, neg)])) == 150  # without replacement while the pool lasts
    assert np.array_equal(order, list(sampler))  # the same epoch, the same draw
    sampler.set_epoch(1)
    assert not np.array_equal(order, list(sampler))
    small_pool = PositiveNegativeSampler([7, 8], [1, 2, 3], num_samples=10, positive_fraction=0.5)
    drawn = np.array(list(small_pool))
    assert sorted(drawn[np.isin(drawn, [7, 8])].tolist()) == [7, 7, 7, 8, 8] or sorted(
        drawn[np.isin(drawn, [7, 8])].tolist()
    ) == [7, 7, 8, 8, 8]  # the pool twice over, then one more without replacement
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=8, sampler=sampler)))
    assert batch["distance"].shape == (8,)
    with pytest.raises(ValueError, match="no positives"):
        PositiveNegativeSampler([], [1, 2], positive_fraction=0.5)


# ------------------------------------------------------------------ data_spec.md's examples
def _examples(section: str) -> list[str]:
    text = (REPO / "data_spec.md").read_text()
    body = text.split(section, 1)[1].split("\n## ", 1)[0]
    return re.findall(r"<!-- example -->\s*```python\n(.*?)```", body, re.S)


def test_data_spec_examples_for_other_methods_run(small):
    path, truth = small
    codes = _examples("## 9. Datasets for other methods")
    assert len(codes) == 2, "data_spec.md §9 lost an example"
    ns: dict = {}
    exec(compile(codes[0].replace('"kitti.zarr"', repr(str(path))), "data_spec §9 frame example", "exec"), ns)
    assert ns["crop"].shape == (4, 1, 48, 205) and ns["depth"].shape == (4, 1, 120, 600)
    assert (ns["c0"], ns["c1"]) == (349, 554)
    ns = {}
    exec(compile(codes[1].replace('"kitti.zarr"', repr(str(path))), "data_spec §9 pair example", "exec"), ns)
    assert ns["S"].shape == (8, 30) and ns["uv"].shape == (8, 96, 2)
    assert bool(ns["ok"].any())  # pairs within 3 m have correspondences


def test_depth_image_agrees_with_the_stored_correspondences(prep_store):
    """On the synthetic town (real geometry): a self pair's correspondences map range pixel (row, col)
    to the image pixel its return projects to (data_spec.md §3.5, from the exact point). The return
    placed at its range pixel's centre lands within half a range pixel's angle of it (0.2° x 0.29°,
    about 1.2 x 1.8 network px), and the depth image holds a return within a pixel or two."""
    ds = FrameDataset(prep_store, "00", depth_image=True)
    q = open_store(prep_store)["00"]
    pairs = q.pairs[:]
    row = int(np.flatnonzero((pairs[:, 0] == 10) & (pairs[:, 1] == 10))[0])
    p = q.pair(row)
    rc, uv = p["corr_range_rc"].astype(int), p["corr_image_uv"]
    assert len(rc) > 200
    rng = np.asarray(q.range[10])
    pts = ds._dirs[rc[:, 0], rc[:, 1]] * rng[rc[:, 0], rc[:, 1], None]
    cam = pts @ ds._T_C_L[:3, :3].T + ds._T_C_L[:3, 3]
    u = ds.K_net[0, 0] * cam[:, 0] / cam[:, 2] + ds.K_net[0, 2]
    v = ds.K_net[1, 1] * cam[:, 1] / cam[:, 2] + ds.K_net[1, 2]
    # The angle δ a return is moved by, seen from the LiDAR, is δ·r_L/|p_C| seen from the camera, and a
    # pinhole magnifies it by 1 + tan² off the optical axis: du <= f_x δ (1 + x²) r_L/|p_C|, x = (u − c_x)/f_x.
    # (Measured: the largest errors reach 0.98 of these bounds horizontally.)
    x, y = (uv[:, 0] - ds.K_net[0, 2]) / ds.K_net[0, 0], (uv[:, 1] - ds.K_net[1, 2]) / ds.K_net[1, 1]
    half_h, half_v = np.pi / 900, np.radians(28.0 / 48) / 2
    parallax = np.linalg.norm(pts, axis=1) / np.linalg.norm(cam, axis=1)
    bound_u = ds.K_net[0, 0] * parallax * (half_h * (1 + x * x) + half_v * np.abs(x * y))
    # y = tan(elevation) / cos(azimuth): off the central column an elevation step grows by sqrt(1 + x²).
    bound_v = ds.K_net[1, 1] * parallax * (half_v * (1 + y * y) * np.sqrt(1 + x * x) + half_h * np.abs(x * y))
    ru, rv = np.abs(u - uv[:, 0]) / bound_u, np.abs(v - uv[:, 1]) / bound_v
    assert ru.max() <= 1.02 and rv.max() <= 1.02, (ru.max(), rv.max())
    assert ru.max() > 0.3 and rv.max() > 0.3  # the bound is tight: some returns sit near a pixel's corner
    depth = ds[int(np.flatnonzero(ds.rows == 10)[0])]["depth"][0].numpy()
    i, j = np.floor(uv[:, 1] + 0.5).astype(int), np.floor(uv[:, 0] + 0.5).astype(int)
    near = np.array([depth[max(a - 2, 0) : a + 3, max(b - 2, 0) : b + 3].max() for a, b in zip(i, j)])
    assert (near > 0).mean() > 0.99
