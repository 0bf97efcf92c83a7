"""Descriptors of a sequence and the chunked multi-view search.

Search: a query's score for a cloud is the best inner product (cosine, descriptors are
L2-normalised) over the cloud's views. The database is visited in blocks of clouds, and queries in
blocks of images, so that the largest temporary is (query block) x (cloud block x n_v) floats,
whatever the map size: a map of a million view descriptors (33k clouds x 30 views x 256 floats
= 1 GB of descriptors) is searched with about 64 MB of scratch at the default block sizes. A
running top-k per query is merged block by block with the tie rule of
:mod:`kitti_xmodal.eval.recall` (descending score, then ascending cloud index), so the chunked
result equals the dense ranking exactly. ``search(..., index="faiss")`` returns the same ranking
from a FAISS exact inner-product index (optional ``faiss-cpu``).

Descriptors: images and range images are read from the store in contiguous batches, encoded
under ``torch.no_grad``, and timed per item for the speed figure.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..progress import Bars

__all__ = [
    "search",
    "SEARCH_INDEXES",
    "dense_cloud_scores",
    "random_yaw_shifts",
    "roll_columns",
    "encode_images",
    "encode_clouds",
    "view_roll_change",
    "random_yaw_angles",
    "RotatedScans",
]


def dense_cloud_scores(query: np.ndarray, views: np.ndarray) -> np.ndarray:
    """(Q, D) best-view inner products of query descriptors (Q, d) against views (D, n_v, d)."""
    q = np.asarray(query, dtype=np.float32)
    v = np.asarray(views, dtype=np.float32)
    return np.einsum("qc,dvc->qdv", q, v).max(axis=2)


def _merge_topk(idx_a, s_a, idx_b, s_b, k):
    idx = np.concatenate([idx_a, idx_b], axis=1)
    s = np.concatenate([s_a, s_b], axis=1)
    # lexsort's last key is primary: descending score, then ascending cloud index.
    order = np.lexsort((idx, -s), axis=1)[:, :k]
    return np.take_along_axis(idx, order, axis=1), np.take_along_axis(s, order, axis=1)


def _search_inputs(query, views, k, query_frame_id, db_frame_id):
    """Checked inputs of both searches: contiguous float32 queries, k clipped to the database,
    and the frame ids as arrays (both None unless both are given: no own-frame removal)."""
    query = np.ascontiguousarray(query, dtype=np.float32)
    if query.ndim != 2 or views.ndim != 3 or views.shape[2] != query.shape[1]:
        raise ValueError(f"expected query (Q, d) and views (D, n_v, d), got {query.shape} and {views.shape}")
    k = min(int(k), views.shape[0])
    if k < 1 or views.shape[1] < 1:
        raise ValueError("search needs k >= 1 and a non-empty database")
    if query_frame_id is None or db_frame_id is None:
        return query, k, None, None
    return query, k, np.asarray(query_frame_id), np.asarray(db_frame_id)


SEARCH_INDEXES = ("chunked", "faiss")


def search(
    query: np.ndarray,
    views: np.ndarray,
    k: int,
    query_frame_id: np.ndarray | None = None,
    db_frame_id: np.ndarray | None = None,
    query_block: int = 256,
    cloud_block: int = 2048,
    index: str = "chunked",
    first_views: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Top-k clouds for every query, by descending best-view score, then ascending cloud index.

    Args:
        query: (Q, d) query descriptors.
        views: (D, n_v, d) view descriptors of every cloud (an ``np.memmap`` works too).
        k: list length; clipped to D.
        query_frame_id, db_frame_id: when given, the cloud with the query's frame id is removed.
        query_block, cloud_block: block sizes; they change memory, not results (with FAISS:
            queries per call, fewer once k' is large, and clouds added to the index per step).
        index: "chunked" (blocked matrix products in NumPy, nothing to install) or "faiss" (an
            exact FAISS inner-product index, the optional ``faiss-cpu``; `_faiss_top_clouds`).
            Same ranking; FAISS's scores may differ in the last float32 bits, and clouds whose
            scores differ by that little may then swap.
        first_views: with FAISS, the first k' views asked per query; by default (k + 1) n_v + 1.

    Returns:
        (index (Q, k) int64, score (Q, k) float32), -1 / -inf where fewer than k candidates remain.
    """
    if index not in SEARCH_INDEXES:
        raise ValueError(f"unknown search index {index!r}; choose one of {', '.join(SEARCH_INDEXES)}")
    faiss = _import_faiss() if index == "faiss" else None  # named before any input is looked at
    query, k, q_fid, db_fid = _search_inputs(query, views, k, query_frame_id, db_frame_id)
    if faiss is not None:
        idx, sc = _faiss_top_clouds(faiss, query, views, k, q_fid, db_fid, query_block, cloud_block, first_views)
    else:
        idx, sc = _chunked_top_clouds(query, views, k, q_fid, db_fid, query_block, cloud_block)
    return np.where(np.isneginf(sc), -1, idx), sc


