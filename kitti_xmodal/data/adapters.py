"""Frame- and pair-level torch Datasets for other methods (data_spec.md, "Datasets for other methods").

Thin wrappers over the store reader: dict out, pair members suffixed 0 (image t1) and 1 (cloud
t2), every tensor in store units. They hold no store handle when pickled, so DataLoader workers
open their own.

Speed: the small arrays (poses, frame ids, the pair index, distances, counts) are read once at
construction; an item then reads only its rows of the sharded arrays (image, range, visible
columns, correspondences), each straight from its shard file (`kitti_xmodal.store.rows`), one
small read and one checksum apiece (benchmarks/bench_datasets.py).

`camera_columns` gives the range columns the camera sees: what LIP-Loc-style methods crop the
range image to (`FrameDataset(crop_to_camera=True)`, `kitti_xmodal.model.liploc`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import StoreError
from ..geometry.camera_view import range_pixel_directions, sparse_depth_image
from ..store.rows import RowReader
from . import labels_from_store as L
from .sampling import PositiveNegativeSampler

#: Pair arrays some stores hold and others do not (format version 2 stores written before the
#: LiDAR-overlap label existed): read when present, never required.
OPTIONAL_PAIR_ARRAYS = ("lidar_overlap", "lidar_yaw")
#: What makes a pair positive or negative (`PairDataset.positive_negative`), with its default
#: (positive, negative) thresholds: the paper's τs+ / τs− on the best view's S; metres between
#: the cameras (the evaluation's 10 m success radius for negatives); OverlapNet's 0.3 overlap.
PAIR_CRITERIA = {"view_similarity": (0.6, 0.2), "distance": (3.0, 10.0), "lidar_overlap": (0.3, 0.1)}


def camera_columns(K: np.ndarray, T_L_C: np.ndarray, image_width: int, range_width: int) -> tuple[int, int]:
    """(c0, c1): the range columns c0 <= c < c1 that the camera's horizontal field of view covers.

    The rays through the outer edges of the image (u = −½ and u = w − ½, the principal row) are
    turned into the LiDAR frame and given their range column (`range_column_of_image_column`);
    the span runs from the column holding the left edge to the one holding the right edge. Only
    directions count (the camera's offset from the LiDAR shifts near points by a few columns,
    see there). KITTI camera 2 at 900 columns: 349..553, about 81.5° of 360°. c1 may exceed W
    when the span wraps past column W − 1 (take columns modulo W).
    """
    left, right = L.range_column_of_image_column(np.array([-0.5, image_width - 0.5]), K, T_L_C, range_width)
    c0, c1 = int(np.floor(left)), int(np.ceil(right))
    if c1 <= c0:
        c1 += range_width
    return c0, c1


def _open(path: Path, seq: str):
    from ..store import open_store

    return open_store(path)[seq]


def _image_tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(np.asarray(image).transpose(2, 0, 1))).float().div_(255.0)


class _StoreDataset(Dataset):
    """What both Datasets share: a lazily opened sequence, its calibration, the camera crop, the
    per-process row readers and the ``transform`` hook."""

    def __init__(self, store: str | Path, seq: str, transform: Callable[[dict], Any] | None = None):
        if transform is not None and not callable(transform):
            raise TypeError(f"transform must be callable (item dict -> item), got {type(transform).__name__}")
        self.path, self.seq = Path(store), str(seq)
        self.transform = transform
        self._sq = None
        self._readers: dict[str, RowReader] = {}
        sq = self.sq  # raises StoreError for a missing store or sequence
        self.range_size = tuple(int(v) for v in sq["range"].shape[1:3])
        self.image_size = tuple(int(v) for v in sq["image"].shape[1:3])
        self.K_net, self.T_L_C2 = sq.K_net, sq.T_L_C2
        self.camera_columns = camera_columns(self.K_net, self.T_L_C2, self.image_size[1], self.range_size[1])
        self.fov = (float(sq.config.range.fov_up_deg), float(sq.config.range.fov_down_deg))
        # Small arrays, read once: an item indexes them instead of asking the store.
        self.frame_id = np.asarray(sq["frame_id"][:], np.int64)
        self.pose = np.asarray(sq["pose"][:], np.float64)

    @property
    def sq(self):
        if self._sq is None:
            self._sq = _open(self.path, self.seq)
        return self._sq

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_sq"] = None  # zarr handles stay in the process that opened them
        state["_readers"] = {}
        return state

    def _row(self, name: str, row: int) -> np.ndarray:
        """Row ``row`` of array ``name``, through this process's `RowReader` of it."""
        reader = self._readers.get(name)
        if reader is None:
            reader = self._readers[name] = RowReader(self.sq[name], f"{self.path}: sequence {self.sq.name}")
        return reader(row)

    def _finish(self, item: dict[str, Any]) -> Any:
        return item if self.transform is None else self.transform(item)

    def crop(self, rng: np.ndarray) -> np.ndarray:
        """(..., H, W) -> (..., H, c1 − c0): the camera's columns of a range image."""
        c0, c1 = self.camera_columns
        return np.take(rng, np.arange(c0, c1) % self.range_size[1], axis=-1)


