"""Visible-point test of paper Eq. 8, counted per point (docs/paper-notes.md §5).

A point of P'_t1 (camera-2 frame at t1), moved into the LiDAR frame at t2, is visible when its
pixel in the range image D_t2 holds a return (D > 0) and |D - r| < ε, r its range at t2.
Counting points (not pixels of a second range image D'_t2) is what lets S reach 1 for a
cloud taken where the image was taken.

Its pixel must exist: a point whose elevation at t2 lies above fov_up or below fov_down was
never looked at by the sensor at t2 and is not visible (``fov_clip=False``, the store's rule).
Clipping it into the border row instead (``fov_clip=True``, the paper's projection read
literally) compares it with a return at another elevation; on a wall nearer than ~70 m the two
ranges still agree within ε, so S was inflated exactly next to buildings.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .spherical import BLOCK, moved_point_pixel, project_moved_block


@njit(cache=True)
def _visible_columns_of(points, T, range_t2, fov_up_deg, fov_down_deg, epsilon, fov_clip, out_cols):
    """out_cols[i] = range column of point i if visible, else -1."""
    height = range_t2.shape[0]
    width = range_t2.shape[1]
    fu = math.radians(fov_up_deg)
    fd = math.radians(fov_down_deg)
    rb = np.empty(BLOCK)
    slow = np.empty(BLOCK, np.bool_)
    rows = np.empty(BLOCK, np.int32)
    cols = np.empty(BLOCK, np.int32)
    flat = np.ascontiguousarray(points[:, :3]).reshape(-1)
    n = points.shape[0]
    for s0 in range(0, n, BLOCK):
        m = min(BLOCK, n - s0)
        project_moved_block(flat, T, s0, m, height, width, fu, fd, fov_clip, rows, cols, rb, slow)
        for k in range(m):
            row = np.int64(rows[k])
            col = np.int64(cols[k])
            if slow[k]:
                row, col = moved_point_pixel(flat, T, s0 + k, rb[k], height, width, fu, fd, fov_clip)
            vis = -1
            if row >= 0:
                d = range_t2[row, col]
                if d > 0.0 and abs(d - rb[k]) < epsilon:
                    vis = col  # type: ignore[assignment]  # Numba unifies the literal -1 and col as int64
            out_cols[s0 + k] = vis


@njit(cache=True)
def visible_mask(
    points: np.ndarray,
    T: np.ndarray,
    range_t2: np.ndarray,
    fov_up_deg: float,
    fov_down_deg: float,
    epsilon: float,
    fov_clip: bool = False,
) -> np.ndarray:
    """(M,) bool: which points are visible in range_t2.

    points: (M, 3) float32 (e.g. P'_t1 in the camera frame at t1); T: (4, 4) float64 from the
    points' frame to the LiDAR frame at t2 (T_L2_C1); range_t2: (H, W) float32 metres, 0 = none;
    epsilon: metres; fov_clip: clip rows outside the vertical field of view into the image
    instead of calling those points not visible (module docstring).
    """
    cols = np.empty(points.shape[0], np.int64)
    _visible_columns_of(points, T, range_t2, fov_up_deg, fov_down_deg, epsilon, fov_clip, cols)
    return cols >= 0


@njit(cache=True)
def count_visible_columns(
    points: np.ndarray,
    T: np.ndarray,
    range_t2: np.ndarray,
    fov_up_deg: float,
    fov_down_deg: float,
    epsilon: float,
    fov_clip: bool = False,
) -> np.ndarray:
    """(W,) int32: visible points (as in `visible_mask`) per range column of range_t2."""
    # The same blocks as `_visible_columns_of`, counted as they are tested: no per-point column
    # array to allocate, fill and read back (~10 % of the kernel at 15k points). The count stays
    # a branch: a branch-free increment (of a dummy column for the points not visible) chains
    # every increment through one memory cell and measured 1.5x slower.
    height = range_t2.shape[0]
    width = range_t2.shape[1]
    fu = math.radians(fov_up_deg)
    fd = math.radians(fov_down_deg)
    rb = np.empty(BLOCK)
    slow = np.empty(BLOCK, np.bool_)
    rows = np.empty(BLOCK, np.int32)
    cols = np.empty(BLOCK, np.int32)
    flat = np.ascontiguousarray(points[:, :3]).reshape(-1)
    n = points.shape[0]
    counts = np.zeros(width, np.int32)
    for s0 in range(0, n, BLOCK):
        m = min(BLOCK, n - s0)
        project_moved_block(flat, T, s0, m, height, width, fu, fd, fov_clip, rows, cols, rb, slow)
        for k in range(m):
            row = np.int64(rows[k])
            col = np.int64(cols[k])
            if slow[k]:
                row, col = moved_point_pixel(flat, T, s0 + k, rb[k], height, width, fu, fd, fov_clip)
            if row >= 0:
                d = range_t2[row, col]
                if d > 0.0 and abs(d - rb[k]) < epsilon:
                    counts[col] += 1
    return counts
