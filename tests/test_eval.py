"""Chunked search, the random-yaw column roll, and `evaluate` end to end on a small store."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kitti_xmodal.config import PrepConfig, RangeConfig, ViewConfig
from kitti_xmodal.errors import InputError, StoreError
from kitti_xmodal.eval import EvalConfig, LoadedModel, evaluate
from kitti_xmodal.eval.recall import rank_clouds, recall_at_n, recall_from_ranking
from kitti_xmodal.eval.retrieve import dense_cloud_scores, random_yaw_shifts, roll_columns, search

# ----------------------------------------------------------------------------- chunked search


def _exact_descriptors(rng, shape):
    """Entries in {-2, -1, 0, 1, 2} / 4: every inner product of 16-d vectors is exact in float32,
    so chunked and dense scores are bit-identical and ties are real ties, not rounding noise."""
    return (rng.integers(-2, 3, size=shape) / 4.0).astype(np.float32)


@pytest.mark.parametrize("qb, cb", [(1, 1), (3, 7), (16, 5), (1000, 1000)])
def test_chunked_search_equals_dense_ranking_with_ties_and_removal(qb, cb):
    rng = np.random.default_rng(3)
    nd, nv, d, nq = 37, 4, 16, 23
    views = _exact_descriptors(rng, (nd, nv, d))
    views[20] = views[3]  # a duplicate cloud: exact ties everywhere it matters
    views[21, 2] = views[3, 0]  # a single duplicated view: ties through the max over views
    query = _exact_descriptors(rng, (nq, d))
    query[5] = views[3, 1]
    qfid = rng.permutation(60)[:nq]
    dfid = rng.permutation(60)[:nd]
    dfid[:5] = qfid[:5]  # five queries have their own cloud in the database
    k = 12
    dense, dense_s = rank_clouds(dense_cloud_scores(query, views), qfid, dfid, k)
    idx, sc = search(query, views, k, qfid, dfid, query_block=qb, cloud_block=cb)
    assert np.array_equal(idx, dense)
    np.testing.assert_array_equal(sc, dense_s.astype(np.float32))
    # The removal happened: no query lists the cloud carrying its own frame id.
    for i in range(nq):
        assert not np.isin(dfid[idx[i]], qfid[i]).any()
    # And there were ties for the test to resolve.
    s = dense_cloud_scores(query, views)
    assert any(len(np.unique(row)) < len(row) for row in s)


def test_chunked_search_recall_equals_dense_recall():
    rng = np.random.default_rng(0)
    nd, nv, d = 60, 3, 16
    views = _exact_descriptors(rng, (nd, nv, d))
    query = _exact_descriptors(rng, (nd, d))
    pos = np.cumsum(rng.uniform(0.5, 3.0, size=(nd, 3)) * [1, 0.3, 0], axis=0)
    fid = np.arange(nd)
    dense = recall_at_n(dense_cloud_scores(query, views), pos, pos, fid, fid, ns=(1, 5, 10))
    idx, _ = search(query, views, 10, fid, fid, query_block=7, cloud_block=9)
    chunked = recall_from_ranking(idx, pos, pos, ns=(1, 5, 10), query_frame_id=fid, db_frame_id=fid)
    assert chunked["recall"] == dense["recall"]
    assert np.array_equal(chunked["hit_rank"], dense["hit_rank"])


def test_search_k_larger_than_database_pads_with_minus_one():
    views = np.eye(3, dtype=np.float32)[:, None, :]
    query = np.eye(3, dtype=np.float32)
    idx, sc = search(query, views, 5, np.arange(3), np.arange(3))
    assert idx.shape == (3, 3)
    assert (idx[:, -1] == -1).all() and np.isneginf(sc[:, -1]).all()
    assert idx[0].tolist() == [1, 2, -1]  # own cloud removed; 1 and 2 tie at 0, index order


def test_search_of_no_queries_gives_empty_lists():
    views = np.eye(3, dtype=np.float32)[:, None, :]
    idx, sc = search(np.zeros((0, 3), np.float32), views, 2)
    assert idx.shape == (0, 2) and sc.shape == (0, 2) and idx.dtype == np.int64


def test_search_rejects_mismatched_dimensions():
    with pytest.raises(ValueError, match="views"):
        search(np.zeros((2, 8), np.float32), np.zeros((3, 2, 4), np.float32), 1)


# ----------------------------------------------------------------------------- random yaw


def _project(xyz, h, w, fov_up=3.0, fov_down=-25.0, clip=False):
    """Hand-written SemanticKITTI projection (docs/paper-notes.md §2), nearest return wins; returns
    outside the vertical field of view dropped (the store's rule) or clipped into the border rows."""
    r = np.linalg.norm(xyz, axis=1)
    yaw = -np.arctan2(xyz[:, 1], xyz[:, 0])
    pitch = np.arcsin(xyz[:, 2] / r)
    fu, fd = np.radians(fov_up), np.radians(fov_down)
    col = np.clip(np.floor(0.5 * (yaw / np.pi + 1.0) * w), 0, w - 1).astype(int)
    row = np.floor((1.0 - (pitch - fd) / (fu - fd)) * h).astype(int)
    inside = (row >= 0) & (row < h)
    row = np.clip(row, 0, h - 1)
    img = np.zeros((h, w))
    for i in np.argsort(-r):  # farthest first, so the nearest is written last and wins
        if clip or inside[i]:
            img[row[i], col[i]] = r[i]
    return img


def _scan(rng, n, h, w):
    # Azimuths kept well inside their column, elevations inside their row, so that a rotation by
    # whole columns cannot push a point across a pixel border by rounding.
    col = rng.integers(0, w, n)
    az = -(((col + rng.uniform(0.2, 0.8, n)) / w) * 2.0 - 1.0) * np.pi
    fu, fd = np.radians(3.0), np.radians(-25.0)
    row = rng.integers(0, h, n)
    pitch = fd + (1.0 - (row + rng.uniform(0.2, 0.8, n)) / h) * (fu - fd)
    r = rng.uniform(2.0, 60.0, n)
    return np.stack([r * np.cos(pitch) * np.cos(az), r * np.cos(pitch) * np.sin(az), r * np.sin(pitch)], 1)


@pytest.mark.parametrize("shift", [1, 7, 30, 449, 899])
def test_column_roll_is_the_range_image_of_the_cloud_rotated_about_z(shift):
    rng = np.random.default_rng(shift)
    h, w = 8, 900
    xyz = _scan(rng, 3000, h, w)  # several points per pixel in places: nearest-wins is exercised
    theta = -shift * 2.0 * np.pi / w  # the documented sign: roll by +s == rotation by -s·360°/W
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    before = _project(xyz, h, w)
    after = _project(xyz @ rot.T, h, w)
    rolled = roll_columns(before[None], np.array([shift]))[0]
    np.testing.assert_allclose(rolled, after, rtol=0, atol=1e-9)
    # The opposite sign is a different image: the test knows the direction.
    assert not np.allclose(np.roll(before, -shift, axis=1), after)


def test_random_yaw_shifts_are_seeded_and_cover_all_columns():
    a = random_yaw_shifts(5000, 900, seed=1)
    assert np.array_equal(a, random_yaw_shifts(5000, 900, seed=1))
    assert not np.array_equal(a, random_yaw_shifts(5000, 900, seed=2))
    assert a.min() >= 0 and a.max() < 900
    assert (a % 30 != 0).mean() > 0.9  # not only multiples of the view stride


# ----------------------------------------------------------------------------- evaluate, hand-made world

N_FRAMES, H, W, L, STRIDE, D = 24, 4, 60, 20, 10, 16


def _positions():
    """An out-and-back route: frames 0..11 at x = 4i, frames 12..23 back at x = 4(23 - i) + 1.

    Frame i and frame 23 - i are 1 m apart (a revisit in the opposite direction), and share the
    place code round(x / 4) = i mod 12 ... mirrored: code(23 - i) = code(i).
    """
    i = np.arange(N_FRAMES)
    x = np.where(i < 12, 4.0 * i, 4.0 * (23 - i) + 1.0)
    return np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)


