"""The camera's view of a stored range image: its column span, and a sparse depth image.

Pure NumPy, no I/O. The store keeps the range of each return, not the point, so a return is
placed at the centre of its range pixel (data_spec.md §3.2 inverted): the direction error is
at most half a pixel, 0.2° horizontally and 0.29° vertically at 48×900.
"""

from __future__ import annotations

import numpy as np


def range_pixel_directions(height: int, width: int, fov_up_deg: float, fov_down_deg: float) -> np.ndarray:
    """(H, W, 3) unit vectors in the LiDAR frame through the centre of every range pixel.

    The inverse of the SemanticKITTI projection of data_spec.md §3.2 at pixel centres:
    yaw = (2 (col + ½) / W − 1) π (clockwise, column W/2 looks along +x),
    pitch = fov_down + (1 − (row + ½) / H) (fov_up − fov_down).
    """
    up, down = np.radians(fov_up_deg), np.radians(fov_down_deg)
    yaw = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * np.pi
    pitch = down + (1.0 - (np.arange(height) + 0.5) / height) * (up - down)
    cp = np.cos(pitch)[:, None]
    # yaw = −atan2(y, x) in the projection, hence y = −sin(yaw).
    return np.stack(np.broadcast_arrays(cp * np.cos(yaw)[None], -cp * np.sin(yaw)[None], np.sin(pitch)[:, None]), -1)


def range_image_points(rng: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points (M, 3) in the LiDAR frame, flat pixel index (M,)) of the returns of a range image (0 = none)."""
    flat = np.asarray(rng, np.float64).reshape(-1)
    idx = np.flatnonzero(flat > 0)
    return directions.reshape(-1, 3)[idx] * flat[idx, None], idx


def sparse_depth_image(
    rng: np.ndarray, directions: np.ndarray, T_C_L: np.ndarray, K: np.ndarray, height: int, width: int
) -> np.ndarray:
    """(h, w) float32 camera depth z (metres) of the range returns seen by the camera; 0 = none.

    Each return is moved into the camera frame (``T_C_L``), kept when z > 0, projected with
    ``K`` and rounded to its pixel (⌊u + ½⌋, ⌊v + ½⌋, data_spec.md §3.1); the nearest return
    wins a pixel.
    """
    pts, _ = range_image_points(rng, directions)
    T = np.asarray(T_C_L, np.float64)
    cam = pts @ T[:3, :3].T + T[:3, 3]
    cam = cam[cam[:, 2] > 0]
    uvw = cam @ np.asarray(K, np.float64).T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    ok = (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    z = cam[ok, 2]
    pix = np.floor(v[ok] + 0.5).astype(np.int64) * width + np.floor(u[ok] + 0.5).astype(np.int64)
    depth = np.full(height * width, np.inf)
    np.minimum.at(depth, pix, z)
    depth[np.isinf(depth)] = 0.0
    return depth.reshape(height, width).astype(np.float32)
