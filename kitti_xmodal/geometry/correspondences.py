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
test of candidates that would be thrown away (typically 7 of 8). The draws come in rounds of
cap - m (m kept so far): whatever their tests say, all of a round's candidates fall within the
first cap visible ones, so no candidate is tested in vain, and a round may be tested in
candidate order, where neighbouring tests read neighbouring z-buffer rows.

Culling (speed only; the output is the same bit for bit). The camera sees ~80° of the 360°
range image and only the band of elevations its crop covers, so most range pixels cannot land in
image t1. `range_block_bounds` (computed once per frame, ``FrameData.range_bounds``) holds the
axis-aligned box of the returns of every block of `BOUND_ROWS` x `BOUND_COLS` range pixels. Each
of the five tests a candidate must pass (z > 0 and the four image borders) is, for z > 0, a
linear half-space in the LiDAR frame at t2; a block is skipped when its whole box lies outside
one of them by a margin of 1e-6 of the coordinates' magnitude, which is ~10^9 times the
rounding error of the per-pixel arithmetic, so every skipped return would have failed that
test in float64 too. Kept blocks are visited row by row, so the candidates keep their
row-major order and go through exactly the per-pixel arithmetic they always did.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_U64 = (1 << 64) - 1
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TWO_M53 = 2.0**-53

#: |(u, v) - pixel centre| <= sqrt(0.5) for the point's own pixel floor(u + 0.5), floor(v + 0.5).
_HALF_DIAG = 0.7071068

#: Range pixels per block of `range_block_bounds`: rows, columns. Smaller blocks cull more
#: pixels but cost more box tests a pair; 4 x 16 and 8 x 32 measured the same as 8 x 16 within
#: the noise of a shared machine (48 x 900 range image, 600 x 120 network image).
BOUND_ROWS = 8
BOUND_COLS = 16

#: A block is culled only when it fails a half-space by this share of the magnitude of the
#: camera coordinates involved: far above float64 rounding (~1e-15), far below a pixel.
_CULL_REL = 1e-6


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
def _offset_table(window: int):
    """`window_offsets` as the depth test reads it: dv, du (int64) and, per offset, the squared
    lower bound (|(dv, du)| - sqrt(0.5))^2 on the distance from (u, v) to that pixel and every
    later one (-1 where that bound is not positive)."""
    off = window_offsets(window)
    n = off.shape[0]
    dv = np.empty(n, np.int64)
    du = np.empty(n, np.int64)
    bound = np.empty(n)
    for o in range(n):
        dv[o] = int(off[o, 0])
        du[o] = int(off[o, 1])
        lower = off[o, 2] - _HALF_DIAG
        bound[o] = lower * lower if lower > 0.0 else -1.0
    return dv, du, bound


@njit(cache=True)
def _depth_test_into(cu, cv, cz, idx, n, depth, margin, window, out):
    """out[k] = candidate idx[k] (of cu, cv, cz) is not hidden, for k < n (module docstring)."""
    # One flat loop, no helper taking arrays: a call per point costs more than the test (Numba
    # reference-counts array arguments; an inlined helper measured 1.7x slower). The search
    # visits `window_offsets` outwards and stops once no later pixel can be strictly nearer
    # (the bound is ~4e-8 below the true one, far above rounding). A point whose window lies
    # inside the image reads the flat z-buffer without bounds checks; the others check each pixel.
    if window < 0:
        for k in range(n):
            out[k] = True
        return
    dv, du, bound = _offset_table(window)
    h = depth.shape[0]
    w = depth.shape[1]
    flat = np.ascontiguousarray(depth).reshape(-1)
    flat_off = dv * w + du
    n_off = dv.shape[0]
    for k in range(n):
        i = idx[k]
        u = cu[i]
        v = cv[i]
        pu = int(math.floor(u + 0.5))
        pv = int(math.floor(v + 0.5))
        best = np.inf
        nearest = 0.0
        if pu >= window and pu < w - window and pv >= window and pv < h - window:
            base = pv * w + pu
            for o in range(n_off):
                if bound[o] > best:
                    break
                d = flat[base + flat_off[o]]
                if d > 0.0:
                    uu = pu + du[o]
                    vv = pv + dv[o]
                    q = (uu - u) * (uu - u) + (vv - v) * (vv - v)
                    # strict: of equally near pixels the first in `window_offsets` order wins
                    if q < best:
                        best = q
                        nearest = d
        else:
            for o in range(n_off):
                if bound[o] > best:
                    break
                vv = pv + dv[o]
                uu = pu + du[o]
                if vv < 0 or vv >= h or uu < 0 or uu >= w:
                    continue
                d = depth[vv, uu]
                if d > 0.0:
                    q = (uu - u) * (uu - u) + (vv - v) * (vv - v)
                    if q < best:
                        best = q
                        nearest = d
        out[k] = not (nearest > 0.0 and nearest < cz[i] - margin)


