"""Pixel correspondences between image t1 and range image t2 (docs/paper-notes.md §7), with the depth test.

Each return that range image D_t2 holds (one point per range pixel, the nearest) is moved into
the camera frame at t1, projected by pinhole into the network image, and kept when it lies
inside the image, in front of the camera, and is not hidden.

Depth test. Camera t1's own points are known only through their z-buffer in the network image
(``FrameData.cam_depth``), which is sparse: about 2.5 network pixels between LiDAR beams. A point
at (u, v) with camera depth z is *hidden* when, among the z-buffer pixels within ``window``
pixels of its own pixel, the one whose centre is nearest to (u, v) holds a depth below
z - ``margin``. (Ties go to the pixel nearer the point's own pixel, then row-major.)
Why the nearest and not the smallest depth in the window: on surfaces seen at a grazing angle
(the road beyond ~10 m) the neighbouring beam, 2-3 pixels away, is metres nearer, and the
smallest-depth rule then removes 30-60 % of the truly visible points at 10-40 m of a real KITTI
scan paired with itself (measured on raw 2011_09_26 frame 3; the nearest-pixel rule keeps 99.7 %).
A point behind an occluder still meets the occluder's points as its nearest neighbours, and the
window lets it find them through the gaps between beams.

Subsampling (`sample_visible_correspondences`). At most ``cap`` of the visible correspondences are kept:
candidates are visited in a random order (a Fisher-Yates shuffle driven by SplitMix64 from
``seed``), and the first ``cap`` that pass the depth test are kept, returned in range-pixel
order. The first k visible items of a uniformly random order are a uniformly random k-subset of
the visible ones, so this is a plain seeded draw without replacement; it only spares the depth
test of candidates that would be thrown away (typically 7 of 8).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .pinhole import in_image

_U64 = (1 << 64) - 1
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TWO_M53 = 2.0**-53

#: |(u, v) - pixel centre| <= sqrt(0.5) for the point's own pixel floor(u + 0.5), floor(v + 0.5).
_HALF_DIAG = 0.7071068

#: Candidates depth-tested at a time while sampling.
_CHUNK = 256


def seed_state(seed: int) -> np.uint64:
    """A Python int seed (any size, any sign) as the SplitMix64 state the kernels take."""
    return np.uint64(int(seed) & _U64)


@njit(cache=True)
def splitmix64(state):
    """One SplitMix64 step: (next state, 64-bit output), both uint64."""
    state = state + _GOLDEN
    z = state
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return state, z ^ (z >> _S31)


@njit(cache=True)
def uniform_below(out, n: int) -> int:
    """An integer in [0, n) from a uint64 draw: floor(53-bit fraction · n), capped at n - 1."""
    k = int(math.floor(float(out >> _S11) * _TWO_M53 * n))
    return min(k, n - 1)


@njit(cache=True)
def window_offsets(window: int) -> np.ndarray:
    """(K, 3) float64 rows (dv, du, |(dv, du)|) of the square window, nearest first (stable).

    Visiting the window outwards lets the depth test stop after the first ring that cannot hold
    a nearer pixel; with a z-buffer 20-30 % full that is a handful of reads instead of (2w+1)^2.
    """
    if window < 0:
        return np.zeros((0, 3))
    n = 2 * window + 1
    out = np.empty((n * n, 3))
    k = 0
    for dv in range(-window, window + 1):
        for du in range(-window, window + 1):
            out[k, 0] = dv
            out[k, 1] = du
            out[k, 2] = math.sqrt(dv * dv + du * du)
            k += 1
    order = np.argsort(out[:, 2], kind="mergesort")
    return out[order].copy()


@njit(cache=True)
def _depth_test_into(uv, z, idx, n, depth, margin, offsets, out):
    # out[k] = candidate idx[k] is not hidden, for k < n. One flat loop, no helper taking
    # arrays: a call per point costs more than the test (Numba reference-counts array arguments).
    h = depth.shape[0]
    w = depth.shape[1]
    n_off = offsets.shape[0]
    for k in range(n):
        i = idx[k]
        u = float(uv[i, 0])
        v = float(uv[i, 1])
        pu = int(math.floor(u + 0.5))
        pv = int(math.floor(v + 0.5))
        best = np.inf
        nearest = 0.0
        for o in range(n_off):
            # Every pixel from here on is at least ring - sqrt(0.5) away from (u, v).
            lower = offsets[o, 2] - _HALF_DIAG
            if lower > 0.0 and lower * lower > best:
                break
            vv = pv + int(offsets[o, 0])
            uu = pu + int(offsets[o, 1])
            if vv < 0 or vv >= h or uu < 0 or uu >= w:
                continue
            d = depth[vv, uu]
            if d > 0.0:
                q = (uu - u) * (uu - u) + (vv - v) * (vv - v)
                # strict: of equally near pixels the first in `window_offsets` order wins
                if q < best:
                    best = q
                    nearest = d
        out[k] = not (nearest > 0.0 and nearest < z[i] - margin)


@njit(cache=True)
def depth_test(uv: np.ndarray, z: np.ndarray, depth: np.ndarray, margin: float, window: int) -> np.ndarray:
    """(Q,) bool, True where a point is NOT hidden (see the module docstring).

    uv: (Q, 2) pixels inside the image of ``depth``; z: (Q,) camera depth, metres;
    depth: (h, w) float32 z-buffer of the camera's own points (0 = none); window < 0: no test.
    """
    q = uv.shape[0]
    out = np.empty(q, np.bool_)
    _depth_test_into(uv, z, np.arange(q), q, depth, margin, window_offsets(window), out)
    return out


@njit(cache=True)
def candidates(
    range_t2: np.ndarray, range_xyz_t2: np.ndarray, T_C1_L2: np.ndarray, K: np.ndarray, height: int, width: int
):
    """Returns of D_t2 that land in image t1, before the depth test, in row-major range-pixel order.

    Returns uv (Q, 2) float64 pixels, z (Q,) float64 camera depth (metres), rc (Q, 2) int32.
    """
    H = range_t2.shape[0]
    W = range_t2.shape[1]
    uv = np.empty((H * W, 2), np.float64)
    zz = np.empty(H * W, np.float64)
    rc = np.empty((H * W, 2), np.int32)
    q = 0
    for row in range(H):
        for col in range(W):
            if not range_t2[row, col] > 0.0:
                continue
            x = float(range_xyz_t2[row, col, 0])
            y = float(range_xyz_t2[row, col, 1])
            z = float(range_xyz_t2[row, col, 2])
            Z = T_C1_L2[2, 0] * x + T_C1_L2[2, 1] * y + T_C1_L2[2, 2] * z + T_C1_L2[2, 3]
            if not Z > 0.0:
                continue
            X = T_C1_L2[0, 0] * x + T_C1_L2[0, 1] * y + T_C1_L2[0, 2] * z + T_C1_L2[0, 3]
            Y = T_C1_L2[1, 0] * x + T_C1_L2[1, 1] * y + T_C1_L2[1, 2] * z + T_C1_L2[1, 3]
            u = (K[0, 0] * X + K[0, 1] * Y) / Z + K[0, 2]
            v = K[1, 1] * Y / Z + K[1, 2]
            if not in_image(u, v, height, width):
                continue
            uv[q, 0] = u
            uv[q, 1] = v
            zz[q] = Z
            rc[q, 0] = row
            rc[q, 1] = col
            q += 1
    # Views, not copies: the callers only read them, and copying ~10k rows cost ~5 % of a pair.
    return uv[:q], zz[:q], rc[:q]


@njit(cache=True)
def _gather(uv, rc, idx, m):
    out_uv = np.empty((m, 2), np.float32)
    out_rc = np.empty((m, 2), np.int32)
    for k in range(m):
        i = idx[k]
        out_uv[k, 0] = uv[i, 0]
        out_uv[k, 1] = uv[i, 1]
        out_rc[k, 0] = rc[i, 0]
        out_rc[k, 1] = rc[i, 1]
    return out_uv, out_rc


@njit(cache=True)
def correspondences(
    range_t2: np.ndarray,
    range_xyz_t2: np.ndarray,
    T_C1_L2: np.ndarray,
    K: np.ndarray,
    depth_t1: np.ndarray,
    margin: float,
    window: int,
):
    """All visible correspondences of a pair, in row-major range-pixel order.

    range_t2: (H, W) float32, 0 = none; range_xyz_t2: (H, W, 3) float32 LiDAR-frame points at t2;
    T_C1_L2: (4, 4) float64 LiDAR t2 -> camera-2 frame t1; K: (3, 3) intrinsics of the network
    image; depth_t1: (h, w) float32 z-buffer of camera t1's points in that image;
    margin: metres; window: half-size in pixels (window < 0 switches the depth test off).
    Returns uv (Q, 2) float32 network-image pixels (u, v) and rc (Q, 2) int32 range pixels (row, col).
    """
    uv, zz, rc = candidates(range_t2, range_xyz_t2, T_C1_L2, K, depth_t1.shape[0], depth_t1.shape[1])
    keep = depth_test(uv, zz, depth_t1, margin, window)
    return _gather(uv, rc, np.flatnonzero(keep), int(keep.sum()))


@njit(cache=True)
def sample_visible_correspondences(
    range_t2: np.ndarray,
    range_xyz_t2: np.ndarray,
    T_C1_L2: np.ndarray,
    K: np.ndarray,
    depth_t1: np.ndarray,
    margin: float,
    window: int,
    cap: int,
    seed,
):
    """At most ``cap`` visible correspondences, a seeded uniform draw (module docstring), in range-pixel order.

    Arguments as `correspondences`, plus cap (>= 0) and seed (uint64 state, see `seed_state`).
    With at most ``cap`` visible correspondences the result equals `correspondences`.
    """
    uv, zz, rc = candidates(range_t2, range_xyz_t2, T_C1_L2, K, depth_t1.shape[0], depth_t1.shape[1])
    q = uv.shape[0]
    offsets = window_offsets(window)
    perm = np.arange(q)
    taken = np.empty(min(cap, q), np.int64)
    ok = np.empty(_CHUNK, np.bool_)
    m = 0
    i = 0
    state = seed
    while i < q and m < cap:
        n = min(_CHUNK, q - i)
        # Shuffle positions i .. i+n-1 into place (Fisher-Yates, one draw each), test them together.
        for k in range(i, i + n):
            state, out = splitmix64(state)
            j = k + uniform_below(out, q - k)
            t = perm[k]
            perm[k] = perm[j]
            perm[j] = t
        _depth_test_into(uv, zz, perm[i : i + n], n, depth_t1, margin, offsets, ok)
        for k in range(n):
            if ok[k] and m < cap:
                taken[m] = perm[i + k]
                m += 1
        i += n
    sel = np.sort(taken[:m])
    return _gather(uv, rc, sel, m)
