"""Spherical projection of LiDAR points into a 360° range image (docs/paper-notes.md §2).

Convention (SemanticKITTI), for a point p = (x, y, z) in the LiDAR frame:

    r     = |p|
    yaw   = -atan2(y, x)                       radians, (-π, π]
    pitch = asin(z / r)                        radians
    col   = floor(0.5 (yaw / π + 1) W)         clipped to [0, W-1]
    row   = floor((1 - (pitch - fov_down) / fov) H)   fov = fov_up - fov_down

so column W/2 looks along LiDAR +x, columns grow clockwise seen from above (towards -y), and a
yaw rotation of the scan by k·360°/W shifts the columns circularly by k. Row 0 is the top
(fov_up). Where several points fall into one pixel the nearest wins (ties: the lower point index).

Rows outside [0, H) lie above fov_up or below fov_down: outside the sensor's vertical field of
view. Every kernel says what it does with them through ``fov_clip``:

- ``fov_clip=False`` (the store's default rule, data_spec.md §3.2): such a point has no pixel
  (row = col = -1, as for a point at r = 0), so it is neither in a range image nor visible;
- ``fov_clip=True`` (SemanticKITTI's projection, the paper read literally): the row is clipped
  into row 0 or H-1.

Columns always wrap: every azimuth is inside the 360° image.

Speed: atan2 and asin dominate the cost of a projection (about 40 ns a point together), and
the visibility test runs this projection on the ~15k camera points of a frame for each of ~400k
pairs. The kernels therefore evaluate both angles with a vectorised polynomial (error below
1e-8 rad, i.e. below 1e-5 px) and call the exact libm functions only for the points whose pixel
coordinate lies within `_GUARD_PX` of a pixel boundary (0.4 % of them). The pixel returned is
therefore the one the formula above gives when evaluated in float64 with libm, at about a third
of the cost of evaluating it so for every point. Any approximation within the guard band gives
that same pixel, which is what lets the loops be rearranged for speed without changing a label.
`project_moved_block` (the visibility test's) moves and projects a block in one vectorised loop;
`load_block` + `project_block` (the per-frame range image's) do the same in two.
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


@njit(cache=True, inline="always", error_model="numpy")
def atan2_fast(y: float, x: float) -> float:
    """atan2(y, x) by polynomial, |error| < 1e-8 rad (float64 in, float64 out).

    Branch-free (selects only), so that loops calling it vectorise.
    """
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    # max(.., tiny) keeps 0/0 out: atan2(0, 0) -> 0 like libm, without a branch.
    t = min(ax, ay) / max(mx, 1e-300)
    s = t * t
    a = t * (_A0 + s * (_A1 + s * (_A2 + s * (_A3 + s * (_A4 + s * (_A5 + s * (_A6 + s * (_A7 + s * _A8))))))))
    a = 0.5 * math.pi - a if ay > ax else a
    a = math.pi - a if x < 0.0 else a
    a = -a if y < 0.0 else a
    return a


@njit(cache=True, inline="always")
def _near_integer(v: float) -> bool:
    f = v - math.floor(v)
    return f < _GUARD_PX or f > 1.0 - _GUARD_PX


@njit(cache=True, inline="always")
def _exact_col(x: float, y: float, width: int) -> float:
    return 0.5 * (-math.atan2(y, x) / math.pi + 1.0) * width


@njit(cache=True, inline="always")
def _exact_row(z: float, r: float, height: int, fov_up: float, fov_down: float) -> float:
    s = min(max(z / r, -1.0), 1.0)
    return (1.0 - (math.asin(s) - fov_down) / (fov_up - fov_down)) * height


@njit(cache=True, inline="always")
def spherical_row(x: float, y: float, z: float, r: float, height: int, fov_up: float, fov_down: float) -> int:
    """Unclipped row of one LiDAR-frame point with range r > 0 (fov in radians): in [0, height)
    exactly when the point lies inside the vertical field of view. Same value as `project_block`."""
    rv = height - (atan2_fast(z, math.sqrt(x * x + y * y)) - fov_down) * (height / (fov_up - fov_down))
    if _near_integer(rv):
        rv = _exact_row(z, r, height, fov_up, fov_down)
    # Clamped to [-1, height] before the cast, so that a ray straight up or down stays an int.
    return int(min(max(math.floor(rv), -1.0), float(height)))


@njit(cache=True, inline="always")
def spherical_pixel(
    x: float, y: float, z: float, r: float, height: int, width: int, fov_up: float, fov_down: float, fov_clip: bool
):
    """(row, col) of one LiDAR-frame point with range r > 0; fov_up/fov_down in radians.

    Returns int64 (row, col); outside the vertical field of view clipped into the border row
    (``fov_clip``) or (-1, -1) (module docstring). The batched `project_block` is faster.
    """
    cv = 0.5 * width - atan2_fast(y, x) * (width / (2.0 * math.pi))
    if _near_integer(cv):
        cv = _exact_col(x, y, width)
    col = min(max(int(math.floor(cv)), 0), width - 1)
    row = spherical_row(x, y, z, r, height, fov_up, fov_down)
    if fov_clip:
        row = min(max(row, 0), height - 1)
    elif row < 0 or row >= height:
        return -1, -1
    return row, col


#: Points per block in the batched kernels: the block's temporaries stay in L1 cache.
BLOCK = 512


@njit(cache=True, error_model="numpy")
def _approx_block(X, Y, Z, n, height, width, fov_up, fov_down, fov_clip, rows, cols, r, exact):
    # A loop of its own, over plain 1-D arrays and without branches, so LLVM vectorises it
    # (AVX2: 4 points at a time). Points within the guard band of a pixel boundary are flagged
    # and redone exactly by `project_block`.
    cs = width / (2.0 * math.pi)
    rs = height / (fov_up - fov_down)
    # Without clipping, rows above/below the window land on -1 / height, and height becomes -1
    # below: the same cast and two selects, so the loop still vectorises.
    lo = 0.0 if fov_clip else -1.0
    hi = height - 1.0 if fov_clip else float(height)
    for k in range(n):
        x = X[k]
        y = Y[k]
        z = Z[k]
        rxy2 = x * x + y * y
        r[k] = math.sqrt(rxy2 + z * z)
        c = 0.5 * width - atan2_fast(y, x) * cs
        v = height - (atan2_fast(z, math.sqrt(rxy2)) - fov_down) * rs
        fc = math.floor(c)
        fv = math.floor(v)
        ec = c - fc
        ev = v - fv
        exact[k] = (ec < _GUARD_PX) | (ec > 1.0 - _GUARD_PX) | (ev < _GUARD_PX) | (ev > 1.0 - _GUARD_PX)
        cols[k] = int(min(max(fc, 0.0), width - 1.0))
        row = int(min(max(fv, lo), hi))
        rows[k] = -1 if row == height else row


@njit(cache=True)
def project_block(X, Y, Z, n, height, width, fov_up, fov_down, fov_clip, rows, cols, r, exact):
    """Pixels of the first n points of the float64 blocks X, Y, Z (LiDAR frame, metres).

    fov_up/fov_down in radians. Writes rows/cols (int64; -1 where r is 0 or not finite, and,
    unless ``fov_clip``, where the point lies outside the vertical field of view; with
    ``fov_clip`` such rows are clipped into the image) and r (range, metres); ``exact`` (bool)
    is a scratch block of the same size. One projection answers both "which pixel" and "inside
    the field of view", so the visibility test pays nothing for the second question.
    """
    _approx_block(X, Y, Z, n, height, width, fov_up, fov_down, fov_clip, rows, cols, r, exact)
    for k in range(n):
        # NaN/inf coordinates would give an undefined pixel index: mark them as no pixel.
        if not (r[k] > 0.0 and r[k] < np.inf):
            rows[k] = -1
            cols[k] = -1
        elif exact[k]:
            row, col = spherical_pixel(X[k], Y[k], Z[k], r[k], height, width, fov_up, fov_down, fov_clip)
            rows[k] = row
            cols[k] = col
        elif rows[k] < 0:
            cols[k] = -1


@njit(cache=True, error_model="numpy")
def project_moved_block(flat, T, s0, n, height, width, fov_up, fov_down, fov_clip, rows, cols, r, slow):
    """`load_block` and the vectorised half of `project_block` in one loop, for points s0 .. s0+n-1.

    flat: the (N, 3) points as one C-contiguous 1-D array; T: (4, 4) float64 to the LiDAR frame;
    fov_up/fov_down in radians. Writes r[:n] (range, metres, the same float64 value as
    `load_block` + `project_block`), rows/cols[:n] (int32) and slow[:n]: where slow is set, the
    pixel must come from `moved_point_pixel` (near a pixel boundary, or r zero or not finite);
    elsewhere rows/cols are the pixel (rows -1 outside the vertical field of view unless
    ``fov_clip``; cols is then meaningless).

    Why fused: indexing ``flat`` at s0 + 3k defeats LLVM's vectoriser (it cannot prove the index
    non-negative), so the separate `load_block` ran scalar at ~3 ns a point; a slice indexed from
    0 vectorises. int32 outputs and ``np.floor`` (a float, where ``math.floor`` is an int64) keep
    the float-to-int casts packed: AVX2 has no packed float64-to-int64 conversion.
    """
    t00, t01, t02, t03 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    t10, t11, t12, t13 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    t20, t21, t22, t23 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    cs = width / (2.0 * math.pi)
    rs = height / (fov_up - fov_down)
    lo = 0.0 if fov_clip else -1.0
    hi = height - 1.0 if fov_clip else float(height)
    f = flat[3 * s0 : 3 * (s0 + n)]
    for k in range(n):
        px = float(f[3 * k])
        py = float(f[3 * k + 1])
        pz = float(f[3 * k + 2])
        x = t00 * px + t01 * py + t02 * pz + t03
        y = t10 * px + t11 * py + t12 * pz + t13
        z = t20 * px + t21 * py + t22 * pz + t23
        rxy2 = x * x + y * y
        rr = math.sqrt(rxy2 + z * z)
        r[k] = rr
        c = 0.5 * width - atan2_fast(y, x) * cs
        v = height - (atan2_fast(z, math.sqrt(rxy2)) - fov_down) * rs
        fc = np.floor(c)
        fv = np.floor(v)
        ec = c - fc
        ev = v - fv
        # written as "all is well" so that a NaN anywhere lands on the slow path
        ok = (ec >= _GUARD_PX) & (ec <= 1.0 - _GUARD_PX) & (ev >= _GUARD_PX) & (ev <= 1.0 - _GUARD_PX)
        slow[k] = not (ok & (rr > 0.0) & (rr < np.inf))
        cols[k] = np.int32(min(max(fc, 0.0), width - 1.0))
        row = np.int32(min(max(fv, lo), hi))
        rows[k] = np.int32(-1) if row == height else row


@njit(cache=True, inline="always")
def moved_point_pixel(flat, T, i, r, height, width, fov_up, fov_down, fov_clip):
    """(row, col) of point i of ``flat`` moved by T, range r (from `project_moved_block`): the slow path.

    (-1, -1) where r is zero or not finite, or outside the vertical field of view unless ``fov_clip``.
    """
    if not (r > 0.0 and r < np.inf):
        return -1, -1
    j = 3 * i
    px = float(flat[j])
    py = float(flat[j + 1])
    pz = float(flat[j + 2])
    x = T[0, 0] * px + T[0, 1] * py + T[0, 2] * pz + T[0, 3]
    y = T[1, 0] * px + T[1, 1] * py + T[1, 2] * pz + T[1, 3]
    z = T[2, 0] * px + T[2, 1] * py + T[2, 2] * pz + T[2, 3]
    return spherical_pixel(x, y, z, r, height, width, fov_up, fov_down, fov_clip)


@njit(cache=True, error_model="numpy")
def load_block(flat, T, s0, n, X, Y, Z):
    """X, Y, Z[:n] = T · points[s0:s0 + n] in float64.

    flat: the (N, 3) points as one C-contiguous 1-D array (``np.ascontiguousarray(p).reshape(-1)``):
    the constant stride of 3 lets the loop vectorise; T: (4, 4) float64.
    """
    t00, t01, t02, t03 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    t10, t11, t12, t13 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    t20, t21, t22, t23 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    base = 3 * s0
    for k in range(n):
        j = base + 3 * k
        x = float(flat[j])
        y = float(flat[j + 1])
        z = float(flat[j + 2])
        X[k] = t00 * x + t01 * y + t02 * z + t03
        Y[k] = t10 * x + t11 * y + t12 * z + t13
        Z[k] = t20 * x + t21 * y + t22 * z + t23


@njit(cache=True)
def block_buffers():
    """Scratch arrays of one block for `load_block` / `project_block`: X, Y, Z, r, exact, rows, cols."""
    return (
        np.empty(BLOCK),
        np.empty(BLOCK),
        np.empty(BLOCK),
        np.empty(BLOCK),
        np.empty(BLOCK, np.bool_),
        np.empty(BLOCK, np.int64),
        np.empty(BLOCK, np.int64),
    )


@njit(cache=True)
def spherical_project(
    xyz: np.ndarray, height: int, width: int, fov_up_deg: float, fov_down_deg: float, fov_clip: bool = False
):
    """Pixel of every point.

    xyz: (N, 3) float32/float64, LiDAR frame, metres.
    Returns rows (N,) int32, cols (N,) int32, r (N,) float64 metres; points with r = 0 (or
    not finite) get row = col = -1, and so do points outside the vertical field of view unless
    ``fov_clip`` (then clipped into the border row, SemanticKITTI's projection).
    """
    n = xyz.shape[0]
    rows = np.empty(n, np.int32)
    cols = np.empty(n, np.int32)
    rr = np.empty(n, np.float64)
    fu = math.radians(fov_up_deg)
    fd = math.radians(fov_down_deg)
    eye = np.eye(4)
    flat = np.ascontiguousarray(xyz[:, :3]).reshape(-1)
    X, Y, Z, rb, exact, rowb, colb = block_buffers()
    for s0 in range(0, n, BLOCK):
        m = min(BLOCK, n - s0)
        load_block(flat, eye, s0, m, X, Y, Z)
        project_block(X, Y, Z, m, height, width, fu, fd, fov_clip, rowb, colb, rb, exact)
        for k in range(m):
            rows[s0 + k] = rowb[k]
            cols[s0 + k] = colb[k]
            rr[s0 + k] = rb[k]
    return rows, cols, rr


@njit(cache=True)
def range_projection(
    xyz: np.ndarray,
    height: int,
    width: int,
    fov_up_deg: float,
    fov_down_deg: float,
    min_range: float,
    max_range: float,
    fov_clip: bool = False,
):
    """Range image of a scan, nearest return per pixel.

    xyz: (N, 3) float32/float64, LiDAR frame, metres. Points with r outside
    [min_range, max_range] are dropped, and so are points outside the vertical field of view
    unless ``fov_clip`` keeps them in the border rows (SemanticKITTI); data_spec.md §3.2 says why
    the store drops them.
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
    # The fused, vectorised block of the visibility test with the identity: the same float64
    # arithmetic as `load_block` + `project_block` (x = 1·x + 0·y + 0·z + 0 in both), so the
    # same pixels and ranges, bit for bit, at a fraction of the scalar load's cost.
    eye = np.eye(4)
    flat = np.ascontiguousarray(xyz[:, :3]).reshape(-1)
    rb = np.empty(BLOCK)
    slow = np.empty(BLOCK, np.bool_)
    rowb = np.empty(BLOCK, np.int32)
    colb = np.empty(BLOCK, np.int32)
    n = xyz.shape[0]
    for s0 in range(0, n, BLOCK):
        m = min(BLOCK, n - s0)
        project_moved_block(flat, eye, s0, m, height, width, fu, fd, fov_clip, rowb, colb, rb, slow)
        for k in range(m):
            r = rb[k]
            if not (r >= min_range and r <= max_range) or r == 0.0:
                continue
            row = int(rowb[k])
            col = int(colb[k])
            if slow[k]:
                row, col = moved_point_pixel(flat, eye, s0 + k, r, height, width, fu, fd, fov_clip)
            if row < 0:
                continue
            if r < best[row, col]:
                best[row, col] = r
                index[row, col] = s0 + k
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