@njit(cache=True)
def depth_test(uv: np.ndarray, z: np.ndarray, depth: np.ndarray, margin: float, window: int) -> np.ndarray:
    """(Q,) bool, True where a point is NOT hidden (see the module docstring).

    uv: (Q, 2) pixels inside the image of ``depth``; z: (Q,) camera depth, metres;
    depth: (h, w) float32 z-buffer of the camera's own points (0 = none); window < 0: no test.
    """
    q = uv.shape[0]
    out = np.empty(q, np.bool_)
    cu = np.empty(q)
    cv = np.empty(q)
    cz = np.empty(q)
    for k in range(q):
        cu[k] = uv[k, 0]
        cv[k] = uv[k, 1]
        cz[k] = z[k]
    _depth_test_into(cu, cv, cz, np.arange(q), q, depth, margin, window, out)
    return out


@njit(cache=True)
def range_block_bounds(range_t2: np.ndarray, range_xyz_t2: np.ndarray) -> np.ndarray:
    """(ceil(H / BOUND_ROWS), ceil(W / BOUND_COLS), 6) float32: per block of range pixels, the box
    (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi) of its returns (range > 0), LiDAR frame, metres.

    A block without returns holds (+inf, ..., -inf, ...); a block with a return whose
    coordinates are not all finite holds NaN, and is never culled. Once per frame
    (``FrameData.range_bounds``); the culling of `candidates` reads it.
    """
    H = range_t2.shape[0]
    W = range_t2.shape[1]
    nbr = (H + BOUND_ROWS - 1) // BOUND_ROWS
    nbc = (W + BOUND_COLS - 1) // BOUND_COLS
    out = np.empty((nbr, nbc, 6), np.float32)
    for br in range(nbr):
        for bc in range(nbc):
            lo0 = lo1 = lo2 = np.inf
            hi0 = hi1 = hi2 = -np.inf
            bad = False
            for row in range(br * BOUND_ROWS, min(H, (br + 1) * BOUND_ROWS)):
                for col in range(bc * BOUND_COLS, min(W, (bc + 1) * BOUND_COLS)):
                    if not range_t2[row, col] > 0.0:
                        continue
                    x = float(range_xyz_t2[row, col, 0])
                    y = float(range_xyz_t2[row, col, 1])
                    z = float(range_xyz_t2[row, col, 2])
                    if not (abs(x) < np.inf and abs(y) < np.inf and abs(z) < np.inf):
                        bad = True
                    lo0 = min(lo0, x)
                    lo1 = min(lo1, y)
                    lo2 = min(lo2, z)
                    hi0 = max(hi0, x)
                    hi1 = max(hi1, y)
                    hi2 = max(hi2, z)
            if bad:
                out[br, bc, :] = np.nan
            else:
                out[br, bc, 0] = lo0
                out[br, bc, 1] = lo1
                out[br, bc, 2] = lo2
                out[br, bc, 3] = hi0
                out[br, bc, 4] = hi1
                out[br, bc, 5] = hi2
    return out


