"""Recall@N on hand-made cases whose answers are worked out by hand in each test."""

from __future__ import annotations

import numpy as np
import pytest

from kitti_xmodal.eval.recall import (
    cloud_scores,
    one_percent_n,
    rank_clouds,
    recall_at_n,
    recall_from_ranking,
)


def _line(n, step=20.0):
    """n camera centres 20 m apart on the x axis, so no two distinct places are within 10 m."""
    return np.stack([np.arange(n) * step, np.zeros(n), np.zeros(n)], axis=1)


def test_own_frame_is_removed_even_when_it_scores_best():
    # Database: clouds 0, 1, 2 at x = 0, 0 (revisit: a second pass at the same spot), 40.
    db = np.array([[0.0, 0, 0], [3.0, 0, 0], [40.0, 0, 0]])
    db_fid = np.array([10, 11, 12])
    # One query, frame 10, at x = 0. Its own cloud 0 has the best score; without removal R@1 = 1
    # for a trivial reason. After removal the ranking is cloud 2 (0.8, 40 m away: wrong), then 1.
    q = db[:1]
    q_fid = np.array([10])
    scores = np.array([[0.99, 0.5, 0.8]])
    r = recall_at_n(scores, q, db, q_fid, db_fid, ns=(1, 2))
    assert r["recall"][1] == 0.0
    assert r["recall"][2] == 1.0
    assert r["hit_rank"].tolist() == [2]
    ranked, _ = rank_clouds(scores, q_fid, db_fid, k=3)
    assert ranked.tolist() == [[2, 1, -1]]  # the removed cloud never fills a slot


def test_removal_is_by_frame_id_not_by_row():
    # The database rows are in another order than the queries: removal must follow frame ids.
    db = np.array([[0.0, 0, 0], [5.0, 0, 0]])
    db_fid = np.array([7, 3])
    q = np.array([[5.0, 0, 0]])  # frame 3 sits at row 1 of the database
    scores = np.array([[0.1, 0.9]])
    r = recall_at_n(scores, q, db, np.array([3]), db_fid, ns=(1,))
    # Cloud of frame 3 removed; the only candidate is frame 7, 5 m away: a hit.
    assert r["recall"][1] == 1.0


def test_ties_rank_by_ascending_cloud_index():
    db = _line(4)
    db[3] = [1.0, 0, 0]  # cloud 3 is the only one near the query (x = 0)
    db_fid = np.arange(100, 104)
    q = np.array([[0.0, 0, 0]])
    # Clouds 1, 2, 3 tie at 0.7. Tie rule: ascending index, so the list is 1, 2, 3, 0.
    scores = np.array([[0.2, 0.7, 0.7, 0.7]])
    ranked, top = rank_clouds(scores, np.array([99]), db_fid, k=4)
    assert ranked.tolist() == [[1, 2, 3, 0]]
    r = recall_at_n(scores, q, db, np.array([99]), db_fid, ns=(1, 2, 3))
    assert (r["recall"][1], r["recall"][2], r["recall"][3]) == (0.0, 0.0, 1.0)
    # The same answer whatever order the input came in: reversing the clouds reverses indices.
    ranked_rev, _ = rank_clouds(scores[:, ::-1], np.array([99]), db_fid[::-1], k=4)
    assert ranked_rev.tolist() == [[0, 1, 2, 3]]


def test_multi_view_max_decides_the_cloud_score():
    db = _line(3)
    db_fid = np.arange(3)
    q = np.array([[40.0, 0, 0]])  # at cloud 2
    # Views (Q=1, D=3, n_v=3): cloud 2 has a poor mean but one excellent view, which must win.
    views = np.array([[[0.6, 0.6, 0.6], [0.5, 0.7, 0.1], [0.0, 0.95, 0.0]]])
    assert cloud_scores(views).tolist() == [[0.6, 0.7, 0.95]]
    r = recall_at_n(views, q, db, np.array([-1]), db_fid, ns=(1,))
    assert r["recall"][1] == 1.0
    # With the mean instead of the max, cloud 2 would rank last: the test discriminates.
    r_mean = recall_at_n(views.mean(axis=2), q, db, np.array([-1]), db_fid, ns=(1, 2))
    assert r_mean["recall"][2] == 0.0


