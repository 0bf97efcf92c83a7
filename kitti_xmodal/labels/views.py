"""From visible points per range column to the similarity of circular views (paper Eq. 9, notes 3 and 5)."""

from __future__ import annotations

import numpy as np
from numba import njit


def _check(W: int, view_width: int, stride: int) -> None:
    if not (0 < view_width <= W):
        raise ValueError(f"view width must be in [1, {W}], got {view_width}")
    if not (0 < stride <= W):
        raise ValueError(f"view stride must be in [1, {W}], got {stride}")


@njit(cache=True)
def _view_sums_rows(vc, view_width, stride):
    # Circular window sums from one running sum over the columns followed by their first L
    # again; exact in int64. NumPy's concatenate/cumsum/fancy-index took ~40 µs a pair, a tenth
    # of a pair's labels, when called per pair.
    n, W = vc.shape
    cs = np.empty(W + view_width + 1, np.int64)
    out = np.empty((n, W // stride), np.int64)
    for i in range(n):
        cs[0] = 0
        for k in range(W + view_width):
            cs[k + 1] = cs[k] + vc[i, k if k < W else k - W]
        for j in range(W // stride):
            out[i, j] = cs[j * stride + view_width] - cs[j * stride]
    return out


@njit(cache=True)
def _similarity_rows(sums, n):
    out = np.empty(sums.shape, np.float32)
    for i in range(sums.shape[0]):
        c = n[i]
        for j in range(sums.shape[1]):
            out[i, j] = np.float32(sums[i, j] / c) if c > 0 else np.float32(0.0)
    return out


def view_sums(visible_columns: np.ndarray, view_width: int, stride: int) -> np.ndarray:
    """(..., W) counts -> (..., W // stride) int64 sums over views j = columns stride·j … stride·j + L - 1 (mod W)."""
    vc = np.asarray(visible_columns)
    W = vc.shape[-1]
    _check(W, view_width, stride)
    return _view_sums_rows(vc.reshape(-1, W), int(view_width), int(stride)).reshape(vc.shape[:-1] + (W // stride,))


def view_similarity(visible_columns: np.ndarray, camera_points, view_width: int, stride: int) -> np.ndarray:
    """S of each view: visible points in the view / |P'_t1|.

    visible_columns: (..., W) ints, visible points of P'_t1 per range column of cloud t2.
    camera_points: (...) ints, |P'_t1| (broadcast against the leading dimensions).
    Returns (..., W // stride) float32 in [0, 1]; 0 where |P'_t1| = 0. (The quotient is taken in
    float64 and rounded once to float32.)
    """
    sums = view_sums(visible_columns, view_width, stride)
    n = np.asarray(camera_points, dtype=np.float64)
    if n.shape != sums.shape[:-1]:
        n = np.broadcast_to(n, sums.shape[:-1])
    n = n.reshape(-1)
    return _similarity_rows(sums.reshape(-1, sums.shape[-1]), n).reshape(sums.shape)
