"""Plain NumPy oracle of the LiDAR-to-LiDAR overlap and yaw (data_spec.md §3.6).

Written from the definition, with exact libm angles and no shared code with the Numba kernels:
move the returns of D_t2 into LiDAR t1, keep those within the range limits and (unless
``clip_rows``) inside the vertical field of view, take the nearest per pixel, and count the
pixels of D_t1 whose range agrees within ε.
"""

from __future__ import annotations

import math

import numpy as np


def moved_range_image(
    range_xyz_t2, range_t2, T_L1_L2, H, W, fov_up_deg, fov_down_deg, min_range, max_range, clip_rows=False
):
    p = np.asarray(range_xyz_t2, np.float64)[np.asarray(range_t2) > 0]
    q = p @ T_L1_L2[:3, :3].T + T_L1_L2[:3, 3]
    r = np.linalg.norm(q, axis=1)
    fu, fd = math.radians(fov_up_deg), math.radians(fov_down_deg)
    with np.errstate(invalid="ignore", divide="ignore"):
        col = np.floor(0.5 * (-np.arctan2(q[:, 1], q[:, 0]) / np.pi + 1.0) * W)
        row = np.floor((1.0 - (np.arcsin(np.clip(q[:, 2] / r, -1, 1)) - fd) / (fu - fd)) * H)
    keep = (r >= min_range) & (r <= max_range) & (r > 0)
    if clip_rows:
        row = np.clip(row, 0, H - 1)
    else:
        keep &= (row >= 0) & (row < H)
    col = np.clip(col, 0, W - 1)
    out = np.full(H * W, np.inf)
    np.minimum.at(out, (row[keep] * W + col[keep]).astype(np.int64), r[keep])
    out[np.isinf(out)] = 0.0
    return out.reshape(H, W)


def scan_overlap(
    range_t1, range_xyz_t2, range_t2, T_L1_L2, fov_up_deg, fov_down_deg, min_range, max_range, epsilon, clip_rows=False
):
    """(matched, valid) pixels of D_t1."""
    H, W = range_t1.shape
    moved = moved_range_image(
        range_xyz_t2, range_t2, T_L1_L2, H, W, fov_up_deg, fov_down_deg, min_range, max_range, clip_rows
    )
    d = np.asarray(range_t1, np.float64)
    valid = d > 0
    matched = valid & (moved > 0) & (np.abs(moved - d) < epsilon)
    return int(matched.sum()), int(valid.sum())


def relative_yaw(T_L1_L2):
    """ZYX yaw of the rotation part, radians."""
    return math.atan2(T_L1_L2[1, 0], T_L1_L2[0, 0])


def overlapnet_yaw_index(yaw, bins=360):
    """OverlapNet's discretised yaw (its orientation-head target), wrapped into 0..bins-1."""
    return (math.floor(-(yaw / math.pi) * bins) // 2 + bins // 2) % bins