@njit(cache=True)
def _kept_blocks(bounds, T, K, height, width):
    """(nbr, nbc) bool: False where no return of the block can land in the image (module docstring)."""
    # The five tests as n · (X, Y, Z) >= 0 in camera coordinates (n[0]: z > 0; then u >= -0.5,
    # u < w - 0.5, v >= -0.5, v < h - 0.5, multiplied through by z > 0, with the kernel's own
    # formulas: u = (K00 X + K01 Y) / Z + K02, v = K11 Y / Z + K12), and mag: the magnitudes of
    # the terms of each, which bound the rounding of both sides.
    nrm = np.zeros((5, 3))
    mag = np.zeros((5, 3))
    nrm[0, 2] = 1.0
    nrm[1, 0], nrm[1, 1], nrm[1, 2] = K[0, 0], K[0, 1], K[0, 2] + 0.5
    nrm[2, 0], nrm[2, 1], nrm[2, 2] = -K[0, 0], -K[0, 1], (width - 0.5) - K[0, 2]
    nrm[3, 1], nrm[3, 2] = K[1, 1], K[1, 2] + 0.5
    nrm[4, 1], nrm[4, 2] = -K[1, 1], (height - 0.5) - K[1, 2]
    mag[0, 2] = 1.0
    mag[1, 0], mag[1, 1], mag[1, 2] = abs(K[0, 0]), abs(K[0, 1]), abs(K[0, 2]) + 0.5
    mag[2, 0], mag[2, 1], mag[2, 2] = abs(K[0, 0]), abs(K[0, 1]), abs(K[0, 2]) + abs(width - 0.5)
    mag[3, 1], mag[3, 2] = abs(K[1, 1]), abs(K[1, 2]) + 0.5
    mag[4, 1], mag[4, 2] = abs(K[1, 1]), abs(K[1, 2]) + abs(height - 0.5)
    # In the LiDAR frame: n · (R p + t) = a · p + b; and |camera coordinate j| <= |R_j|·|p| + |t_j|.
    a = np.zeros((5, 3))
    aa = np.zeros((5, 3))
    b = np.zeros(5)
    msum = np.zeros(5)
    for i in range(5):
        for k in range(3):
            a[i, k] = nrm[i, 0] * T[0, k] + nrm[i, 1] * T[1, k] + nrm[i, 2] * T[2, k]
            aa[i, k] = abs(a[i, k])
        b[i] = nrm[i, 0] * T[0, 3] + nrm[i, 1] * T[1, 3] + nrm[i, 2] * T[2, 3]
        msum[i] = mag[i, 0] + mag[i, 1] + mag[i, 2]
    rmax = 0.0
    tmax = 0.0
    for j in range(3):
        rmax = max(rmax, abs(T[j, 0]) + abs(T[j, 1]) + abs(T[j, 2]))
        tmax = max(tmax, abs(T[j, 3]))
    nbr = bounds.shape[0]
    nbc = bounds.shape[1]
    keep = np.zeros((nbr, nbc), np.bool_)
    for br in range(nbr):
        for bc in range(nbc):
            lo0, lo1, lo2 = float(bounds[br, bc, 0]), float(bounds[br, bc, 1]), float(bounds[br, bc, 2])
            hi0, hi1, hi2 = float(bounds[br, bc, 3]), float(bounds[br, bc, 4]), float(bounds[br, bc, 5])
            if lo0 > hi0:  # no returns
                continue
            c0, c1, c2 = 0.5 * (lo0 + hi0), 0.5 * (lo1 + hi1), 0.5 * (lo2 + hi2)
            e0, e1, e2 = 0.5 * (hi0 - lo0), 0.5 * (hi1 - lo1), 0.5 * (hi2 - lo2)
            # bound on every |camera coordinate| of the box: |p|_1 <= sum |c_k| + e_k
            scale = rmax * (abs(c0) + e0 + abs(c1) + e1 + abs(c2) + e2) + tmax
            cull = False
            for i in range(5):
                top = a[i, 0] * c0 + a[i, 1] * c1 + a[i, 2] * c2 + aa[i, 0] * e0 + aa[i, 1] * e1 + aa[i, 2] * e2
                if top + b[i] < -_CULL_REL * msum[i] * scale:
                    cull = True
            # NaN boxes compare False everywhere: kept
            keep[br, bc] = not cull
    return keep


@njit(cache=True, error_model="numpy")
def _project_run(rng, xyz, T, K, height, width, tu, tv, tz, tok):
    # The candidate test of consecutive range pixels without a branch, so that LLVM vectorises
    # it (slices indexed from 0, see `spherical.project_moved_block`): the same float64
    # operations, in the same order, as the scalar test (u, v are garbage where Z <= 0, and
    # discarded there). tok[k] = 1 where pixel k is a candidate.
    t00, t01, t02, t03 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    t10, t11, t12, t13 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    t20, t21, t22, t23 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    k00, k01, k02, k11, k12 = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    for k in range(rng.shape[0]):
        x = float(xyz[3 * k])
        y = float(xyz[3 * k + 1])
        z = float(xyz[3 * k + 2])
        Z = t20 * x + t21 * y + t22 * z + t23
        X = t00 * x + t01 * y + t02 * z + t03
        Y = t10 * x + t11 * y + t12 * z + t13
        u = (k00 * X + k01 * Y) / Z + k02
        v = k11 * Y / Z + k12
        tu[k] = u
        tv[k] = v
        tz[k] = Z
        ok = (rng[k] > 0.0) & (Z > 0.0) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
        tok[k] = 1 if ok else 0


