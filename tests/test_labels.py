"""Labels (frame, pair, views, pair mining) against the NumPy reference, closed-form scenes and invariants."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from kitti_xmodal.config import PrepConfig
from kitti_xmodal.geometry import crop_and_resize
from kitti_xmodal.labels import compute_frame, mine_pairs, pair_labels, view_similarity
from kitti_xmodal.testing import numpy_reference as ref

CFG = PrepConfig()


def _unchecked(cfg: PrepConfig, **pair) -> PrepConfig:
    """``cfg`` with pair settings that PrepConfig's own check refuses, set past it: what the
    kernels do with them (an occlusion window of -1 turns the depth test off)."""
    out = dataclasses.replace(cfg)
    object.__setattr__(out, "pair", dataclasses.replace(cfg.pair, **pair))
    return out


IMG_SHAPE = (376, 1241)


def blank_image(seed=0):
    return np.random.default_rng(seed).integers(0, 256, IMG_SHAPE + (3,), dtype=np.uint8)


@pytest.fixture(scope="module")
def calib():
    return ref.kitti_like_calib()


@pytest.fixture(scope="module")
def street():
    return ref.street_scene(0)


def camera_pose(calib, T_W_L):
    """T_W_C2 of the camera on a LiDAR at T_W_L."""
    return T_W_L @ calib.T_L_C2


def frame_at(calib, boxes, T_W_L, seed, cfg=CFG, azimuths=1800):
    scan = ref.raycast_scan(T_W_L, boxes, azimuths=azimuths, seed=seed)
    return scan, compute_frame(scan, blank_image(seed), calib, cfg)


def S_of(p, f1, cfg=CFG):
    return view_similarity(p.visible_columns, f1.camera_points, cfg.view.width, cfg.view.stride)


# ---------------------------------------------------------------------------------------------
def test_compute_frame_matches_reference(calib, street):
    scan, f = frame_at(calib, street, ref.lidar_pose(), 1)
    rc, ic = CFG.range, CFG.image
    D, X, _ = ref.range_image(
        scan[:, :3], rc.height, rc.width, rc.fov_up_deg, rc.fov_down_deg, rc.min_range, rc.max_range
    )
    np.testing.assert_array_equal(f.range, D)
    np.testing.assert_array_equal(f.range_xyz, X)
    box = ref.crop_box(*IMG_SHAPE, ic.height, ic.width)
    assert f.crop_box == box == (0, 128, 1241, 376)
    Kn = ref.net_intrinsics(calib.P2[:, :3], box, ic.height, ic.width)
    np.testing.assert_allclose(f.K_net, Kn)
    cam, _, depth = ref.camera_points(
        scan,
        calib.T_C2_C0 @ calib.T_C0_L,
        Kn,
        ic.height,
        ic.width,
        rc.min_range,
        rc.max_range,
        (rc.height, rc.fov_up_deg, rc.fov_down_deg),
    )
    np.testing.assert_allclose(f.cam_points, cam, atol=1e-5)
    np.testing.assert_array_equal(f.cam_depth, depth)
    assert f.camera_points == len(cam) > 5000
    np.testing.assert_array_equal(f.image, crop_and_resize(blank_image(1), box, ic.height, ic.width))
    assert f.range.dtype == np.float32 and f.range_xyz.dtype == np.float32 and f.image.dtype == np.uint8
    assert f.cam_points.dtype == np.float32 and f.cam_depth.dtype == np.float32 and f.K_net.dtype == np.float64


def test_compute_frame_without_network_image_has_the_same_geometry(calib, street):
    scan = ref.raycast_scan(ref.lidar_pose(), street, azimuths=600, seed=4)
    a = compute_frame(scan, blank_image(4), calib, CFG)
    b = compute_frame(scan, blank_image(4), calib, CFG, network_image=False)
    assert b.image is None
    for name in ("range", "range_xyz", "K_net", "cam_points", "cam_depth"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.crop_box == b.crop_box and a.camera_points == b.camera_points


def test_compute_frame_rejects_bad_shapes(calib):
    with pytest.raises(ValueError, match="scan"):
        compute_frame(np.zeros((10, 2), np.float32), blank_image(), calib, CFG)
    with pytest.raises(ValueError, match="image"):
        compute_frame(np.zeros((10, 4), np.float32), np.zeros((376, 1241), np.uint8), calib, CFG)


def test_compute_frame_of_an_empty_scan_is_empty(calib):
    f = compute_frame(np.zeros((0, 4), np.float32), blank_image(), calib, CFG)
    assert f.camera_points == 0 and not f.range.any() and not f.cam_depth.any()
    p = pair_labels(f, f, np.eye(4), np.eye(4), calib, CFG, True, 0)
    assert p.visible_columns.sum() == 0 and len(p.corr_image_uv) == 0
    assert not S_of(p, f).any()


@pytest.mark.parametrize(
    "dx,dy,yaw,rule",
    [
        (0.0, 0.0, 0.0, "sensor"),
        (2.0, 0.5, 0.1, "sensor"),
        (-8.0, 1.0, -0.3, "sensor"),
        (15.0, 0.0, math.pi, "sensor"),
        (2.0, 0.5, 0.1, "clip"),
        (-8.0, 1.0, -0.3, "clip"),
    ],
)
def test_pair_labels_match_the_per_pair_reference(calib, street, dx, dy, yaw, rule):
    T1, T2 = ref.lidar_pose(), ref.lidar_pose(dx, dy, yaw)
    cfg = dataclasses.replace(CFG, pair=dataclasses.replace(CFG.pair, corr_cap=700, fov_rule=rule))
    s1, f1 = frame_at(calib, street, T1, 1, cfg)
    s2, f2 = frame_at(calib, street, T2, 2, cfg)
    P1, P2 = camera_pose(calib, T1), camera_pose(calib, T2)
    got = pair_labels(f1, f2, P1, P2, calib, cfg, True, seed=11)
    exp = ref.pair_labels_from_scans(s1, s2, IMG_SHAPE, P1, P2, calib, cfg, True, seed=11)
    np.testing.assert_array_equal(got.visible_columns, exp["visible_columns"])
    np.testing.assert_array_equal(got.corr_range_rc, exp["corr_range_rc"])
    np.testing.assert_allclose(got.corr_image_uv, exp["corr_image_uv"], atol=1e-4)
    np.testing.assert_allclose(S_of(got, f1, cfg), exp["view_similarity"], atol=1e-6)
    assert got.visible_columns.dtype == np.int32 and got.visible_columns.shape == (CFG.range.width,)
    assert got.corr_image_uv.dtype == np.float32 and got.corr_range_rc.dtype == np.int32
    assert 0 < got.visible_columns.sum() <= f1.camera_points
    assert len(got.corr_range_rc) <= 700
    if (dx, dy) == (2.0, 0.5):
        assert len(got.corr_range_rc) == 700  # the cap (and so the seeded draw) is exercised


def test_clip_rule_adds_exactly_the_points_outside_the_fov_that_meet_a_border_row(calib, street):
    # Scans from HDL-64E beams lie inside the window, so both rules give the same range images
    # and P'_t; they differ only in the points of P'_t1 outside the window at t2. Moving 8 m
    # closer to the buildings lifts their upper points above fov_up: the sensor rule drops
    # exactly those that the clipping rule (the former labels) counted against row 0 or H-1.
    clip_cfg = dataclasses.replace(CFG, pair=dataclasses.replace(CFG.pair, fov_rule="clip"))
    T1, T2 = ref.lidar_pose(), ref.lidar_pose(8.0, 1.0, -0.3)
    s1, f1 = frame_at(calib, street, T1, 1)
    s2, f2 = frame_at(calib, street, T2, 2)
    _, g1 = frame_at(calib, street, T1, 1, clip_cfg)
    _, g2 = frame_at(calib, street, T2, 2, clip_cfg)
    np.testing.assert_array_equal(f2.range, g2.range)
    np.testing.assert_array_equal(f1.cam_points, g1.cam_points)
    P1, P2 = camera_pose(calib, T1), camera_pose(calib, T2)
    sensor = pair_labels(f1, f2, P1, P2, calib, CFG).visible_columns
    clipped = pair_labels(g1, g2, P1, P2, calib, clip_cfg).visible_columns
    rc = CFG.range
    T_L2_C1 = ref.inv(P2 @ calib.T_C2_L) @ P1
    moved = ref.apply(T_L2_C1, f1.cam_points)
    outside = ref.spherical(moved, rc.height, rc.width, rc.fov_up_deg, rc.fov_down_deg)[0] < 0
    extra = ref.visible_columns(
        f1.cam_points[outside], T_L2_C1, f2.range, rc.fov_up_deg, rc.fov_down_deg, CFG.pair.epsilon, clip=True
    )
    np.testing.assert_array_equal(clipped - sensor, extra)
    assert extra.sum() > 0.02 * sensor.sum()  # the inflation the clipping rule caused near buildings


def test_fov_rule_must_be_known(calib):
    bad = _unchecked(CFG, fov_rule="wide")
    with pytest.raises(ValueError, match="fov_rule"):
        compute_frame(np.zeros((10, 4), np.float32), blank_image(), calib, bad)


def test_correspondence_cap_is_seeded_and_keeps_range_pixel_order(calib, street):
    T1, T2 = ref.lidar_pose(), ref.lidar_pose(1.5, 0.3)
    _, f1 = frame_at(calib, street, T1, 1)
    _, f2 = frame_at(calib, street, T2, 2)
    P1, P2 = camera_pose(calib, T1), camera_pose(calib, T2)
    big = dataclasses.replace(CFG, pair=dataclasses.replace(CFG.pair, corr_cap=10**6))
    full = pair_labels(f1, f2, P1, P2, calib, big, True, seed=0)
    q = len(full.corr_range_rc)
    assert q > 2000
    cfg = dataclasses.replace(CFG, pair=dataclasses.replace(CFG.pair, corr_cap=q // 4))
    a = pair_labels(f1, f2, P1, P2, calib, cfg, True, seed=5)
    b = pair_labels(f1, f2, P1, P2, calib, cfg, True, seed=5)
    c = pair_labels(f1, f2, P1, P2, calib, cfg, True, seed=6)
    np.testing.assert_array_equal(a.corr_range_rc, b.corr_range_rc)
    assert len(a.corr_range_rc) == q // 4
    assert not np.array_equal(a.corr_range_rc, c.corr_range_rc)
    # A subset of the full list, still in row-major range-pixel order.
    key = lambda rc: rc[:, 0] * CFG.range.width + rc[:, 1]  # noqa: E731
    assert np.all(np.diff(key(a.corr_range_rc)) > 0)
    assert np.isin(key(a.corr_range_rc), key(full.corr_range_rc)).all()
    assert np.all(np.diff(key(full.corr_range_rc)) > 0)
    assert pair_labels(f1, f2, P1, P2, calib, cfg, False, seed=5).corr_image_uv is None


# ---------------------------------------------------------------------------------------------
def test_view_similarity_matches_reference_and_wraps():
    rng = np.random.default_rng(0)
    vc = rng.integers(0, 30, (4, 3, 900))
    n = rng.integers(0, 20000, (4, 3))
    n[0, 0] = 0
    for L, stride in ((200, 10), (200, 30), (900, 900), (1, 1), (250, 7)):
        got = view_similarity(vc, n, L, stride)
        np.testing.assert_allclose(got, ref.view_similarity(vc, n, L, stride), rtol=1e-6)
        assert got.shape == (4, 3, 900 // stride) and got.dtype == np.float32
    assert not view_similarity(vc, n, 200, 10)[0, 0].any()
    # One point in column 5: views starting at 0 and 5 hold it, and so do the wrapped views
    # starting at 710 ... 890 (they cover columns up to 909 and 1089 mod 900).
    one = np.zeros(900, int)
    one[5] = 1
    s = view_similarity(one, 1, 200, 5)
    assert set(np.flatnonzero(s)) == {0, 1} | set(range(142, 180))
    np.testing.assert_array_equal(view_similarity(np.full(900, 2), 1800, 900, 10), 1.0)
    with pytest.raises(ValueError):
        view_similarity(one, 1, 901, 10)


def test_view_facing_the_camera_at_t2_equal_t1_has_S_near_1(calib, street):
    T = ref.lidar_pose(3.0, -0.5, 0.2)
    _, f = frame_at(calib, street, T, 3)
    P = camera_pose(calib, T)
    p = pair_labels(f, f, P, P, calib, CFG, False, 0)
    S = S_of(p, f)
    # The camera looks along LiDAR +x, i.e. column W/2: the view centred there is j = (450 - 100) / 10.
    assert int(np.argmax(S)) == 35
    assert S[35] > 0.9
    # Views on the far side of the scan see none of the camera's points.
    assert S[(35 + 45) % 90] == 0.0


def test_similarity_falls_with_distance(calib, street):
    T1 = ref.lidar_pose()
    _, f1 = frame_at(calib, street, T1, 1, azimuths=1200)
    best = []
    for back in (0.0, 3.0, 10.0, 25.0, 50.0):
        T2 = ref.lidar_pose(-back)
        _, f2 = frame_at(calib, street, T2, 10 + int(back), azimuths=1200)
        p = pair_labels(f1, f2, camera_pose(calib, T1), camera_pose(calib, T2), calib, CFG, False, 0)
        best.append(S_of(p, f1).max())
    assert all(a > b for a, b in zip(best, best[1:])), best
    assert best[0] > 0.9 and best[-1] < 0.3
    # The paper's thresholds: a positive within 3 m is above tau_s+ = 0.6 here.
    assert best[1] > 0.6


def test_rotating_cloud_t2_shifts_columns_and_reorders_views(calib, street):
    T1 = ref.lidar_pose()
    s1, f1 = frame_at(calib, street, T1, 1)
    T2 = ref.lidar_pose(2.0, 0.3)
    s2, f2 = frame_at(calib, street, T2, 2)
    P1, P2 = camera_pose(calib, T1), camera_pose(calib, T2)
    base = pair_labels(f1, f2, P1, P2, calib, CFG, False, 0).visible_columns
    W, stride = CFG.range.width, CFG.view.stride
    for k in (3 * stride, 450):
        # The LiDAR at t2 turned by -k·360°/W about its z axis: its scan is the same scan
        # rotated by +k·360°/W in its own frame (yaw = -atan2, so columns move by +k).
        a = -2 * math.pi * k / W
        Rz = np.eye(4)
        Rz[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
        s2r = s2.copy()
        s2r[:, :3] = (s2[:, :3].astype(np.float64) @ Rz[:3, :3].T).astype(np.float32)
        f2r = compute_frame(s2r, blank_image(2), calib, CFG)
        P2r = T2 @ np.linalg.inv(Rz) @ calib.T_L_C2
        rot = pair_labels(f1, f2r, P1, P2r, calib, CFG, False, 0).visible_columns
        # float32 rounding of the rotated points may move a point across a pixel boundary:
        # allow a few in ten thousand, nothing more.
        assert np.abs(rot - np.roll(base, k)).sum() <= 5e-4 * base.sum() + 2
        assert np.isclose(f2r.range, np.roll(f2.range, k, axis=1), rtol=1e-5, atol=0).mean() > 0.999
        S = view_similarity(base, f1.camera_points, CFG.view.width, stride)
        Sr = view_similarity(rot, f1.camera_points, CFG.view.width, stride)
        np.testing.assert_allclose(Sr, np.roll(S, k // stride), atol=2e-3)
        np.testing.assert_allclose(np.sort(Sr), np.sort(S), atol=2e-3)


def test_correspondences_use_camera_2_not_camera_0(calib):
    # One landmark in an otherwise empty scene: its correspondence must sit where the raw KITTI
    # formula P2 · Tr · p puts it, mapped into the network image; P0 = K [I | 0] would put it
    # fx · 0.06 m / z (here about 5 network pixels) to the side.
    T1, T2 = ref.lidar_pose(0, 0, 0.05), ref.lidar_pose(1.2, -0.4, -0.1)
    p_W = np.array([4.3, 0.6, 1.2, 1.0])
    scans = {}
    for name, T in (("1", T1), ("2", T2)):
        p_L = np.linalg.inv(T) @ p_W
        scans[name] = np.array([[*p_L[:3], 0.0]], np.float32)
    f1 = compute_frame(scans["1"], blank_image(), calib, CFG)
    f2 = compute_frame(scans["2"], blank_image(), calib, CFG)
    p = pair_labels(f1, f2, camera_pose(calib, T1), camera_pose(calib, T2), calib, CFG, True, 0)
    assert len(p.corr_image_uv) == 1
    x0, y0, x1, y1 = f1.crop_box
    sx, sy = CFG.image.width / (x1 - x0), CFG.image.height / (y1 - y0)

    def to_net(P):
        q = P @ calib.T_C0_L @ np.linalg.inv(T1) @ p_W
        return np.array([(q[0] / q[2] - x0 + 0.5) * sx - 0.5, (q[1] / q[2] - y0 + 0.5) * sy - 0.5])

    uv2 = to_net(calib.P2)
    uv0 = to_net(np.hstack([calib.P2[:, :3], np.zeros((3, 1))]))
    np.testing.assert_allclose(p.corr_image_uv[0], uv2, atol=1e-3)
    assert np.linalg.norm(uv2 - uv0) > 3.0
    # The range pixel is the landmark's own pixel in D_t2, and camera t1 sees it: visible once.
    assert f2.range[tuple(p.corr_range_rc[0])] > 0
    assert p.visible_columns.sum() == 1 == f1.camera_points


def test_correspondences_use_camera_2_on_real_calibration(kitti_raw_drive):
    from kitti_xmodal.readers import load_raw_calib

    calib = load_raw_calib(kitti_raw_drive)
    T = ref.lidar_pose()
    p_W = np.array([3.5, 0.4, 1.0, 1.0])
    scan = np.array([[*(np.linalg.inv(T) @ p_W)[:3], 0.0]], np.float32)
    f = compute_frame(scan, np.zeros((375, 1242, 3), np.uint8), calib, CFG)
    P = camera_pose(calib, T)
    p = pair_labels(f, f, P, P, calib, CFG, True, 0)
    x0, y0, x1, y1 = f.crop_box
    sx, sy = CFG.image.width / (x1 - x0), CFG.image.height / (y1 - y0)
    q = calib.P2 @ calib.T_C0_L @ np.linalg.inv(T) @ p_W  # KITTI raw: P_rect_02 · R_rect_00 · [R|T]
    uv = [(q[0] / q[2] - x0 + 0.5) * sx - 0.5, (q[1] / q[2] - y0 + 0.5) * sy - 0.5]
    np.testing.assert_allclose(p.corr_image_uv[0], uv, atol=1e-3)


def test_correspondences_hidden_behind_a_nearer_surface_are_removed(calib):
    # Camera t1 looks at a wall 20 m ahead with a 1 m wide pillar 6 m ahead; the LiDAR at t2,
    # 2.5 m to the side, sees the wall behind the pillar. Closed form: a wall point is hidden from
    # camera t1 iff the segment from camera t1's centre to it crosses the pillar.
    pillar = np.array([6.0, -0.5, 0.0, 6.4, 0.5, 4.0])
    wall = np.array([20.0, -15.0, 0.0, 21.0, 15.0, 8.0])
    boxes = np.array([pillar, wall])
    T1, T2 = ref.lidar_pose(), ref.lidar_pose(0.0, 2.5)
    _, f1 = frame_at(calib, boxes, T1, 1)
    _, f2 = frame_at(calib, boxes, T2, 2)
    P1, P2 = camera_pose(calib, T1), camera_pose(calib, T2)
    cfg_all = dataclasses.replace(CFG, pair=dataclasses.replace(CFG.pair, corr_cap=10**6))
    cfg_off = _unchecked(cfg_all, occlusion_window=-1)
    everything = pair_labels(f1, f2, P1, P2, calib, cfg_off, True, 0)
    kept = pair_labels(f1, f2, P1, P2, calib, cfg_all, True, 0)
    rc = everything.corr_range_rc
    p_L2 = f2.range_xyz[rc[:, 0], rc[:, 1]].astype(np.float64)
    p_W = p_L2 @ T2[:3, :3].T + T2[:3, 3]
    c_W = P1[:3, 3]

    def crosses(box, grow):
        lo, hi = box[:3] - grow, box[3:] + grow
        d = p_W - c_W
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - c_W) / d, (hi - c_W) / d
        tn = np.nanmax(np.minimum(t1, t2), axis=1)
        tf = np.nanmin(np.maximum(t1, t2), axis=1)
        return (tn <= tf) & (tf > 0) & (tn < 1)

    on_wall = (np.abs(p_W[:, 0] - 20.0) < 0.01) & (np.abs(p_W[:, 1]) < 15) & (p_W[:, 2] > 0.1)
    key = lambda a: a[:, 0] * 10000 + a[:, 1]  # noqa: E731
    is_kept = np.isin(key(rc), key(kept.corr_range_rc))
    # Deep in the pillar's shadow: all removed. "Deep" is 3 network px (5 cm at 6 m) inside its
    # edges, because the z-buffer comes from the LiDAR, 27 cm behind the camera, which sees a
    # sliver of wall beside the pillar that the camera does not; and below the LiDAR's top beam
    # (+2°), above which LiDAR t1 has no pillar points at all.
    seen = pillar.copy()
    seen[5] = 1.73 + 6.0 * math.tan(math.radians(1.5))
    deep = on_wall & crosses(seen, np.array([-0.06, -0.06, -0.06]))
    # Clear of it by 10 cm (~6 px): kept.
    clear = on_wall & ~crosses(pillar, np.array([0.1, 0.1, 0.1]))
    assert deep.sum() > 50 and clear.sum() > 1000
    assert not is_kept[deep].any()
    assert is_kept[clear].mean() > 0.99
    # The pillar's own points and the ground in front of it are visible from both.
    assert is_kept[~on_wall & (p_W[:, 2] > 0.2)].mean() > 0.95


def test_real_scan_paired_with_itself(kitti_raw_drive):
    from kitti_xmodal.readers import load_raw_calib, read_image_file, read_scan_file

    calib = load_raw_calib(kitti_raw_drive)
    scan = read_scan_file(kitti_raw_drive / "velodyne_points" / "data" / "0000000003.bin")
    image = read_image_file(kitti_raw_drive / "image_02" / "data" / "0000000003.png")
    f = compute_frame(scan, image, calib, CFG)
    P = np.eye(4)
    big = dataclasses.replace(CFG, pair=dataclasses.replace(CFG.pair, corr_cap=10**6))
    p = pair_labels(f, f, P, P, calib, big, True, 0)
    S = S_of(p, f)
    # S near 1 in the view facing the camera (below 1 only where a camera point lost its range
    # pixel to a return more than ε nearer: depth edges inside one 0.4° x 0.58° pixel).
    assert int(np.argmax(S)) == 35 and S[35] > 0.85
    # Paired with itself, the camera sees what the LiDAR saw (up to the 27 cm between them):
    # the depth test keeps nearly every correspondence.
    off = _unchecked(big, occlusion_window=-1)
    everything = pair_labels(f, f, P, P, calib, off, True, 0)
    assert len(p.corr_range_rc) > 0.97 * len(everything.corr_range_rc) > 3000


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed,r", [(0, 20.0), (1, 3.0), (2, 0.0)])
def test_mine_pairs_matches_brute_force(seed, r):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 150, (400, 3)) * [1, 1, 0.05]
    pairs, dist = mine_pairs(pos, r)
    ep, ed = ref.mine_pairs(pos, r)
    np.testing.assert_array_equal(pairs, ep)  # brute force lists them in (t1, t2) order too
    np.testing.assert_allclose(dist, ed, rtol=1e-6)
    assert pairs.dtype == np.int32 and dist.dtype == np.float32
    assert (pairs[:, 0] == pairs[:, 1]).sum() == 400
    if r > 0:
        assert len(pairs) > 400


def test_mine_pairs_edge_cases():
    pairs, dist = mine_pairs(np.zeros((0, 3)), 20.0)
    assert pairs.shape == (0, 2) and dist.shape == (0,)
    # Repeated positions (a car waiting at a light) pair with each other at distance 0.
    pairs, dist = mine_pairs(np.zeros((3, 3)), 1.0)
    assert len(pairs) == 9 and not dist.any()
    with pytest.raises(ValueError):
        mine_pairs(np.zeros((5, 2)), 1.0)


# --------------------------------------------------------------------- a pair block at once
@pytest.mark.parametrize("rule", ["sensor", "clip"])
def test_a_block_of_pairs_at_once_equals_pair_labels_and_the_reference(calib, street, rule):
    from kitti_xmodal.labels import visible_columns_block

    cfg = dataclasses.replace(CFG, pair=dataclasses.replace(CFG.pair, fov_rule=rule))
    lidar = [ref.lidar_pose(0.0), ref.lidar_pose(3.0, 0.4, 0.2), ref.lidar_pose(-6.0, -1.0, math.pi)]
    scans, frames = zip(*(frame_at(calib, street, T, i + 1, cfg) for i, T in enumerate(lidar)))
    poses = np.stack([camera_pose(calib, T) for T in lidar])
    # Rows into the poses of a longer sequence, in any order, repeats and self pairs included.
    seq_poses = np.concatenate([np.tile(np.eye(4), (5, 1, 1)), poses])
    local = np.array([[0, 0], [0, 1], [1, 0], [2, 1], [1, 2], [2, 2], [0, 1]])
    got = visible_columns_block(list(frames), local, local + 5, seq_poses, calib.T_L_C2, cfg)
    assert got.shape == (len(local), cfg.range.width) and got.dtype == np.int32
    for (a, b), vc in zip(local.tolist(), got):
        one = pair_labels(frames[a], frames[b], poses[a], poses[b], calib, cfg)
        np.testing.assert_array_equal(vc, one.visible_columns)
    a, b = local[1]
    exp = ref.pair_labels_from_scans(scans[a], scans[b], IMG_SHAPE, poses[a], poses[b], calib, cfg, False, 0)
    np.testing.assert_array_equal(got[1], exp["visible_columns"])
    assert got[1].sum() > 0 and got[0].sum() > got[1].sum()
    empty = visible_columns_block(list(frames), np.zeros((0, 2), int), np.zeros((0, 2), int), poses, calib.T_L_C2, cfg)
    assert empty.shape == (0, cfg.range.width)


def test_the_seeds_of_a_block_are_numpys_seed_sequence():
    from kitti_xmodal.labels import pair_seeds
    from kitti_xmodal.prep.tasks import pair_seed

    rng = np.random.default_rng(5)
    f1 = rng.integers(0, 2**32, 300, dtype=np.uint64).astype(np.int64)
    f2 = rng.integers(0, 5000, 300)
    f1[:3] = [0, 1, 2**32 - 1]
    for seed, seq in ((0, "00"), (7, "kitti360/0003"), (2**32 - 1, "05"), (2**40 + 3, "00"), (2**70, "x")):
        got = pair_seeds(seed, seq, f1, f2)
        want = [pair_seed(seed, seq, a, b) for a, b in zip(f1.tolist(), f2.tolist())]
        assert got.tolist() == want, (seed, seq)
    # Beyond 32 bits a frame id takes NumPy's own path, with the same result.
    assert pair_seeds(3, "00", [2**33], [4]).tolist() == [pair_seed(3, "00", 2**33, 4)]
    assert pair_seeds(3, "00", [], []).tolist() == []
