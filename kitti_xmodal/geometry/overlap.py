"""LiDAR-to-LiDAR overlap of two whole scans and their relative yaw (OverlapNet's ground truth).

Overlap of scan t1 with scan t2 (data_spec.md §3.6): the returns of range image D_t2 are moved
into the LiDAR frame of t1 and projected into a range image of D_t1's size, nearest return per
pixel (D'); a pixel of D_t1 is *matched* when D_t1 > 0, D' > 0 and |D' - D_t1| < ε. The overlap
is (matched pixels) / (pixels of D_t1 with a return), in [0, 1].

The vertical field-of-view decision is explicit (``clip_rows``): by default a moved return
counts only when its unclipped row lies inside the image (0 <= row < H), i.e. when the sensor
at t1 could have seen it; ``clip_rows=True`` clamps it into the border rows as OverlapNet's own
projection does. Columns always wrap.

The projection evaluates the angles with the polynomial ``atan2_fast`` and redoes the points
near a pixel boundary with exact libm angles, so the pixel is the one the float64 libm formula
gives (the same scheme as ``geometry/spherical.py``), but the row is computed here without
clipping, so that this module does not depend on the clipping rule of the shared projection.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .spherical import atan2_fast

#: A pixel coordinate this close to an integer is recomputed with exact atan2/asin (the
#: polynomial's error is below 1e-5 px at the sizes used).
_GUARD_PX = 1e-3


@njit(cache=True, inline="always")
def _near_integer(v: float) -> bool:
    f = v - math.floor(v)
    return f < _GUARD_PX or f > 1.0 - _GUARD_PX


@njit(cache=True)
def moved_range_image(
    range_xyz_t2, range_t2, T_L1_L2, height, width, fov_up_deg, fov_down_deg, min_range, max_range, clip_rows
):
    """D': the returns of D_t2 moved into the LiDAR frame of t1, nearest per pixel.

    range_xyz_t2: (H2, W2, 3) float32, the point behind each pixel of D_t2 (LiDAR frame at t2);
    range_t2: (H2, W2) float32 metres, 0 = no return (selects which pixels hold a point);
    T_L1_L2: (4, 4) float64, LiDAR t2 -> LiDAR t1.
    A moved point is dropped when its range lies outside [min_range, max_range] and, unless
    ``clip_rows``, when its unclipped row lies outside [0, height).
    Returns (height, width) float64 metres, 0 = nothing projected there.
    """
    fu = math.radians(fov_up_deg)
    fd = math.radians(fov_down_deg)
    cs = width / (2.0 * math.pi)
    rs = height / (fu - fd)
    best = np.full((height, width), np.inf)
    t00, t01, t02, t03 = T_L1_L2[0, 0], T_L1_L2[0, 1], T_L1_L2[0, 2], T_L1_L2[0, 3]
    t10, t11, t12, t13 = T_L1_L2[1, 0], T_L1_L2[1, 1], T_L1_L2[1, 2], T_L1_L2[1, 3]
    t20, t21, t22, t23 = T_L1_L2[2, 0], T_L1_L2[2, 1], T_L1_L2[2, 2], T_L1_L2[2, 3]
    for i in range(range_t2.shape[0]):
        for j in range(range_t2.shape[1]):
            if not (range_t2[i, j] > 0.0):
                continue
            px = float(range_xyz_t2[i, j, 0])
            py = float(range_xyz_t2[i, j, 1])
            pz = float(range_xyz_t2[i, j, 2])
            x = t00 * px + t01 * py + t02 * pz + t03
            y = t10 * px + t11 * py + t12 * pz + t13
            z = t20 * px + t21 * py + t22 * pz + t23
            rxy = math.sqrt(x * x + y * y)
            r = math.sqrt(x * x + y * y + z * z)
            if not (r >= min_range and r <= max_range) or r == 0.0:
                continue
            cv = 0.5 * width - atan2_fast(y, x) * cs
            if _near_integer(cv):
                cv = 0.5 * (-math.atan2(y, x) / math.pi + 1.0) * width
            rv = height - (atan2_fast(z, rxy) - fd) * rs
            if _near_integer(rv):
                rv = (1.0 - (math.asin(min(max(z / r, -1.0), 1.0)) - fd) / (fu - fd)) * height
            row = int(math.floor(rv))
            if row < 0 or row >= height:
                if not clip_rows:
                    continue
                row = min(max(row, 0), height - 1)
            # cv lies in [0, W) up to the polynomial's rounding at yaw = ±π: clamp that.
            col = min(max(int(math.floor(cv)), 0), width - 1)
            if r < best[row, col]:
                best[row, col] = r
    for i in range(height):
        for j in range(width):
            if best[i, j] == np.inf:
                best[i, j] = 0.0
    return best


@njit(cache=True)
def scan_overlap(
    range_t1, range_xyz_t2, range_t2, T_L1_L2, fov_up_deg, fov_down_deg, min_range, max_range, epsilon, clip_rows
):
    """Overlap of scan t1 with scan t2: (matched pixels of D_t1, pixels of D_t1 with a return).

    range_t1: (H, W) float32 metres, 0 = none; the other arguments as in `moved_range_image`.
    The overlap is the first over the second (0 where D_t1 is empty).
    """
    height = range_t1.shape[0]
    width = range_t1.shape[1]
    moved = moved_range_image(
        range_xyz_t2, range_t2, T_L1_L2, height, width, fov_up_deg, fov_down_deg, min_range, max_range, clip_rows
    )
    matched = 0
    valid = 0
    for i in range(height):
        for j in range(width):
            d = range_t1[i, j]
            if d > 0.0:
                valid += 1
                m = moved[i, j]
                if m > 0.0 and abs(m - d) < epsilon:
                    matched += 1
    return matched, valid


@njit(cache=True)
def relative_yaw(T_L1_L2) -> float:
    """Yaw of LiDAR t2 relative to LiDAR t1, radians in (-π, π]: the rotation about t1's z axis
    (up), counter-clockwise seen from above, of the ZYX (yaw-pitch-roll) decomposition of the
    rotation part of T_L1_L2: atan2(R[1, 0], R[0, 0])."""
    return math.atan2(T_L1_L2[1, 0], T_L1_L2[0, 0])