@njit(cache=True)
def _candidates(range_t2, range_xyz_t2, T_C1_L2, K, height, width, bounds):
    """Candidates (as `candidates`): (Q, u, v, z (float64), row, col (int32)); arrays of room >= Q."""
    H = range_t2.shape[0]
    W = range_t2.shape[1]
    nbr = (H + BOUND_ROWS - 1) // BOUND_ROWS
    nbc = (W + BOUND_COLS - 1) // BOUND_COLS
    if bounds.shape[0] != nbr or bounds.shape[1] != nbc or bounds.shape[2] != 6:
        raise ValueError("range bounds do not match the range image: use range_block_bounds(range, range_xyz)")
    keep = _kept_blocks(bounds, T_C1_L2, K, height, width)
    # Room for every pixel of the kept blocks only: buffers of H·W entries (1.4 MB) are mmap'd
    # afresh on every call, and the page faults of the part written cost more than the culling saves.
    room = 0
    for br in range(nbr):
        for bc in range(nbc):
            if keep[br, bc]:
                room += (min(H, (br + 1) * BOUND_ROWS) - br * BOUND_ROWS) * (
                    min(W, (bc + 1) * BOUND_COLS) - bc * BOUND_COLS
                )
    cu = np.empty(room + 1)
    cv = np.empty(room + 1)
    cz = np.empty(room + 1)
    crow = np.empty(room + 1, np.int32)
    ccol = np.empty(room + 1, np.int32)
    tu = np.empty(W)
    tv = np.empty(W)
    tz = np.empty(W)
    tok = np.empty(W, np.int64)
    rflat = np.ascontiguousarray(range_t2).reshape(-1)
    xflat = np.ascontiguousarray(range_xyz_t2).reshape(-1)
    # runs of kept blocks per block row: [start column, end column)
    run0 = np.empty(nbc, np.int64)
    run1 = np.empty(nbc, np.int64)
    q = 0
    for br in range(nbr):
        nr = 0
        bc = 0
        while bc < nbc:
            if keep[br, bc]:
                s = bc
                while bc < nbc and keep[br, bc]:
                    bc += 1
                run0[nr] = s * BOUND_COLS
                run1[nr] = min(W, bc * BOUND_COLS)
                nr += 1
            else:
                bc += 1
        if nr == 0:
            continue
        for row in range(br * BOUND_ROWS, min(H, (br + 1) * BOUND_ROWS)):
            for g in range(nr):
                c0 = run0[g]
                n = run1[g] - c0
                p0 = row * W + c0
                _project_run(
                    rflat[p0 : p0 + n], xflat[3 * p0 : 3 * (p0 + n)], T_C1_L2, K, height, width, tu, tv, tz, tok
                )
                # compaction without a branch: every pixel is written at q, only the candidates advance it
                for k in range(n):
                    cu[q] = tu[k]
                    cv[q] = tv[k]
                    cz[q] = tz[k]
                    crow[q] = row
                    ccol[q] = c0 + k
                    q += tok[k]
    return q, cu, cv, cz, crow, ccol


@njit(cache=True)
def candidates(
    range_t2: np.ndarray,
    range_xyz_t2: np.ndarray,
    T_C1_L2: np.ndarray,
    K: np.ndarray,
    height: int,
    width: int,
    bounds=None,
):
    """Returns of D_t2 that land in image t1, before the depth test, in row-major range-pixel order.

    bounds: `range_block_bounds` of D_t2 (computed here when None).
    Returns uv (Q, 2) float64 pixels, z (Q,) float64 camera depth (metres), rc (Q, 2) int32.
    """
    if bounds is None:
        bnd = range_block_bounds(range_t2, range_xyz_t2)
    else:
        bnd = bounds
    q, cu, cv, cz, crow, ccol = _candidates(range_t2, range_xyz_t2, T_C1_L2, K, height, width, bnd)
    uv = np.empty((q, 2))
    rc = np.empty((q, 2), np.int32)
    for k in range(q):
        uv[k, 0] = cu[k]
        uv[k, 1] = cv[k]
        rc[k, 0] = crow[k]
        rc[k, 1] = ccol[k]
    return uv, cz[:q].copy(), rc


@njit(cache=True)
def _emit(cu, cv, crow, ccol, chosen, q, m):
    # chosen (int8, Q) marks the kept candidates (_KEPT): read out in candidate (range-pixel) order.
    out_uv = np.empty((m, 2), np.float32)
    out_rc = np.empty((m, 2), np.int32)
    j = 0
    for k in range(q):
        if chosen[k] == _KEPT:
            out_uv[j, 0] = cu[k]
            out_uv[j, 1] = cv[k]
            out_rc[j, 0] = crow[k]
            out_rc[j, 1] = ccol[k]
            j += 1
    return out_uv, out_rc


