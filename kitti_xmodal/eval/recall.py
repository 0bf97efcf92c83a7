"""Recall@N of cross-modal retrieval (docs/paper-notes.md §8 and the evaluation protocol), pure NumPy.

Protocol, as the paper states it and as settled here:

- The database is every cloud of a sequence; the queries are every image of the same sequence.
- The cloud that carries the query's own frame id is removed from that query's candidates, since
  it was taken where the image was taken and would make R@1 trivial.
- A cloud's score is the best score over its views (multi-view matching: a cloud is a candidate
  as soon as any of its views matches).
- A query succeeds at N when any of its top-N clouds lies within ``threshold`` metres (10 m) of
  the query camera.
- R@1% uses N = 1% of the database size, rounded half up, and at least 1 (see
  :func:`one_percent_n`).

Deterministic ties: clouds are ranked by descending score and, among equal scores, by ascending
cloud index (database row). Rankings therefore do not depend on the sort algorithm, the number
of chunks in a search, or the platform; :mod:`kitti_xmodal.eval.retrieve` follows the same rule so
that its chunked search returns exactly the dense ranking.

Queries without any database cloud within the threshold (after the removal of their own cloud)
cannot succeed whatever the model does; they are left out of the denominator and counted in
``queries_without_positive``, so that a sparse route does not lower every model's recall alike.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

__all__ = [
    "one_percent_n",
    "cloud_scores",
    "rank_clouds",
    "positives_within",
    "recall_from_ranking",
    "recall_at_n",
    "chance_recall",
]


def one_percent_n(db_size: int) -> int:
    """N of R@1%: 1% of the database size rounded half up, never below 1.

    Half up (not Python's round-half-to-even) so that 150 clouds give 2 and 250 give 3, which is
    what a reader computes by hand. Small maps (< 150 clouds) give N = 1, i.e. R@1% = R@1.
    """
    if db_size < 0:
        raise ValueError(f"database size must be >= 0, got {db_size}")
    return max(1, int(math.floor(db_size / 100.0 + 0.5)))


def cloud_scores(scores: np.ndarray) -> np.ndarray:
    """Reduce view scores (Q, D, n_v) to cloud scores (Q, D) by the max over views; (Q, D) passes through."""
    scores = np.asarray(scores)
    if scores.ndim == 3:
        if scores.shape[2] == 0:
            raise ValueError("view score matrix has zero views per cloud")
        return scores.max(axis=2)
    if scores.ndim != 2:
        raise ValueError(f"scores must be (Q, D) or (Q, D, n_v), got shape {scores.shape}")
    return scores


def _exclusion_mask(query_frame_id: np.ndarray, db_frame_id: np.ndarray) -> np.ndarray:
    return np.asarray(query_frame_id)[:, None] == np.asarray(db_frame_id)[None, :]


def rank_clouds(
    scores: np.ndarray,
    query_frame_id: Sequence[int] | np.ndarray,
    db_frame_id: Sequence[int] | np.ndarray,
    k: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Top-k clouds per query from a dense score matrix, with the query's own frame removed.

    Args:
        scores: (Q, D) cloud scores or (Q, D, n_v) view scores, higher = more similar.
        query_frame_id: (Q,) frame id of each query image.
        db_frame_id: (D,) frame id of each database cloud.
        k: how many to keep; clipped to the number of candidates.

    Returns:
        (index (Q, k') int64, score (Q, k') float64) with k' = min(k, D). Removed clouds get score
        -inf and index -1 where they would otherwise fill the list (a query whose whole database
        is removed).
    """
    s = cloud_scores(scores).astype(np.float64, copy=True)
    q, d = s.shape
    qf = np.asarray(query_frame_id)
    df = np.asarray(db_frame_id)
    if qf.shape != (q,) or df.shape != (d,):
        raise ValueError(f"frame ids must be ({q},) and ({d},), got {qf.shape} and {df.shape}")
    if np.isnan(s).any():
        raise ValueError("score matrix contains NaN")
    excluded = _exclusion_mask(qf, df)
    s[excluded] = -np.inf
    k = min(int(k), d)
    # A stable sort of the negated scores keeps equal scores in ascending cloud order: the tie rule.
    order = np.argsort(-s, axis=1, kind="stable")[:, :k]
    top = np.take_along_axis(s, order, axis=1)
    removed = np.take_along_axis(excluded, order, axis=1)
    order = np.where(removed, -1, order)
    return order.astype(np.int64), top


def _positive_counts(query_pos, db_pos, threshold, query_frame_id=None, db_frame_id=None):
    """(p, c): per query, admissible clouds within ``threshold`` (inclusive) and admissible clouds in all.

    A KD-tree keeps this O((Q + D) log D) in time and O(Q + D) in memory, so it scales with the
    chunked search rather than needing a Q x D distance matrix.
    """
    from scipy.spatial import cKDTree

    qp = np.asarray(query_pos, dtype=np.float64)
    dp = np.asarray(db_pos, dtype=np.float64)
    if len(dp) == 0:
        return np.zeros(len(qp), np.int64), np.zeros(len(qp), np.int64)
    # A hair above the threshold so that "within" is inclusive, as in recall_from_ranking.
    p = np.asarray(cKDTree(dp).query_ball_point(qp, threshold * (1 + 1e-12), return_length=True), dtype=np.int64)
    c = np.full(len(qp), len(dp), dtype=np.int64)
    if query_frame_id is not None and db_frame_id is not None:
        qf, df = np.asarray(query_frame_id), np.asarray(db_frame_id)
        order = np.argsort(df, kind="stable")
        sorted_df = df[order]
        lo = np.searchsorted(sorted_df, qf, side="left")
        hi = np.searchsorted(sorted_df, qf, side="right")
        for i in np.flatnonzero(hi > lo):  # queries whose own frame is in the database
            own = order[lo[i] : hi[i]]
            c[i] -= len(own)
            p[i] -= int((((dp[own] - qp[i]) ** 2).sum(-1) <= threshold * threshold).sum())
    return p, c


def positives_within(
    query_pos: np.ndarray,
    db_pos: np.ndarray,
    threshold: float,
    query_frame_id: np.ndarray | None = None,
    db_frame_id: np.ndarray | None = None,
) -> np.ndarray:
    """(Q,) bool: does the query have at least one admissible cloud within ``threshold`` metres?"""
    p, _ = _positive_counts(query_pos, db_pos, threshold, query_frame_id, db_frame_id)
    return p > 0


def recall_from_ranking(
    ranked: np.ndarray,
    query_pos: np.ndarray,
    db_pos: np.ndarray,
    ns: Iterable[int] = (1, 5, 10),
    threshold: float = 10.0,
    query_frame_id: np.ndarray | None = None,
    db_frame_id: np.ndarray | None = None,
    db_size: int | None = None,
) -> dict:
    """Recall@N from ranked cloud indices (Q, K) (-1 = no candidate), positions in metres.

    ``ns`` larger than K are an error: a ranking of K clouds says nothing about rank K+1. The
    result also holds ``"R@1%"`` (with ``"n_1pct"``) when the ranking is long enough.

    Returns a dict: ``recall`` {N: fraction}, ``curve`` (list over N = 1..K), ``"R@1%"``,
    ``n_1pct``, ``queries`` (counted), ``queries_without_positive``, ``hit_rank`` (Q,) int, the
    1-based rank of the first correct cloud (0 = none in the list; -1 = query left out).
    """
    ranked = np.asarray(ranked)
    qp = np.asarray(query_pos, dtype=np.float64)
    dp = np.asarray(db_pos, dtype=np.float64)
    if ranked.ndim != 2 or ranked.shape[0] != len(qp):
        raise ValueError(f"ranking must be (Q={len(qp)}, K), got shape {ranked.shape}")
    if qp.ndim != 2 or qp.shape[1] != 3 or dp.ndim != 2 or dp.shape[1] != 3:
        raise ValueError(f"positions must be (Q, 3) and (D, 3), got {qp.shape} and {dp.shape}")
    if threshold <= 0:
        raise ValueError(f"threshold must be > 0 metres, got {threshold}")
    kk = ranked.shape[1]
    ns = sorted({int(n) for n in ns})
    if any(n < 1 for n in ns):
        raise ValueError(f"N must be >= 1, got {ns}")
    if ns and ns[-1] > kk:
        raise ValueError(f"Recall@{ns[-1]} needs a ranking of at least {ns[-1]} clouds, got {kk}")
    db_size = len(dp) if db_size is None else int(db_size)

    valid = ranked >= 0
    safe = np.where(valid, ranked, 0)
    dist2 = ((dp[safe] - qp[:, None, :]) ** 2).sum(-1)
    hit = valid & (dist2 <= threshold * threshold)
    has_pos = positives_within(qp, dp, threshold, query_frame_id, db_frame_id)

    first = np.where(hit.any(axis=1), hit.argmax(axis=1) + 1, 0)
    hit_rank = np.where(has_pos, first, -1)
    counted = int(has_pos.sum())

    def at(n: int) -> float:
        if counted == 0:
            return float("nan")
        return float(((hit_rank >= 1) & (hit_rank <= n)).sum() / counted)

    curve = [at(n) for n in range(1, kk + 1)]
    n1 = one_percent_n(db_size)
    return {
        "recall": {n: at(n) for n in ns},
        "curve": curve,
        "R@1%": at(n1) if n1 <= kk else None,
        "n_1pct": n1,
        "queries": counted,
        "queries_without_positive": int(len(qp) - counted),
        "threshold": float(threshold),
        "hit_rank": hit_rank,
    }


def recall_at_n(
    scores: np.ndarray,
    query_pos: np.ndarray,
    db_pos: np.ndarray,
    query_frame_id: np.ndarray,
    db_frame_id: np.ndarray,
    ns: Iterable[int] = (1, 5, 10),
    threshold: float = 10.0,
) -> dict:
    """Recall@N (and R@1%) of a dense score matrix: the reference the chunked search must match.

    Args:
        scores: (Q, D) cloud scores or (Q, D, n_v) view scores (max over views taken), higher is better.
        query_pos: (Q, 3) query camera centres, metres.
        db_pos: (D, 3) database camera centres (the camera pose of the cloud's frame), metres.
        query_frame_id, db_frame_id: frame ids; a query's own frame is removed from its candidates.
        ns: the N to report.
        threshold: success radius in metres.

    Returns: see :func:`recall_from_ranking`.
    """
    s = cloud_scores(scores)
    ns = sorted({int(n) for n in ns})
    d = s.shape[1]
    k = max([one_percent_n(d), *ns]) if ns else one_percent_n(d)
    if k > d:
        raise ValueError(f"Recall@{k} asked of a database of {d} clouds")
    ranked, _ = rank_clouds(s, query_frame_id, db_frame_id, k)
    return recall_from_ranking(
        ranked,
        query_pos,
        db_pos,
        ns=ns,
        threshold=threshold,
        query_frame_id=query_frame_id,
        db_frame_id=db_frame_id,
        db_size=d,
    )


def chance_recall(
    query_pos: np.ndarray,
    db_pos: np.ndarray,
    query_frame_id: np.ndarray,
    db_frame_id: np.ndarray,
    max_n: int = 50,
    threshold: float = 10.0,
) -> dict:
    """Expected Recall@N (N = 1..max_n) of a uniformly random ranking: the floor any model must beat.

    A query with p admissible positives among c candidates misses with a random top-N list with
    probability C(c - p, N) / C(c, N) = prod_{i<N} (c - p - i) / (c - i). On small maps with
    revisits this floor is high (every neighbour within 10 m counts), which is why a number
    without it is hard to read. Queries without positives are left out, as in the metric.
    """
    dp = np.asarray(db_pos, dtype=np.float64)
    p, c = _positive_counts(query_pos, dp, threshold, query_frame_id, db_frame_id)
    p, c = p.astype(np.float64), c.astype(np.float64)
    keep = p > 0
    p, c = p[keep], c[keep]
    max_n = int(min(max_n, c.min())) if len(c) else 0
    miss = np.ones(len(p))
    curve = []
    for i in range(max_n):
        miss *= np.clip((c - p - i) / (c - i), 0.0, 1.0)
        curve.append(float(1.0 - miss.mean()) if len(p) else float("nan"))
    n1 = one_percent_n(len(dp))

    def at(n):
        return curve[n - 1] if n <= len(curve) else None

    return {
        "R@1": at(1),
        "R@5": at(5),
        "R@10": at(10),
        "R@1%": at(n1),
        "n_1pct": n1,
        "curve": curve,
        "queries": int(keep.sum()),
    }
