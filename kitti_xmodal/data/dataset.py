"""Torch Dataset over the label store: one training item per image t1.

Each item holds image t1, a positive cloud t2 within τd+ (a pair with pixel correspondences)
with its per-view similarities for the training view setting, n_s sampled correspondences,
and a far cloud t3 (> τd- from t1) for the scene term. The batch layout is the one in
docs/CONTRACTS.md ("Training batch").

Determinism: every random choice of item `index` in epoch `e` comes from a generator seeded by
(seed, e, index), never from worker-local state, so batches do not depend on `num_workers`.

Workers: the store handle is opened lazily inside each process and dropped on pickling; only
small numpy index arrays travel to the workers.

Resizing: when the model's input sizes differ from the stored ones, the image is resized
bilinearly (antialiased) and the range image by nearest-exact sampling (averaging would
invent ranges between a surface and an empty pixel). Correspondences (`corr_image_uv`,
`corr_range_rc`) and the view setting stay in *store* units: the model config records the store
sizes (`store_image_size`, `store_range_width`) and the model and loss rescale, so one batch
format serves every preset. `view_sim` has n_v = W_store / Δ entries whatever the model size.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from ..errors import StoreError, StoreInputError
from ..store.schema import FORMAT_VERSION  # noqa: F401  (re-exported: the version the Dataset reads)
from . import labels_from_store as L
from .config import DataConfig

if TYPE_CHECKING:
    from ..store import Store

#: Fourth entry of a splice generator's seed: keeps its draws apart from the item's own.
_SPLICE_STREAM = 1
#: ... and of the redraw of a spliced item's far cloud.
_FAR_STREAM = 2


def _open_store(path: Path) -> Store:
    from ..store import open_store

    return open_store(path)


def _arr(seq_store, name: str):
    """A zarr array of a sequence group, whether the reader exposes it as attribute or item."""
    try:
        return getattr(seq_store, name)
    except AttributeError:
        pass
    try:
        return seq_store[name]
    except (KeyError, TypeError) as exc:
        raise StoreError(f"the store has no array {name!r}") from exc


def jitter_colour(img: torch.Tensor, rng: np.random.Generator, strength: float) -> torch.Tensor:
    """(3, H, W) float image in [0, 1] -> the same with a random brightness, contrast, saturation and
    white balance of strength ``strength`` (see `XModalDataset`), drawn from ``rng``."""
    s = float(strength)
    bright, contrast, sat = (1.0 + s * (2.0 * rng.random(3) - 1.0)).tolist()
    gain = torch.from_numpy((1.0 + s / 3.0 * (2.0 * rng.random(3) - 1.0)).astype(np.float32))[:, None, None]
    grey = (0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2])[None]
    out = grey + sat * (img - grey)  # saturation: away from or towards the pixel's own grey
    mean = out.mean()
    out = mean + contrast * (out - mean)
    return (out * (bright * gain)).clamp_(0.0, 1.0)


class _ChunkCache:
    """Rows of zarr arrays served from whole decoded chunks, least recently used ones evicted.

    A zarr read decodes every chunk it touches, so reading one frame out of a 64-frame chunk costs
    as much as reading all 64; keeping the decoded chunk makes the neighbours of a frame (its
    positives lie within a few frames) and repeated reads nearly free. Where a store's chunks
    are single rows (sharded layouts), this degenerates to plain row reads.
    """

    def __init__(self, max_chunks: int, whole: bool = False):
        self.max_chunks = int(max_chunks)
        self.whole = bool(whole)
        self._blocks: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()

    def row(self, arr, name: str, i: int) -> np.ndarray:
        if self.whole:  # the array read once, whole, and kept: no eviction, no per-row zarr call
            key = (name, -1)
            block = self._blocks.get(key)
            if block is None:
                block = self._blocks[key] = np.asarray(arr[:])
            return block[i]
        if self.max_chunks <= 0:
            return np.asarray(arr[i])
        c = int(arr.chunks[0])
        key = (name, i // c)
        block = self._blocks.get(key)
        if block is None:
            start = key[1] * c
            block = np.asarray(arr[start : min(start + c, arr.shape[0])])  # one contiguous, chunk-aligned read
            self._blocks[key] = block
            # The budget is per array, so a large image chunk cannot evict every small label chunk.
            same = [k for k in self._blocks if k[0] == name]
            if len(same) > self.max_chunks:
                del self._blocks[same[0]]
        else:
            self._blocks.move_to_end(key)
        return block[i - key[1] * c]


@dataclass
class _SeqIndex:
    """The small per-sequence arrays the sampler needs, read once at construction."""

    name: str
    positions: np.ndarray  # (N, 3) camera centres
    frame_ok: np.ndarray  # (N,) bool
    pairs: np.ndarray  # (P, 2) int64
    pair_corr: np.ndarray  # (P,) int64
    camera_points: np.ndarray  # (N,) int64
    corr_count: np.ndarray  # (Q,) int64
    pos_rows: np.ndarray  # (K,) pair rows that are positives, grouped by t1
    range_shape: tuple[int, int]
    image_shape: tuple[int, int]
    self_rows: np.ndarray  # (N,) pair row of (t, t) with enough correspondences, -1 where none
    splice_cols: np.ndarray | None = None  # (w,) range column of the cut before each image column (splicing only)
    pair_keys: np.ndarray | None = None  # (P,) t1 * (N + 1) + t2 of every pair, built on first use (`pair_view_sim`)


class XModalDataset(Dataset):
    """Training items over one or more sequences of a label store.

    Args:
        store: path of the store, or the store opened (`kitti_xmodal.store.open_store`); items
            open it by path in each process that reads them.
        config: the data settings (`DataConfig`, which validates them; a `TrainConfig` is one),
            listed below. Default: ``DataConfig()``.
        seqs: sequences to use (default: all in the store).
        image_size, range_size: (h, w) / (H, W) of the model inputs (the model config's
            ``image_size`` / ``range_size``); None keeps the stored size.
        distinct_sequences: every sequence is a different place (the synthetic towns; the model
            config's ``loss_distinct_sequences``). Splicing then takes its other pieces from any
            sequence; otherwise only from the item's own sequence, where their distances are known.

    Fields of ``config``:
        view_width, view_stride: L and Δ in columns of the *stored* range image (the paper's
            200 / 10 on 900 columns); the model sees them scaled to its own range width, see
            `model_view_width` / `model_view_stride`.
        n_s: sampled correspondences per item.
        positive_distance: τd+ (m); far_distance: τd- (m).
        seed: base seed; items depend on (seed, epoch, index) only.
        include_self: whether the pair (t1, t1) counts as a positive.
        min_correspondences: positives need at least this many stored correspondences.
        limit: use only the first `limit` items (a fixed small subset, for tests and demos); 0 = all.
        cache_chunks: decoded chunks kept per array and process (0 = none); changes speed and
            memory only, never the items.
        preload: keep every array an item reads (images, ranges, pair labels) whole in memory,
            read on first use in each process: about 50 MB per 80-frame synthetic sequence,
            about 3 GB for KITTI 00 (images and ranges 1.8 GB). A store of single-row chunks
            otherwise costs one zarr read (about 3 ms) per row, several per item. Changes speed
            and memory only, never the items; `cache_chunks` is then unused.
        yaw_roll: rotate the clouds t2 and t3 by a random yaw (a circular shift of the range
            image by a whole number of view strides, with view_sim and the correspondences'
            columns shifted alike). Positives otherwise always sit in the views facing forward,
            and a backbone that knows its column (VMamba's scans do) can learn that position
            instead of the content; multi-view retrieval is meant to be yaw-invariant anyway.
        mirror: with probability 1/2, mirror the image and its positive cloud left-right
            together (`labels_from_store.mirror_pair`), the far cloud t3 too: twice the street
            layouts from the same frames, and no "traffic keeps right" shortcut.
        colour_jitter: strength s of a random photometric change of every image (`jitter_colour`):
            brightness, contrast and saturation each scaled by a factor in [1 - s, 1 + s], each
            channel's gain by one in [1 - s/3, 1 + s/3]. Light and paint are what a town's images
            share and a new town's do not, so a model trained without it can tell places apart
            by their colour; 0 = off. The geometry, and so every label, stays as it is.
        splice: probability that an item is spliced from `splice_pieces` frames
            (`labels_from_store.splice_frames`): the image is cut at random columns in its middle
            half and the cloud along the same rays, each strip taken from the self pair of another
            frame (frames of one sequence lie farther than τd- apart). The positive is then
            the spliced cloud and t2 = t1; t3 is a cloud of the first piece's sequence farther than
            τd- from every piece of that sequence. Each piece keeps its own sequence, frame and
            camera position (``piece_*`` in the item), so the loss can tell which other clouds are
            far from *every* piece. A training image can then no longer be recognised as a whole,
            only strip by strip. The choice comes from a generator of its own, so items that are
            not spliced stay as they were; 0 = off.
        splice_pieces: frames per spliced item (2 or more).
    """

    def __init__(
        self,
        store: str | Path | Any,
        config: DataConfig | None = None,
        seqs: Sequence[str] | None = None,
        *,
        image_size: tuple[int, int] | None = None,
        range_size: tuple[int, int] | None = None,
        distinct_sequences: bool = False,
    ):
        self.config = DataConfig() if config is None else config
        self.distinct_sequences = bool(distinct_sequences)
        # An opened store (`kitti_xmodal.store.open_store`) is read here and kept as `store` for the
        # process that built the dataset; items reopen it by path in each process (`_seq`).
        self.store = _open_store(Path(store)) if isinstance(store, (str, Path)) else store
        self.path = Path(self.store.path)
        self.epoch = 0
        self._store: Store | None = None
        self._cache: _ChunkCache | None = None
        self._arrays: dict = {}
        self._seq_handles: dict = {}
        self.seqs = self._resolve_sequences(seqs)
        self._index = [
            self._build_index(self.store[name], name, self.config.include_self, self.config.min_correspondences)
            for name in self.seqs
        ]
        self._items, self.dropped_no_far = self._list_items()
        self._set_sizes(image_size, range_size)

    @property
    def view_width(self) -> int:
        """L, in stored range columns (the training view width)."""
        return int(self.config.view_width)

    @property
    def view_stride(self) -> int:
        """Δ, in stored range columns (the training view stride)."""
        return int(self.config.view_stride)

    # ---------------------------------------------------------------- construction
    def _resolve_sequences(self, seqs: Sequence[str] | None) -> list[str]:
        available = list(self.store.sequences)
        chosen = list(seqs) if seqs else available
        missing = [s for s in chosen if s not in available]
        if not missing:
            return chosen
        try:  # "kitti/00" or a bare "0000" that one group holds name a listed sequence
            return [self.store.resolve(s) for s in chosen]
        except StoreError:
            raise StoreInputError(f"{self.path}: no sequence {missing} (the store holds {available})") from None

    def _list_items(self) -> tuple[np.ndarray, int]:
        """((n, 4) int64 rows of (seq, t1, first pos row, end pos row), images dropped for want of a far cloud)."""
        items: list[tuple[int, int, int, int]] = []
        no_far = 0
        for si, idx in enumerate(self._index):
            t1s = idx.pairs[idx.pos_rows, 0]
            if len(t1s) == 0:
                continue
            starts = np.flatnonzero(np.r_[True, t1s[1:] != t1s[:-1]])
            ends = np.r_[starts[1:], len(t1s)]
            ok_pos = idx.positions[idx.frame_ok]
            for a, b in zip(starts, ends):
                t1 = int(t1s[a])
                # The scene term needs a far cloud: without one the image is dropped, unless the
                # run has no scene term (require_far=False), which then keeps it with t3 = t1.
                if not np.any(np.linalg.norm(ok_pos - idx.positions[t1], axis=1) > self.config.far_distance):
                    if self.config.require_far:
                        no_far += 1
                        continue
                items.append((si, t1, int(a), int(b)))
        if not items:
            raise StoreError(
                f"{self.path}: empty split for sequences {self.seqs}: no image has both a positive "
                f"cloud within {self.config.positive_distance} m (with correspondences) and a cloud farther "
                f"than {self.config.far_distance} m ({no_far} images had a positive but no far cloud)"
            )
        if self.config.limit:
            items = items[: self.config.limit]
        return np.asarray(items, np.int64), no_far

    def _set_sizes(self, image_size, range_size) -> None:
        """The stored and model input sizes, and the view setting scaled to the model's range width."""
        shapes = {i.range_shape for i in self._index}
        ishapes = {i.image_shape for i in self._index}
        if len(shapes) > 1 or len(ishapes) > 1:
            raise StoreError(f"{self.path}: sequences differ in range or image size ({shapes}, {ishapes})")
        self.stored_range_size = shapes.pop()
        self.stored_image_size = ishapes.pop()
        L.check_view_setting(self.stored_range_size[1], self.view_width, self.view_stride)
        self.image_size = tuple(image_size) if image_size else self.stored_image_size
        self.range_size = tuple(range_size) if range_size else self.stored_range_size
        ratio = self.range_size[1] / self.stored_range_size[1]
        mw, ms = self.view_width * ratio, self.view_stride * ratio
        if abs(mw - round(mw)) > 1e-9 or abs(ms - round(ms)) > 1e-9 or round(ms) == 0:
            raise ValueError(
                f"view L={self.view_width}, Δ={self.view_stride} on {self.stored_range_size[1]} stored columns "
                f"do not scale to whole columns of the model's {self.range_size[1]}-column range image"
            )
        self.model_view_width, self.model_view_stride = int(round(mw)), int(round(ms))
        self.num_views = L.num_views(self.stored_range_size[1], self.view_stride)

    def _build_index(self, sq, name: str, include_self: bool, min_corr: int) -> _SeqIndex:
        for req in ("corr_pair", "pair_corr", "corr_count", "corr_image_uv", "corr_range_rc"):
            try:
                _arr(sq, req)
            except StoreError:
                raise StoreError(
                    f"{self.path}: sequence {name} has no pixel correspondences (array {req!r} missing); "
                    f"prepare it with correspondences for pairs within {self.config.positive_distance} m"
                ) from None
        pose = np.asarray(_arr(sq, "pose")[...])
        positions = L.camera_positions(pose)
        frame_ok = np.asarray(_arr(sq, "frame_ok")[...]).astype(bool)
        pairs = np.asarray(_arr(sq, "pairs")[...]).astype(np.int64)
        pair_distance = np.asarray(_arr(sq, "pair_distance")[...])
        pair_corr = np.asarray(_arr(sq, "pair_corr")[...]).astype(np.int64)
        corr_count = np.asarray(_arr(sq, "corr_count")[...]).astype(np.int64)
        camera_points = np.asarray(_arr(sq, "camera_points")[...]).astype(np.int64)
        if len(corr_count) == 0 or corr_count.sum() == 0:
            raise StoreError(
                f"{self.path}: sequence {name} holds no pixel correspondences; training needs pairs "
                f"within {self.config.positive_distance} m with correspondences"
            )
        if len(pair_corr) != len(pairs):
            raise StoreError(
                f"{self.path}: sequence {name}: pair_corr has {len(pair_corr)} rows for {len(pairs)} pairs"
            )
        if np.any(np.diff(pairs[:, 0]) < 0):
            # Grouping positives by t1 below relies on the (t1, t2) order the store promises.
            order = np.lexsort((pairs[:, 1], pairs[:, 0]))
            raise StoreError(
                f"{self.path}: sequence {name}: pairs are not sorted by t1 (first offender at row {int(order[0])})"
            )
        pos_rows = L.positive_pairs(
            pairs,
            pair_distance,
            pair_corr,
            corr_count,
            frame_ok,
            self.config.positive_distance,
            min_corr,
            include_self,
        )
        rng_h, rng_w = _arr(sq, "range").shape[1:3]
        img_h, img_w = _arr(sq, "image").shape[1:3]
        rng_shape, img_shape = (int(rng_h), int(rng_w)), (int(img_h), int(img_w))
        self_rows = np.full(len(positions), -1, np.int64)
        own = np.flatnonzero((pairs[:, 0] == pairs[:, 1]) & (pair_corr >= 0))
        own = own[corr_count[pair_corr[own]] >= max(min_corr, 1)]
        own = own[frame_ok[pairs[own, 0]]]
        self_rows[pairs[own, 0]] = own
        splice_cols = self._splice_columns(sq, name, img_shape, rng_shape) if self.config.splice else None
        return _SeqIndex(
            name,
            positions,
            frame_ok,
            pairs,
            pair_corr,
            camera_points,
            corr_count,
            pos_rows,
            rng_shape,
            img_shape,
            self_rows,
            splice_cols,
        )

    def _splice_columns(self, sq, name: str, img_shape, rng_shape) -> np.ndarray:
        """(w,) range column of the cut before each image column, checked to run left to right."""
        try:
            K, T = np.asarray(sq.K_net, np.float64), np.asarray(sq.T_L_C2, np.float64)
        except (AttributeError, KeyError) as exc:
            raise StoreError(f"{self.path}: sequence {name} has no K_net / T_L_C2, which splicing needs") from exc
        w, width = img_shape[1], rng_shape[1]
        cols = np.floor(L.range_column_of_image_column(np.arange(w) - 0.5, K, T, width) + 0.5).astype(np.int64)
        mid = cols[w // 4 : w - w // 4]
        if np.any(np.diff(mid) < 0) or mid.min() <= 0 or mid.max() >= width:
            raise StoreError(
                f"{self.path}: sequence {name}: the camera's middle columns do not map to increasing range columns "
                f"inside (0, {width}) (got {int(mid.min())}..{int(mid.max())}); splicing needs a forward-looking camera"
            )
        return cols

    # ---------------------------------------------------------------- worker-side
    def __getstate__(self) -> dict[str, Any]:
        # zarr handles (and whatever the store reader caches) stay in the process that opened them.
        state = self.__dict__.copy()
        state["store"] = None
        state["_store"] = None
        state["_cache"] = None
        state["_arrays"] = {}
        state["_seq_handles"] = {}
        return state

    def _seq(self, si: int):
        if self._store is None:
            self._store = _open_store(self.path)
            self._cache = _ChunkCache(self.config.cache_chunks, whole=self.config.preload)
            self._arrays = {}
            self._seq_handles = {}
        if si not in self._seq_handles:
            self._seq_handles[si] = self._store[self.seqs[si]]
        return self._seq_handles[si]

    def _array(self, si: int, sq, name: str):
        # Looking an array up in a zarr group costs a metadata round trip; do it once per process.
        key = (si, name)
        a = self._arrays.get(key)
        if a is None:
            a = self._arrays[key] = _arr(sq, name)
        return a

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self._items)

    def item_rng(self, index: int, epoch: int | None = None) -> np.random.Generator:
        """The generator of item `index` in `epoch` (default: the current epoch)."""
        e = self.epoch if epoch is None else int(epoch)
        return np.random.default_rng([int(self.config.seed), e, int(index)])

    def choose(self, index: int, epoch: int | None = None) -> tuple[int, int, int, int, np.random.Generator]:
        """(seq index, t1, positive pair row, t3, rng) of an item, without reading any image."""
        if not 0 <= index < len(self._items):
            raise IndexError(f"item {index} out of range for {len(self._items)} items")
        si, t1, a, b = (int(x) for x in self._items[index])
        idx = self._index[si]
        rng = self.item_rng(index, epoch)
        prow = int(idx.pos_rows[a + rng.integers(b - a)])
        far = np.flatnonzero(L.far_mask(idx.positions, t1, self.config.far_distance, idx.frame_ok))
        # No far cloud (kept by require_far=False): t3 = t1 stands in, a cloud no scene term reads.
        t3 = int(far[rng.integers(len(far))]) if len(far) else t1
        return si, t1, prow, t3, rng

    def __getitem__(self, index: int) -> dict[str, Any]:
        si, t1, prow, t3, rng = self.choose(index)
        idx = self._index[si]
        t2 = int(idx.pairs[prow, 1])
        plan = self.splice_plan(index) if self.config.splice else None
        if plan is None:
            image = self._row(si, "image", t1)  # (h, w, 3) uint8
            rng_pos = np.asarray(self._row(si, "range", t2), np.float32)
            vis, uv, rc = self._pair_labels(si, prow)
            camera_points = idx.camera_points[t1]
            pieces = [(si, t1)]
        else:
            image, rng_pos, vis, uv, rc, camera_points = self._splice(*plan)
            t2 = t1
            pieces = plan[0]
            t3 = self._far_from_pieces(index, si, t3, pieces)
        rng_neg = np.asarray(self._row(si, "range", t3), np.float32)

        # Coordinates stay in store units: the model config records the store sizes and its
        # loss rescales (ModelConfig.store_image_size / store_range_width).
        uv_s, rc_s, valid = L.draw_correspondence_anchors(
            uv,
            rc,
            self.config.n_s,
            rng,
            image_size=self.stored_image_size,
            range_size=self.stored_range_size,
        )
        n_views = vis.shape[-1] // self.view_stride  # what view_similarity_from_columns returns
        # Drawn after every other choice (the roll, then the mirror, then the colour jitter), so items
        # without them stay as they were.
        k_pos, k_neg = (int(k) for k in rng.integers(0, n_views, size=2)) if self.config.yaw_roll else (0, 0)
        mirrored = bool(self.config.mirror and rng.random() < 0.5)
        if mirrored:
            image, uv_s, rc_s, rng_pos, vis = L.mirror_pair(np.asarray(image), uv_s, rc_s, valid, rng_pos, vis)
            rng_neg = rng_neg[..., ::-1]
        view_sim = L.view_similarity_from_columns(vis, camera_points, self.view_width, self.view_stride)
        if self.config.yaw_roll:
            rng_pos, view_sim, rc_s = L.roll_yaw(rng_pos, view_sim, rc_s, valid, k_pos, self.view_stride)
            rng_neg = np.roll(rng_neg, k_neg * self.view_stride, axis=-1)
        # Transposing the uint8 array before the float conversion keeps the conversion contiguous.
        img = torch.from_numpy(np.ascontiguousarray(np.asarray(image).transpose(2, 0, 1))).float().div_(255.0)
        if tuple(img.shape[1:]) != self.image_size:
            img = F.interpolate(img[None], size=self.image_size, mode="bilinear", align_corners=False, antialias=True)[
                0
            ]
            img = img.clamp_(0.0, 1.0)
        if self.config.colour_jitter:
            img = jitter_colour(img, rng, self.config.colour_jitter)
        return {
            "image": img.contiguous(),
            "range_pos": self._resize_range(rng_pos),
            "range_neg": self._resize_range(rng_neg),
            "view_sim": torch.from_numpy(view_sim),
            "corr_image_uv": torch.from_numpy(uv_s),
            "corr_range_rc": torch.from_numpy(rc_s),
            "corr_valid": torch.from_numpy(valid),
            "t1": torch.tensor(t1, dtype=torch.int64),
            "t2": torch.tensor(t2, dtype=torch.int64),
            "t3": torch.tensor(t3, dtype=torch.int64),
            # camera centres (world frame, metres): what in-batch negatives are chosen by
            "xyz_t1": torch.from_numpy(idx.positions[t1].astype(np.float32)),
            "xyz_t2": torch.from_numpy(idx.positions[t2].astype(np.float32)),
            "xyz_t3": torch.from_numpy(idx.positions[t3].astype(np.float32)),
            "seq": self.seqs[si],
            # what exact labels against clouds of other items or of earlier steps need
            # (`kitti_xmodal.train.places`, `kitti_xmodal.train.memory`)
            "seq_id": torch.tensor(si, dtype=torch.int64),
            "roll_pos": torch.tensor(k_pos, dtype=torch.int64),
            "roll_neg": torch.tensor(k_neg, dtype=torch.int64),
            "mirrored": torch.tensor(mirrored),
            **self._pieces(pieces),
        }

    def _pieces(self, pieces: list[tuple[int, int]]) -> dict[str, torch.Tensor]:
        """piece_seq_id (P,), piece_t (P,) and piece_xyz (P, 3) of an item, padded with -1 / 0 to P pieces."""
        p = self.config.splice_pieces if self.config.splice else 1
        seq_id, t = np.full(p, -1, np.int64), np.full(p, -1, np.int64)
        xyz = np.zeros((p, 3), np.float32)
        for k, (sj, tj) in enumerate(pieces):
            seq_id[k], t[k], xyz[k] = sj, tj, self._index[sj].positions[tj]
        return {
            "piece_seq_id": torch.from_numpy(seq_id),
            "piece_t": torch.from_numpy(t),
            "piece_xyz": torch.from_numpy(xyz),
        }

    def _far_from_pieces(self, index: int, si: int, t3: int, pieces: list[tuple[int, int]]) -> int:
        """t3 if it lies farther than τd- from every piece of sequence ``si``, else a cloud that does (or t3 if none)."""
        idx = self._index[si]
        own = np.array([idx.positions[t] for s, t in pieces if s == si])
        far = idx.frame_ok & (
            np.linalg.norm(idx.positions[:, None] - own[None], axis=-1) > self.config.far_distance
        ).all(1)
        if far[t3] or not far.any():
            return t3
        choices = np.flatnonzero(far)
        return int(
            choices[
                np.random.default_rng([int(self.config.seed), self.epoch, int(index), _FAR_STREAM]).integers(
                    len(choices)
                )
            ]
        )

    def pair_view_sim(self, seq_id: int, t1: int, t2: int, roll: int = 0, mirrored: bool = False) -> np.ndarray | None:
        """(n_v,) view similarities of image t1 against cloud t2 of sequence ``seq_id``, rolled by ``roll``
        view strides and mirrored like a training item; None when the store holds no such pair (> 20 m)."""
        idx = self._index[seq_id]
        if idx.pair_keys is None:
            idx.pair_keys = idx.pairs[:, 0] * (len(idx.positions) + 1) + idx.pairs[:, 1]
        key = t1 * (len(idx.positions) + 1) + t2
        row = int(np.searchsorted(idx.pair_keys, key))
        if row >= len(idx.pair_keys) or idx.pair_keys[row] != key:
            return None
        vis = np.asarray(self._row(seq_id, "visible_columns", row))
        if mirrored:
            vis = vis[::-1]
        sim = L.view_similarity_from_columns(vis, idx.camera_points[t1], self.view_width, self.view_stride)
        return np.roll(sim, int(roll), axis=-1) if roll else sim

    def splice_rng(self, index: int, epoch: int | None = None) -> np.random.Generator:
        """The generator of item `index`'s splice (a stream apart from `item_rng`'s)."""
        e = self.epoch if epoch is None else int(epoch)
        return np.random.default_rng([int(self.config.seed), e, int(index), _SPLICE_STREAM])

    def splice_plan(self, index: int, epoch: int | None = None) -> tuple[list[tuple[int, int]], np.ndarray] | None:
        """([(seq index, frame), ...], image cuts) of item `index`'s splice, its own t1 first; None = not spliced.

        The cuts are k - 1 distinct image columns in the middle half, increasing. Other frames
        are drawn from the items (of the same sequence unless ``distinct_sequences``); one within
        τd- of a frame already chosen in the same sequence is drawn again (up to 10 times per
        piece), so that the strips show different places.
        """
        si, t1 = (int(x) for x in self._items[index][:2])
        srng = self.splice_rng(index, epoch)
        if srng.random() >= self.config.splice or self._index[si].self_rows[t1] < 0:
            return None
        w = self.stored_image_size[1]
        cut_u = np.sort(srng.choice(np.arange(w // 4 + 1, w - w // 4), self.config.splice_pieces - 1, replace=False))
        plan = [(si, t1)]
        for _ in range(10 * self.config.splice_pieces):
            if len(plan) == self.config.splice_pieces:
                break
            sj, tj = (int(x) for x in self._items[srng.integers(len(self._items))][:2])
            if sj != si and not self.distinct_sequences:
                continue  # distances to another sequence's frames are unknown: its piece could show this place
            if self._index[sj].self_rows[tj] < 0 or not np.array_equal(self._splice_cols(sj), self._splice_cols(si)):
                continue  # no self pair, or another camera calibration (its cuts would fall elsewhere)
            pos = self._index[sj].positions[tj]
            if any(
                a == sj and np.linalg.norm(self._index[a].positions[b] - pos) <= self.config.far_distance
                for a, b in plan
            ):
                continue
            plan.append((sj, tj))
        return (plan, cut_u) if len(plan) == self.config.splice_pieces else None

    def _row(self, si: int, name: str, i: int) -> np.ndarray:
        arr = self._array(si, self._seq(si), name)  # opens the store (and the cache) on first use
        assert self._cache is not None
        return self._cache.row(arr, f"{si}/{name}", i)

    def _pair_labels(self, si: int, prow: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(visible_columns (W,), corr_uv (n, 2) float32, corr_rc (n, 2)) of pair row `prow`, all its stored correspondences."""
        q = int(self._index[si].pair_corr[prow])
        n = int(self._index[si].corr_count[q])
        return (
            np.asarray(self._row(si, "visible_columns", prow)),
            np.asarray(self._row(si, "corr_image_uv", q)[:n], np.float32),
            np.asarray(self._row(si, "corr_range_rc", q)[:n]),
        )

    def _splice(self, plan: list[tuple[int, int]], cut_u: np.ndarray):
        """(image, range, visible_columns, corr_uv, corr_rc, camera_points) of a spliced item (`splice_plan`)."""
        frames = []
        for sj, tj in plan:
            vis, uv, rc = self._pair_labels(sj, int(self._index[sj].self_rows[tj]))
            frames.append(
                (
                    np.asarray(self._row(sj, "image", tj)),
                    np.asarray(self._row(sj, "range", tj), np.float32),
                    vis,
                    uv,
                    rc,
                    int(self._index[sj].camera_points[tj]),
                )
            )
        images, ranges, visible, corr_uv, corr_rc, camera_points = (list(part) for part in zip(*frames))
        si = plan[0][0]  # the cuts follow the first frame's camera (splice_plan mixes no other calibration)
        return L.splice_frames(
            images, ranges, visible, corr_uv, corr_rc, camera_points, cut_u, self._splice_cols(si)[cut_u]
        )

    def _splice_cols(self, si: int) -> np.ndarray:
        cols = self._index[si].splice_cols
        assert cols is not None  # every sequence has them once splicing is on, and only then is a splice planned
        return cols

    def _resize_range(self, r: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(np.ascontiguousarray(r))[None]  # (1, H, W)
        if tuple(t.shape[1:]) != self.range_size:
            t = F.interpolate(t[None], size=self.range_size, mode="nearest-exact")[0]
        return t.contiguous()
