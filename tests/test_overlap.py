"""LiDAR-to-LiDAR overlap and yaw (data_spec.md §3.6) against the NumPy oracle and closed-form cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kitti_xmodal.config import PrepConfig
from kitti_xmodal.geometry.overlap import moved_range_image, relative_yaw, scan_overlap
from kitti_xmodal.labels import compute_frame
from kitti_xmodal.labels.overlap import lidar_overlap_yaw, lidar_T_L1_L2
from kitti_xmodal.testing import numpy_reference as ref
from kitti_xmodal.testing import overlap_reference as oref

CFG = PrepConfig()
RC = CFG.range


@pytest.fixture(scope="module")
def calib():
    return ref.kitti_like_calib()


@pytest.fixture(scope="module")
def street():
    return ref.street_scene(0)


def frame(calib, scan):
    return compute_frame(scan, np.zeros((376, 1241, 3), np.uint8), calib, CFG, network_image=False)


def args(f1, f2, T, clip=False, eps=1.0):
    return (
        f1.range,
        f2.range_xyz,
        f2.range,
        np.ascontiguousarray(T),
        RC.fov_up_deg,
        RC.fov_down_deg,
        RC.min_range,
        RC.max_range,
        eps,
        clip,
    )


@pytest.mark.parametrize("dx, dy, yaw", [(0.0, 0.0, 0.0), (3.0, 0.4, 0.2), (12.0, -1.0, -2.5), (40.0, 2.0, 3.0)])
@pytest.mark.parametrize("clip", [False, True])
def test_overlap_matches_numpy_reference(calib, street, dx, dy, yaw, clip):
    T1, T2 = ref.lidar_pose(0, 0, 0.1), ref.lidar_pose(dx, dy, 0.1 + yaw, height=1.9)
    f1 = frame(calib, ref.raycast_scan(T1, street, azimuths=900, seed=1))
    f2 = frame(calib, ref.raycast_scan(T2, street, azimuths=900, seed=2))
    T = np.linalg.inv(T1) @ T2
    got = scan_overlap(*args(f1, f2, T, clip))
    want = oref.scan_overlap(*args(f1, f2, T, clip))
    assert got == want
    moved = moved_range_image(
        f2.range_xyz,
        f2.range,
        np.ascontiguousarray(T),
        RC.height,
        RC.width,
        RC.fov_up_deg,
        RC.fov_down_deg,
        RC.min_range,
        RC.max_range,
        clip,
    )
    want_moved = oref.moved_range_image(
        f2.range_xyz, f2.range, T, RC.height, RC.width, RC.fov_up_deg, RC.fov_down_deg, RC.min_range, RC.max_range, clip
    )
    np.testing.assert_allclose(moved, want_moved, rtol=1e-12)
    assert 0 <= got[0] <= got[1]


def test_overlap_falls_with_distance(calib, street):
    T1 = ref.lidar_pose(0, 0, 0)
    f1 = frame(calib, ref.raycast_scan(T1, street, azimuths=900, seed=1))
    ov = []
    for dx in (0.0, 5.0, 20.0, 60.0):
        T2 = ref.lidar_pose(dx, 0, 0)
        f2 = frame(calib, ref.raycast_scan(T2, street, azimuths=900, seed=2))
        m, v = scan_overlap(*args(f1, f2, np.linalg.inv(T1) @ T2))
        ov.append(m / v)
    assert ov == sorted(ov, reverse=True) and ov[0] > 0.95 and ov[-1] < 0.2


def test_a_scan_against_itself_has_overlap_1_and_yaw_0(calib, street):
    f = frame(calib, ref.raycast_scan(ref.lidar_pose(2, 1, 0.3), street, azimuths=900, seed=3))
    m, v = scan_overlap(*args(f, f, np.eye(4)))
    assert v > 10000 and m == v
    assert relative_yaw(np.eye(4)) == 0.0
    pose = ref.lidar_pose(2, 1, 0.3) @ calib.T_L_C2
    overlap, yaw = lidar_overlap_yaw(f, f, pose, pose, calib, CFG)
    assert overlap == 1.0 and abs(yaw) < 1e-12


@pytest.mark.parametrize("k", [1, 90, 225, -300])
def test_a_scan_against_itself_rotated_gives_that_yaw(calib, street, k):
    # The same scan seen from a LiDAR turned by theta about its z axis: its points are the first
    # scan's rotated by -theta, and theta = k·360°/W shifts the range columns by exactly k.
    theta = k * 2 * math.pi / RC.width
    scan = ref.raycast_scan(ref.lidar_pose(0, 0, 0), street, azimuths=900, seed=3)
    c, s = math.cos(-theta), math.sin(-theta)
    rot = scan.copy()
    rot[:, 0] = c * scan[:, 0] - s * scan[:, 1]
    rot[:, 1] = s * scan[:, 0] + c * scan[:, 1]
    f1, f2 = frame(calib, scan), frame(calib, rot)
    T_W_C2_1 = ref.lidar_pose(0, 0, 0, height=0) @ calib.T_L_C2
    T_W_C2_2 = ref.lidar_pose(0, 0, theta, height=0) @ calib.T_L_C2
    overlap, yaw = lidar_overlap_yaw(f1, f2, T_W_C2_1, T_W_C2_2, calib, CFG)
    assert yaw == pytest.approx(math.atan2(math.sin(theta), math.cos(theta)), abs=1e-9)
    # Rounding of the rotated float32 points may move a return across a pixel edge, no more.
    assert overlap > 0.995
    np.testing.assert_allclose(lidar_T_L1_L2(T_W_C2_1, T_W_C2_2, calib.T_L_C2)[:3, 3], 0, atol=1e-12)


def test_points_outside_the_vertical_fov_are_not_counted_unless_clipped():
    # Scan t1 holds returns at 10 m in 100 columns of its bottom row and 100 columns of a middle
    # row. Scan t2's returns, in t1's frame, lie at 10 m in the same columns: 100 inside the field
    # of view (pitch -10°) and 100 below it (pitch -30°, which t1 never saw). The sensor's rule
    # matches the first 100 only: overlap 1/2. The clipped projection pushes the others into the
    # bottom row, where they agree with t1's returns: overlap 1.
    H, W = RC.height, RC.width
    cols = np.arange(300, 400)
    yaw = -((cols + 0.5) / W * 2 - 1) * np.pi  # the azimuth of each column's centre
    fu, fd = np.radians(RC.fov_up_deg), np.radians(RC.fov_down_deg)
    row_in = int(np.floor((1 - (np.radians(-10) - fd) / (fu - fd)) * H))
    rng1 = np.zeros((H, W), np.float32)
    rng1[row_in, cols] = 10.0
    rng1[H - 1, cols] = 10.0
    pts = []
    for pitch in (np.radians(-10), np.radians(-30)):
        pts.append(
            np.stack(
                [
                    10 * np.cos(pitch) * np.cos(yaw),
                    10 * np.cos(pitch) * np.sin(yaw),
                    np.full(len(cols), 10 * np.sin(pitch)),
                ],
                1,
            )
        )
    xyz2 = np.zeros((2, W, 3), np.float32)
    xyz2[0, cols], xyz2[1, cols] = pts
    rng2 = np.linalg.norm(xyz2, axis=2).astype(np.float32)
    T = np.eye(4)
    common = (rng1, xyz2, rng2, T, RC.fov_up_deg, RC.fov_down_deg, RC.min_range, RC.max_range, 1.0)
    assert scan_overlap(*common, False) == oref.scan_overlap(*common, False) == (100, 200)
    assert scan_overlap(*common, True) == oref.scan_overlap(*common, True) == (200, 200)


def test_yaw_sign_convention():
    # LiDAR t2 turned 30° counter-clockwise (seen from above) relative to t1: yaw = +30°.
    T2 = ref.lidar_pose(5, 0, math.radians(30))
    assert relative_yaw(np.ascontiguousarray(T2)) == pytest.approx(math.radians(30))
    assert relative_yaw(np.ascontiguousarray(np.linalg.inv(T2))) == pytest.approx(-math.radians(30))


def test_overlapnet_yaw_index_reference():
    assert oref.overlapnet_yaw_index(0.0) == 180
    assert oref.overlapnet_yaw_index(math.pi / 2) == 90
    assert oref.overlapnet_yaw_index(-math.pi) == 0


@pytest.mark.parametrize("value", ["0", "-1", "nan"])
def test_a_bad_overlap_epsilon_is_refused_before_any_work(value):
    from kitti_xmodal.prep.plan import check_config

    with pytest.raises(ValueError, match="overlap_epsilon"):
        check_config(PrepConfig().with_overrides([f"pair.overlap_epsilon={value}"]))
    check_config(PrepConfig().with_overrides(["pair.overlap_epsilon=0.5", "pair.lidar_overlap=true"]))