def _code(x):
    return np.round(x / 4.0).astype(int)


class _FakeSeq:
    """The reader interface `evaluate` uses (CONTRACTS.md), over numpy arrays."""

    def __init__(self, name, path, image_hw=(8, 8)):
        pos = _positions()
        codes = _code(pos[:, 0])
        self.name, self.path = name, path
        pose = np.tile(np.eye(4), (N_FRAMES, 1, 1))
        pose[:, :3, 3] = pos
        image = np.zeros((N_FRAMES, *image_hw, 3), np.uint8)
        image[..., 0] = codes[:, None, None]  # the fake model reads the place code from red
        rng = np.zeros((N_FRAMES, H, W), np.float32)
        band = (np.arange(N_FRAMES) * 7) % W  # each cloud's content sits in a different column band
        for f in range(N_FRAMES):
            cols = (band[f] + np.arange(3)) % W
            rng[f][:, cols] = codes[f] + 1.0
        self.arrays = {
            "image": image,
            "range": rng,
            "pose": pose,
            "frame_id": np.arange(N_FRAMES) + 100,
            "frame_ok": np.ones(N_FRAMES, bool),
        }
        self.attrs = {"fingerprint": f"fake-{name}"}
        self.config = PrepConfig(range=RangeConfig(height=H, width=W), view=ViewConfig(width=L, stride=STRIDE))
        self.T_L_C2 = np.eye(4)

    def __getitem__(self, k):
        return self.arrays[k]