#: Pending, kept, and tested-hidden candidates of `_visible_of_candidates`.
_PENDING, _KEPT, _HIDDEN = 1, 2, 3

#: Below this many draws a round tests them in the order drawn, instead of sweeping all candidates.
_SWEEP_MIN = 64


@njit(cache=True)
def _visible_of_candidates(cu, cv, cz, q, depth_t1, margin, window, cap, seed, sample):
    """(state (Q,) int8, m): `_KEPT` marks all visible candidates, or (``sample``) the seeded
    draw of at most cap; m: how many."""
    state = np.zeros(q, np.int8)
    m = 0
    if not sample:
        ok = np.empty(q, np.bool_)
        _depth_test_into(cu, cv, cz, np.arange(q), q, depth_t1, margin, window, ok)
        for k in range(q):
            if ok[k]:
                state[k] = _KEPT
                m += 1
        return state, m
    # Rounds of n = cap - m Fisher-Yates draws: whatever the tests say, all n are within the
    # first cap visible ones, so a round's tests may run in any order. Run in candidate order,
    # consecutive tests read neighbouring z-buffer rows (2.5x faster than in the drawn order).
    perm = np.arange(q)
    room = max(0, min(cap, q))
    batch = np.empty(room, np.int64)
    ok = np.empty(room, np.bool_)
    rng = seed
    k = 0
    while k < q and m < cap:
        n = min(cap - m, q - k)
        for t in range(k, k + n):
            rng, out = splitmix64(rng)
            j = t + uniform_below(out, q - t)
            c = perm[j]
            perm[j] = perm[t]
            perm[t] = c
        if n >= _SWEEP_MIN:
            for t in range(k, k + n):
                state[perm[t]] = _PENDING
            nb = 0
            for c in range(q):
                if state[c] == _PENDING:
                    batch[nb] = c
                    nb += 1
        else:
            nb = n
            for t in range(n):
                batch[t] = perm[k + t]
        _depth_test_into(cu, cv, cz, batch, nb, depth_t1, margin, window, ok)
        for t in range(nb):
            if ok[t]:
                state[batch[t]] = _KEPT
                m += 1
            else:
                state[batch[t]] = _HIDDEN
        k += n
    return state, m


@njit(cache=True)
def correspondences(
    range_t2: np.ndarray,
    range_xyz_t2: np.ndarray,
    T_C1_L2: np.ndarray,
    K: np.ndarray,
    depth_t1: np.ndarray,
    margin: float,
    window: int,
    bounds=None,
):
    """All visible correspondences of a pair, in row-major range-pixel order.

    range_t2: (H, W) float32, 0 = none; range_xyz_t2: (H, W, 3) float32 LiDAR-frame points at t2;
    T_C1_L2: (4, 4) float64 LiDAR t2 -> camera-2 frame t1; K: (3, 3) intrinsics of the network
    image; depth_t1: (h, w) float32 z-buffer of camera t1's points in that image;
    margin: metres; window: half-size in pixels (window < 0 switches the depth test off);
    bounds: `range_block_bounds` of D_t2 (computed here when None).
    Returns uv (Q, 2) float32 network-image pixels (u, v) and rc (Q, 2) int32 range pixels (row, col).
    """
    if bounds is None:
        bnd = range_block_bounds(range_t2, range_xyz_t2)
    else:
        bnd = bounds
    q, cu, cv, cz, crow, ccol = _candidates(
        range_t2, range_xyz_t2, T_C1_L2, K, depth_t1.shape[0], depth_t1.shape[1], bnd
    )
    chosen, m = _visible_of_candidates(cu, cv, cz, q, depth_t1, margin, window, 0, np.uint64(0), False)
    return _emit(cu, cv, crow, ccol, chosen, q, m)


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
    bounds=None,
):
    """At most ``cap`` visible correspondences, a seeded uniform draw (module docstring), in range-pixel order.

    Arguments as `correspondences`, plus cap (>= 0) and seed (uint64 state, see `seed_state`).
    With at most ``cap`` visible correspondences the result equals `correspondences`.
    """
    if bounds is None:
        bnd = range_block_bounds(range_t2, range_xyz_t2)
    else:
        bnd = bounds
    q, cu, cv, cz, crow, ccol = _candidates(
        range_t2, range_xyz_t2, T_C1_L2, K, depth_t1.shape[0], depth_t1.shape[1], bnd
    )
    chosen, m = _visible_of_candidates(cu, cv, cz, q, depth_t1, margin, window, cap, seed, True)
    return _emit(cu, cv, crow, ccol, chosen, q, m)
