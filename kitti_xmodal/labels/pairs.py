"""Pair mining and the labels of one (image t1, cloud t2) pair."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from ..config import PrepConfig
from ..geometry.correspondences import range_block_bounds, sample_visible_correspondences, seed_state
from ..geometry.transforms import pair_transforms
from ..geometry.visibility import count_visible_columns
from ..readers.calib import Calibration
from .frame import FrameData, fov_clip


@dataclass
class PairLabels:
    """Labels of (image t1, cloud t2).

    visible_columns: (W,) int32, points of P'_t1 visible in D_t2, per range column of t2.
    corr_image_uv: (Q, 2) float32 (u, v) network-image pixels of image t1, or None.
    corr_range_rc: (Q, 2) int32 (row, col) pixels of range image t2, or None.
    """

    visible_columns: np.ndarray
    corr_image_uv: np.ndarray | None = None
    corr_range_rc: np.ndarray | None = None


_calib_cache: list = [None, None]


def _T_L_C2(calib: Calibration) -> np.ndarray:
    # Calibration derives T_L_C2 afresh on every access (a solve and two inverses, ~10 µs);
    # a pipeline calls pair_labels ~400k times with one calibration, so remember the last one.
    if _calib_cache[0] is not calib:
        _calib_cache[0], _calib_cache[1] = calib, np.ascontiguousarray(calib.T_L_C2, dtype=np.float64)
    return _calib_cache[1]


def _f64(T) -> np.ndarray:
    # A pose row of the store's (N, 4, 4) float64 array is already what the kernels take; the
    # conversion costs a call a pair only where it is needed.
    if type(T) is np.ndarray and T.dtype == np.float64 and T.flags.c_contiguous:
        return T
    return np.ascontiguousarray(T, dtype=np.float64)


def _bounds(f2: FrameData) -> np.ndarray:
    """The block boxes of range image t2 (computed here for a FrameData made without compute_frame)."""
    return range_block_bounds(f2.range, f2.range_xyz) if f2.range_bounds is None else f2.range_bounds


@njit(cache=True)
def _pair_kernel(
    cam_points,
    range_t2,
    range_xyz_t2,
    range_bounds_t2,
    K_net,
    depth_t1,
    T_W_C2_t1,
    T_W_C2_t2,
    T_L_C2,
    fov_up_deg,
    fov_down_deg,
    epsilon,
    clip,
    with_correspondences,
    margin,
    window,
    cap,
    seed,
):
    # One compiled call a pair: three calls from Python (transforms, visibility,
    # correspondences) cost ~10 µs of dispatch and argument checks, 3 % of a pair.
    T_L2_C1, T_C1_L2 = pair_transforms(T_W_C2_t1, T_W_C2_t2, T_L_C2)
    vis = count_visible_columns(cam_points, T_L2_C1, range_t2, fov_up_deg, fov_down_deg, epsilon, clip)
    if not with_correspondences:
        return vis, np.zeros((0, 2), np.float32), np.zeros((0, 2), np.int32)
    uv, rc = sample_visible_correspondences(
        range_t2, range_xyz_t2, T_C1_L2, K_net, depth_t1, margin, window, cap, seed, range_bounds_t2
    )
    return vis, uv, rc


def pair_labels(
    f1: FrameData,
    f2: FrameData,
    T_W_C2_t1: np.ndarray,
    T_W_C2_t2: np.ndarray,
    calib: Calibration,
    cfg: PrepConfig,
    with_correspondences: bool = False,
    seed: int = 0,
) -> PairLabels:
    """Labels of image t1 (frame f1) against cloud t2 (frame f2).

    T_W_C2_t1, T_W_C2_t2: (4, 4) poses of camera 2. ``seed`` (any int) fixes which correspondences
    are kept when more than cfg.pair.corr_cap are visible (the pipeline derives it from cfg.seed
    and the pair); the draw is described in `kitti_xmodal.geometry.correspondences`.
    """
    rc, pc = cfg.range, cfg.pair
    vis, uv, rcs = _pair_kernel(
        f1.cam_points,
        f2.range,
        f2.range_xyz,
        _bounds(f2),
        f1.K_net,
        f1.cam_depth,
        _f64(T_W_C2_t1),
        _f64(T_W_C2_t2),
        _T_L_C2(calib),
        rc.fov_up_deg,
        rc.fov_down_deg,
        pc.epsilon,
        fov_clip(cfg),
        bool(with_correspondences),
        pc.occlusion_margin,
        pc.occlusion_window,
        pc.corr_cap,
        seed_state(seed),
    )
    if not with_correspondences:
        return PairLabels(visible_columns=vis)
    return PairLabels(visible_columns=vis, corr_image_uv=uv, corr_range_rc=rcs)


@njit(cache=True)
def _correspondence_kernel(
    range_t2, range_xyz_t2, range_bounds_t2, K_net, depth_t1, T_W_C2_t1, T_W_C2_t2, T_L_C2, margin, window, cap, seed
):
    _, T_C1_L2 = pair_transforms(T_W_C2_t1, T_W_C2_t2, T_L_C2)
    return sample_visible_correspondences(
        range_t2, range_xyz_t2, T_C1_L2, K_net, depth_t1, margin, window, cap, seed, range_bounds_t2
    )


def pair_correspondences(
    f1: FrameData,
    f2: FrameData,
    T_W_C2_t1: np.ndarray,
    T_W_C2_t2: np.ndarray,
    calib: Calibration,
    cfg: PrepConfig,
    seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The correspondences of `pair_labels` alone, (uv, rc), in one compiled call: for the pairs
    whose visible columns come from `kitti_xmodal.labels.block`."""
    pc = cfg.pair
    return _correspondence_kernel(
        f2.range,
        f2.range_xyz,
        _bounds(f2),
        f1.K_net,
        f1.cam_depth,
        _f64(T_W_C2_t1),
        _f64(T_W_C2_t2),
        _T_L_C2(calib),
        pc.occlusion_margin,
        pc.occlusion_window,
        pc.corr_cap,
        seed_state(seed),
    )


def mine_pairs(positions: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Every ordered pair (t1, t2) with |positions[t1] - positions[t2]| <= max_distance.

    positions: (N, 3) camera centres, metres. Both orders are listed (image t1 with cloud t2 is
    not the same label as image t2 with cloud t1), self pairs included.
    Returns pairs (P, 2) int32 sorted by (t1, t2) and distance (P,) float32 metres.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got shape {pos.shape}")
    n = len(pos)
    if n == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    half = cKDTree(pos).query_pairs(float(max_distance), output_type="ndarray").astype(np.int64).reshape(-1, 2)
    diag = np.repeat(np.arange(n, dtype=np.int64)[:, None], 2, axis=1)
    pairs = np.concatenate([half, half[:, ::-1], diag], axis=0)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    pairs = pairs[order]
    dist = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
    return pairs.astype(np.int32), dist.astype(np.float32)