class FrameDataset(_StoreDataset):
    """One item per usable frame (``frame_ok``) of sequence ``seq``.

    Item keys: ``image`` (3, h, w) float32 in [0, 1]; ``range`` (1, H, W) float32 metres (0 = no
    return); ``pose`` (4, 4) float64 T_W_C2; ``frame_id``, ``row`` int64. With
    ``crop_to_camera``: ``range_crop`` (1, H, c1 − c0), the columns of `camera_columns`. With
    ``depth_image``: ``depth`` (1, h, w) float32, the camera depth z of the range returns seen
    by camera 2, each return at its pixel centre, projected with K_net, nearest wins, 0 = none.
    ``transform``: called on each item dict, its result is the item (augmentation, renaming,
    another format); it runs in the DataLoader worker, so it must pickle.
    """

    def __init__(
        self,
        store: str | Path,
        seq: str,
        *,
        crop_to_camera: bool = False,
        depth_image: bool = False,
        transform: Callable[[dict], Any] | None = None,
    ):
        super().__init__(store, seq, transform)
        self.crop_to_camera, self.depth_image = bool(crop_to_camera), bool(depth_image)
        self.rows = np.flatnonzero(np.asarray(self.sq["frame_ok"][:], dtype=bool))
        self.frame_ids = self.frame_id[self.rows]
        if depth_image:
            height, width = self.range_size
            self._dirs = range_pixel_directions(height, width, *self.fov)
            self._T_C_L = np.linalg.inv(self.T_L_C2)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> Any:
        row = int(self.rows[i])
        rng = self._row("range", row)
        out = {
            "image": _image_tensor(self._row("image", row)),
            "range": torch.from_numpy(rng)[None],
            "pose": torch.from_numpy(self.pose[row].copy()),
            "frame_id": torch.tensor(int(self.frame_ids[i]), dtype=torch.int64),
            "row": torch.tensor(row, dtype=torch.int64),
        }
        if self.crop_to_camera:
            out["range_crop"] = torch.from_numpy(np.ascontiguousarray(self.crop(rng)))[None]
        if self.depth_image:
            d = sparse_depth_image(rng, self._dirs, self._T_C_L, self.K_net, *self.image_size)
            out["depth"] = torch.from_numpy(d)[None]
        return self._finish(out)