class _FakeStore:
    def __init__(self, path):
        self.path = path
        self.seqs = {"07": _FakeSeq("07", path)}
        self.sequences = list(self.seqs)

    def __getitem__(self, s):
        if s not in self.seqs:
            raise StoreError(f"{self.path}: no sequence {s!r} (holds: {', '.join(self.sequences)})")
        return self.seqs[s]


class _CodeModel:
    """Descriptors with known answers: an image -> one-hot of its place code (optionally mirrored);
    a view -> one-hot of the code of the returns it holds, or a fixed 'empty' axis when it holds none."""

    def __init__(self, mirror=False):
        self.mirror = mirror
        self.calls = 0

    def eval(self):
        return self

    def to(self, *_):
        return self

    def encode_image(self, img):
        import torch

        self.calls += 1
        code = torch.round(img[:, 0, 0, 0] * 255).long()
        if self.mirror:
            code = 11 - code
        return {"global": torch.nn.functional.one_hot(code, D).float()}

    def encode_range(self, rng, view_width, view_stride):
        import torch

        self.calls += 1
        r = rng[:, 0].numpy()
        n_v = r.shape[2] // view_stride
        out = np.zeros((len(r), n_v, D), np.float32)
        for b in range(len(r)):
            for j in range(n_v):
                cols = (view_stride * j + np.arange(view_width)) % r.shape[2]
                v = r[b][:, cols]
                if (v > 0).any():
                    out[b, j, int(v[v > 0][0]) - 1] = 1.0
                else:
                    out[b, j, D - 1] = 1.0
        return {"views": torch.from_numpy(out)}


def _lm(label, model, key):
    return LoadedModel(label, f"fake:{label}", key, model, None, {}, L)