def test_threshold_is_inclusive_and_in_metres():
    db = np.array([[10.0, 0, 0], [0.0, 10.0001, 0]])
    q = np.zeros((1, 3))
    s1 = np.array([[0.9, 0.1]])
    s2 = np.array([[0.1, 0.9]])
    fid = np.array([5, 6])
    assert recall_at_n(s1, q, db, np.array([0]), fid, ns=(1,), threshold=10.0)["recall"][1] == 1.0
    assert recall_at_n(s2, q, db, np.array([0]), fid, ns=(1,), threshold=10.0)["recall"][1] == 0.0
    assert recall_at_n(s2, q, db, np.array([0]), fid, ns=(1,), threshold=10.5)["recall"][1] == 1.0


@pytest.mark.parametrize(
    "size, n",
    [
        (0, 1),
        (1, 1),
        (49, 1),
        (99, 1),
        (100, 1),
        (149, 1),
        (150, 2),
        (151, 2),
        (249, 2),
        (250, 3),
        (4541, 45),
        (4550, 46),
        (1_000_000, 10_000),
    ],
)
def test_one_percent_rule_rounds_half_up_and_is_at_least_one(size, n):
    assert one_percent_n(size) == n


def test_r_at_1pct_on_a_small_map_equals_r_at_1():
    # 30 clouds: 1% is 0.3, so R@1% uses N = 1. A query whose right answer is at rank 2 counts
    # for R@2 but not for R@1%.
    n = 30
    db = _line(n)
    fid = np.arange(n)
    q = db[[5]]
    scores = np.zeros((1, n))
    scores[0, 29] = 2.0  # rank 1: cloud 29, 480 m away
    scores[0, 5] = 1.0  # rank 2: cloud 5, the right place
    ranked, _ = rank_clouds(scores, np.array([-1]), fid, k=n)
    assert ranked[0, 0] == 29
    r = recall_at_n(scores, q, db, np.array([-1]), fid, ns=(1, 5))
    assert r["n_1pct"] == 1
    assert r["R@1%"] == r["recall"][1] == 0.0
    assert r["hit_rank"][0] == 2 and r["recall"][5] == 1.0


def test_r_at_1pct_uses_rounded_n_on_a_larger_map():
    # 250 clouds: N = 3. The right cloud at rank 3 counts; at rank 4 it does not.
    n = 250
    db = _line(n)
    fid = np.arange(n)
    q = db[[0]]
    s3 = np.zeros(n)
    s3[1], s3[2], s3[3] = 5.0, 4.0, 3.0  # three wrong clouds (20-60 m away) at the top
    s3[0] = 3.5  # the right cloud third
    r3 = recall_at_n(s3[None], q, db, np.array([-1]), fid, ns=(1,))
    assert r3["n_1pct"] == 3 and r3["hit_rank"][0] == 3 and r3["R@1%"] == 1.0
    s4 = s3.copy()
    s4[0] = 2.5  # the right cloud fourth
    r4 = recall_at_n(s4[None], q, db, np.array([-1]), fid, ns=(1, 5))
    assert r4["hit_rank"][0] == 4 and r4["R@1%"] == 0.0


def test_queries_without_any_positive_are_left_out_and_counted():
    db = _line(3)
    fid = np.arange(3)
    q = np.array([[0.0, 0, 0], [1000.0, 0, 0]])  # the second query is nowhere near the map
    scores = np.array([[0.9, 0.1, 0.0], [0.9, 0.1, 0.0]])
    r = recall_at_n(scores, q, db, np.array([-1, -2]), fid, ns=(1,))
    assert r["queries"] == 1 and r["queries_without_positive"] == 1
    assert r["recall"][1] == 1.0
    assert r["hit_rank"].tolist() == [1, -1]


