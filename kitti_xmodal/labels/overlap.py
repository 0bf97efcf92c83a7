"""LiDAR-to-LiDAR overlap and relative yaw of one pair of frames (data_spec.md §3.6)."""

from __future__ import annotations

import numpy as np

from ..config import PrepConfig
from ..geometry.overlap import relative_yaw, scan_overlap
from ..geometry.transforms import pair_transforms
from ..readers.calib import Calibration
from .frame import FrameData


def lidar_T_L1_L2(T_W_C2_t1: np.ndarray, T_W_C2_t2: np.ndarray, T_L_C2: np.ndarray) -> np.ndarray:
    """LiDAR t2 -> LiDAR t1 from the camera-2 poses and the camera-LiDAR calibration."""
    T_L_C2 = np.ascontiguousarray(T_L_C2, dtype=np.float64)
    _, T_C1_L2 = pair_transforms(
        np.ascontiguousarray(T_W_C2_t1, dtype=np.float64), np.ascontiguousarray(T_W_C2_t2, dtype=np.float64), T_L_C2
    )
    return np.ascontiguousarray(T_L_C2 @ T_C1_L2)


def lidar_overlap_yaw(
    f1: FrameData,
    f2: FrameData,
    T_W_C2_t1: np.ndarray,
    T_W_C2_t2: np.ndarray,
    calib: Calibration,
    cfg: PrepConfig,
    T_L_C2: np.ndarray | None = None,
) -> tuple[float, float]:
    """(overlap in [0, 1], yaw in radians) of scan t1 (frame f1) with scan t2 (frame f2).

    Only the range images and their points are used (``f.range``, ``f.range_xyz``), so the pair
    phase computes it from the frames it already holds. ``T_L_C2`` saves the calibration's
    inversion when the caller has it.
    """
    rc, pc = cfg.range, cfg.pair
    T = lidar_T_L1_L2(T_W_C2_t1, T_W_C2_t2, calib.T_L_C2 if T_L_C2 is None else T_L_C2)
    matched, valid = scan_overlap(
        f1.range,
        f2.range_xyz,
        f2.range,
        T,
        rc.fov_up_deg,
        rc.fov_down_deg,
        rc.min_range,
        rc.max_range,
        pc.overlap_epsilon,
        pc.fov_rule == "clip",
    )  # the store's vertical field-of-view rule (§3.3)
    return (matched / valid if valid else 0.0), float(relative_yaw(T))