def _chunked_top_clouds(query, views, k, query_frame_id, db_frame_id, query_block, cloud_block):
    """`search` by chunked matrix products: a running top-k per query block, merged cloud block by cloud block."""
    exclude = query_frame_id is not None
    nq, d = query.shape
    nd, nv, _ = views.shape
    if not nq:  # no query blocks at all; concatenate needs at least one
        return np.empty((0, k), dtype=np.int64), np.empty((0, k), dtype=np.float32)
    best_i = [np.full((len(query[q0 : q0 + query_block]), 0), -1, dtype=np.int64) for q0 in range(0, nq, query_block)]
    best_s = [np.full((len(b), 0), -np.inf, dtype=np.float32) for b in best_i]
    for c0 in range(0, nd, cloud_block):
        block = np.asarray(views[c0 : c0 + cloud_block], dtype=np.float32)
        nc = len(block)
        flat = block.reshape(nc * nv, d)
        cols = np.arange(c0, c0 + nc, dtype=np.int64)
        for b, q0 in enumerate(range(0, nq, query_block)):
            qb = query[q0 : q0 + query_block]
            s = (qb @ flat.T).reshape(len(qb), nc, nv).max(axis=2)
            if exclude:
                s[query_frame_id[q0 : q0 + query_block, None] == db_frame_id[None, c0 : c0 + nc]] = -np.inf
            cand_i = np.broadcast_to(cols, s.shape)
            best_i[b], best_s[b] = _merge_topk(best_i[b], best_s[b], cand_i, s, k)
    return np.concatenate(best_i, axis=0), np.concatenate(best_s, axis=0)


def _import_faiss():
    from ..optional import require

    return require("faiss", "the faiss search index (--index faiss; the default chunked index needs nothing)")


def _clouds_from_views(s, v, nd, nv, k, q_fid, db_fid):
    """Best view per cloud from FAISS view lists (r, k') sorted by descending score.

    Returns the (r, k) top clouds by (descending score, ascending cloud), padded with -1 / -inf,
    and for each row whether the list is final: the k-th cloud scores strictly above the last
    returned view, so no cloud with an unreturned view can equal or beat it.
    """
    r, kv = s.shape
    row = np.repeat(np.arange(r, dtype=np.int64), kv)
    cloud = v.ravel() // nv
    sc = s.ravel()
    keep = v.ravel() >= 0
    if q_fid is not None:
        keep &= db_fid[np.maximum(cloud, 0)] != q_fid[row]
    row, cloud, sc = row[keep], cloud[keep], sc[keep]
    # One entry per (row, cloud): its best view. A stable sort by (row, cloud) keeps each group in
    # FAISS's order, descending score, so the group's first entry is the best.
    o = np.argsort(row * nd + cloud, kind="stable")
    row, cloud, sc = row[o], cloud[o], sc[o]
    first = np.ones(len(row), dtype=bool)
    first[1:] = (row[1:] != row[:-1]) | (cloud[1:] != cloud[:-1])
    row, cloud, sc = row[first], cloud[first], sc[first]
    # Rank clouds within each row by the tie rule of kitti_xmodal.eval.recall.
    o = np.lexsort((cloud, -sc, row))
    row, cloud, sc = row[o], cloud[o], sc[o]
    start = np.searchsorted(row, np.arange(r))
    rank = np.arange(len(row)) - start[row]
    top = rank < k
    idx = np.full((r, k), -1, dtype=np.int64)
    out = np.full((r, k), -np.inf, dtype=np.float32)
    idx[row[top], rank[top]] = cloud[top]
    out[row[top], rank[top]] = sc[top]
    final = out[:, k - 1] > s[:, kv - 1]
    return idx, out, final


