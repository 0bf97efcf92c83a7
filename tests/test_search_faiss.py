"""The FAISS multi-view search returns the chunked search's ranking (kitti_xmodal.eval.retrieve)."""

from __future__ import annotations

import json

import numpy as np
import pytest

faiss = pytest.importorskip("faiss")

from kitti_xmodal.eval.recall import rank_clouds  # noqa: E402
from kitti_xmodal.eval.retrieve import dense_cloud_scores, search  # noqa: E402


def _grid_descriptors(rng, shape, levels=64):
    """Random entries on the grid j / levels, |j| <= levels: every inner product of <= 32-d vectors
    is a multiple of 1 / levels² below 2^24 of them, so it is exact in float32 whatever the
    summation order (FAISS, BLAS, einsum). Scores agree bit for bit and ties are real ties."""
    return (rng.integers(-levels, levels + 1, size=shape) / levels).astype(np.float32)


def _normalised(rng, shape):
    x = rng.standard_normal(shape).astype(np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


class _Recorder:
    """Wraps faiss.IndexFlatIP to record the k' of every search call."""

    def __init__(self, monkeypatch):
        self.ks = []
        real = faiss.IndexFlatIP
        rec = self

        class Index(real):
            def search(self, x, k, *a, **kw):
                rec.ks.append(int(k))
                return super().search(x, k, *a, **kw)

        monkeypatch.setattr(faiss, "IndexFlatIP", Index)


def _assert_same(query, views, k, qfid=None, dfid=None, **kw):
    a_i, a_s = search(query, views, k, qfid, dfid)
    b_i, b_s = search(query, views, k, qfid, dfid, index="faiss", **kw)
    assert b_i.dtype == np.int64 and b_s.dtype == np.float32
    np.testing.assert_array_equal(b_i, a_i)
    np.testing.assert_array_equal(b_s, a_s)
    return b_i, b_s


# ----------------------------------------------------------------------------- exact descriptors


@pytest.mark.parametrize(
    "nd, nv, d, nq, k",
    [
        (1, 1, 4, 3, 1),
        (5, 3, 8, 7, 4),
        (5, 3, 8, 7, 5),
        (5, 3, 8, 7, 9),  # k >= clouds - 1
        (37, 4, 16, 23, 12),
        (120, 6, 32, 41, 50),
        (300, 2, 8, 70, 10),
    ],
)
@pytest.mark.parametrize("remove_own", [False, True])
def test_faiss_equals_chunked_search_on_exact_descriptors(nd, nv, d, nq, k, remove_own):
    rng = np.random.default_rng(nd * 1000 + k)
    views = _grid_descriptors(rng, (nd, nv, d))
    query = _grid_descriptors(rng, (nq, d))
    qfid = dfid = None
    if remove_own:
        dfid = rng.permutation(nd + nq)[:nd]
        qfid = rng.permutation(nd + nq)[:nq]
        m = min(nq, nd)
        qfid[:m] = dfid[rng.permutation(nd)[:m]]  # most queries have their own cloud in the database
        for i in range(m):  # ... and it is their best match
            query[i] = views[np.flatnonzero(dfid == qfid[i])[0], 0]
    idx, sc = _assert_same(query, views, k, qfid, dfid, query_block=16, cloud_block=7)
    assert idx.shape == (nq, min(k, nd))
    if remove_own:
        for i in range(nq):
            assert not np.isin(dfid[idx[i][idx[i] >= 0]], qfid[i]).any()
        if k >= nd and nq <= nd:
            assert (idx[:, -1] == -1).all() and np.isneginf(sc[:, -1]).all()


def test_faiss_equals_dense_ranking_with_ties_and_removal():
    """The case of tests/test_eval.py: duplicate clouds and views, so the tie rule decides."""
    rng = np.random.default_rng(3)
    nd, nv, d, nq = 37, 4, 16, 23
    views = (rng.integers(-2, 3, size=(nd, nv, d)) / 4.0).astype(np.float32)
    views[20] = views[3]
    views[21, 2] = views[3, 0]
    query = (rng.integers(-2, 3, size=(nq, d)) / 4.0).astype(np.float32)
    query[5] = views[3, 1]
    qfid = rng.permutation(60)[:nq]
    dfid = rng.permutation(60)[:nd]
    dfid[:5] = qfid[:5]
    dense, dense_s = rank_clouds(dense_cloud_scores(query, views), qfid, dfid, 12)
    idx, sc = search(query, views, 12, qfid, dfid, first_views=3, index="faiss")
    np.testing.assert_array_equal(idx, dense)
    np.testing.assert_array_equal(sc, dense_s.astype(np.float32))
    assert idx[5, 0] == 3 and idx[5, 1] == 20  # tied duplicates: ascending cloud index


def test_all_scores_tied_ranks_by_cloud_index(monkeypatch):
    """A collapsed model: every view scores the same, so even the default k' grows to every view."""
    rec = _Recorder(monkeypatch)
    nd, nv, d = 30, 5, 8
    views = np.zeros((nd, nv, d), np.float32)
    views[..., 0] = 1.0
    query = np.zeros((6, d), np.float32)
    query[:, 0] = 1.0
    fid = np.arange(nd)
    idx, sc = _assert_same(query, views, 10, fid[:6], fid)
    assert idx[0].tolist() == list(range(1, 11)) and idx[3].tolist() == [0, 1, 2] + list(range(4, 11))
    assert rec.ks[0] == 11 * nv + 1 and max(rec.ks) == nd * nv


def test_default_k_prime_needs_no_growth_without_ties(monkeypatch):
    rec = _Recorder(monkeypatch)
    rng = np.random.default_rng(2)
    views, query = _normalised(rng, (60, 6, 16)), _normalised(rng, (9, 16))
    _, sc = search(query, views, 5, np.arange(9), np.arange(60), index="faiss")
    assert rec.ks == [6 * 6 + 1] and np.isfinite(sc).all()


def test_k_prime_grows_when_one_cloud_owns_the_top_views(monkeypatch):
    """Cloud 7's 40 views all beat every other cloud, and the query's own cloud 2 is next: the first
    k' = 4 views name one cloud, so k' must double (past the 80 views of clouds 7 and 2) until
    k = 5 clouds other than the query's own appear."""
    rec = _Recorder(monkeypatch)
    rng = np.random.default_rng(5)
    nd, nv, d = 50, 40, 16
    views = _grid_descriptors(rng, (nd, nv, d)) / 4
    views[7, :, 0] = 1.0 + np.arange(nv) / 64  # all distinct, all above the rest
    views[2, :, 0] = 0.75  # the first query's own cloud, next best
    query = np.zeros((2, d), np.float32)
    query[:, 0] = 1.0
    qfid = np.array([2, 99])
    idx, _ = _assert_same(query, views, 5, qfid, np.arange(nd), first_views=4)
    assert idx[0, 0] == 7 and 2 not in idx[0] and idx[1, :2].tolist() == [7, 2]
    assert rec.ks[0] == 4 and max(rec.ks) >= 128 and rec.ks == sorted(rec.ks) and max(rec.ks) <= nd * nv


def test_only_queries_that_lack_clouds_are_searched_again(monkeypatch):
    calls = []
    real = faiss.IndexFlatIP

    class Index(real):
        def search(self, x, k, *a, **kw):
            calls.append((len(x), int(k)))
            return super().search(x, k, *a, **kw)

    monkeypatch.setattr(faiss, "IndexFlatIP", Index)
    nd, nv, d = 20, 8, 4
    views = np.zeros((nd, nv, d), np.float32)
    views[:, 0, 1] = np.arange(nd) / 32  # view 0 of each cloud: clouds ordered along axis 1
    views[0, :, 0] = 1.0 + np.arange(nv) / 32  # cloud 0 owns the top views of an axis-0 query
    query = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 1, 0, 0]], np.float32)
    _assert_same(query, views, 3, first_views=8)
    # The axis-1 queries have 8 distinct clouds in their first 8 views and are done at once; the
    # axis-0 query sees only cloud 0, then ties at 0, and alone grows k' up to every view.
    assert calls == [(3, 8), (1, 16), (1, 32), (1, 64), (1, 128), (1, nd * nv)]


