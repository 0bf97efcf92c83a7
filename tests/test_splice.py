"""Spliced training items: column strips of several frames, image and cloud cut along the same rays.

The cut geometry is checked against the spherical projection and against the correspondences
that preparation computed on the synthetic store; the splice itself against hand-built frames
whose every value says which frame it came from.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_dataset import _cfg, _ds, _plain_views

from kitti_xmodal.data import XModalDataset, range_column_of_image_column, splice_frames
from kitti_xmodal.errors import StoreError
from kitti_xmodal.geometry.spherical import spherical_project
from kitti_xmodal.synth.sensors import kitti_rig, t_c2_c0


def _kitti_T_L_C2() -> np.ndarray:
    P, Tr = kitti_rig()
    return np.linalg.inv(Tr) @ np.linalg.inv(t_c2_c0(P[2]))  # camera 2 -> camera 0 -> LiDAR


def test_range_column_of_image_column_follows_the_spherical_projection():
    # A point 10 km along the ray of image column u projects (by the store's own projection) to
    # the range column the function names: at that distance the camera's offset is invisible.
    K = np.array([[347.55, 0.0, 293.31], [0.0, 347.83, 27.43], [0.0, 0.0, 1.0]])
    T = _kitti_T_L_C2()
    u = np.array([0.0, 75.5, 150.0, 299.5, 450.0, 599.0])
    ray = np.stack([(u - K[0, 2]) / K[0, 0], np.zeros_like(u), np.ones_like(u)], 1)
    xyz_cam = 1e4 * ray / np.linalg.norm(ray, axis=1, keepdims=True)
    xyz_lidar = xyz_cam @ T[:3, :3].T + T[:3, 3]
    _, cols, _ = spherical_project(xyz_lidar, 48, 900, 2.0, -24.9)
    got = range_column_of_image_column(u, K, T, 900)
    np.testing.assert_array_equal(np.floor(got).astype(int), cols)
    assert np.all(np.diff(got) > 0)  # left to right in the image is left to right in the range image
    # The principal point looks straight ahead (column W/2 up to the rig's 0.03° of yaw).
    assert abs(range_column_of_image_column(K[0, 2], K, T, 900) - 450.0) < 0.1


def test_cut_columns_agree_with_the_prepared_correspondences(prep_store):
    # Preparation's kernels put every self-pair correspondence (u, v) <-> (row, col) on one LiDAR
    # point. The ray of column u, drawn from the LiDAR's centre instead of the camera's, misses
    # that point's column by the parallax of the camera's offset t: at most W |t| / (2 pi r)
    # columns for a point at range r, plus the column's own width.
    from kitti_xmodal.store import open_store

    st = open_store(prep_store)["00"]
    pairs = np.asarray(st["pairs"])
    pair_corr = np.asarray(st["pair_corr"])
    W = st.config.range.width
    t = np.linalg.norm(st.T_L_C2[:2, 3])
    off, bound = [], []
    for f in range(0, st.n_frames, 7):
        p = int(np.flatnonzero((pairs[:, 0] == f) & (pairs[:, 1] == f))[0])
        q = int(pair_corr[p])
        n = int(st["corr_count"][q])
        uv, rc = np.asarray(st["corr_image_uv"][q, :n]), np.asarray(st["corr_range_rc"][q, :n])
        col = range_column_of_image_column(uv[:, 0], st.K_net, st.T_L_C2, W)
        off.append(np.abs(col - (rc[:, 1] + 0.5)))
        bound.append(W * t / (2 * np.pi * np.asarray(st["range"][f])[rc[:, 0], rc[:, 1]]) + 1.0)
    off, bound = np.concatenate(off), np.concatenate(bound)
    assert len(off) > 1000 and t > 0.2
    assert np.all(off <= bound)
    assert np.quantile(off, 0.5) < 1.5  # most points: the column itself or its neighbour


def _frames(k, h=4, w=16, H=3, W=80, seed=0):
    """k frames whose image, range and visible counts hold i + 1 (frame i), with random correspondences."""
    rng = np.random.default_rng(seed)
    images = [np.full((h, w, 3), i + 1, np.uint8) for i in range(k)]
    ranges = [np.full((H, W), 10.0 * (i + 1), np.float32) for i in range(k)]
    vis = [np.full(W, i + 1, np.int64) for i in range(k)]
    uv = [
        np.stack([rng.uniform(-0.5, w - 0.51, 50), rng.uniform(0, h - 1, 50)], 1).astype(np.float32) for _ in range(k)
    ]
    rc = [np.stack([rng.integers(0, H, 50), rng.integers(0, W, 50)], 1) for _ in range(k)]
    cam = [100 * (i + 1) for i in range(k)]
    return images, ranges, vis, uv, rc, cam


def test_splice_frames_takes_each_strip_and_sector_from_its_frame():
    images, ranges, vis, uv, rc, cam = _frames(3)
    cut_u, cut_col = [4, 9], [30, 50]
    img, rng, v, uv_o, rc_o, cp = splice_frames(images, ranges, vis, uv, rc, cam, cut_u, cut_col)
    want_strip = np.repeat([1, 2, 3], [4, 5, 7])
    want_sector = np.repeat([1, 2, 3], [30, 20, 30])
    np.testing.assert_array_equal(img[0, :, 0], want_strip)
    assert np.all(img == img[:1, :, :1])  # every row and channel alike
    np.testing.assert_array_equal(rng[1], 10.0 * want_sector)
    np.testing.assert_array_equal(v, want_sector)
    # correspondences: kept one by one where pixel and column both lie in their own frame's piece
    want = []
    for i in range(3):
        for (a, b), (r, c) in zip(uv[i].tolist(), rc[i].tolist()):
            if want_strip[int(np.floor(a + 0.5))] == i + 1 and want_sector[c] == i + 1:
                want.append((a, b, r, c))
    got = [tuple(x) for x in np.concatenate([uv_o, rc_o], 1).tolist()]
    assert got == [tuple(float(x) for x in w) for w in want]
    # |P'| per strip: visible count x camera points / the frame's whole visible count
    assert cp == round(30 * 1 * 100 / 80 + 20 * 2 * 200 / 160 + 30 * 3 * 300 / 240)


def test_splice_of_a_frame_with_itself_gives_the_frame_back():
    images, ranges, vis, uv, rc, cam = _frames(1, seed=3)
    vis = [np.random.default_rng(1).integers(0, 9, 80)]
    two = [x * 2 for x in (images, ranges, vis, uv, rc, cam)]
    img, rng, v, uv_o, rc_o, cp = splice_frames(*two, [7], [41])
    np.testing.assert_array_equal(img, images[0])
    np.testing.assert_array_equal(rng, ranges[0])
    np.testing.assert_array_equal(v, vis[0])
    # each correspondence survives exactly once unless its pixel and column fall on different sides
    strip = np.floor(uv[0][:, 0] + 0.5) >= 7
    keep = strip == (rc[0][:, 1] >= 41)
    assert len(uv_o) == keep.sum()
    assert cp == cam[0]


def test_splice_frames_rejects_bad_cuts():
    images, ranges, vis, uv, rc, cam = _frames(2)
    with pytest.raises(ValueError, match="image cuts must increase"):
        splice_frames(images, ranges, vis, uv, rc, cam, [16], [40])
    with pytest.raises(ValueError, match="range cuts must increase"):
        splice_frames(images, ranges, vis, uv, rc, cam, [8], [0])
    with pytest.raises(ValueError, match="2 frames need 1 cuts"):
        splice_frames(images, ranges, vis, uv, rc, cam, [4, 8], [20, 40])
    with pytest.raises(ValueError, match="same number"):
        splice_frames(images, ranges[:1], vis, uv, rc, cam, [8], [40])


def test_dataset_splice_on_prepared_store(prep_store):
    from kitti_xmodal.store import open_store

    st = open_store(prep_store)["00"]
    images, ranges = np.asarray(st["image"]), np.asarray(st["range"])
    pairs, vis_all = np.asarray(st["pairs"]), np.asarray(st["visible_columns"])
    cam = np.asarray(st["camera_points"])
    pos = np.asarray(st["pose"])[:, :3, 3]
    W = ranges.shape[-1]
    ds = XModalDataset(prep_store, _cfg(n_s=64, splice=1.0))
    plain = XModalDataset(prep_store, _cfg(n_s=64))
    spliced = 0
    for index in range(0, len(ds), 5):
        chosen = ds.splice_plan(index)
        if chosen is None:
            continue
        spliced += 1
        (frames, cut_u) = chosen
        (_, a), (_, b) = frames
        it = ds[index]
        assert int(it["t1"]) == int(it["t2"]) == a and np.linalg.norm(pos[a] - pos[b]) > ds.config.far_distance
        np.testing.assert_array_equal(it["xyz_t2"].numpy(), it["xyz_t1"].numpy())
        u = int(cut_u[0])
        c = int(np.floor(range_column_of_image_column(u - 0.5, st.K_net, st.T_L_C2, W) + 0.5))
        img = np.rint(it["image"].numpy().transpose(1, 2, 0) * 255).astype(np.uint8)
        np.testing.assert_array_equal(img[:, :u], images[a][:, :u])
        np.testing.assert_array_equal(img[:, u:], images[b][:, u:])
        r = it["range_pos"][0].numpy()
        np.testing.assert_array_equal(r[:, :c], ranges[a][:, :c])
        np.testing.assert_array_equal(r[:, c:], ranges[b][:, c:])
        # view similarities: the plain per-view sums of the spliced self-pair counts
        pa = int(np.flatnonzero((pairs[:, 0] == a) & (pairs[:, 1] == a))[0])
        pb = int(np.flatnonzero((pairs[:, 0] == b) & (pairs[:, 1] == b))[0])
        vis = np.r_[vis_all[pa][:c], vis_all[pb][c:]]
        cp = round(
            vis_all[pa][:c].sum() * cam[a] / vis_all[pa].sum() + vis_all[pb][c:].sum() * cam[b] / vis_all[pb].sum()
        )
        np.testing.assert_allclose(
            it["view_sim"].numpy(), _plain_views(vis, cp, ds.view_width, ds.view_stride), rtol=1e-6
        )
        # every sampled correspondence lands on a return of the spliced cloud, on its own side of both cuts
        v = it["corr_valid"].numpy()
        assert v.sum() > 0
        px = np.floor(it["corr_image_uv"].numpy()[v, 0] + 0.5)
        col = it["corr_range_rc"].numpy()[v, 1]
        rows = it["corr_range_rc"].numpy()[v, 0]
        assert np.all((px < u) == (col < c)) and np.all(r[rows, col] > 0)
        # the far cloud is the first frame's, as without splicing
        assert (
            int(it["t3"]) == int(plain[index]["t3"])
            and np.linalg.norm(pos[int(it["t3"])] - pos[a]) > ds.config.far_distance
        )
    assert spliced >= 3
    # the same item twice is the same splice
    np.testing.assert_array_equal(
        ds[0]["image"].numpy(), XModalDataset(prep_store, _cfg(n_s=64, splice=1.0))[0]["image"].numpy()
    )


def test_dataset_items_that_are_not_spliced_stay_as_they_were(prep_store):
    plain, half = XModalDataset(prep_store, _cfg(n_s=64)), XModalDataset(prep_store, _cfg(n_s=64, splice=0.5))
    kept = 0
    for index in range(len(plain)):
        if half.splice_plan(index) is not None:
            continue
        kept += 1
        a, b = plain[index], half[index]
        for k in (
            "image",
            "range_pos",
            "range_neg",
            "view_sim",
            "corr_image_uv",
            "corr_range_rc",
            "corr_valid",
            "t2",
            "t3",
        ):
            np.testing.assert_array_equal(a[k].numpy(), b[k].numpy(), err_msg=k)
    assert 0 < kept < len(plain)


def test_dataset_splice_settings_are_checked(tiny_store_path):
    with pytest.raises(ValueError, match=r"splice=1.5 must be a number in \[0, 1\]"):
        _ds(tiny_store_path, splice=1.5)
    with pytest.raises(ValueError, match="splice_pieces=1 must be an integer >= 2"):
        _ds(tiny_store_path, splice=0.5, splice_pieces=1)
    # the hand-made store records no camera: splicing cannot place its cuts, and says so
    with pytest.raises(StoreError, match="no K_net / T_L_C2"):
        _ds(tiny_store_path, splice=0.5)


@pytest.fixture(scope="module")
def tiny_store_path(tmp_path_factory):
    from test_dataset import make_tiny_store

    path = tmp_path_factory.mktemp("tiny_splice") / "tiny.zarr"
    make_tiny_store(path)
    return path