def test_a_query_whose_only_neighbour_is_itself_has_no_positive():
    db = _line(3)
    fid = np.arange(3)
    r = recall_at_n(np.eye(3), db, db, fid, fid, ns=(1,))
    # Places are 20 m apart: once its own cloud is removed no query has a positive.
    assert r["queries"] == 0 and np.isnan(r["recall"][1])


def test_recall_fractions_over_several_queries_and_the_curve():
    db = _line(5)
    fid = np.arange(5)
    q = db.copy()
    qfid = fid + 100  # not in the database: nothing removed
    # Query i's right cloud is i; hand-made ranks: 1, 1, 2, 3, 5.
    scores = np.zeros((5, 5))
    ranks = [1, 1, 2, 3, 5]
    for i, r in enumerate(ranks):
        others = [j for j in range(5) if j != i]
        order = others[: r - 1] + [i] + others[r - 1 :]
        for pos, j in enumerate(order):
            scores[i, j] = 1.0 - 0.1 * pos
    res = recall_at_n(scores, q, db, qfid, fid, ns=(1, 2, 3, 5))
    assert res["hit_rank"].tolist() == ranks
    assert res["recall"] == {1: 0.4, 2: 0.6, 3: 0.8, 5: 1.0}
    assert res["curve"] == [0.4, 0.6, 0.8, 0.8, 1.0]


def test_bad_inputs_give_clear_errors():
    db = _line(3)
    fid = np.arange(3)
    with pytest.raises(ValueError, match="at least 5"):
        recall_from_ranking(np.zeros((1, 3), int), db[:1], db, ns=(5,))
    with pytest.raises(ValueError, match="NaN"):
        rank_clouds(np.full((1, 3), np.nan), fid[:1], fid, 1)
    with pytest.raises(ValueError, match="Q, D"):
        cloud_scores(np.zeros(3))
    with pytest.raises(ValueError, match="database of 3"):
        recall_at_n(np.zeros((1, 3)), db[:1], db, fid[:1], fid, ns=(10,))


def test_chance_recall_matches_the_hypergeometric_formula():
    from kitti_xmodal.eval.recall import chance_recall

    # 10 clouds on a line 20 m apart; queries at cloud 0 and cloud 1 positions + 1 m, not in the
    # database. Query 0 has p = 1 positive of c = 10; query 1 also 1 of 10.
    db = _line(10)
    q = db[:2] + [1.0, 0, 0]
    r = chance_recall(q, db, np.array([-1, -2]), np.arange(10), max_n=10)
    # P(hit in top N) = N / 10 for p = 1.
    np.testing.assert_allclose(r["curve"], np.arange(1, 11) / 10)
    # With its own frame removed and two positives: c = 9, p = 2: R@1 = 2/9, R@2 = 1 - (7/9)(6/8).
    db2 = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]] + [[20.0 * i, 0, 0] for i in range(1, 8)])
    r2 = chance_recall(db2[:1], db2, np.array([0]), np.arange(10), max_n=3)
    np.testing.assert_allclose(r2["curve"][:2], [2 / 9, 1 - (7 / 9) * (6 / 8)])


def test_positive_counts_equal_brute_force_with_duplicated_and_missing_frame_ids():
    from kitti_xmodal.eval.recall import _positive_counts

    rng = np.random.default_rng(2)
    db = rng.uniform(0, 60, (300, 3)) * [1, 1, 0]
    q = rng.uniform(0, 60, (80, 3)) * [1, 1, 0]
    dfid = rng.integers(0, 200, 300)  # some ids repeat (two clouds of one frame), some absent
    qfid = rng.integers(0, 200, 80)
    p, c = _positive_counts(q, db, 10.0, qfid, dfid)
    d = np.linalg.norm(q[:, None] - db[None], axis=-1)
    adm = qfid[:, None] != dfid[None]
    assert np.array_equal(p, ((d <= 10.0) & adm).sum(1))
    assert np.array_equal(c, adm.sum(1))