def test_evaluate_on_a_hand_made_world_gives_the_worked_out_recalls(tmp_path):
    st = _FakeStore(tmp_path / "fake.zarr")
    good, mirrored = _CodeModel(), _CodeModel(mirror=True)
    res = evaluate(
        st,
        "07",
        [_lm("good", good, "k-good"), _lm("mirrored", mirrored, "k-mirror")],
        tmp_path / "ev",
        EvalConfig(view_stride=STRIDE, random_yaw=True, seed=3, batch=5, examples=2),
        progress=False,
    )
    g = res["sequences"]["07"]["good"]
    # Query i's best cloud (its own frame removed) is its revisit 23 - i, 1 m away: R@1 = 1.
    assert g["standard"]["R@1"] == 1.0 and g["standard"]["queries"] == N_FRAMES
    assert g["n_views"] == W // STRIDE
    # The best view wins wherever a random yaw moves the content, so yaw does not hurt here.
    assert g["random_yaw"]["R@1"] == 1.0
    # Views of this model follow their columns exactly: rolling by k·Δ changes nothing.
    assert g["roll_change"]["by_k"][1] == pytest.approx(0.0, abs=1e-7)
    # Mirrored codes: query code c retrieves code 11 - c, within 10 m only for c in {5, 6}
    # (|4c - 4(11 - c)| = 4 m); frames 5, 6, 17, 18 succeed: R@1 = 4/24.
    m = res["sequences"]["07"]["mirrored"]
    assert m["standard"]["R@1"] == pytest.approx(4 / 24)
    # The database is 24 clouds, so R@1% uses N = 1.
    assert m["standard"]["n_1pct"] == 1 and m["standard"]["R@1%"] == m["standard"]["R@1"]
    # Files: results, table, curves, examples, rankings.
    out = tmp_path / "ev"
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["sequences"]["07"]["good"]["standard"]["R@1"] == 1.0
    assert len(on_disk["sequences"]["07"]["good"]["standard"]["curve"]) == N_FRAMES  # curve up to N = min(50, database)
    table = (out / "results.md").read_text()
    assert "| 07 | good |" in table and "100.0" in table and "16.7" in table
    for f in ("recall-07.png", "examples-07-good.png", "ranking-07-mirrored.npz"):
        assert (out / f).stat().st_size > 0
    z = np.load(out / "ranking-07-good.npz")
    assert (z["index"][:, 0] == N_FRAMES - 1 - np.arange(N_FRAMES)).all()


class _ConstantModel(_CodeModel):
    """A collapsed model: the same descriptor for everything."""

    def encode_image(self, img):
        import torch

        return {"global": torch.nn.functional.one_hot(torch.zeros(len(img), dtype=torch.long), D).float()}

    def encode_range(self, rng, view_width, view_stride):
        import torch

        n_v = rng.shape[-1] // view_stride
        return {"views": torch.nn.functional.one_hot(torch.zeros(len(rng), n_v, dtype=torch.long), D).float()}


def test_a_collapsed_model_ranks_by_the_tie_rule_and_shows_zero_spread(tmp_path):
    st = _FakeStore(tmp_path / "fake.zarr")
    res = evaluate(
        st,
        "07",
        [_lm("flat", _ConstantModel(), "k-flat")],
        tmp_path / "ev",
        EvalConfig(view_stride=STRIDE, examples=0),
        progress=False,
    )
    r = res["sequences"]["07"]["flat"]
    # Every score ties, so every query's top cloud is cloud 0 (x = 0), or cloud 1 for query 0.
    # Within 10 m of x = 0: frames 0, 1, 2 (x = 0, 4, 8) and 21, 22, 23 (x = 9, 5, 1): R@1 = 6/24.
    assert r["standard"]["R@1"] == pytest.approx(6 / 24)
    assert r["descriptor_spread"]["images"] == pytest.approx(0.0, abs=1e-7)
    # ... and nearly the same ten clouds fill every top-10 list (hubs by construction): cloud 1
    # is in every list but its own frame's, 23 of 24; uniform lists would give top_share 5/24.
    assert r["hubness"]["max_query_share"] == pytest.approx(23 / 24) and r["hubness"]["top_share"] >= 0.45
    good = evaluate(
        st,
        "07",
        [_lm("good", _CodeModel(), "k-good")],
        tmp_path / "ev2",
        EvalConfig(view_stride=STRIDE, examples=0),
        progress=False,
    )
    assert good["sequences"]["07"]["good"]["descriptor_spread"]["images"] > 0.5