# ----------------------------------------------------------------------------- float descriptors


@pytest.mark.parametrize("nd, nv, d, nq, k", [(40, 3, 32, 30, 10), (200, 8, 64, 64, 50), (9, 4, 16, 12, 20)])
def test_faiss_equals_chunked_search_on_normalised_float_descriptors(nd, nv, d, nq, k):
    """Real float32 descriptors: FAISS and NumPy sum in other orders, so scores agree to ~1e-7, and
    indices must agree exactly wherever the ranking is not decided by such rounding: on every
    query whose scores around the top k are more than 1e-5 apart."""
    rng = np.random.default_rng(nd + k)
    views = _normalised(rng, (nd, nv, d))
    query = _normalised(rng, (nq, d))
    fid = np.arange(max(nd, nq))
    qfid, dfid = fid[:nq], fid[:nd]
    a_i, a_s = search(query, views, k, qfid, dfid)
    b_i, b_s = search(query, views, k, qfid, dfid, query_block=7, first_views=2, index="faiss")
    np.testing.assert_allclose(b_s, a_s, rtol=0, atol=1e-5)
    exact = np.einsum("qc,dvc->qdv", query.astype(np.float64), views.astype(np.float64)).max(axis=2)
    exact[qfid[:, None] == dfid[None, :]] = -np.inf
    top = -np.sort(-exact, axis=1)[:, : min(k, nd) + 1]
    top = top[:, np.isfinite(top).all(axis=0)]
    separated = (np.diff(-top, axis=1) > 1e-5).all(axis=1)
    assert separated.mean() > 0.5  # the check below is not vacuous
    np.testing.assert_array_equal(b_i[separated], a_i[separated])
    # Near-tied rows may swap near-tied clouds only: the same clouds up to the last near-tie.
    for i in np.flatnonzero(~separated):
        np.testing.assert_allclose(exact[i, b_i[i][b_i[i] >= 0]], exact[i, a_i[i][a_i[i] >= 0]], atol=1e-5)


