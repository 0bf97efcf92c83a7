"""From visible points per range column to the similarity of circular views (paper Eq. 9, notes 3 and 5)."""
from __future__ import annotations

import numpy as np


def view_sums(visible_columns: np.ndarray, view_width: int, stride: int) -> np.ndarray:
    """(..., W) counts -> (..., W // stride) int64 sums over views j = columns stride·j … stride·j + L - 1 (mod W)."""
    vc = np.asarray(visible_columns)
    W = vc.shape[-1]
    if not (0 < view_width <= W):
        raise ValueError(f"view width must be in [1, {W}], got {view_width}")
    if not (0 < stride <= W):
        raise ValueError(f"view stride must be in [1, {W}], got {stride}")
    # Circular window sums from one cumulative sum over the columns followed by their first L again.
    ext = np.concatenate([vc, vc[..., :view_width]], axis=-1).astype(np.int64)
    cs = np.concatenate([np.zeros(vc.shape[:-1] + (1,), np.int64), np.cumsum(ext, axis=-1)], axis=-1)
    starts = np.arange(W // stride) * stride
    return cs[..., starts + view_width] - cs[..., starts]


def view_similarity(visible_columns: np.ndarray, camera_points, view_width: int, stride: int) -> np.ndarray:
    """S of each view: visible points in the view / |P'_t1|.

    visible_columns: (..., W) ints, visible points of P'_t1 per range column of cloud t2.
    camera_points: (...) ints, |P'_t1| (broadcast against the leading dimensions).
    Returns (..., W // stride) float32 in [0, 1]; 0 where |P'_t1| = 0.
    """
    sums = view_sums(visible_columns, view_width, stride)
    n = np.asarray(camera_points, dtype=np.float64)[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(n > 0, sums / np.where(n > 0, n, 1.0), 0.0)
    return s.astype(np.float32)