def test_descriptors_are_cached_by_model_key_and_settings(tmp_path):
    st = _FakeStore(tmp_path / "fake.zarr")
    m = _CodeModel()
    evaluate(
        st, "07", [_lm("a", m, "key-1")], tmp_path / "ev", EvalConfig(view_stride=STRIDE, examples=0), progress=False
    )
    calls = m.calls
    assert calls > 0
    res = evaluate(
        st, "07", [_lm("a", m, "key-1")], tmp_path / "ev", EvalConfig(view_stride=STRIDE, examples=0), progress=False
    )
    assert m.calls == calls  # nothing recomputed
    assert res["sequences"]["07"]["a"]["speed"]["from_cache"] is True
    evaluate(
        st,
        "07",
        [_lm("a", m, "key-1")],
        tmp_path / "ev",
        EvalConfig(view_stride=2 * STRIDE, examples=0),
        progress=False,
    )
    assert m.calls == calls + 2  # another stride: the clouds again (2 batches: 16 + 8), the queries not
    evaluate(
        st, "07", [_lm("a", m, "key-2")], tmp_path / "ev", EvalConfig(view_stride=STRIDE, examples=0), progress=False
    )
    assert m.calls == calls + 2 + 4  # another model key: everything again


def test_frames_marked_bad_are_left_out(tmp_path):
    st = _FakeStore(tmp_path / "fake.zarr")
    ok = np.ones(N_FRAMES, bool)
    ok[[0, 23]] = False  # frame 0 and its revisit
    st.seqs["07"].arrays["frame_ok"] = ok
    res = evaluate(
        st,
        "07",
        [_lm("good", _CodeModel(), "k")],
        tmp_path / "ev",
        EvalConfig(view_stride=STRIDE, examples=0),
        progress=False,
    )
    g = res["sequences"]["07"]["good"]
    assert g["database"] == N_FRAMES - 2 and g["standard"]["queries"] == N_FRAMES - 2


def test_unknown_sequence_and_missing_checkpoint_give_clear_errors(tmp_path):
    st = _FakeStore(tmp_path / "fake.zarr")
    with pytest.raises(StoreError, match="no sequence '99'.*holds: 07"):
        evaluate(st, "99", [_lm("a", _CodeModel(), "k")], tmp_path / "ev", progress=False)
    with pytest.raises(InputError, match="checkpoint not found"):
        evaluate(st, "07", [tmp_path / "nope.pt"], tmp_path / "ev", progress=False)
    with pytest.raises(InputError, match="not a file"):
        evaluate(st, "07", [tmp_path], tmp_path / "ev", progress=False)
    with pytest.raises(ValueError, match="at least one checkpoint"):
        evaluate(st, "07", [], tmp_path / "ev", progress=False)


# ----------------------------------------------------------------------------- real checkpoints


def _default_sized_store(tmp_path, n=5):
    """A fake store with the default layout (images 120x600, ranges 48x900) and random content."""
    st = _FakeStore(tmp_path / "fake.zarr")
    sq = st.seqs["07"]
    rng = np.random.default_rng(0)
    pos = np.stack([np.arange(n) * 2.0, np.zeros(n), np.zeros(n)], 1)
    pose = np.tile(np.eye(4), (n, 1, 1))
    pose[:, :3, 3] = pos
    sq.arrays = {
        "image": rng.integers(0, 256, (n, 120, 600, 3), dtype=np.uint8),
        "range": (rng.uniform(0, 40, (n, 48, 900)) * (rng.uniform(size=(n, 48, 900)) > 0.3)).astype(np.float32),
        "pose": pose,
        "frame_id": np.arange(n),
        "frame_ok": np.ones(n, bool),
    }
    sq.config = PrepConfig()
    return st


def _save_checkpoint(path, cfg, train_cfg=None, ema_seed=None):
    """A checkpoint in the format of kitti_xmodal.train.checkpoint (what `load_checkpoint` reads);
    with ``ema_seed``, its moving average holds the weights that seed builds."""
    import torch

    from kitti_xmodal.model import build_model
    from kitti_xmodal.train.checkpoint import CKPT_FORMAT, CKPT_VERSION
    from kitti_xmodal.train.config import TrainConfig

    torch.manual_seed(0)
    model = build_model(cfg)
    ema = None
    if ema_seed is not None:
        torch.manual_seed(ema_seed)
        ema = build_model(cfg).state_dict()
    torch.save(
        {
            "format": CKPT_FORMAT,
            "version": CKPT_VERSION,
            "model_config": cfg.to_dict(),
            "model": model.state_dict(),
            "step": 0,
            "epoch": 0,
            "model_ema": ema,
            "train_config": (train_cfg or TrainConfig()).to_dict(),
        },
        path,
    )
    return path


