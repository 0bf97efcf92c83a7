"""Frame- and pair-level torch Datasets for other methods (data_spec.md, "Datasets for other methods").

Thin wrappers over the store reader: dict out, pair members suffixed 0 (image t1) and 1 (cloud
t2), every tensor in store units. They hold no store handle when pickled, so DataLoader workers
open their own.

`camera_columns` gives the range columns the camera sees: what LIP-Loc-style methods crop the
range image to (`FrameDataset(crop_to_camera=True)`, `kitti_xmodal.model.liploc`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import StoreError
from ..geometry.camera_view import range_pixel_directions, sparse_depth_image
from . import labels_from_store as L

#: Pair arrays some stores hold and others do not (format version 2 stores written before the
#: LiDAR-overlap label existed): read when present, never required.
OPTIONAL_PAIR_ARRAYS = ("lidar_overlap", "lidar_yaw")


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
    """What both Datasets share: a lazily opened sequence, its calibration and the camera crop."""

    def __init__(self, store: str | Path, seq: str):
        self.path, self.seq = Path(store), str(seq)
        self._sq = None
        sq = _open(self.path, self.seq)  # raises StoreError for a missing store or sequence
        self.range_size = tuple(int(v) for v in sq["range"].shape[1:3])
        self.image_size = tuple(int(v) for v in sq["image"].shape[1:3])
        self.K_net, self.T_L_C2 = sq.K_net, sq.T_L_C2
        self.camera_columns = camera_columns(self.K_net, self.T_L_C2, self.image_size[1], self.range_size[1])
        self.fov = (float(sq.config.range.fov_up_deg), float(sq.config.range.fov_down_deg))

    @property
    def sq(self):
        if self._sq is None:
            self._sq = _open(self.path, self.seq)
        return self._sq

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_sq"] = None  # zarr handles stay in the process that opened them
        return state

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
    """

    def __init__(self, store: str | Path, seq: str, *, crop_to_camera: bool = False, depth_image: bool = False):
        super().__init__(store, seq)
        self.crop_to_camera, self.depth_image = bool(crop_to_camera), bool(depth_image)
        self.rows = np.flatnonzero(np.asarray(self.sq["frame_ok"][:], dtype=bool))
        self.frame_ids = np.asarray(self.sq["frame_id"][:])[self.rows]
        if depth_image:
            self._dirs = range_pixel_directions(*self.range_size, *self.fov)
            self._T_C_L = np.linalg.inv(self.T_L_C2)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict[str, Any]:
        row = int(self.rows[i])
        rng = np.asarray(self.sq["range"][row], np.float32)
        out = {
            "image": _image_tensor(self.sq["image"][row]),
            "range": torch.from_numpy(rng)[None],
            "pose": torch.from_numpy(np.asarray(self.sq["pose"][row], np.float64)),
            "frame_id": torch.tensor(int(self.frame_ids[i]), dtype=torch.int64),
            "row": torch.tensor(row, dtype=torch.int64),
        }
        if self.crop_to_camera:
            out["range_crop"] = torch.from_numpy(np.ascontiguousarray(self.crop(rng)))[None]
        if self.depth_image:
            d = sparse_depth_image(rng, self._dirs, self._T_C_L, self.K_net, *self.image_size)
            out["depth"] = torch.from_numpy(d)[None]
        return out


