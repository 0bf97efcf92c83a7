"""Rigid transforms of point sets, and the pair transform of paper Eq. 7.

Naming: T_A_B maps coordinates in frame B to frame A (p_A = T_A_B p_B), 4x4 float64.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["invert_se3", "transform_points", "pair_transforms", "lidar_t2_from_camera_t1", "camera_t1_from_lidar_t2"]


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack of them, shape (..., 4, 4))."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


@njit(cache=True)
def transform_points(xyz: np.ndarray, T: np.ndarray) -> np.ndarray:
    """p' = R p + t for (N, 3) float32/float64 points; T (4, 4) float64. Returns (N, 3) float32.

    Computed in float64 and rounded once, so chaining transforms does not pile up float32 error.
    """
    n = xyz.shape[0]
    out = np.empty((n, 3), np.float32)
    for i in range(n):
        x = float(xyz[i, 0])
        y = float(xyz[i, 1])
        z = float(xyz[i, 2])
        for k in range(3):
            out[i, k] = T[k, 0] * x + T[k, 1] * y + T[k, 2] * z + T[k, 3]
    return out


@njit(cache=True)
def _rigid_inverse(T):
    out = np.eye(4)
    for i in range(3):
        for j in range(3):
            out[i, j] = T[j, i]
    for i in range(3):
        out[i, 3] = -(T[0, i] * T[0, 3] + T[1, i] * T[1, 3] + T[2, i] * T[2, 3])
    return out


@njit(cache=True)
def pair_transforms(T_W_C2_t1: np.ndarray, T_W_C2_t2: np.ndarray, T_L_C2: np.ndarray):
    """(T_L2_C1, T_C1_L2) of a pair; one small kernel, because ~400k pairs each need them and
    NumPy's per-call overhead on 4x4 matrices (~20 µs) would be a tenth of a pair's cost."""
    T_L2_C1 = T_L_C2 @ _rigid_inverse(T_W_C2_t2) @ T_W_C2_t1
    return T_L2_C1, _rigid_inverse(T_L2_C1)


def lidar_t2_from_camera_t1(T_W_C2_t1: np.ndarray, T_W_C2_t2: np.ndarray, T_L_C2: np.ndarray) -> np.ndarray:
    """T_L2_C1 = T_L_C2 · inv(T_W_C2_t2) · T_W_C2_t1 (paper Eq. 7): camera-2 frame at t1 -> LiDAR at t2."""
    return pair_transforms(_f64(T_W_C2_t1), _f64(T_W_C2_t2), _f64(T_L_C2))[0]


def camera_t1_from_lidar_t2(T_W_C2_t1: np.ndarray, T_W_C2_t2: np.ndarray, T_L_C2: np.ndarray) -> np.ndarray:
    """T_C1_L2 = inv(T_W_C2_t1) · T_W_C2_t2 · inv(T_L_C2): LiDAR at t2 -> camera-2 frame at t1."""
    return pair_transforms(_f64(T_W_C2_t1), _f64(T_W_C2_t2), _f64(T_L_C2))[1]


def _f64(T) -> np.ndarray:
    return np.ascontiguousarray(T, dtype=np.float64)
