"""Geometry kernels against the NumPy reference, closed-form cases, and real KITTI samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kitti_xmodal.geometry import (
    adjust_intrinsics,
    atan2_fast,
    camera_fov_points,
    correspondences,
    count_visible_columns,
    crop_and_resize,
    crop_box,
    depth_test,
    fov_mask,
    project_pinhole,
    range_projection,
    sample_visible_correspondences,
    seed_state,
    spherical_project,
    transform_points,
    visible_mask,
)
from kitti_xmodal.geometry.spherical import _GUARD_PX
from kitti_xmodal.testing import numpy_reference as ref

H, W, FU, FD = 48, 900, 3.0, -25.0


def random_cloud(n, seed, spread=30.0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * [spread, spread, spread / 8]
    return pts.astype(np.float32)


# ---------------------------------------------------------------------------------------------
def test_atan2_fast_error_below_1e8_including_axes_and_signed_zeros():
    rng = np.random.default_rng(0)
    y = rng.normal(size=20000) * 10.0 ** rng.uniform(-3, 3, 20000)
    x = rng.normal(size=20000) * 10.0 ** rng.uniform(-3, 3, 20000)
    specials = [
        (0.0, 1.0),
        (1.0, 0.0),
        (0.0, -1.0),
        (-1.0, 0.0),
        (1.0, 1.0),
        (-1.0, -1.0),
        (1.0, -1.0),
        (0.0, 0.0),
        (1e-30, -1.0),
        (-1e-30, -1.0),
    ]
    y = np.concatenate([y, [s[0] for s in specials]])
    x = np.concatenate([x, [s[1] for s in specials]])
    got = np.array([atan2_fast(a, b) for a, b in zip(y, x)])
    err = np.abs(got - np.arctan2(y, x))
    assert err.max() < 1e-8
    # The guard band must dwarf the polynomial's error in pixels at any plausible width.
    assert err.max() * 4096 / (2 * np.pi) < _GUARD_PX / 10


def test_degenerate_points_get_no_pixel():
    pts = np.array([[0, 0, 0], [np.nan, 1, 1], [np.inf, 0, 0], [1, -np.inf, 0], [3, 4, 0]], np.float32)
    rows, cols, _ = spherical_project(pts, H, W, FU, FD)
    assert rows.tolist()[:4] == [-1] * 4 and cols.tolist()[:4] == [-1] * 4 and rows[4] >= 0
    rng, _, idx = range_projection(pts, H, W, FU, FD, 0.5, 120.0)
    assert (rng > 0).sum() == 1 and rng[idx >= 0][0] == 5.0
    D = np.full((H, W), 5.0, np.float32)
    assert count_visible_columns(pts, np.eye(4), D, FU, FD, 1.0).sum() == 1


def test_spherical_projection_closed_form_directions():
    pts = np.array(
        [
            [10, 0, 0],
            [0, 10, 0],
            [0, -10, 0],
            [-10, 0.001, 0],
            [10, 0, 10 * math.tan(math.radians(2.9))],
            [10, 0, -10 * math.tan(math.radians(24.9))],
            [0, 0, 5],
            [0, 0, -5],
        ],
        np.float32,
    )
    rows, cols, r = spherical_project(pts, H, W, FU, FD)
    # +x looks into column W/2; +y (left, yaw -90°) into W/4; -y into 3W/4; -x to the wrap (column 0).
    assert cols[:4].tolist() == [W // 2, W // 4, 3 * W // 4, 0]
    # 2.9° is in the top row, -24.9° in the bottom row; straight up/down lie outside the vertical
    # field of view: no pixel, unless clipped into the first/last row.
    assert rows[4] == 0 and rows[5] == H - 1 and rows[6:].tolist() == [-1, -1] and cols[6:].tolist() == [-1, -1]
    crows, ccols, _ = spherical_project(pts, H, W, FU, FD, True)
    assert crows[6] == 0 and crows[7] == H - 1 and ccols[6] >= 0 and ccols[7] >= 0
    np.testing.assert_array_equal(crows[:6], rows[:6])
    np.testing.assert_array_equal(ccols[:6], cols[:6])
    # Horizontal rays: pitch 0 lies 3/28 of the fov below the top -> row floor(48 * 3 / 28) = 5.
    assert rows[0] == 5
    np.testing.assert_allclose(r[:3], 10.0, rtol=1e-6)


@pytest.mark.parametrize("seed,clip", [(0, False), (1, False), (0, True)])
def test_spherical_projection_matches_reference_on_random_points(seed, clip):
    pts = random_cloud(50000, seed)
    rows, cols, r = spherical_project(pts, H, W, FU, FD, clip)
    er, ec, rr = ref.spherical(pts, H, W, FU, FD, clip)
    assert 0.05 < np.mean(ref.spherical(pts, H, W, FU, FD)[0] < 0) < 0.95  # both kinds of point occur
    np.testing.assert_array_equal(rows, er)
    np.testing.assert_array_equal(cols, ec)
    np.testing.assert_allclose(r, rr, rtol=1e-12)


def test_spherical_projection_exact_on_pixel_boundaries():
    # Points placed on column and row boundaries take the exact (guarded) path; a polynomial
    # alone would put about half of them into the neighbouring pixel.
    k = np.arange(W)
    yaw = (2.0 * k / W - 1.0) * np.pi
    rows_b = np.arange(0, H + 1)  # the window's own edges (rows 0 and H) included
    pitch = math.radians(FD) + (1.0 - rows_b / H) * math.radians(FU - FD)
    Y, P = np.meshgrid(yaw, pitch)
    Y, P = Y.ravel(), P.ravel()
    pts = np.stack([np.cos(P) * np.cos(-Y), np.cos(P) * np.sin(-Y), np.sin(P)], 1) * 20.0
    rows, cols, _ = spherical_project(pts, H, W, FU, FD)
    # On a boundary one ulp decides, and NumPy's vectorised arctan2 may differ from libm's by
    # one ulp, so the expectation here is the formula evaluated with libm (Python's math).
    fu, fd = math.radians(FU), math.radians(FD)
    ec, er = [], []
    for x, y, z in pts.astype(np.float64):
        r = math.sqrt(x * x + y * y + z * z)
        c = min(max(math.floor(0.5 * (-math.atan2(y, x) / math.pi + 1.0) * W), 0), W - 1)
        row = math.floor((1.0 - (math.asin(z / r) - fd) / (fu - fd)) * H)
        er.append(row if 0 <= row < H else -1)
        ec.append(c if 0 <= row < H else -1)
    np.testing.assert_array_equal(cols, ec)
    np.testing.assert_array_equal(rows, er)
    assert 0 < np.sum(np.asarray(er) == -1) < len(er) / 10  # some edge points fall just outside
    crows, _, _ = spherical_project(pts, H, W, FU, FD, True)
    np.testing.assert_array_equal(
        crows, np.clip([e if e >= 0 else (0 if z > 0 else H - 1) for e, z in zip(er, pts[:, 2])], 0, H - 1)
    )
    # ... and a good share of these points sit just below their boundary, so a wrong guard shows.
    assert np.mean(np.asarray(ec) != np.arange(pts.shape[0]) % W) > 0.05
    # The range image's own (fused) projection puts each of them, one point at a time, where
    # the formula does: every point in a range image of its own is the only return of one pixel.
    for i in range(0, len(pts), 41):  # a prime stride: every column and row phase in turn
        rng, _, idx = range_projection(pts[i : i + 1], H, W, FU, FD, 0.5, 120.0)
        where = np.argwhere(idx == 0)
        assert [tuple(w) for w in where] == ([(er[i], ec[i])] if er[i] >= 0 else []), i


@pytest.mark.parametrize("seed,clip", [(0, False), (3, False), (0, True)])
def test_range_projection_matches_reference(seed, clip):
    pts = random_cloud(60000, seed)
    # Duplicates and exact ties in range exercise "nearest wins, ties to the lower index".
    pts = np.concatenate([pts, pts[:500], -pts[:200]])
    got = range_projection(pts, H, W, FU, FD, 0.5, 120.0, clip)
    exp = ref.range_image(pts, H, W, FU, FD, 0.5, 120.0, clip)
    for g, e in zip(got, exp):
        np.testing.assert_array_equal(g, e)


def test_range_projection_drops_returns_outside_the_vertical_fov_unless_clipped():
    # One column: returns at 2.9° (row 0), 5° (above fov_up) and -24.9° (row H-1), -30° (below).
    el = np.radians([2.9, 5.0, -24.9, -30.0])
    d = np.array([20.0, 8.0, 4.0, 3.0])
    pts = np.stack([d * np.cos(el), np.zeros(4), d * np.sin(el)], 1).astype(np.float32)
    rng, _, idx = range_projection(pts, H, W, FU, FD, 0.5, 120.0)
    assert (rng > 0).sum() == 2 and idx[0, W // 2] == 0 and idx[H - 1, W // 2] == 2
    # Clipped (SemanticKITTI), the nearer out-of-window returns take over the border pixels.
    rng, _, idx = range_projection(pts, H, W, FU, FD, 0.5, 120.0, True)
    assert (rng > 0).sum() == 2 and idx[0, W // 2] == 1 and idx[H - 1, W // 2] == 3


def test_range_projection_keeps_nearest_and_drops_out_of_range():
    pts = np.array([[10, 0, 0], [5, 0, 0], [7, 0, 0], [0.3, 0, 0], [200, 0, 0], [0, 8, 0]], np.float32)
    rng, xyz, idx = range_projection(pts, H, W, FU, FD, 0.5, 120.0)
    assert rng[5, W // 2] == 5.0 and idx[5, W // 2] == 1
    np.testing.assert_array_equal(xyz[5, W // 2], [5, 0, 0])
    assert rng[5, W // 4] == 8.0
    assert (rng > 0).sum() == 2  # 0.3 m and 200 m are outside [0.5, 120]
    assert np.all(idx[rng == 0] == -1) and np.all(xyz[rng == 0] == 0)


def test_range_image_of_rotated_cloud_shifts_columns():
    # Points at pixel centres (yaw and pitch), so a rotation by whole columns cannot push any
    # point across a boundary through rounding: the range image must shift exactly.
    rng = np.random.default_rng(5)
    c = rng.integers(0, W, 20000)
    rr = rng.integers(0, H, 20000)
    yaw = (2.0 * (c + 0.5) / W - 1.0) * np.pi
    pitch = math.radians(FD) + (1.0 - (rr + 0.5) / H) * math.radians(FU - FD)
    dist = rng.uniform(2, 60, 20000)
    pts = np.stack([np.cos(pitch) * np.cos(-yaw), np.cos(pitch) * np.sin(-yaw), np.sin(pitch)], 1) * dist[:, None]
    D = range_projection(pts, H, W, FU, FD, 0.5, 120.0)[0]
    for k in (1, 37, 450):
        a = -2 * np.pi * k / W  # yaw = -atan2: a rotation by -a about z adds k columns
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        Dk = range_projection(pts @ Rz.T, H, W, FU, FD, 0.5, 120.0)[0]
        np.testing.assert_allclose(Dk, np.roll(D, k, axis=1), rtol=1e-6)


@pytest.mark.parametrize("seed,clip", [(0, False), (1, False), (0, True), (1, True)])
def test_visibility_kernels_match_reference(seed, clip):
    rng = np.random.default_rng(seed)
    scan = random_cloud(60000, seed)
    D = range_projection(scan, H, W, FU, FD, 0.5, 120.0)[0]
    # Points near the scan's own returns (some within ε, some not) seen from a moved frame.
    a = rng.uniform(-0.2, 0.2)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = rng.normal(size=3) * 0.5
    pts = (ref.apply(np.linalg.inv(T), scan[:20000]) + rng.normal(size=(20000, 3)) * 0.1).astype(np.float32)
    D = range_projection(scan, H, W, FU, FD, 0.5, 120.0, clip)[0]
    counts = count_visible_columns(pts, T, D, FU, FD, 1.0, clip)
    np.testing.assert_array_equal(counts, ref.visible_columns(pts, T, D, FU, FD, 1.0, clip))
    mask = visible_mask(pts, T, D, FU, FD, 1.0, clip)
    assert mask.sum() == counts.sum() and 0.05 < mask.mean() < 0.95
    # A strided view (columns of an (N, 4) scan) gives the same answer as a contiguous copy.
    wide = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], 1)
    np.testing.assert_array_equal(count_visible_columns(wide[:, :3], T, D, FU, FD, 1.0, clip), counts)


def _wall(d, elevations_deg, n_cols=40):
    """Points of a vertical wall x = d (LiDAR frame), at the centres of range columns W/2 - 20 ...
    W/2 + 19 and at exact elevations: (n, 3) float64, and the elevation (degrees) of each point."""
    c = W // 2 - n_cols // 2 + np.arange(n_cols) + 0.5
    az = -(2.0 * c / W - 1.0) * np.pi  # yaw = -atan2(y, x) at the column centre
    A, E = np.meshgrid(az, np.radians(elevations_deg))
    horiz = d / np.cos(A)  # horizontal distance to the wall along azimuth A
    pts = np.stack([np.full(A.shape, d), d * np.tan(A), horiz * np.tan(E)], -1).reshape(-1, 3)
    return pts, np.degrees(E).ravel()


@pytest.mark.parametrize("d", [4.0, 12.0, 35.0])
def test_wall_taller_than_the_fov_visible_count_is_the_analytic_count(d):
    # A wall from -40° to +20° of elevation at t2, points every 0.25° (offset 0.125°, so none
    # lies on the window's edges), seen from t1 1.5 m behind and 0.4 m to the side. Sensor t2's
    # own scan of the wall covers only its window, so D_t2 is the wall there, and every point of
    # the wall inside the window at t2 agrees with its pixel within ε (a pixel spans at most
    # 0.53 % of d in range here): visible = the points with fov_down < elevation < fov_up.
    el = -40.0 + 0.125 + 0.25 * np.arange(240)
    wall_L2, el_deg = _wall(d, el)
    n_in = int(((el > FD) & (el < FU)).sum())
    assert n_in == 112  # -24.875° ... 2.875°: (2.875 + 24.875) / 0.25 + 1
    inside = (el_deg > FD) & (el_deg < FU)
    D = range_projection(wall_L2[inside], H, W, FU, FD, 0.5, 120.0)[0]
    T = np.eye(4)  # L2 <- frame of the points (t1), a translation
    T[:3, 3] = [1.5, 0.4, 0.0]
    pts_t1 = (wall_L2 - T[:3, 3]).astype(np.float32)
    counts = count_visible_columns(pts_t1, T, D, FU, FD, 1.0)
    assert counts.sum() == n_in * 40
    np.testing.assert_array_equal(counts[W // 2 - 20 : W // 2 + 20], n_in)
    np.testing.assert_array_equal(visible_mask(pts_t1, T, D, FU, FD, 1.0), inside)
    # The clipping rule compares the points above and below the window with the border rows'
    # returns; on a near wall those agree within ε, so it counts more than the sensor saw.
    clipped = count_visible_columns(pts_t1, T, D, FU, FD, 1.0, True).sum()
    assert clipped == ref.visible_columns(pts_t1, T, D, FU, FD, 1.0, True).sum()
    if d <= 12.0:
        assert clipped > n_in * 40
    # Under either rule the range image of the whole wall (what a sensor with a wider window would
    # return) keeps the window's returns alone, or clips the rest into the border rows.
    D_all = range_projection(wall_L2, H, W, FU, FD, 0.5, 120.0)[0]
    np.testing.assert_array_equal(D_all, D)


def test_correspondences_hold_no_return_outside_the_vertical_fov():
    # A street scan at t2 plus a sign board 8 m ahead at 3.5-5° of elevation, above fov_up (as a
    # LiDAR with a taller window would return it). The camera's crop reaches above the LiDAR's
    # window, so with clipped rows these returns take over row 0 and become correspondences on a
    # row that is not their elevation. Under the sensor rule D_t2 holds none of them, and every
    # correspondence's return lies in the row of its own elevation.
    calib = ref.kitti_like_calib()
    boxes = ref.street_scene(1)
    T_W_L1, T_W_L2 = ref.lidar_pose(), ref.lidar_pose(2.0, 0.3)
    s1 = ref.raycast_scan(T_W_L1, boxes, azimuths=1000, seed=1)
    s2 = ref.raycast_scan(T_W_L2, boxes, azimuths=1000, seed=2)
    el = np.radians(np.arange(3.5, 5.01, 0.25))
    az = np.radians(np.arange(-15.0, 15.0, 0.2))
    A, E = np.meshgrid(az, el)
    sign = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3) * (
        8.0 / np.cos(A)
    ).reshape(-1, 1)
    s2 = np.concatenate([sign, s2[:, :3]]).astype(np.float32)
    box = crop_box(376, 1241, 120, 600)
    Kn = adjust_intrinsics(calib.K, box, 120, 600)
    _, _, depth1 = camera_fov_points(s1[:, :3].copy(), calib.T_C2_L, Kn, 120, 600, 0.5, 120.0, H, FU, FD)
    T_C1_L2 = calib.T_C2_L @ np.linalg.inv(T_W_L1) @ T_W_L2
    found = {}
    for clip in (False, True):
        D2, X2, _ = range_projection(s2, H, W, FU, FD, 0.5, 120.0, clip)
        uv, rc = correspondences(D2, X2, T_C1_L2, Kn, depth1, 0.5, 2)
        euv, erc = ref.correspondences(D2, X2, T_C1_L2, Kn, depth1, 0.5, 2)
        np.testing.assert_array_equal(rc, erc)
        true_row = ref.spherical(X2[rc[:, 0], rc[:, 1]], H, W, FU, FD)[0]
        found[clip] = int((true_row != rc[:, 0]).sum())
        assert len(rc) > 500
    assert found[False] == 0 and found[True] > 50


def test_transform_points_matches_numpy():
    pts = random_cloud(1000, 2)
    a = 0.3
    T = np.eye(4)
    T[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [1.0, -2.0, 0.5]
    np.testing.assert_allclose(transform_points(pts, T), ref.apply(T, pts), rtol=1e-6, atol=1e-5)


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "size,box",
    [((376, 1241), (0, 128, 1241, 376)), ((370, 1226), (0, 125, 1226, 370)), ((375, 1242), (0, 127, 1242, 375))],
)
def test_crop_box_kitti_sizes(size, box):
    assert crop_box(size[0], size[1], 120, 600) == box
    assert crop_box(size[0], size[1], 120, 600) == ref.crop_box(size[0], size[1], 120, 600)


def test_crop_box_center_anchor_and_tall_image():
    x0, y0, x1, y1 = crop_box(376, 1241, 120, 600, "center")
    assert (x0, x1, y1 - y0) == (0, 1241, 248) and y0 == 64
    assert crop_box(400, 1000, 120, 600) == (0, 200, 1000, 400)
    # A network aspect wider than the image (w/h = 100/120): full height, centred horizontally.
    assert crop_box(200, 500, 120, 100) == (166, 0, 333, 200)
    with pytest.raises(ValueError):
        crop_box(376, 1241, 120, 600, "top")


def test_adjusted_intrinsics_follow_cv2_resize():
    # A bright Gaussian blob at a known sub-pixel raw position: after crop + INTER_AREA its
    # centroid in the network image must sit where K_net projects the same ray.
    Hr, Wr, h, w = 376, 1241, 120, 600
    K = np.array([[718.856, 0, 607.19], [0, 718.856, 185.22], [0, 0, 1]])
    box = crop_box(Hr, Wr, h, w)
    Kn = adjust_intrinsics(K, box, h, w)
    p = np.array([[1.3, 0.9, 10.0]])
    u_raw, v_raw, _ = ref.pinhole(p, K)
    vv, uu = np.mgrid[0:Hr, 0:Wr]
    blob = np.exp(-((uu - u_raw[0]) ** 2 + (vv - v_raw[0]) ** 2) / (2 * 6.0**2))
    img = np.repeat((blob * 255).round().astype(np.uint8)[..., None], 3, axis=2)
    net = crop_and_resize(img, box, h, w)
    assert net.shape == (h, w, 3) and net.dtype == np.uint8
    m = net[..., 0].astype(np.float64)
    nv, nu = np.mgrid[0:h, 0:w]
    cu, cv = (m * nu).sum() / m.sum(), (m * nv).sum() / m.sum()
    u_net, v_net = project_pinhole(p, Kn)[0][0]
    assert abs(cu - u_net) < 0.05 and abs(cv - v_net) < 0.05
    np.testing.assert_allclose(Kn, ref.net_intrinsics(K, box, h, w))


def test_fov_mask_bounds_are_half_open():
    uv = np.array(
        [
            [-0.5, 0.0],
            [-0.5001, 0.0],
            [599.4999, 0.0],
            [599.5, 0.0],
            [3.0, -0.5],
            [3.0, 119.5],
            [3.0, 119.49],
            [3.0, 3.0],
        ]
    )
    z = np.array([1, 1, 1, 1, 1, 1, 1, -1.0])
    assert fov_mask(uv, z, 120, 600).tolist() == [True, False, True, False, True, False, True, False]


@pytest.mark.parametrize("window", [False, True])
def test_camera_fov_points_match_reference(window):
    calib = ref.kitti_like_calib()
    pts = random_cloud(80000, 4)
    box = crop_box(376, 1241, 120, 600)
    Kn = adjust_intrinsics(calib.K, box, 120, 600)
    fov = (H, FU, FD) if window else None
    got = camera_fov_points(pts, calib.T_C2_L, Kn, 120, 600, 0.5, 120.0, *((H, FU, FD) if window else ()))
    exp = ref.camera_points(pts, calib.T_C2_C0 @ calib.T_C0_L, Kn, 120, 600, 0.5, 120.0, fov)
    np.testing.assert_array_equal(got[1], exp[1])
    np.testing.assert_allclose(got[0], exp[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(got[2], exp[2])
    assert len(got[0]) > 1000
    # The camera's crop reaches ~5° above the LiDAR's horizon: the window test removes points.
    everything = camera_fov_points(pts, calib.T_C2_L, Kn, 120, 600, 0.5, 120.0)[1]
    assert (len(got[1]) < len(everything)) == window


def test_depth_test_closed_form():
    depth = np.zeros((20, 20), np.float32)
    depth[10, 10] = 5.0  # an occluder point
    depth[10, 13] = 20.0  # a background point
    uv = np.array([[10.2, 10.1], [11.4, 10.0], [12.6, 10.0], [10.0, 13.5], [0.0, 0.0], [10.0, 10.0]])
    z = np.array([20.0, 20.0, 20.0, 20.0, 20.0, 5.3])
    vis = depth_test(uv, z, depth, 0.5, 2)
    # nearest z-buffer pixel: (10,10) occluder -> hidden; 11.4 still nearer (10,10) -> hidden;
    # 12.6 nearer the background pixel -> visible; v = 13.5 is 3.5 rows away -> nothing -> visible;
    # a point within the margin of the occluder itself -> visible.
    assert vis.tolist() == [False, False, True, True, True, True]
    assert depth_test(uv, z, depth, 0.5, -1).all()
    np.testing.assert_array_equal(vis, ref.not_hidden(uv[:, 0], uv[:, 1], z, depth, 0.5, 2))


def _street_pair(calib, window_scene_seed=1):
    boxes = ref.street_scene(window_scene_seed)
    T_W_L1 = ref.lidar_pose()
    T_W_L2 = ref.lidar_pose(2.0, 0.7)
    s1 = ref.raycast_scan(T_W_L1, boxes, azimuths=1000, seed=1)
    s2 = ref.raycast_scan(T_W_L2, boxes, azimuths=1000, seed=2)
    box = crop_box(376, 1241, 120, 600)
    Kn = adjust_intrinsics(calib.K, box, 120, 600)
    _, _, depth1 = camera_fov_points(s1[:, :3].copy(), calib.T_C2_L, Kn, 120, 600, 0.5, 120.0)
    D2, X2, _ = range_projection(s2[:, :3].copy(), H, W, FU, FD, 0.5, 120.0)
    T_C1_L2 = calib.T_C2_L @ np.linalg.inv(T_W_L1) @ T_W_L2
    return D2, X2, T_C1_L2, Kn, depth1


@pytest.mark.parametrize("window", [-1, 0, 2])
def test_correspondence_kernel_matches_reference(window):
    D2, X2, T_C1_L2, Kn, depth1 = _street_pair(ref.kitti_like_calib())
    uv, rc = correspondences(D2, X2, T_C1_L2, Kn, depth1, 0.5, window)
    euv, erc = ref.correspondences(D2, X2, T_C1_L2, Kn, depth1, 0.5, window)
    np.testing.assert_array_equal(rc, erc)
    np.testing.assert_allclose(uv, euv, atol=1e-4)
    assert len(rc) > 500
    for cap, seed in ((100, 0), (100, 2**63 + 7), (len(rc) - 1, 3), (10**6, 4)):
        suv, src = sample_visible_correspondences(D2, X2, T_C1_L2, Kn, depth1, 0.5, window, cap, seed_state(seed))
        euv, erc = ref.correspondences(D2, X2, T_C1_L2, Kn, depth1, 0.5, window, cap, seed)
        np.testing.assert_array_equal(src, erc)
        np.testing.assert_allclose(suv, euv, atol=1e-4)
        assert len(src) == min(cap, len(rc))


def test_sampled_correspondences_are_a_uniform_draw_of_the_visible_ones():
    D2, X2, T_C1_L2, Kn, depth1 = _street_pair(ref.kitti_like_calib())
    uv, rc = correspondences(D2, X2, T_C1_L2, Kn, depth1, 0.5, 2)
    key_all = rc[:, 0] * W + rc[:, 1]
    bins = np.array_split(np.arange(len(rc)), 8)  # 8 groups of visible points, in range-pixel order
    counts = np.zeros(8)
    cap, draws = 60, 300
    for seed in range(draws):
        _, src = sample_visible_correspondences(D2, X2, T_C1_L2, Kn, depth1, 0.5, 2, cap, seed_state(seed))
        key = src[:, 0] * W + src[:, 1]
        assert len(key) == cap and np.all(np.diff(key) > 0)  # no repeats, in order
        pos = np.searchsorted(key_all, key)
        assert np.array_equal(key_all[pos], key)  # only visible correspondences
        for b, idx in enumerate(bins):
            counts[b] += np.isin(pos, idx).sum()
    expected = np.array([len(b) for b in bins]) * cap * draws / len(rc)
    # Each group gets its share: ~2250 draws a group, binomial sd ~45, so 10 % is > 4 sd.
    np.testing.assert_allclose(counts, expected, rtol=0.1)


# ---------------------------------------------------------------------------------------------
# real KITTI raw samples
def _raw(kitti_raw_drive, i):
    from kitti_xmodal.readers import load_raw_calib, read_image_file, read_scan_file

    calib = load_raw_calib(kitti_raw_drive)
    scan = read_scan_file(kitti_raw_drive / "velodyne_points" / "data" / f"{i:010d}.bin")
    image = read_image_file(kitti_raw_drive / "image_02" / "data" / f"{i:010d}.png")
    return calib, scan, image


def test_real_scan_range_image_fills_the_lidar_band(kitti_raw_drive):
    calib, scan, _ = _raw(kitti_raw_drive, 0)
    rng, _, idx = range_projection(scan[:, :3].copy(), H, W, FU, FD, 0.5, 120.0)
    exp = ref.range_image(scan[:, :3], H, W, FU, FD, 0.5, 120.0)
    np.testing.assert_array_equal(rng, exp[0])
    # The HDL-64E covers about +2° ... -24.8° with ~0.4° between beams and ~0.17° between
    # firings: every 0.58° x 0.4° pixel of that band sees a beam, so most hold a return (the
    # rest: sky through the upper beams, glass, absorbing surfaces).
    pitch = np.degrees(np.arcsin(scan[:, 2] / np.linalg.norm(scan[:, :3], axis=1)))
    band_rows = np.unique(ref.spherical(scan[np.abs(pitch - np.median(pitch)) < 8, :3], H, W, FU, FD)[0])
    fill = (rng[band_rows] > 0).mean()
    assert fill > 0.85, fill
    assert (rng > 0).mean() > 0.7
    # Every return is one of the scan's points, and the nearest of its pixel.
    assert np.all(idx[rng > 0] >= 0)


def test_real_scan_points_land_in_the_network_image(kitti_raw_drive):
    calib, scan, image = _raw(kitti_raw_drive, 3)
    h, w = 120, 600
    box = crop_box(*image.shape[:2], h, w)
    assert box == (0, 127, 1242, 375)
    Kn = adjust_intrinsics(calib.K, box, h, w)
    cam, idx, depth = camera_fov_points(scan[:, :3].copy(), calib.T_C2_L, Kn, h, w, 0.5, 120.0)
    # Independent estimate from angles alone (camera 27 cm from the LiDAR, negligible beyond a
    # few metres): azimuth within the half-FOV atan(cx/fx) to either side, elevation between the
    # crop's top and bottom rows.
    K = calib.K
    x, y, z = scan[:, 0].astype(float), scan[:, 1].astype(float), scan[:, 2].astype(float)
    az = np.arctan2(y, x)
    left, right = math.atan((K[0, 2] + 0.5) / K[0, 0]), math.atan((image.shape[1] - 0.5 - K[0, 2]) / K[0, 0])
    up = math.atan((K[1, 2] - box[1] + 0.5) / K[1, 1])
    down = math.atan((box[3] - 0.5 - K[1, 2]) / K[1, 1])
    el = np.arctan2(z, x)  # elevation seen by a pinhole camera: angle in the x-z plane
    est = ((az < left) & (az > -right) & (el < up) & (el > -down) & (x > 0)).sum()
    assert abs(len(cam) - est) / est < 0.1, (len(cam), est)
    assert 0.08 < len(cam) / len(scan) < 0.25
    # The road fills the bottom of the image, near; the far scene is higher up.
    assert (depth[60:] > 0).mean() > 0.1
    med = [np.median(depth[r0 : r0 + 10][depth[r0 : r0 + 10] > 0]) for r0 in (30, 100)]
    assert med[1] < med[0]
    exp = ref.camera_points(scan, calib.T_C2_C0 @ calib.T_C0_L, Kn, h, w, 0.5, 120.0)
    np.testing.assert_array_equal(idx, exp[1])