def test_untrained_and_saved_tiny_checkpoints_evaluate_identically(tmp_path):
    from kitti_xmodal.model import ModelConfig

    st = _default_sized_store(tmp_path)
    ck = _save_checkpoint(tmp_path / "tiny.pt", ModelConfig.preset("tiny"))
    res = evaluate(
        st,
        "07",
        [ck, "untrained:tiny"],
        tmp_path / "ev",
        EvalConfig(examples=0, random_yaw=True, seed=0, batch=5, roll_clouds=2, roll_ks=(1,)),
        progress=False,
    )
    a, b = res["sequences"]["07"]["tiny"], res["sequences"]["07"]["untrained-tiny"]
    assert a["n_views"] == b["n_views"] == 900 // 30 and a["view_width"] == 200
    # Both are torch.manual_seed(0) + build_model: the same weights, so the same rankings.
    za = np.load(tmp_path / "ev" / "ranking-07-tiny.npz")
    zb = np.load(tmp_path / "ev" / "ranking-07-untrained-tiny.npz")
    np.testing.assert_array_equal(za["index"], zb["index"])
    assert a["speed"]["ms_per_image"] > 0 and a["speed"]["ms_per_cloud"] > 0
    assert set(a["roll_change"]["by_k"]) == {1}


def test_evaluation_uses_the_moving_average_where_the_checkpoint_has_one(tmp_path):
    from kitti_xmodal.model import ModelConfig

    st = _default_sized_store(tmp_path)
    ck = _save_checkpoint(tmp_path / "tiny.pt", ModelConfig.preset("tiny"), ema_seed=1)
    res = evaluate(
        st, "07", [ck, "untrained:tiny"], tmp_path / "ev", EvalConfig(examples=0, seed=1, batch=5), progress=False
    )
    a = res["sequences"]["07"]["tiny"]
    assert a["weights"] == "ema" and a["step"] == 0
    # The average was built like the untrained model of seed 1, the last weights with seed 0.
    za = np.load(tmp_path / "ev" / "ranking-07-tiny.npz")
    zb = np.load(tmp_path / "ev" / "ranking-07-untrained-tiny.npz")
    np.testing.assert_array_equal(za["index"], zb["index"])
    # ... and the last weights (seed 0) rank differently, so the equality above is not a given.
    evaluate(st, "07", ["untrained:tiny"], tmp_path / "ev0", EvalConfig(examples=0, seed=0, batch=5), progress=False)
    assert not np.array_equal(np.load(tmp_path / "ev0" / "ranking-07-untrained-tiny.npz")["score"], za["score"])


def test_single_360_descriptor_baseline_gets_one_view(tmp_path):
    from kitti_xmodal.model import ModelConfig
    from kitti_xmodal.train.config import TrainConfig

    st = _default_sized_store(tmp_path)
    ck = _save_checkpoint(
        tmp_path / "global.pt", ModelConfig.preset("tiny"), TrainConfig(view_width=900, view_stride=900)
    )
    res = evaluate(st, "07", [f"single-360={ck}"], tmp_path / "ev", EvalConfig(examples=0, batch=6), progress=False)
    g = res["sequences"]["07"]["single-360"]  # LABEL=PATH names the row
    assert (g["n_views"], g["view_width"], g["view_stride"]) == (1, 900, 900)


