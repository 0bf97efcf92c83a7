"""The per-pair kernels (visibility counts, correspondences with culling and the seeded draw)
against the plain NumPy reference, bit for bit, on varied geometry.

The reference computes the same labels by other arithmetic (matrix products, exact libm angles),
so the integer outputs (counts, range pixels, which correspondences a seed keeps) must be equal,
and the float32 pixels (u, v) are checked against the kernels' formula evaluated element-wise in
NumPy (the same IEEE float64 operations in the same order), which must agree exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kitti_xmodal.geometry import (
    adjust_intrinsics,
    camera_fov_points,
    correspondences,
    count_visible_columns,
    crop_box,
    depth_test,
    range_projection,
    sample_visible_correspondences,
    seed_state,
    visible_mask,
)
from kitti_xmodal.geometry.correspondences import candidates, range_block_bounds
from kitti_xmodal.testing import numpy_reference as ref

H, W, FU, FD = 48, 900, 3.0, -25.0
h, w = 120, 600

# (dx, dy, yaw) of LiDAR t2 against LiDAR t1: the same place, near, far, turned round (most of
# D_t2 behind camera t1), sideways and turned.
POSES = [(0.0, 0.0, 0.0), (2.0, 0.7, 0.0), (15.0, 1.0, 0.3), (0.0, 0.0, math.pi), (3.0, -2.0, -0.5)]


@pytest.fixture(scope="module")
def scene():
    calib = ref.kitti_like_calib()
    boxes = ref.street_scene(4)
    box = crop_box(376, 1241, h, w)
    K = adjust_intrinsics(calib.K, box, h, w)
    T_W_L1 = ref.lidar_pose()
    s1 = ref.raycast_scan(T_W_L1, boxes, azimuths=900, seed=1)
    cam1, _, depth1 = camera_fov_points(s1[:, :3].copy(), calib.T_C2_L, K, h, w, 0.5, 120.0, H, FU, FD)
    pairs = []
    for k, (dx, dy, yaw) in enumerate(POSES):
        T_W_L2 = ref.lidar_pose(dx, dy, yaw)
        s2 = ref.raycast_scan(T_W_L2, boxes, azimuths=900, seed=2 + k)
        D2, X2, _ = range_projection(s2[:, :3].copy(), H, W, FU, FD, 0.5, 120.0)
        T_C1_L2 = calib.T_C2_L @ np.linalg.inv(T_W_L1) @ T_W_L2
        pairs.append((D2, X2, T_C1_L2))
    return K, cam1, depth1, pairs


def exact_uv(X2, rc, T, K):
    """The kernels' (u, v) of the range pixels rc, element-wise in NumPy, as float32."""
    p = X2[rc[:, 0], rc[:, 1]].astype(np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    Z = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
    X = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
    Y = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
    u = (K[0, 0] * X + K[0, 1] * Y) / Z + K[0, 2]
    v = K[1, 1] * Y / Z + K[1, 2]
    return np.stack([u, v], 1).astype(np.float32)


@pytest.mark.parametrize("k", range(len(POSES)))
def test_visible_columns_equal_the_reference(scene, k):
    K, cam1, depth1, pairs = scene
    D2, X2, T_C1_L2 = pairs[k]
    T_L2_C1 = np.linalg.inv(T_C1_L2)
    for clip in (False, True):
        got = count_visible_columns(cam1, T_L2_C1, D2, FU, FD, 1.0, clip)
        want = ref.visible_columns(cam1, T_L2_C1, D2, FU, FD, 1.0, clip)
        np.testing.assert_array_equal(got, want)
        assert got.sum() == visible_mask(cam1, T_L2_C1, D2, FU, FD, 1.0, clip).sum()
    if k == 0:
        assert got.sum() > 0.5 * len(cam1)  # the same place: most of P'_t1 visible


@pytest.mark.parametrize("k", range(len(POSES)))
@pytest.mark.parametrize("window", [-1, 0, 2, 3])
def test_correspondences_equal_the_reference_bit_for_bit(scene, k, window):
    K, _, depth1, pairs = scene
    D2, X2, T = pairs[k]
    bounds = range_block_bounds(D2, X2)
    uv, rc = correspondences(D2, X2, T, K, depth1, 0.5, window, bounds)
    euv, erc = ref.correspondences(D2, X2, T, K, depth1, 0.5, window)
    np.testing.assert_array_equal(rc, erc)
    np.testing.assert_array_equal(uv, exact_uv(X2, rc, T, K))
    np.testing.assert_allclose(uv, euv, atol=1e-3)
    assert len(rc) > 300
    # the image borders are reached, so culling near them is exercised
    if len(uv) and k in (0, 1):
        assert uv[:, 0].min() < 5 and uv[:, 0].max() > w - 6
    n = len(rc)
    for cap, seed in ((0, 1), (1, 2), (100, 3), (n - 1, 4), (n, 5), (n + 10, 6), (10**6, 2**64 - 1)):
        suv, src = sample_visible_correspondences(
            D2, X2, T, K, depth1, 0.5, window, max(cap, 0), seed_state(seed), bounds
        )
        _, erc = ref.correspondences(D2, X2, T, K, depth1, 0.5, window, max(cap, 0), seed)
        np.testing.assert_array_equal(src, erc)
        np.testing.assert_array_equal(suv, exact_uv(X2, src, T, K))
        assert len(src) == min(max(cap, 0), n)
    # without the per-frame bounds the kernels compute them: the same result
    suv2, src2 = sample_visible_correspondences(D2, X2, T, K, depth1, 0.5, window, 100, seed_state(3))
    np.testing.assert_array_equal(src2, ref.correspondences(D2, X2, T, K, depth1, 0.5, window, 100, 3)[1])


def test_culling_keeps_every_candidate(scene):
    # NaN bounds cull nothing: every pose, rotated about all axes, gives the same candidates.
    K, _, _, pairs = scene
    D2, X2, _ = pairs[1]
    bounds = range_block_bounds(D2, X2)
    none = np.full_like(bounds, np.nan)
    rng = np.random.default_rng(0)
    culled = 0
    for _ in range(40):
        a, b, c = rng.uniform(-math.pi, math.pi, 3)
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
        Ry = np.array([[math.cos(c), 0, math.sin(c)], [0, 1, 0], [-math.sin(c), 0, math.cos(c)]])
        T = np.eye(4)
        T[:3, :3] = Rz @ Rx @ Ry
        T[:3, 3] = rng.normal(size=3) * 5
        got = candidates(D2, X2, T, K, h, w, bounds)
        want = candidates(D2, X2, T, K, h, w, none)
        for g, e in zip(got, want):
            np.testing.assert_array_equal(g, e)
        culled += len(got[0]) < (D2 > 0).sum()
    assert culled == 40


def test_range_block_bounds_hold_the_returns():
    rng = np.random.default_rng(1)
    D = np.where(rng.random((H, W)) < 0.5, rng.uniform(1, 50, (H, W)), 0).astype(np.float32)
    X = rng.normal(size=(H, W, 3)).astype(np.float32) * 20
    D[:8, :16] = 0  # an empty block
    X[20, 100] = np.nan
    D[20, 100] = 5.0  # a return with a NaN coordinate: its block is never culled
    b = range_block_bounds(D, X)
    assert b.shape == (6, 57, 6) and b.dtype == np.float32
    assert np.all(b[0, 0, :3] == np.inf) and np.all(b[0, 0, 3:] == -np.inf)
    assert np.isnan(b[2, 6]).all()
    br, bc = 3, 10
    sel = D[br * 8 : br * 8 + 8, bc * 16 : bc * 16 + 16] > 0
    pts = X[br * 8 : br * 8 + 8, bc * 16 : bc * 16 + 16][sel]
    np.testing.assert_array_equal(b[br, bc], np.concatenate([pts.min(0), pts.max(0)]))
    assert b[5, 56, 0] <= b[5, 56, 3]  # the last, narrower block (900 = 56 x 16 + 4)


def test_empty_range_image_and_nothing_in_front():
    K = adjust_intrinsics(ref.kitti_like_calib().K, crop_box(376, 1241, h, w), h, w)
    depth = np.zeros((h, w), np.float32)
    D = np.zeros((H, W), np.float32)
    X = np.zeros((H, W, 3), np.float32)
    uv, rc = sample_visible_correspondences(D, X, np.eye(4), K, depth, 0.5, 2, 10, seed_state(0))
    assert uv.shape == (0, 2) and rc.shape == (0, 2) and uv.dtype == np.float32 and rc.dtype == np.int32
    # every return behind the camera (z < 0 in the camera frame)
    D[:] = 10.0
    X[..., 2] = -10.0
    uv, rc = correspondences(D, X, np.eye(4), K, depth, 0.5, 2)
    assert len(rc) == 0
    assert count_visible_columns(np.zeros((0, 3), np.float32), np.eye(4), D, FU, FD, 1.0).sum() == 0


def test_depth_test_at_the_image_corners():
    # A point in a corner meets its window half outside the image: the bounds-checked path.
    depth = np.zeros((h, w), np.float32)
    depth[0, 1] = 3.0
    depth[h - 1, w - 1] = 30.0
    uv = np.array([[0.2, 0.1], [w - 1.0, h - 1.2], [w - 1.4, h - 1.4], [300.0, 60.0]])
    z = np.array([10.0, 10.0, 40.0, 10.0])
    got = depth_test(uv, z, depth, 0.5, 2)
    np.testing.assert_array_equal(got, ref.not_hidden(uv[:, 0], uv[:, 1], z, depth, 0.5, 2))
    assert got.tolist() == [False, True, False, True]