def test_faiss_reads_a_memmap_and_rejects_bad_shapes(tmp_path):
    rng = np.random.default_rng(1)
    views = _grid_descriptors(rng, (11, 3, 8))
    mm = np.lib.format.open_memmap(tmp_path / "v.npy", mode="w+", dtype=np.float32, shape=views.shape)
    mm[:] = views
    query = _grid_descriptors(rng, (5, 8))
    _assert_same(query, mm, 4, cloud_block=4)
    with pytest.raises(ValueError, match="views"):
        search(np.zeros((2, 8), np.float32), np.zeros((3, 2, 4), np.float32), 1, index="faiss")
    with pytest.raises(ValueError, match="k >= 1"):
        search(query, views, 0, index="faiss")


def test_missing_faiss_names_the_package(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "faiss", None)  # `import faiss` now fails as if it were not installed
    with pytest.raises(ImportError, match=r"faiss-cpu.*kitti-xmodal\[faiss\]|kitti-xmodal\[faiss\].*faiss-cpu"):
        search(np.eye(2, dtype=np.float32), np.eye(2, dtype=np.float32)[:, None], 1, index="faiss")


# ----------------------------------------------------------------------------- evaluate and the CLI


def test_evaluate_with_the_faiss_index_gives_the_chunked_results(tmp_path):
    from test_eval import STRIDE, _CodeModel, _FakeStore, _lm

    from kitti_xmodal.eval import EvalConfig, evaluate

    st = _FakeStore(tmp_path / "fake.zarr")
    runs = {
        index: evaluate(
            st,
            "07",
            [_lm("good", _CodeModel(), "k-good")],
            tmp_path / index,
            EvalConfig(view_stride=STRIDE, random_yaw=True, seed=3, batch=12, examples=0, index=index),
            progress=False,
        )
        for index in ("chunked", "faiss")
    }
    on_disk = json.loads((tmp_path / "faiss" / "results.json").read_text())
    assert on_disk["settings"]["index"] == "faiss" and runs["chunked"]["settings"]["index"] == "chunked"
    c, f = runs["chunked"]["sequences"]["07"]["good"], runs["faiss"]["sequences"]["07"]["good"]
    assert f["standard"] == c["standard"] and f["random_yaw"] == c["random_yaw"]
    a = np.load(tmp_path / "chunked" / "ranking-07-good.npz")
    b = np.load(tmp_path / "faiss" / "ranking-07-good.npz")
    np.testing.assert_array_equal(a["index"], b["index"])
    np.testing.assert_array_equal(a["score"], b["score"])


def test_evaluate_and_cli_reject_an_unknown_index(tmp_path, capsys):
    from test_eval import _CodeModel, _FakeStore, _lm

    from kitti_xmodal.cli.eval import main
    from kitti_xmodal.eval import EvalConfig, evaluate

    with pytest.raises(ValueError, match="index='annoy' must be one of 'chunked', 'faiss'"):
        evaluate(
            _FakeStore(tmp_path / "fake.zarr"),
            "07",
            [_lm("a", _CodeModel(), "k")],
            tmp_path / "ev",
            EvalConfig(index="annoy"),
            progress=False,
        )
    with pytest.raises(SystemExit) as e:
        main(
            [
                "--store",
                str(tmp_path / "none.zarr"),
                "--seq",
                "00",
                "--untrained",
                "tiny",
                "--out",
                str(tmp_path / "o"),
                "--index",
                "annoy",
            ]
        )
    assert e.value.code == 2  # a bad setting is bad input
    assert "index='annoy' must be one of 'chunked', 'faiss'" in capsys.readouterr().err