def test_checkpoint_built_for_another_store_layout_is_refused(tmp_path):
    from kitti_xmodal.eval import CheckpointMismatchError
    from kitti_xmodal.model import ModelConfig

    st = _default_sized_store(tmp_path)
    small = ModelConfig.preset("tiny").with_overrides(["store_image_size=[60,300]"])
    ck = _save_checkpoint(tmp_path / "small.pt", small)
    with pytest.raises(CheckpointMismatchError, match=r"stored images 60x300.*holds 120x600"):
        evaluate(st, "07", [ck], tmp_path / "ev", progress=False)
    wide = ModelConfig.preset("paper").with_overrides(["store_range_size=[48,1800]", "range_size=[48,1800]"])
    ck = _save_checkpoint(tmp_path / "wide.pt", wide)
    with pytest.raises(CheckpointMismatchError, match=r"preset .paper.*range images 48x1800.*holds 48x900"):
        evaluate(st, "07", [ck], tmp_path / "ev", progress=False)


def test_view_stride_that_does_not_scale_to_the_model_is_refused(tmp_path):
    from kitti_xmodal.eval import CheckpointMismatchError

    st = _default_sized_store(tmp_path)
    # tiny halves the width (900 -> 450): a stride of 25 stored columns is 12.5 model columns.
    with pytest.raises(CheckpointMismatchError, match="view-stride"):
        evaluate(st, "07", ["untrained:tiny"], tmp_path / "ev", EvalConfig(view_stride=25), progress=False)
    with pytest.raises(ValueError, match="must divide"):
        evaluate(st, "07", ["untrained:tiny"], tmp_path / "ev", EvalConfig(view_stride=31), progress=False)


def test_a_file_that_is_not_a_checkpoint_and_an_unknown_preset_give_clear_errors(tmp_path):
    from kitti_xmodal.errors import XmodalError

    st = _default_sized_store(tmp_path)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00not a checkpoint")
    with pytest.raises(XmodalError, match="junk.pt: not a readable checkpoint"):
        evaluate(st, "07", [junk], tmp_path / "ev", progress=False)
    with pytest.raises(InputError, match="unknown model preset"):
        evaluate(st, "07", ["untrained:huge"], tmp_path / "ev", progress=False)


# ----------------------------------------------------------------------------- the command line


def test_cli_expands_space_separated_lists():
    from kitti_xmodal.cli.eval import _expand_checkpoint_lists

    argv = ["--store", "s.zarr", "--checkpoint", "a.pt", "b.pt", "--seq", "00", "02", "--out", "o", "--random-yaw"]
    assert _expand_checkpoint_lists(argv) == [
        "--store",
        "s.zarr",
        "--checkpoint",
        "a.pt",
        "--checkpoint",
        "b.pt",
        "--seq",
        "00",
        "--seq",
        "02",
        "--out",
        "o",
        "--random-yaw",
    ]


def test_cli_reports_a_missing_store_and_missing_checkpoints_clearly(tmp_path, capsys):
    from kitti_xmodal.cli.eval import main

    with pytest.raises(SystemExit) as e:
        main(
            ["--store", str(tmp_path / "none.zarr"), "--seq", "00", "--untrained", "tiny", "--out", str(tmp_path / "o")]
        )
    assert e.value.code == 2
    assert "none.zarr: no label store here" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--store", str(tmp_path / "none.zarr"), "--seq", "00", "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    assert "--checkpoint" in capsys.readouterr().err


def test_reprojected_scans_at_column_yaws_equal_the_column_roll(tmp_path):
    from kitti_xmodal.config import RangeConfig
    from kitti_xmodal.eval.retrieve import RotatedScans

    rng = np.random.default_rng(5)
    h, w = 8, 900
    xyz = _scan(rng, 4000, h, w)
    velo = tmp_path / "sequences" / "00" / "velodyne"
    velo.mkdir(parents=True)
    np.hstack([xyz, np.zeros((len(xyz), 1))]).astype(np.float32).tofile(velo / "000004.bin")
    cfg = RangeConfig(height=h, width=w, min_range=0.5, max_range=120.0)
    k = 37
    # Rotation by -k·360°/W about z == roll by +k columns (the sign random_yaw_shifts documents).
    scans = RotatedScans(tmp_path, "00", np.array([4, 4]), np.array([0.0, -k * 2 * np.pi / w]), cfg)
    both = scans[0:2]
    assert both.shape == (2, h, w) and (both[0] > 0).sum() > 1000
    np.testing.assert_allclose(both[1], np.roll(both[0], k, axis=1), atol=1e-4)
    # And the unrotated projection agrees with the hand-written reference projection.
    np.testing.assert_allclose(both[0], _project(xyz.astype(np.float32).astype(np.float64), h, w), atol=1e-4)
    with pytest.raises(InputError, match="velodyne folder is missing"):
        RotatedScans(tmp_path, "01", np.array([0]), np.array([0.0]), cfg)