class PairDataset(_StoreDataset):
    """One item per stored pair (image t1, cloud t2) of sequence ``seq``, with its labels.

    Args:
        view_width, view_stride: L and Δ (store columns) of ``view_similarity``; default the
            store's own (`cfg.view`). Any L <= W and Δ dividing W (Eq. 9 from the per-column counts).
        max_distance: keep only pairs at most this far apart (metres); None = every stored pair (<= 20 m).
        crop_to_camera: add ``range1_crop``, the cloud's camera columns (`camera_columns`).

    Item keys: ``image0`` (3, h, w), ``range1`` (1, H, W); ``row0``, ``row1``, ``frame_id0``,
    ``frame_id1`` int64; ``pose0``, ``pose1`` (4, 4) float64; ``distance`` (m);
    ``visible_columns`` (W,) int64; ``camera_points0``; ``view_similarity`` (W/Δ,) float32;
    ``corr_uv0`` (cap, 2) float32 and ``corr_rc1`` (cap, 2) int64, padded with −1 past
    ``corr_count`` (0 for pairs farther than corr_distance), ``corr_valid`` (cap,) bool; and,
    where the store holds them, ``lidar_overlap`` and ``lidar_yaw`` (NaN = not computed).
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
    ):
        super().__init__(store, seq)
        view = self.sq.config.view
        self.view_width = int(view.width if view_width is None else view_width)
        self.view_stride = int(view.stride if view_stride is None else view_stride)
        L.check_view_setting(self.range_size[1], self.view_width, self.view_stride)
        self.crop_to_camera = bool(crop_to_camera)
        dist = np.asarray(self.sq["pair_distance"][:])
        if max_distance is not None and not max_distance >= 0:
            raise ValueError(f"max_distance must be >= 0 metres, got {max_distance}")
        self.rows = np.arange(len(dist)) if max_distance is None else np.flatnonzero(dist <= max_distance)
        self.pairs = np.asarray(self.sq["pairs"][:], np.int64)
        self.pair_corr = np.asarray(self.sq["pair_corr"][:], np.int64)
        self.corr_count = np.asarray(self.sq["corr_count"][:], np.int64)
        self.camera_points = np.asarray(self.sq["camera_points"][:], np.int64)
        self.frame_id = np.asarray(self.sq["frame_id"][:], np.int64)
        self.cap = int(self.sq["corr_image_uv"].shape[1])
        self.optional = tuple(n for n in OPTIONAL_PAIR_ARRAYS if n in self.sq.group)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict[str, Any]:
        sq, p = self.sq, int(self.rows[i])
        t1, t2 = (int(v) for v in self.pairs[p])
        rng = np.asarray(sq["range"][t2], np.float32)
        vis = np.asarray(sq["visible_columns"][p], np.int64)
        uv = np.full((self.cap, 2), -1.0, np.float32)
        rc = np.full((self.cap, 2), -1, np.int64)
        q = int(self.pair_corr[p])
        n = int(self.corr_count[q]) if q >= 0 else 0
        if n:
            uv[:n] = sq["corr_image_uv"][q, :n]
            rc[:n] = sq["corr_range_rc"][q, :n]
        out = {
            "image0": _image_tensor(sq["image"][t1]),
            "range1": torch.from_numpy(rng)[None],
            "row0": torch.tensor(t1),
            "row1": torch.tensor(t2),
            "frame_id0": torch.tensor(int(self.frame_id[t1])),
            "frame_id1": torch.tensor(int(self.frame_id[t2])),
            "pose0": torch.from_numpy(np.asarray(sq["pose"][t1], np.float64)),
            "pose1": torch.from_numpy(np.asarray(sq["pose"][t2], np.float64)),
            "distance": torch.tensor(float(sq["pair_distance"][p]), dtype=torch.float32),
            "visible_columns": torch.from_numpy(vis),
            "camera_points0": torch.tensor(int(self.camera_points[t1])),
            "view_similarity": torch.from_numpy(
                L.view_similarity_from_columns(vis, self.camera_points[t1], self.view_width, self.view_stride).astype(
                    np.float32
                )
            ),
            "corr_uv0": torch.from_numpy(uv),
            "corr_rc1": torch.from_numpy(rc),
            "corr_valid": torch.from_numpy(np.arange(self.cap) < n),
            "corr_count": torch.tensor(n),
        }
        if self.crop_to_camera:
            out["range1_crop"] = torch.from_numpy(np.ascontiguousarray(self.crop(rng)))[None]
        for name in self.optional:
            out[name] = torch.tensor(float(sq.group[name][p]), dtype=torch.float32)
        return out


def check_same_camera(columns: list[tuple[int, int]], where: str) -> tuple[int, int]:
    """The one camera column span of several sequences; a StoreError when they differ."""
    if len(set(columns)) != 1:
        raise StoreError(
            f"{where}: sequences see different camera columns {sorted(set(columns))}; "
            f"a single-view model crops one span"
        )
    return columns[0]