class PairDataset(_StoreDataset):
    """One item per stored pair (image t1, cloud t2) of sequence ``seq``, with its labels.

    Args:
        view_width, view_stride: L and Δ (store columns) of ``view_similarity``; default the
            store's own (`cfg.view`). Any L <= W and Δ dividing W (Eq. 9 from the per-column counts).
        max_distance: keep only pairs at most this far apart (metres); None = every stored pair (<= 20 m).
        crop_to_camera: add ``range1_crop``, the cloud's camera columns (`camera_columns`).
        transform: called on each item dict, its result is the item (as for `FrameDataset`).

    Item keys: ``image0`` (3, h, w), ``range1`` (1, H, W); ``row0``, ``row1``, ``frame_id0``,
    ``frame_id1`` int64; ``pose0``, ``pose1`` (4, 4) float64; ``distance`` (m);
    ``visible_columns`` (W,) int64; ``camera_points0``; ``view_similarity`` (W/Δ,) float32;
    ``corr_uv0`` (cap, 2) float32 and ``corr_rc1`` (cap, 2) int64, padded with −1 past
    ``corr_count`` (0 for pairs farther than corr_distance), ``corr_valid`` (cap,) bool; and,
    where the store holds them, ``lidar_overlap`` and ``lidar_yaw`` (NaN = not computed).

    `positive_negative` splits the items into positives and negatives by a label, and `sampler`
    draws batches with a set share of each (`PositiveNegativeSampler`).
    """

    def __init__(
        self,
        store: str | Path,
        seq: str,
        *,
        view_width: int | None = None,
        view_stride: int | None = None,
        max_distance: float | None = None,
        crop_to_camera: bool = False,
        transform: Callable[[dict], Any] | None = None,
    ):
        super().__init__(store, seq, transform)
        sq = self.sq
        view = sq.config.view
        self.view_width = int(view.width if view_width is None else view_width)
        self.view_stride = int(view.stride if view_stride is None else view_stride)
        L.check_view_setting(self.range_size[1], self.view_width, self.view_stride)
        self.crop_to_camera = bool(crop_to_camera)
        if max_distance is not None and not max_distance >= 0:
            raise ValueError(f"max_distance must be >= 0 metres, got {max_distance}")
        self.distance = np.asarray(sq["pair_distance"][:], np.float32)
        self.rows = (
            np.arange(len(self.distance)) if max_distance is None else np.flatnonzero(self.distance <= max_distance)
        )
        self.pairs = np.asarray(sq["pairs"][:], np.int64)
        self.pair_corr = np.asarray(sq["pair_corr"][:], np.int64)
        self.corr_count = np.asarray(sq["corr_count"][:], np.int64)
        self.camera_points = np.asarray(sq["camera_points"][:], np.int64)
        self.cap = int(sq["corr_image_uv"].shape[1])
        self.optional = {n: np.asarray(sq.group[n][:], np.float32) for n in OPTIONAL_PAIR_ARRAYS if n in sq.group}

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> Any:
        p = int(self.rows[i])
        t1, t2 = (int(v) for v in self.pairs[p])
        rng = self._row("range", t2)
        vis = self._row("visible_columns", p).astype(np.int64)
        uv = np.full((self.cap, 2), -1.0, np.float32)
        rc = np.full((self.cap, 2), -1, np.int64)
        q = int(self.pair_corr[p])
        n = int(self.corr_count[q]) if q >= 0 else 0
        if n:
            uv[:n] = self._row("corr_image_uv", q)[:n]
            rc[:n] = self._row("corr_range_rc", q)[:n]
        S = L.view_similarity_from_columns(vis, self.camera_points[t1], self.view_width, self.view_stride)
        out = {
            "image0": _image_tensor(self._row("image", t1)),
            "range1": torch.from_numpy(rng)[None],
            "row0": torch.tensor(t1),
            "row1": torch.tensor(t2),
            "frame_id0": torch.tensor(int(self.frame_id[t1])),
            "frame_id1": torch.tensor(int(self.frame_id[t2])),
            "pose0": torch.from_numpy(self.pose[t1].copy()),
            "pose1": torch.from_numpy(self.pose[t2].copy()),
            "distance": torch.tensor(float(self.distance[p]), dtype=torch.float32),
            "visible_columns": torch.from_numpy(vis),
            "camera_points0": torch.tensor(int(self.camera_points[t1])),
            "view_similarity": torch.from_numpy(S.astype(np.float32)),
            "corr_uv0": torch.from_numpy(uv),
            "corr_rc1": torch.from_numpy(rc),
            "corr_valid": torch.from_numpy(np.arange(self.cap) < n),
            "corr_count": torch.tensor(n),
        }
        if self.crop_to_camera:
            out["range1_crop"] = torch.from_numpy(np.ascontiguousarray(self.crop(rng)))[None]
        for name, values in self.optional.items():
            out[name] = torch.tensor(float(values[p]), dtype=torch.float32)
        return self._finish(out)

    def best_view_similarity(self) -> np.ndarray:
        """(len,) float32: the largest ``view_similarity`` of each item's pair (this dataset's L, Δ).

        From the stored ``view_similarity`` when L, Δ are the store's; otherwise from
        ``visible_columns`` (Eq. 9), a pair block at a time.
        """
        view = self.sq.config.view
        if (self.view_width, self.view_stride) == (int(view.width), int(view.stride)):
            return np.asarray(self.sq["view_similarity"][:], np.float32).max(axis=1)[self.rows]
        out = np.empty(len(self.rows), np.float32)
        block = int(self.sq.config.pairs_per_block)
        for s in range(0, len(self.rows), block):
            rows = self.rows[s : s + block]
            out[s : s + len(rows)] = self.sq.views(rows, self.view_width, self.view_stride).max(axis=1)
        return out

    def positive_negative(
        self, by: str = "view_similarity", positive: float | None = None, negative: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(positives, negatives): item indices (into this dataset) of the pairs each label puts on
        either side; pairs between the two thresholds are in neither.

        ``by`` (defaults in `PAIR_CRITERIA`): ``"view_similarity"``, the best view's S ≥
        ``positive`` (0.6) / ≤ ``negative`` (0.2); ``"distance"``, the cameras ≤ ``positive``
        (3 m) / ≥ ``negative`` (10 m) apart; ``"lidar_overlap"``, overlap ≥ ``positive`` (0.3) /
        ≤ ``negative`` (0.1), in stores made with ``pair.lidar_overlap``. Stored pairs lie within
        20 m (data_spec.md §2), so every negative here is a near one; far negatives are frames
        (`FrameDataset`) farther than 20 m (`kitti_xmodal.data.far_mask`).
        """
        if by not in PAIR_CRITERIA:
            raise ValueError(f"by={by!r}: choose one of {', '.join(PAIR_CRITERIA)}")
        pos_t, neg_t = PAIR_CRITERIA[by]
        pos_t = pos_t if positive is None else float(positive)
        neg_t = neg_t if negative is None else float(negative)
        if by == "distance":
            score = self.distance[self.rows]
            pos, neg = score <= pos_t, score >= neg_t
        else:
            if by == "lidar_overlap":
                overlap = self.optional.get("lidar_overlap")
                if overlap is None or np.isnan(overlap).all():
                    raise StoreError(
                        f"{self.path}: sequence {self.seq} has no LiDAR overlap labels (prepare it with "
                        f"--set pair.lidar_overlap=true)"
                    )
                score = overlap[self.rows]
            else:
                score = self.best_view_similarity()
            pos, neg = score >= pos_t, score <= neg_t
        if (pos & neg).any():
            raise ValueError(f"by={by!r}: thresholds positive={pos_t} and negative={neg_t} overlap")
        return np.flatnonzero(pos), np.flatnonzero(neg)

    def sampler(
        self,
        by: str = "view_similarity",
        positive: float | None = None,
        negative: float | None = None,
        positive_fraction: float = 0.5,
        num_samples: int | None = None,
        seed: int = 0,
    ) -> PositiveNegativeSampler:
        """A `PositiveNegativeSampler` over `positive_negative` (``by``, ``positive``, ``negative``):
        pass it as the DataLoader's ``sampler``."""
        pos, neg = self.positive_negative(by, positive, negative)
        return PositiveNegativeSampler(pos, neg, num_samples, positive_fraction, seed)


def check_same_camera(columns: list[tuple[int, int]], where: str) -> tuple[int, int]:
    """The one camera column span of several sequences; a StoreError when they differ."""
    if len(set(columns)) != 1:
        raise StoreError(
            f"{where}: sequences see different camera columns {sorted(set(columns))}; "
            f"a single-view model crops one span"
        )
    return columns[0]