@pytest.mark.parametrize("rule", ["sensor", "clip"])
def test_reprojected_scans_follow_the_stores_fov_rule(tmp_path, rule):
    # Near returns above fov_up and below fov_down (as a real HDL-64E gives within a few metres):
    # the re-projection must drop or clip them as the store's range images did, at any yaw.
    from kitti_xmodal.config import RangeConfig
    from kitti_xmodal.eval.retrieve import RotatedScans

    rng = np.random.default_rng(6)
    h, w = 8, 900
    xyz = _scan(rng, 3000, h, w)
    az = rng.uniform(-np.pi, np.pi, 600)
    el = np.radians(np.r_[rng.uniform(3.3, 8.0, 300), rng.uniform(-35.0, -25.3, 300)])
    d = rng.uniform(0.6, 1.9, 600)  # nearer than every return of _scan (2 m and more)
    extra = np.stack([d * np.cos(el) * np.cos(az), d * np.cos(el) * np.sin(az), d * np.sin(el)], 1)
    xyz = np.concatenate([xyz, extra]).astype(np.float32).astype(np.float64)
    velo = tmp_path / "sequences" / "00" / "velodyne"
    velo.mkdir(parents=True)
    np.hstack([xyz, np.zeros((len(xyz), 1))]).astype(np.float32).tofile(velo / "000004.bin")
    cfg = RangeConfig(height=h, width=w, min_range=0.5, max_range=120.0)
    k = 37
    scans = RotatedScans(tmp_path, "00", np.array([4, 4]), np.array([0.0, -k * 2 * np.pi / w]), cfg, rule)
    both = scans[0:2]
    np.testing.assert_allclose(both[0], _project(xyz, h, w, clip=rule == "clip"), atol=1e-4)
    np.testing.assert_allclose(both[1], np.roll(both[0], k, axis=1), atol=1e-4)
    near = (both[0] > 0) & (both[0] < 2.0)  # only the out-of-window returns are this near
    assert near.sum() > 100 if rule == "clip" else near.sum() == 0
    with pytest.raises(ValueError, match="fov_rule"):
        RotatedScans(tmp_path, "00", np.array([4]), np.array([0.0]), cfg, "wide")


def test_hubness_counts_the_clouds_that_top_every_list():
    from kitti_xmodal.eval.entries import hubness

    # 4 queries over 10 clouds, top 3: clouds 7 and 8 sit in every list, the rest vary.
    idx = np.array([[7, 8, 0], [8, 7, 1], [7, 2, 8], [3, 8, 7]])
    h = hubness(idx, n_db=10, n=3, top=2)
    assert h["top_share"] == pytest.approx(8 / 12)  # 7 and 8 hold 8 of the 12 slots
    assert h["max_query_share"] == 1.0 and h["uniform_share"] == pytest.approx(0.2)
    # every list different: the two most frequent clouds hold 2 of 12 slots
    h = hubness(np.arange(12).reshape(4, 3), n_db=12, n=3, top=2)
    assert h["top_share"] == pytest.approx(2 / 12) and h["max_query_share"] == 0.25
    # padding (-1) is not a cloud; nothing ranked at all gives None
    assert hubness(np.array([[5, -1], [5, -1]]), n_db=6, n=2, top=1)["top_share"] == 1.0
    assert hubness(np.full((2, 3), -1), n_db=6)["top_share"] is None
