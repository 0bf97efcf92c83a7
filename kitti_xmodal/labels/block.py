"""The labels of many pairs in one call: what a pair block of the prep computes.

`pair_labels` answers one pair; called ~400k times from Python (KITTI-00), its per-call costs
(argument checks and dispatch of three jitted functions, the transforms, the result object)
came to ~80 µs a pair beside ~450 µs of kernel, a sixth of the pair phase. Here one jitted loop
runs the same kernels (`pair_transforms`, `count_visible_columns`) over every pair of a block,
so the results are those of `pair_labels` bit for bit (tests/test_labels.py checks it), and
the correspondence seeds of a block are drawn in one call too (`pair_seeds`).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np
from numba import njit

from ..config import PrepConfig
from ..geometry.transforms import pair_transforms
from ..geometry.visibility import count_visible_columns
from .frame import FrameData, fov_clip


@njit(cache=True)
def _visible_block(
    cam_flat, cam_start, ranges, local, rows, order, poses, T_L_C2, fov_up, fov_down, epsilon, clip, out
):
    for k in range(order.shape[0]):
        p = order[k]
        a = local[p, 0]
        b = local[p, 1]
        T_L2_C1, _ = pair_transforms(poses[rows[p, 0]], poses[rows[p, 1]], T_L_C2)
        out[p] = count_visible_columns(
            cam_flat[cam_start[a] : cam_start[a + 1]], T_L2_C1, ranges[b], fov_up, fov_down, epsilon, clip
        )


def visible_columns_block(
    frames: Sequence[FrameData],
    local: np.ndarray,
    rows: np.ndarray,
    poses: np.ndarray,
    T_L_C2: np.ndarray,
    cfg: PrepConfig,
) -> np.ndarray:
    """(P, W) int32 ``visible_columns`` of P pairs, as `pair_labels` gives them.

    frames: the FrameData the pairs use; local: (P, 2) indices into ``frames`` of each pair's
    (t1, t2); rows: (P, 2) their rows into ``poses``, the (N, 4, 4) T_W_C2 of the sequence;
    T_L_C2: (4, 4) float64 of the calibration.
    """
    rc, W = cfg.range, cfg.range.width
    out = np.zeros((len(local), W), np.int32)
    if not len(local):
        return out
    counts = np.array([f.cam_points.shape[0] for f in frames], np.int64)
    cam_start = np.zeros(len(frames) + 1, np.int64)
    np.cumsum(counts, out=cam_start[1:])
    cam_flat = np.concatenate([np.asarray(f.cam_points, np.float32).reshape(-1, 3) for f in frames])
    ranges = np.stack([f.range for f in frames])
    local = np.ascontiguousarray(local, np.int64)
    # Pairs in the order of their cloud t2: the range image, read at random pixels, then stays
    # in cache across consecutive pairs, and P'_t1 is read straight through (4 % faster than the
    # block's (t1, t2) order on KITTI-00; each pair's result is its own either way).
    order = np.lexsort((local[:, 0], local[:, 1]))
    _visible_block(
        cam_flat,
        cam_start,
        ranges,
        local,
        np.ascontiguousarray(rows, np.int64),
        order,
        np.ascontiguousarray(poses, np.float64),
        np.ascontiguousarray(T_L_C2, np.float64),
        rc.fov_up_deg,
        rc.fov_down_deg,
        cfg.pair.epsilon,
        fov_clip(cfg),
        out,
    )
    return out


# ----------------------------------------------------------------------------------- seeds
# NumPy's SeedSequence (the mixing of M. O'Neill's randutils seed_seq_fe, pool of 4 words),
# evaluated for the first 32-bit word of its state only: NumPy's object costs ~12 µs a pair.
_M32 = 0xFFFFFFFF
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715


@njit(cache=True, inline="always")
def _hashmix(v, h):
    v ^= h
    h = (h * _MULT_A) & _M32
    v = (v * h) & _M32
    return v ^ (v >> 16), h


@njit(cache=True, inline="always")
def _mix(x, y):
    r = (_MIX_L * x - _MIX_R * y) & _M32
    return r ^ (r >> 16)


@njit(cache=True)
def seed_sequence_word(entropy: np.ndarray) -> int:
    """``SeedSequence(words).generate_state(1, np.uint32)[0]`` for uint32 ``words`` (int64 array)."""
    n = entropy.shape[0]
    pool = np.zeros(4, np.int64)
    h = _INIT_A
    for i in range(4):
        pool[i], h = _hashmix(entropy[i] if i < n else 0, h)
    for s in range(4):
        for d in range(4):
            if s != d:
                v, h = _hashmix(pool[s], h)
                pool[d] = _mix(pool[d], v)
    for s in range(4, n):
        for d in range(4):
            v, h = _hashmix(entropy[s], h)
            pool[d] = _mix(pool[d], v)
    v = pool[0] ^ _INIT_B
    v = (v * ((_INIT_B * _MULT_B) & _M32)) & _M32
    return v ^ (v >> 16)


@njit(cache=True)
def _seeds(prefix, fid1, fid2, out):
    n = prefix.shape[0]
    words = np.empty(n + 2, np.int64)
    words[:n] = prefix
    for i in range(fid1.shape[0]):
        words[n] = fid1[i]
        words[n + 1] = fid2[i]
        out[i] = seed_sequence_word(words)


def _words(value: int) -> list[int] | None:
    """The uint32 words SeedSequence makes of a non-negative int (little-endian, 0 -> [0])."""
    if value < 0:
        return None
    words = [value & _M32]
    value >>= 32
    while value:
        words.append(value & _M32)
        value >>= 32
    return words


def pair_seeds(seed: int, seq: str, frame_id1: np.ndarray, frame_id2: np.ndarray) -> np.ndarray:
    """(Q,) int64 seeds of the correspondence draws of Q pairs: ``pair_seed`` of each, at once.

    ``pair_seed(seed, seq, f1, f2)`` is the first word of ``SeedSequence([seed, crc32(seq), f1,
    f2])``; this evaluates the same mixing (tests/test_labels.py compares it with NumPy's) and
    falls back to NumPy's object where an entry is negative or a frame id exceeds 32 bits.
    """
    f1 = np.asarray(frame_id1, np.int64).reshape(-1)
    f2 = np.asarray(frame_id2, np.int64).reshape(-1)
    prefix = _words(int(seed))
    out = np.empty(len(f1), np.int64)
    fits = len(f1) == 0 or (min(f1.min(), f2.min()) >= 0 and max(f1.max(), f2.max()) <= _M32)
    if prefix is None or not fits:
        for i, (a, b) in enumerate(zip(f1.tolist(), f2.tolist())):
            ss = np.random.SeedSequence([int(seed), zlib.crc32(seq.encode()), a, b])
            out[i] = int(ss.generate_state(1, dtype=np.uint32)[0])
        return out
    prefix.append(zlib.crc32(seq.encode()) & _M32)
    _seeds(np.array(prefix, np.int64), f1, f2, out)
    return out
