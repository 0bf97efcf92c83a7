"""The training Dataset, its sampler and the label functions behind it.

Most tests run on a tiny hand-made store (frames on a line 1 m apart, random labels) written
with the store's own writer, so that every expected value is known independently of the label
kernels; one test runs on the real synthetic store (`prep_store`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from kitti_xmodal.config import ImageConfig, PairConfig, PrepConfig, RangeConfig, ViewConfig
from kitti_xmodal.data import (
    EpochSampler,
    XModalDataset,
    draw_correspondence_anchors,
    positive_pairs,
    view_similarity_from_columns,
)
from kitti_xmodal.errors import StoreError
from kitti_xmodal.train.config import TrainConfig

TINY = PrepConfig(
    range=RangeConfig(height=8, width=60),
    image=ImageConfig(height=12, width=60),
    view=ViewConfig(width=20, stride=5),
    pair=PairConfig(corr_cap=40),
    frames_per_block=8,
    pairs_per_block=64,
    corr_pairs_per_block=16,
)


def make_tiny_store(
    path: Path,
    n: int = 40,
    cfg: PrepConfig = TINY,
    with_corr: bool = True,
    seed: int = 0,
    bad_frames: tuple[int, ...] = (),
    attrs: dict | None = None,
) -> dict:
    """Frames 1 m apart along x; pairs within 20 m; correspondences (random) within 3 m.

    ``attrs``: further sequence attributes (a calibration: ``K_net``, ``T_L_C2``).
    Returns the ground truth the tests compare against.
    """
    from kitti_xmodal.store import writer

    rng = np.random.default_rng(seed)
    H, W = cfg.range.height, cfg.range.width
    h, w = cfg.image.height, cfg.image.width
    pose = np.tile(np.eye(4), (n, 1, 1))
    pose[:, 0, 3] = np.arange(n, dtype=float)
    root, _ = writer.open_for_writing(path, {"test": "tiny"}, overwrite=True)
    g = writer.init_sequence(root, "00", {"config": cfg.to_dict(), **(attrs or {})}, cfg, np.arange(n), pose)
    rng_img = rng.uniform(1, 50, (n, H, W)).astype(np.float32)
    images = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    cam = rng.integers(50, 400, n).astype(np.int32)
    ok = np.ones(n, bool)
    ok[list(bad_frames)] = False
    fpb = cfg.frames_per_block
    for b in range(-(-n // fpb)):
        s = slice(b * fpb, min(n, (b + 1) * fpb))
        writer.write_frame_block(
            g, cfg, b, {"range": rng_img[s], "image": images[s], "frame_ok": ok[s], "camera_points": cam[s]}
        )
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    d = np.abs(i - j).astype(float)
    sel = d <= 20
    pairs = np.stack([i[sel], j[sel]], 1).astype(np.int32)
    dist = d[sel].astype(np.float32)
    corr_pair = np.flatnonzero(dist <= 3.0) if with_corr else np.zeros(0, np.int64)
    writer.init_pairs(g, cfg, pairs, dist, corr_pair)
    P, Q, cap = len(pairs), len(corr_pair), cfg.pair.corr_cap
    vis = rng.integers(0, 6, (P, W)).astype(np.uint16)
    counts = rng.integers(3, cap + 1, Q).astype(np.int32)
    uv = np.full((Q, cap, 2), -1, np.float32)
    rc = np.full((Q, cap, 2), -1, np.int16)
    for q in range(Q):
        k = counts[q]
        flat = rng.choice(H * W, k, replace=False)  # one correspondence per range pixel
        rc[q, :k] = np.stack([flat // W, flat % W], 1)
        uv[q, :k] = rng.uniform([0, 0], [w - 1, h - 1], (k, 2))
    ppb, cpb = cfg.pairs_per_block, cfg.corr_pairs_per_block
    for b in range(-(-P // ppb)):
        s, e = b * ppb, min(P, (b + 1) * ppb)
        owned = {}
        for c in range(-(-Q // cpb)):
            cs, ce = c * cpb, min(Q, (c + 1) * cpb)
            if s <= corr_pair[cs] < e:  # a correspondence chunk belongs to the block of its first pair
                owned[cs] = (counts[cs:ce], uv[cs:ce], rc[cs:ce])
        writer.write_pair_block(g, cfg, b, vis[s:e], np.zeros((e - s, W // cfg.view.stride), np.float32), owned)
    writer.finalise(path, {"00": {}})
    return {
        "pose": pose,
        "pairs": pairs,
        "dist": dist,
        "vis": vis,
        "cam": cam,
        "range": rng_img,
        "images": images,
        "counts": counts,
        "uv": uv,
        "rc": rc,
        "corr_pair": corr_pair,
        "ok": ok,
    }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny") / "tiny.zarr"
    truth = make_tiny_store(path)
    return path, truth


def _plain_views(cols, cam, L, stride):
    W = len(cols)
    out = []
    for j in range(W // stride):
        s = sum(int(cols[(stride * j + c) % W]) for c in range(L))
        out.append(s / cam if cam > 0 else 0.0)
    return np.array(out, np.float32)


# ------------------------------------------------------------------ label functions
@pytest.mark.parametrize("L,stride", [(200, 10), (200, 30), (900, 30), (7, 3)])
def test_view_similarity_matches_plain_loop(L, stride):
    rng = np.random.default_rng(L + stride)
    cols = rng.integers(0, 40, (5, 900)).astype(np.uint16)
    cam = rng.integers(0, 3000, 5)
    cam[0] = 0  # a frame whose camera saw no point: S = 0, no division by zero
    got = view_similarity_from_columns(cols, cam, L, stride)
    want = np.stack([_plain_views(c, k, L, stride) for c, k in zip(cols, cam)])
    assert got.shape == (5, 900 // stride) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert np.all(got[0] == 0)


def test_view_similarity_yaw_shift_reorders_views():
    # A cloud rotated by k·Δ columns only reorders its views (docs/paper-notes.md §3).
    rng = np.random.default_rng(1)
    cols = rng.integers(0, 9, 900)
    s0 = view_similarity_from_columns(cols, 1000, 200, 30)
    s1 = view_similarity_from_columns(np.roll(cols, 60), 1000, 200, 30)
    np.testing.assert_allclose(np.roll(s0, 2), s1)


def test_view_similarity_full_view_is_visible_ratio():
    cols = np.zeros(60, int)
    cols[[3, 30, 59]] = [5, 10, 5]
    s = view_similarity_from_columns(cols, 40, 60, 5)
    np.testing.assert_allclose(s, 0.5)  # every view is the whole panorama: 20 / 40


@pytest.mark.parametrize("L,stride,msg", [(20, 7, "does not divide"), (61, 5, "exceeds"), (0, 5, "positive")])
def test_view_similarity_rejects_bad_settings(L, stride, msg):
    with pytest.raises(ValueError, match=msg):
        view_similarity_from_columns(np.zeros(60), 1, L, stride)


def test_positive_pairs_filters():
    pairs = np.array([[0, 0], [0, 1], [0, 2], [1, 2], [2, 2]])
    dist = np.array([0.0, 1.0, 4.0, 2.0, 0.0])
    pair_corr = np.array([0, 1, -1, 2, 3])
    counts = np.array([10, 10, 0, 10])
    ok = np.array([True, True, True])
    assert positive_pairs(pairs, dist, pair_corr, counts, ok, 3.0).tolist() == [0, 1, 4]  # 3 has no corr
    assert positive_pairs(pairs, dist, pair_corr, counts, ok, 3.0, include_self=False).tolist() == [1]
    ok[1] = False
    assert positive_pairs(pairs, dist, pair_corr, counts, ok, 3.0).tolist() == [0, 4]
    assert positive_pairs(pairs, dist, pair_corr, counts, np.ones(3, bool), 3.0, min_correspondences=11).tolist() == []


def test_draw_correspondence_anchors_pads_and_subsamples():
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 50, (10, 2)).astype(np.float32)
    rc = np.stack([np.arange(10), np.arange(10) * 2], 1)
    out_uv, out_rc, valid = draw_correspondence_anchors(uv, rc, 16, np.random.default_rng(1))
    assert out_uv.shape == (16, 2) and out_rc.shape == (16, 2) and out_rc.dtype == np.int64
    assert valid.sum() == 10 and not valid[10:].any() and np.all(out_uv[10:] == 0)
    # the kept rows are the input rows (as pairs), whatever their order
    got = {(tuple(np.round(a, 4)), tuple(b)) for a, b in zip(out_uv[valid], out_rc[valid])}
    assert got == {(tuple(np.round(a, 4)), tuple(b)) for a, b in zip(uv, rc)}
    out_uv, out_rc, valid = draw_correspondence_anchors(uv, rc, 4, np.random.default_rng(1))
    assert valid.all() and len({tuple(r) for r in out_rc}) == 4


def test_draw_correspondence_anchors_rescales_pixel_centres():
    uv = np.array([[0.0, 0.0], [599.0, 119.0]])
    rc = np.array([[0, 0], [47, 899]])
    out_uv, out_rc, _ = draw_correspondence_anchors(
        uv, rc, 2, np.random.default_rng(0), image_scale=(0.5, 0.5), range_scale=(0.5, 0.5)
    )
    order = np.argsort(out_uv[:, 0])
    # centre of pixel 0 at scale 1/2 lies at -0.25; pixel 599's at 299.25 (OpenCV centre convention)
    np.testing.assert_allclose(out_uv[order], [[-0.25, -0.25], [299.25, 59.25]])
    assert out_rc[order].tolist() == [[0, 0], [23, 449]]


# ------------------------------------------------------------------ dataset on the tiny store
def _cfg(**kw) -> TrainConfig:
    """Training settings for a dataset; every stored correspondence makes a positive."""
    kw.setdefault("min_correspondences", 1)
    return TrainConfig(**kw)


def _ds(path, seqs=None, image_size=None, range_size=None, **kw):
    kw.setdefault("view_width", 20)
    kw.setdefault("view_stride", 5)
    kw.setdefault("n_s", 32)
    return XModalDataset(path, _cfg(**kw), seqs, image_size=image_size, range_size=range_size)


def test_dataset_item_contents(tiny):
    path, truth = tiny
    ds = _ds(path)
    # t1 needs a far cloud (> 20 m); on a 40-frame line, frames 20..19 have none: 0..18 and 21..39 do
    want_t1 = [t for t in range(40) if t <= 18 or t >= 21]
    assert [int(ds._items[i, 1]) for i in range(len(ds))] == want_t1
    assert ds.dropped_no_far == 40 - len(want_t1)
    for index in (0, 5, len(ds) - 1):
        it = ds[index]
        t1, t2, t3 = int(it["t1"]), int(it["t2"]), int(it["t3"])
        assert abs(t1 - t2) <= 3 and abs(t1 - t3) > 20
        np.testing.assert_allclose(it["image"].numpy(), truth["images"][t1].transpose(2, 0, 1) / 255.0, atol=1e-6)
        np.testing.assert_array_equal(it["range_pos"][0].numpy(), truth["range"][t2])
        np.testing.assert_array_equal(it["range_neg"][0].numpy(), truth["range"][t3])
        p = int(np.flatnonzero((truth["pairs"][:, 0] == t1) & (truth["pairs"][:, 1] == t2))[0])
        np.testing.assert_allclose(it["view_sim"].numpy(), _plain_views(truth["vis"][p], truth["cam"][t1], 20, 5))
        q = int(np.flatnonzero(truth["corr_pair"] == p)[0])
        k = int(truth["counts"][q])
        assert int(it["corr_valid"].sum()) == min(k, 32)
        v = it["corr_valid"].numpy()
        stored = {tuple(r) for r in truth["rc"][q, :k].tolist()}
        assert {tuple(r) for r in it["corr_range_rc"][v].tolist()} <= stored
        # each sampled pair is a stored (uv, rc) pair
        lookup = {tuple(r): tuple(u) for r, u in zip(truth["rc"][q, :k].tolist(), truth["uv"][q, :k].tolist())}
        for u, r in zip(it["corr_image_uv"][v].tolist(), it["corr_range_rc"][v].tolist()):
            np.testing.assert_allclose(u, lookup[tuple(r)], rtol=1e-6)
        assert it["seq"] == "00"


def test_dataset_yaw_roll_moves_cloud_and_labels_together(tiny):
    path, truth = tiny
    plain, rolled = _ds(path), _ds(path, yaw_roll=True)
    W, stride = truth["range"].shape[-1], 5
    shifts = set()
    for index in range(0, len(plain), 4):
        a, b = plain[index], rolled[index]
        t1, t2 = int(a["t1"]), int(a["t2"])
        assert (t1, t2, int(a["t3"])) == (int(b["t1"]), int(b["t2"]), int(b["t3"]))
        np.testing.assert_array_equal(a["image"].numpy(), b["image"].numpy())
        np.testing.assert_array_equal(a["corr_image_uv"].numpy(), b["corr_image_uv"].numpy())
        # find the shift: the rolled range image is the stored one rolled by a multiple of the stride
        found = [
            s
            for s in range(0, W, stride)
            if np.array_equal(b["range_pos"][0].numpy(), np.roll(truth["range"][t2], s, axis=-1))
        ]
        assert len(found) >= 1
        s = found[0]
        shifts.add(s)
        # the views of the rotated cloud, computed from scratch, are the shifted labels
        p = int(np.flatnonzero((truth["pairs"][:, 0] == t1) & (truth["pairs"][:, 1] == t2))[0])
        want = _plain_views(np.roll(truth["vis"][p], s), truth["cam"][t1], 20, stride)
        np.testing.assert_allclose(b["view_sim"].numpy(), want)
        v = b["corr_valid"].numpy()
        rc_a, rc_b = a["corr_range_rc"].numpy(), b["corr_range_rc"].numpy()
        np.testing.assert_array_equal(rc_b[v, 0], rc_a[v, 0])
        np.testing.assert_array_equal(rc_b[v, 1], (rc_a[v, 1] + s) % W)
        np.testing.assert_array_equal(rc_b[~v], rc_a[~v])
        # each correspondence still points at the same return
        np.testing.assert_array_equal(
            b["range_pos"][0].numpy()[rc_b[v, 0], rc_b[v, 1]], truth["range"][t2][rc_a[v, 0], rc_a[v, 1]]
        )
    assert len(shifts) > 1  # the yaw is drawn per item


def test_mirror_pair_is_the_spherical_projection_of_the_mirrored_scan():
    """Column c of a range image holds yaw bin c; y -> -y must land every point in bin W - 1 - c."""
    from kitti_xmodal.data.labels_from_store import mirror_pair

    W = 900
    rng = np.random.default_rng(0)
    p = rng.normal(size=(5000, 2))
    col = lambda x, y: np.floor(0.5 * (-np.arctan2(y, x) / np.pi + 1) * W).astype(int)  # data_spec §3.2
    c, c_m = col(p[:, 0], p[:, 1]), col(p[:, 0], -p[:, 1])
    rimg = np.zeros((1, W))
    rimg[0, c] = np.hypot(p[:, 0], p[:, 1])
    vis = np.bincount(c, minlength=W)
    image = rng.integers(0, 255, (4, 10, 3), dtype=np.uint8)
    uv = np.array([[0.0, 1.0], [2.5, 3.0], [-1.0, -1.0]])
    rc = np.array([[0, c[0]], [0, c[1]], [-1, -1]])
    valid = np.array([True, True, False])
    im_m, uv_m, rc_m, r_m, vis_m = mirror_pair(image, uv, rc, valid, rimg, vis)
    np.testing.assert_array_equal(r_m[0, c_m], rimg[0, c])  # each return sits where the mirrored point projects
    np.testing.assert_array_equal(vis_m, np.bincount(c_m, minlength=W))
    np.testing.assert_array_equal(rc_m, [[0, c_m[0]], [0, c_m[1]], [-1, -1]])
    np.testing.assert_array_equal(im_m[:, 9 - 2], image[:, 2])
    np.testing.assert_allclose(uv_m, [[9.0, 1.0], [6.5, 3.0], [-1.0, -1.0]])  # padding untouched
    # twice is the identity
    back = mirror_pair(im_m, uv_m, rc_m, valid, r_m, vis_m)
    for a, b in zip(back, (image, uv, rc, rimg, vis)):
        np.testing.assert_array_equal(a, b)


def test_dataset_mirror_flips_image_clouds_and_labels_together(tiny):
    path, truth = tiny
    plain, mirrored = _ds(path), _ds(path, mirror=True)
    W, w = truth["range"].shape[-1], truth["images"].shape[2]
    flipped = 0
    for index in range(len(plain)):
        a, b = plain[index], mirrored[index]
        t1, t2, t3 = int(a["t1"]), int(a["t2"]), int(a["t3"])
        assert (t1, t2, t3) == (int(b["t1"]), int(b["t2"]), int(b["t3"]))
        if np.array_equal(a["image"].numpy(), b["image"].numpy()):
            np.testing.assert_array_equal(a["range_pos"].numpy(), b["range_pos"].numpy())
            continue
        flipped += 1
        np.testing.assert_array_equal(b["image"].numpy(), a["image"].numpy()[..., ::-1])
        np.testing.assert_array_equal(b["range_pos"][0].numpy(), truth["range"][t2][:, ::-1])
        np.testing.assert_array_equal(b["range_neg"][0].numpy(), truth["range"][t3][:, ::-1])
        p = int(np.flatnonzero((truth["pairs"][:, 0] == t1) & (truth["pairs"][:, 1] == t2))[0])
        np.testing.assert_allclose(b["view_sim"].numpy(), _plain_views(truth["vis"][p][::-1], truth["cam"][t1], 20, 5))
        v = b["corr_valid"].numpy()
        np.testing.assert_allclose(b["corr_image_uv"].numpy()[v, 0], (w - 1) - a["corr_image_uv"].numpy()[v, 0])
        np.testing.assert_array_equal(b["corr_range_rc"].numpy()[v, 1], (W - 1) - a["corr_range_rc"].numpy()[v, 1])
        # each correspondence still pairs the same image content with the same return
        rc = b["corr_range_rc"].numpy()[v]
        np.testing.assert_array_equal(
            b["range_pos"][0].numpy()[rc[:, 0], rc[:, 1]],
            a["range_pos"][0].numpy()[a["corr_range_rc"].numpy()[v, 0], a["corr_range_rc"].numpy()[v, 1]],
        )
    assert 0.25 * len(plain) < flipped < 0.75 * len(plain)  # about half the items, drawn per item


def test_jitter_colour_matches_a_plain_per_pixel_formula():
    from kitti_xmodal.data.dataset import jitter_colour

    g = np.random.default_rng(3)
    img = g.random((3, 5, 7)).astype(np.float32) * 0.8
    got = jitter_colour(torch.from_numpy(img.copy()), np.random.default_rng(42), 0.4).numpy()
    # the same draws, in the documented order: brightness, contrast, saturation, then three gains
    r = np.random.default_rng(42)
    b, c, s = 1 + 0.4 * (2 * r.random(3) - 1)
    gain = 1 + 0.4 / 3 * (2 * r.random(3) - 1)
    want = np.empty_like(img)
    grey = 0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2]
    sat = np.stack([grey + s * (img[k] - grey) for k in range(3)])
    m = sat.mean()
    for k in range(3):
        want[k] = np.clip((m + c * (sat[k] - m)) * b * gain[k], 0, 1)
    np.testing.assert_allclose(got, want, atol=1e-6)
    # a grey picture stays grey up to the white balance: saturation cannot colour it
    grey_img = np.repeat(img[:1], 3, axis=0)
    out = jitter_colour(torch.from_numpy(grey_img), np.random.default_rng(7), 0.4).numpy()
    r = np.random.default_rng(7)
    r.random(3)
    gain = 1 + 0.4 / 3 * (2 * r.random(3) - 1)
    np.testing.assert_allclose(out[1] / gain[1] * gain[0], out[0], atol=1e-5)


def test_dataset_colour_jitter_changes_pixels_only(tiny):
    path, _ = tiny
    plain, jit = _ds(path), _ds(path, colour_jitter=0.3)
    changed = 0
    for index in range(len(plain)):
        a, b = plain[index], jit[index]
        for k in (
            "range_pos",
            "range_neg",
            "view_sim",
            "corr_image_uv",
            "corr_range_rc",
            "corr_valid",
            "t1",
            "t2",
            "t3",
        ):
            np.testing.assert_array_equal(a[k].numpy(), b[k].numpy(), err_msg=k)
        assert 0 <= b["image"].min() and b["image"].max() <= 1
        changed += not np.allclose(a["image"].numpy(), b["image"].numpy(), atol=1e-3)
    assert changed == len(plain)
    np.testing.assert_array_equal(_ds(path, colour_jitter=0.3)[2]["image"].numpy(), jit[2]["image"].numpy())
    with pytest.raises(ValueError, match=r"colour_jitter=1.5 must be a number in \[0, 1\)"):
        _ds(path, colour_jitter=1.5)


def test_dataset_batch_shapes_and_dtypes(tiny):
    path, _ = tiny
    ds = _ds(path, image_size=(6, 30), range_size=(4, 60))
    b = next(iter(DataLoader(ds, batch_size=3)))
    assert b["image"].shape == (3, 3, 6, 30) and b["image"].dtype == torch.float32
    assert 0 <= b["image"].min() and b["image"].max() <= 1
    assert b["range_pos"].shape == (3, 1, 4, 60) and b["range_neg"].shape == (3, 1, 4, 60)
    assert b["view_sim"].shape == (3, 60 // 5) and b["view_sim"].dtype == torch.float32
    assert b["corr_image_uv"].shape == (3, 32, 2) and b["corr_image_uv"].dtype == torch.float32
    assert b["corr_range_rc"].shape == (3, 32, 2) and b["corr_range_rc"].dtype == torch.int64
    assert b["corr_valid"].shape == (3, 32) and b["corr_valid"].dtype == torch.bool
    for k in ("t1", "t2", "t3"):
        assert b[k].shape == (3,) and b[k].dtype == torch.int64
    assert b["seq"] == ["00"] * 3
    # correspondences stay in store units (the loss rescales): they fit the stored grids
    v = b["corr_valid"]
    assert b["corr_image_uv"][v][:, 0].max() <= 59 and b["corr_range_rc"][v][:, 0].max() <= 7


def test_dataset_resizes_range_by_nearest(tiny):
    path, truth = tiny
    ds = _ds(path, range_size=(4, 30), view_width=20, view_stride=10)
    it = ds[0]
    t2 = int(it["t2"])
    # nearest-exact keeps stored values only (no invented ranges between a surface and a hole)
    np.testing.assert_array_equal(it["range_pos"][0].numpy(), truth["range"][t2][1::2, 1::2])
    assert (ds.model_view_width, ds.model_view_stride) == (10, 5)


def test_dataset_rejects_views_that_do_not_scale(tiny):
    path, _ = tiny
    with pytest.raises(ValueError, match="whole columns"):
        _ds(path, range_size=(4, 30), view_width=20, view_stride=5)  # Δ 2.5 model columns


def test_dataset_depends_on_seed_epoch_index_only(tiny):
    path, _ = tiny
    a, b = _ds(path, seed=3), _ds(path, seed=3)
    picks = lambda ds: [ds.choose(i)[1:4] for i in range(len(ds))]
    assert picks(a) == picks(b)
    b.set_epoch(1)
    assert picks(a) != picks(b)  # a new epoch draws new positives and far clouds
    c = _ds(path, seed=4)
    assert picks(a) != picks(c)
    # reading items out of order changes nothing
    x = a[7]
    _ = a[3]
    y = a[7]
    for k in x:
        if torch.is_tensor(x[k]):
            assert torch.equal(x[k], y[k]), k


def _all_batches(ds, workers, epoch, start=None):
    sampler = EpochSampler(len(ds), seed=5)
    sampler.set_epoch(epoch)
    ds.set_epoch(epoch)
    loader = DataLoader(
        ds, batch_size=4, sampler=sampler, num_workers=workers, multiprocessing_context=start if workers else None
    )
    return list(loader)


@pytest.mark.parametrize("start", ["fork", "spawn"])
def test_dataset_identical_across_worker_counts(tiny, start):
    path, _ = tiny
    ds = _ds(path, seed=11, limit=12)
    _ = ds[0]  # the parent has an open store (and zarr's I/O thread) before the workers start
    b0 = _all_batches(ds, 0, epoch=2)
    b2 = _all_batches(ds, 2, epoch=2, start=start)
    assert len(b0) == len(b2) == 3
    for x, y in zip(b0, b2):
        assert x["seq"] == y["seq"]
        for k in x:
            if torch.is_tensor(x[k]):
                assert torch.equal(x[k], y[k]), k


@pytest.mark.parametrize("kw", [{"cache_chunks": 1}, {"preload": True}, {"preload": True, "splice": 0.7}])
def test_chunk_cache_changes_nothing_but_speed(request, kw):
    # Splicing needs the camera model that only prepared stores hold.
    path = request.getfixturevalue("prep_store") if "splice" in kw else request.getfixturevalue("tiny")[0]
    plain = {"splice": kw.get("splice", 0.0)}
    a, b = _ds(path, cache_chunks=0, **plain), _ds(path, **kw)  # cache_chunks=1: every other read evicts
    for i in list(range(len(a))) + [0, len(a) - 1, 3]:
        x, y = a[i], b[i]
        for k in x:
            if torch.is_tensor(x[k]):
                assert torch.equal(x[k], y[k]), (i, k)


def test_preload_reads_each_array_once(prep_store, monkeypatch):
    from kitti_xmodal.data import dataset as D

    reads: dict[str, int] = {}

    class Counting:
        def __init__(self, arr, name):
            self.arr, self.name = arr, name
            self.chunks, self.shape = arr.chunks, arr.shape

        def __getitem__(self, key):
            reads[self.name] = reads.get(self.name, 0) + 1
            return self.arr[key]

    real = D._arr
    monkeypatch.setattr(D, "_arr", lambda sq, name: Counting(real(sq, name), name))
    ds = _ds(prep_store, preload=True, splice=0.5)
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            ds[i]
    # The index reads the small arrays (poses, pairs, ...) once at construction; items read the rest once.
    assert {"image", "range", "visible_columns", "corr_image_uv", "corr_range_rc"} <= set(reads)
    assert max(reads.values()) == 1, reads


def test_dataset_pickles_without_store_handle(tiny):
    import pickle

    path, _ = tiny
    ds = _ds(path)
    _ = ds[0]
    assert ds._store is not None  # opened lazily by the first read
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._store is None
    assert torch.equal(clone[4]["image"], ds[4]["image"])


def test_dataset_skips_bad_frames(tmp_path):
    path = tmp_path / "bad.zarr"
    make_tiny_store(path, bad_frames=(2, 3))
    ds = _ds(path)
    t1s = {int(ds._items[i, 1]) for i in range(len(ds))}
    assert not t1s & {2, 3}
    for i in range(len(ds)):
        _, t1, prow, t3, _ = ds.choose(i)
        assert int(ds._index[0].pairs[prow, 1]) not in (2, 3) and t3 not in (2, 3)


# ------------------------------------------------------------------ errors
def test_error_no_correspondences(tmp_path):
    path = tmp_path / "nocorr.zarr"
    make_tiny_store(path, with_corr=False)
    with pytest.raises(StoreError, match="no pixel correspondences"):
        _ds(path)


def test_error_empty_split(tmp_path):
    path = tmp_path / "short.zarr"
    make_tiny_store(path, n=15)  # the whole route is shorter than 20 m: no far cloud anywhere
    with pytest.raises(StoreError, match="empty split"):
        _ds(path)


def test_require_far_false_keeps_images_without_a_far_cloud(tiny, tmp_path):
    """Without the scene term no far cloud is drawn, so short towns need not have one: every image
    with a positive is kept, those the filter keeps still draw a t3 beyond 20 m, and those
    without one take t3 = t1."""
    path, truth = tiny
    kept = _ds(path)
    every = _ds(path, require_far=False)
    assert every.dropped_no_far == 0
    # every frame of the 40-frame line has its self pair, so every frame is an image now
    assert [int(every._items[i, 1]) for i in range(len(every))] == list(range(40))
    by_t1 = {int(every._items[i, 1]): i for i in range(len(every))}
    for i in range(len(kept)):
        t1 = int(kept._items[i, 1])
        far = np.flatnonzero(np.abs(np.arange(40) - t1) > 20)  # the tiny line: 1 m a frame
        assert int(every.choose(by_t1[t1])[3]) in far.tolist()
    for t1 in (19, 20):  # no frame of the line lies farther than 20 m from these
        assert int(every.choose(by_t1[t1])[3]) == t1
        item = every[by_t1[t1]]
        assert int(item["t3"]) == t1
    short = tmp_path / "short.zarr"
    make_tiny_store(short, n=15)  # shorter than 20 m: refused with the filter, trained on without it
    assert len(_ds(short, require_far=False)) == 15


def test_error_other_format_version(tmp_path):
    path = tmp_path / "v0.zarr"
    make_tiny_store(path, n=25)
    meta = path / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["format_version"] = 0
    meta.write_text(json.dumps(doc))
    with pytest.raises(StoreError, match="format version"):
        _ds(path)


def test_error_missing_store_and_sequence(tmp_path, tiny):
    with pytest.raises(StoreError, match="no label store"):
        _ds(tmp_path / "nothing.zarr")
    with pytest.raises(StoreError, match="no sequence"):
        _ds(tiny[0], seqs=["07"])


def test_error_bad_arguments(tiny):
    with pytest.raises(ValueError, match="n_s"):
        _ds(tiny[0], n_s=0)
    with pytest.raises(ValueError, match="far_distance"):
        _ds(tiny[0], far_distance=2.0)
    with pytest.raises(IndexError):
        _ds(tiny[0]).choose(10_000)


# ------------------------------------------------------------------ sampler
def test_sampler_is_a_partition_and_resumes():
    s = EpochSampler(10, seed=1)
    s.set_epoch(3)
    full = list(s)
    assert sorted(full) == list(range(10))
    s.set_epoch(4)
    assert list(s) != full
    s.set_epoch(3, skip=4)
    assert list(s) == full[4:] and len(s) == 6
    ranks = [EpochSampler(10, seed=1, num_replicas=3, rank=r) for r in range(3)]
    for r in ranks:
        r.set_epoch(3)
    parts = [list(r) for r in ranks]
    assert all(len(p) == 4 for p in parts)  # padded by wrapping so ranks step together
    assert set().union(*map(set, parts)) == set(range(10))
    assert EpochSampler(10, shuffle=False).epoch_indices(0).tolist() == list(range(10))
    with pytest.raises(ValueError):
        EpochSampler(0)
    with pytest.raises(ValueError):
        EpochSampler(5, num_replicas=2, rank=2)


# ------------------------------------------------------------------ on the real synthetic store
def test_dataset_on_prepared_store(prep_store):
    from kitti_xmodal.store import open_store

    st = open_store(prep_store)["00"]
    ds = XModalDataset(prep_store, _cfg(n_s=64))
    cfg = st.config
    it = ds[0]
    assert it["image"].shape == (3, cfg.image.height, cfg.image.width)
    assert it["range_pos"].shape == (1, cfg.range.height, cfg.range.width)
    # With the stored view setting, the derived similarities equal the stored ones.
    ds2 = XModalDataset(prep_store, _cfg(n_s=64, view_width=cfg.view.width, view_stride=cfg.view.stride))
    for i in range(0, len(ds2), max(1, len(ds2) // 5)):
        _, t1, prow, _, _ = ds2.choose(i)
        got = ds2[i]["view_sim"].numpy()
        np.testing.assert_allclose(got, np.asarray(st["view_similarity"][prow]), atol=1e-6)
    # Another stride than the stored one: derived from visible_columns, checked by the plain loop.
    ds3 = XModalDataset(prep_store, _cfg(n_s=64, view_width=200, view_stride=30))
    vis_all, cam_all = st["visible_columns"][:], st["camera_points"][:]
    for i in range(0, len(ds3), max(1, len(ds3) // 4)):
        _, t1, prow, _, _ = ds3.choose(i)
        np.testing.assert_allclose(
            ds3[i]["view_sim"].numpy(), _plain_views(vis_all[prow], cam_all[t1], 200, 30), rtol=1e-6
        )
    pos = st["pose"][:][:, :3, 3]
    for i in range(0, len(ds), max(1, len(ds) // 7)):
        it = ds[i]
        t1, t2, t3 = int(it["t1"]), int(it["t2"]), int(it["t3"])
        assert np.linalg.norm(pos[t1] - pos[t2]) <= 3.0 + 1e-6
        assert np.linalg.norm(pos[t1] - pos[t3]) > 20.0
        assert it["corr_valid"].any()