def _faiss_top_clouds(faiss, query, views, k, q_fid, db_fid, query_block, cloud_block, first_views):
    """`search` from a FAISS exact inner-product index over every view.

    Why: for maps too large for the chunked path's time (its memory is already bounded). Both
    pay the same exact (Q x D·n_v) product; FAISS then selects the top views in multithreaded
    C++ where the chunked path merges blocks in single-threaded NumPy, and its index is the
    usual starting point for faster (GPU or approximate) searches. On one thread it is not
    faster: measured on a 2-core Intel Xeon with OMP_NUM_THREADS=1, 2000 queries x 8000
    clouds x 30 views x 256 floats took 5.3 s against 4.4 s for the chunked search; any gain
    needs more cores and was not measured. It holds a float32 copy of all D·n_v view
    descriptors in memory (``views`` may be an ``np.memmap``; it is read in blocks of
    ``cloud_block`` clouds).

    Exact, not approximate: an ``IndexFlatIP`` over every view returns the top k' views per query;
    views map to clouds (a cloud's first, i.e. best, returned view is its score), the query's own
    frame is removed, and clouds rank by descending score then ascending cloud index. A query's
    list is final once its k-th cloud scores strictly above the last returned view (an unreturned
    view scores at most that, so it can neither beat nor tie the list); otherwise k' doubles, per
    query block and only for the queries still lacking, until that holds or all views were
    returned. Many top views of one cloud, or heavy ties (a collapsed model), only make k' grow.
    The first k', (k + 1) n_v + 1 by default, always holds k clouds other than the query's own,
    so k' grows only where scores tie at the last returned view. On exactly representable
    descriptors the result is the chunked search's, bit for bit.
    """
    nq, d = query.shape
    nd, nv, _ = views.shape
    index = faiss.IndexFlatIP(d)
    for c0 in range(0, nd, cloud_block):
        index.add(np.ascontiguousarray(views[c0 : c0 + cloud_block], dtype=np.float32).reshape(-1, d))
    n = nd * nv
    # (k + 1) n_v + 1 views hold at least k + 2 clouds, so k others than the query's own.
    k0 = min(n, max(1, (k + 1) * nv + 1 if first_views is None else int(first_views)))
    budget = max(1, int(query_block) * int(cloud_block))
    idx = np.full((nq, k), -1, dtype=np.int64)
    sc = np.full((nq, k), -np.inf, dtype=np.float32)
    # faiss-cpu 1.16 scores batches of fewer than distance_compute_blas_threshold (128000) queries
    # by per-query dot products, here about 6x slower on one thread than its BLAS path; ask for
    # the BLAS path (the same exact product, up to rounding) for this call only.
    blas_threshold = faiss.cvar.distance_compute_blas_threshold
    faiss.cvar.distance_compute_blas_threshold = min(blas_threshold, 20)
    try:
        for q0 in range(0, nq, query_block):
            pending = np.arange(q0, min(nq, q0 + query_block))
            kv = k0
            while len(pending):
                rows = max(1, min(len(pending), budget // kv))
                left = []
                for r0 in range(0, len(pending), rows):
                    p = pending[r0 : r0 + rows]
                    s, v = index.search(query[p], kv)
                    bi, bs, final = _clouds_from_views(s, v, nd, nv, k, None if q_fid is None else q_fid[p], db_fid)
                    if kv >= n:
                        final[:] = True
                    idx[p[final]], sc[p[final]] = bi[final], bs[final]
                    left.append(p[~final])
                pending = np.concatenate(left)
                kv = min(n, 2 * kv)
    finally:
        faiss.cvar.distance_compute_blas_threshold = blas_threshold
    return idx, sc


def random_yaw_shifts(n: int, width: int, seed: int) -> np.ndarray:
    """(n,) seeded column shifts in [0, width) for the random-yaw test (paper Table II).

    A shift of s columns (``np.roll(range_image, s, axis=-1)``) is exactly the range image of the
    cloud rotated about the LiDAR z axis by -s·360°/W: the projection's column is
    floor(0.5 (yaw/π + 1) W) with yaw = -atan2(y, x), so adding a multiple of 2π/W to the azimuth
    moves every point by a whole number of columns and leaves its row, its range and the
    nearest-wins choice inside a pixel unchanged. The store keeps only range images, so column
    multiples are the yaws we can apply without the raw scans; shifts are drawn uniformly over
    all W columns, not only multiples of the view stride, so the views are also misaligned with
    the original view grid, the harder case.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7A3]))
    return rng.integers(0, width, size=n, dtype=np.int64)


def roll_columns(range_images: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """Circularly shift each range image (B, ..., W) by its own number of columns."""
    out = np.empty_like(range_images)
    for i, s in enumerate(np.asarray(shifts)):
        out[i] = np.roll(range_images[i], int(s), axis=-1)
    return out


class _Clock:
    """Model time per item, leaving out the first batch when there are others: the first call pays
    one-off costs (allocator growth, lazy kernel set-up) that are no part of the per-item speed."""

    def __init__(self):
        self.calls, self.seconds, self.items = 0, 0.0, 0
        self.first = (0.0, 0)

    def add(self, seconds: float, items: int) -> None:
        if self.calls == 0:
            self.first = (seconds, items)
        else:
            self.seconds += seconds
            self.items += items
        self.calls += 1

    def per_item(self) -> float:
        if self.items == 0:
            return self.first[0] / max(1, self.first[1])
        return self.seconds / self.items


def _batches(n: int, batch: int):
    for s0 in range(0, n, batch):
        yield s0, min(n, s0 + batch)


def _resize_images(x, size):
    """As the training data pipeline does (kitti_xmodal.data.dataset): bilinear, antialiased, clamped."""
    import torch.nn.functional as F

    if size is None or tuple(x.shape[2:]) == tuple(size):
        return x
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False, antialias=True).clamp_(0.0, 1.0)


def _resize_ranges(x, size):
    """As the training data pipeline does: nearest-exact, since averaging would invent ranges at edges."""
    import torch.nn.functional as F

    if size is None or tuple(x.shape[2:]) == tuple(size):
        return x
    return F.interpolate(x, size=tuple(size), mode="nearest-exact")


def encode_images(
    model,
    images,
    batch: int = 16,
    device: str = "cpu",
    progress: bool = True,
    description: str = "query images",
    size: tuple[int, int] | None = None,
) -> tuple[np.ndarray, float]:
    """Global descriptors (N, d_g) float32 of uint8 images (N, h, w, 3) and model seconds per image.

    ``images`` may be a zarr array; it is read in contiguous slices of ``batch`` frames.
    ``size``: the model's input size (h, w); images are resized to it like the training data.
    """
    import torch

    n = images.shape[0]
    out = None
    clock = _Clock()
    with Bars(progress) as bars, torch.no_grad():  # bars on stderr: stdout carries results only
        bar = bars.add(description, n)
        for s0, s1 in _batches(n, batch):
            arr = np.asarray(images[s0:s1])
            x = torch.from_numpy(arr).permute(0, 3, 1, 2).float().div_(255.0)
            x = _resize_images(x, size).to(device)
            t0 = time.perf_counter()
            g = model.encode_image(x)["global"]
            clock.add(time.perf_counter() - t0, s1 - s0)
            g = g.float().cpu().numpy()
            if out is None:
                out = np.empty((n, g.shape[1]), dtype=np.float32)
            out[s0:s1] = g
            bars.advance(bar, s1 - s0)
    return out, clock.per_item()


def encode_clouds(
    model,
    ranges,
    view_width: int,
    view_stride: int,
    batch: int = 16,
    device: str = "cpu",
    shifts: np.ndarray | None = None,
    progress: bool = True,
    description: str = "database clouds",
    transform: Callable[[np.ndarray], np.ndarray] | None = None,
    size: tuple[int, int] | None = None,
) -> tuple[np.ndarray, float]:
    """View descriptors (N, n_v, d_g) float32 of range images (N, H, W) and model seconds per cloud.

    ``view_width`` / ``view_stride`` are in stored range columns (the model rescales them).
    ``shifts`` (N,) rolls each range image by that many stored columns first (the random-yaw
    test), before the resize to the model's ``size`` (H, W): the cloud is rotated, then projected,
    then seen by the model, as on a real rotated scan.
    """
    import torch

    n = ranges.shape[0]
    out = None
    clock = _Clock()
    with Bars(progress) as bars, torch.no_grad():  # bars on stderr: stdout carries results only
        bar = bars.add(description, n)
        for s0, s1 in _batches(n, batch):
            arr = np.asarray(ranges[s0:s1], dtype=np.float32)
            if shifts is not None:
                arr = roll_columns(arr, shifts[s0:s1])
            if transform is not None:
                arr = transform(arr)
            x = _resize_ranges(torch.from_numpy(np.ascontiguousarray(arr))[:, None], size).to(device)
            t0 = time.perf_counter()
            v = model.encode_range(x, view_width=view_width, view_stride=view_stride)["views"]
            clock.add(time.perf_counter() - t0, s1 - s0)
            v = v.float().cpu().numpy()
            if out is None:
                out = np.empty((n,) + v.shape[1:], dtype=np.float32)
            out[s0:s1] = v
            bars.advance(bar, s1 - s0)
    return out, clock.per_item()


def view_roll_change(
    model,
    ranges: np.ndarray,
    view_width: int,
    view_stride: int,
    ks=(1, 5),
    batch: int = 16,
    device: str = "cpu",
    views: np.ndarray | None = None,
    size: tuple[int, int] | None = None,
) -> dict:
    """How much view descriptors change when a cloud is rotated by k·Δ columns (docs/paper-notes.md §10).

    Rolling a range image by s = k·Δ columns moves the content of view j - k to view j (views wrap
    around, point 3), so an exactly yaw-equivariant network gives views'[j] == views[(j - k) mod n_v].
    We report the mean cosine distance 1 - <views'[j], views[(j - k) mod n_v]> over clouds and views,
    and, as a yardstick, the mean cosine distance between views of different clouds at the same
    index (what "unrelated" looks like for this model).

    Args:
        ranges: (N, H, W) range images (a small sample suffices).
        views: their unrolled view descriptors, when already computed.
    """
    ranges = np.asarray(ranges, dtype=np.float32)
    n = len(ranges)
    if views is None:
        views, _ = encode_clouds(model, ranges, view_width, view_stride, batch, device, progress=False, size=size)
    nv = views.shape[1]
    out = {"clouds": int(n), "view_stride": int(view_stride), "n_views": int(nv), "by_k": {}}
    for k in ks:
        shifts = np.full(n, k * view_stride, dtype=np.int64)
        rolled, _ = encode_clouds(
            model, ranges, view_width, view_stride, batch, device, shifts=shifts, progress=False, size=size
        )
        matched = np.roll(views, k, axis=1)  # matched[:, j] = views[:, (j - k) mod n_v]
        cos = (rolled * matched).sum(-1)
        out["by_k"][int(k)] = float(np.mean(1.0 - cos))
    if n >= 2:
        other = np.roll(views, 1, axis=0)
        out["unrelated"] = float(np.mean(1.0 - (views * other).sum(-1)))
    else:
        out["unrelated"] = None
    return out


def random_yaw_angles(n: int, seed: int) -> np.ndarray:
    """(n,) seeded yaws in [0, 2π) for the re-projection variant of the random-yaw test."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7A4]))
    return rng.uniform(0.0, 2.0 * np.pi, size=n)


class RotatedScans:
    """Range images of raw scans rotated about the LiDAR z axis by any yaw, projected on demand.

    Array-like over rows (``shape``, slices), so it drops into :func:`encode_clouds` in place of
    the store's ``range`` array. Unlike a column roll this also covers yaws between column
    multiples, where the projection re-bins points, as it would for a real rotated scan. It needs
    the KITTI-layout folder the store was prepared from; the projection settings come from the
    store (``PrepConfig.range``, and ``pair.fov_rule`` for returns outside the vertical field of
    view), so an unrotated scan reproduces the stored range image. A yaw leaves elevations alone,
    so the same returns stay inside (or outside) the field of view.
    """

    def __init__(
        self,
        root,
        seq: str,
        frame_ids: np.ndarray,
        yaws: np.ndarray,
        range_cfg,
        fov_rule: str = "sensor",
        layout: str = "kitti",
    ):
        from ..errors import InputError

        if layout == "kitti360":  # the store group says which layout the scans are in
            from ..readers.kitti360 import drive_name

            self.dir, self.name_format = (
                Path(root) / "data_3d_raw" / drive_name(seq) / "velodyne_points" / "data",
                "{:010d}.bin",
            )
        else:
            self.dir, self.name_format = Path(root) / "sequences" / str(seq) / "velodyne", "{:06d}.bin"
        if not self.dir.is_dir():
            raise InputError(
                self.dir, f"velodyne folder is missing (--root must be the {layout} folder the store was prepared from)"
            )
        self.frame_ids = np.asarray(frame_ids)
        self.yaws = np.asarray(yaws, dtype=np.float64)
        self.cfg = range_cfg
        if fov_rule not in ("sensor", "clip"):
            raise ValueError(f"fov_rule must be 'sensor' or 'clip', got {fov_rule!r}")
        self.fov_clip = fov_rule == "clip"
        self.shape = (len(self.frame_ids), int(range_cfg.height), int(range_cfg.width))

    def __len__(self):
        return self.shape[0]

    def _one(self, i: int) -> np.ndarray:
        from ..geometry.spherical import range_projection
        from ..readers.kitti import read_scan_file

        pts = read_scan_file(self.dir / self.name_format.format(int(self.frame_ids[i])), check_coverage=False)
        c, s = np.cos(self.yaws[i]), np.sin(self.yaws[i])
        xyz = pts[:, :3].astype(np.float64) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
        c_ = self.cfg
        rng, _, _ = range_projection(
            xyz, c_.height, c_.width, c_.fov_up_deg, c_.fov_down_deg, c_.min_range, c_.max_range, self.fov_clip
        )
        return rng

    def __getitem__(self, i):
        if isinstance(i, slice):
            return (
                np.stack([self._one(k) for k in range(*i.indices(len(self)))])
                if len(range(*i.indices(len(self))))
                else np.zeros((0,) + self.shape[1:], np.float32)
            )
        return self._one(int(i))
