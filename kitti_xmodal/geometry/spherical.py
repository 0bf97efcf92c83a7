"""Spherical projection of LiDAR points into a 360° range image (paper-notes point 2).

Convention (SemanticKITTI), for a point p = (x, y, z) in the LiDAR frame:

    r     = |p|
    yaw   = -atan2(y, x)                       radians, (-π, π]
    pitch = asin(z / r)                        radians
    col   = floor(0.5 (yaw / π + 1) W)         clipped to [0, W-1]
    row   = floor((1 - (pitch - fov_down) / fov) H)   clipped to [0, H-1], fov = fov_up - fov_down

so column W/2 looks along LiDAR +x, columns grow clockwise seen from above (towards -y), and a
yaw rotation of the scan by k·360°/W shifts the columns circularly by k. Row 0 is the top
(fov_up). Where several points fall into one pixel the nearest wins (ties: the lower point index).

Speed: atan2 and asin dominate the cost of a projection (about 40 ns a point together), and
the visibility test runs this projection on ~25k points for each of ~400k pairs. The kernels
therefore evaluate both angles with a polynomial (error below 1e-8 rad, i.e. below 1e-5 px) and
call the exact libm functions only for the rare points whose pixel coordinate lies within
`_GUARD_PX` of a pixel boundary. The pixel returned is therefore the one the exact formula above
gives (bit for bit in the formula's float64 evaluation), at roughly a third of the cost.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# atan(t) ≈ t · P(t²) on t in [0, 1]: least-squares fit on Chebyshev nodes (our own fit,
# max abs error 6.3e-9 rad, checked in tests/test_geometry.py).
_A0 = 0.9999999055434062
_A1 = -0.33332657838614743
_A2 = 0.19986537259375237
_A3 = -0.1416433173419236
_A4 = 0.10507313691408755
_A5 = -0.07247937985930046
_A6 = 0.03989941137281563
_A7 = -0.014458605262044837
_A8 = 0.0024682234263997613

#: A pixel coordinate this close to an integer is recomputed with exact atan2/asin. The
#: polynomial's error is below 1e-5 px at W = 4096 columns, so 1e-3 px leaves a wide margin.
_GUARD_PX = 1e-3


@njit(cache=True, inline="always")
def atan2_fast(y: float, x: float) -> float:
    """atan2(y, x) by polynomial, |error| < 1e-8 rad (float64 in, float64 out)."""
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    if mx == 0.0:
        return 0.0
    t = min(ax, ay) / mx
    s = t * t
    a = t * (_A0 + s * (_A1 + s * (_A2 + s * (_A3 + s * (_A4 + s * (_A5 + s * (_A6 + s * (_A7 + s * _A8))))))))
    if ay > ax:
        a = 0.5 * math.pi - a
    if x < 0.0:
        a = math.pi - a
    if y < 0.0:
        a = -a
    return a


@njit(cache=True, inline="always")
def _near_integer(v: float) -> bool:
    f = v - math.floor(v)
    return f < _GUARD_PX or f > 1.0 - _GUARD_PX


@njit(cache=True, inline="always")
def spherical_pixel(x: float, y: float, z: float, r: float, height: int, width: int,
                    fov_up: float, fov_down: float):
    """(row, col) of a LiDAR-frame point with range r > 0; fov_up/fov_down in radians.

    Returns int64 (row, col), clipped to the image.
    """
    fov = fov_up - fov_down
    cv = 0.5 * (-atan2_fast(y, x) / math.pi + 1.0) * width
    if _near_integer(cv):
        cv = 0.5 * (-math.atan2(y, x) / math.pi + 1.0) * width
    rv = (1.0 - (atan2_fast(z, math.sqrt(x * x + y * y)) - fov_down) / fov) * height
    if _near_integer(rv):
        s = min(max(z / r, -1.0), 1.0)
        rv = (1.0 - (math.asin(s) - fov_down) / fov) * height
    col = int(math.floor(cv))
    row = int(math.floor(rv))
    col = min(max(col, 0), width - 1)
    row = min(max(row, 0), height - 1)
    return row, col


@njit(cache=True)
def spherical_project(xyz: np.ndarray, height: int, width: int, fov_up_deg: float, fov_down_deg: float):
    """Pixel of every point.

    xyz: (N, 3) float32/float64, LiDAR frame, metres.
    Returns rows (N,) int32, cols (N,) int32, r (N,) float64 metres; points with r = 0 get
    row = col = -1.
    """
    n = xyz.shape[0]
    rows = np.empty(n, np.int32)
    cols = np.empty(n, np.int32)
    rr = np.empty(n, np.float64)
    fu = math.radians(fov_up_deg)
    fd = math.radians(fov_down_deg)
    for i in range(n):
        x = float(xyz[i, 0])
        y = float(xyz[i, 1])
        z = float(xyz[i, 2])
        r = math.sqrt(x * x + y * y + z * z)
        rr[i] = r
        if r > 0.0:
            row, col = spherical_pixel(x, y, z, r, height, width, fu, fd)
            rows[i] = row
            cols[i] = col
        else:
            rows[i] = -1
            cols[i] = -1
    return rows, cols, rr


@njit(cache=True)
def range_projection(xyz: np.ndarray, height: int, width: int, fov_up_deg: float, fov_down_deg: float,
                     min_range: float, max_range: float):
    """Range image of a scan, nearest return per pixel.

    xyz: (N, 3) float32/float64, LiDAR frame, metres. Points with r outside
    [min_range, max_range] are dropped.
    Returns
      range (H, W) float32 metres, 0 = no return;
      range_xyz (H, W, 3) float32, the LiDAR-frame point behind each pixel (0 where none);
      index (H, W) int32, the row of that point in ``xyz`` (-1 where none).
    """
    fu = math.radians(fov_up_deg)
    fd = math.radians(fov_down_deg)
    # float64 ranges decide "nearest", so the winner does not depend on float32 rounding.
    best = np.full((height, width), np.inf)
    index = np.full((height, width), -1, np.int32)
    for i in range(xyz.shape[0]):
        x = float(xyz[i, 0])
        y = float(xyz[i, 1])
        z = float(xyz[i, 2])
        r = math.sqrt(x * x + y * y + z * z)
        if not (r >= min_range and r <= max_range) or r == 0.0:
            continue
        row, col = spherical_pixel(x, y, z, r, height, width, fu, fd)
        if r < best[row, col]:
            best[row, col] = r
            index[row, col] = i
    rng = np.zeros((height, width), np.float32)
    pts = np.zeros((height, width, 3), np.float32)
    for row in range(height):
        for col in range(width):
            i = index[row, col]
            if i >= 0:
                rng[row, col] = best[row, col]
                pts[row, col, 0] = xyz[i, 0]
                pts[row, col, 1] = xyz[i, 1]
                pts[row, col, 2] = xyz[i, 2]
    return rng, pts, index
