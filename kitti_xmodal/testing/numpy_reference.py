"""Plain NumPy implementation of the labels: the test oracle and the benchmark's reference.

Written from the conventions (docs/paper-notes.md §2, §4, §5, §7, §9; docs/CONTRACTS.md) without the
Numba kernels, with exact libm angles and vectorised NumPy throughout. `pair_labels_from_scans`
is the per-pair generator in the style of the published overlap scripts: for every pair it
starts from the raw scans, filters the camera's points, builds the range image of the moved
points (D'_t2) and of scan t2 (D_t2) and compares them; nothing is shared between pairs.

Also here: `raycast_scan`, a small analytic LiDAR simulator (ground plane and boxes), so the
tests can make KITTI-shaped scans of a known scene from any pose.
"""

from __future__ import annotations

import math

import numpy as np


# ---------------------------------------------------------------------------------------------
# spherical projection
def spherical(xyz, H, W, fov_up_deg, fov_down_deg, clip=False):
    """rows, cols (int64), r (float64) by the SemanticKITTI formulas, exact angles.

    Rows outside [0, H) (outside the vertical field of view) are clipped into the image with
    ``clip``, else those points get row = col = -1; points with r = 0 or NaN get -1 either way.
    """
    p = np.asarray(xyz, dtype=np.float64)
    r = np.linalg.norm(p, axis=1)
    fu, fd = math.radians(fov_up_deg), math.radians(fov_down_deg)
    with np.errstate(invalid="ignore", divide="ignore"):
        yaw = -np.arctan2(p[:, 1], p[:, 0])
        pitch = np.arcsin(np.clip(p[:, 2] / r, -1.0, 1.0))
    col = np.floor(0.5 * (yaw / np.pi + 1.0) * W)
    row = np.floor((1.0 - (pitch - fd) / (fu - fd)) * H)
    bad = ~((r > 0) & np.isfinite(r))
    col = np.clip(np.nan_to_num(col, nan=-1), 0, W - 1).astype(np.int64)
    row = np.nan_to_num(row, nan=-1)
    out = ~((row >= 0) & (row < H))
    row = np.clip(row, 0, H - 1).astype(np.int64)
    none = bad if clip else bad | out
    row[none] = -1
    col[none] = -1
    return row, col, r


def range_image(xyz, H, W, fov_up_deg, fov_down_deg, min_range, max_range, clip=False):
    """(range (H,W) float32, range_xyz (H,W,3) float32, index (H,W) int32): nearest wins, ties to the lower index.

    Points outside the vertical field of view are dropped, or kept in the border rows with ``clip``.
    """
    xyz = np.asarray(xyz)
    row, col, r = spherical(xyz, H, W, fov_up_deg, fov_down_deg, clip)
    ok = np.flatnonzero((r >= min_range) & (r <= max_range) & (r > 0) & (row >= 0))
    pix = row[ok] * W + col[ok]
    order = np.lexsort((ok, r[ok], pix))  # by pixel, then range, then index
    pix_s = pix[order]
    first = np.ones(len(pix_s), bool)
    first[1:] = pix_s[1:] != pix_s[:-1]
    win = ok[order][first]
    rng = np.zeros(H * W, np.float32)
    pts = np.zeros((H * W, 3), np.float32)
    idx = np.full(H * W, -1, np.int32)
    rng[pix_s[first]] = r[win]
    pts[pix_s[first]] = xyz[win, :3]
    idx[pix_s[first]] = win
    return rng.reshape(H, W), pts.reshape(H, W, 3), idx.reshape(H, W)


# ---------------------------------------------------------------------------------------------
# camera
def apply(T, xyz):
    xyz = np.asarray(xyz, dtype=np.float64)
    return xyz @ T[:3, :3].T + T[:3, 3]


def pinhole(xyz_cam, K):
    p = np.asarray(xyz_cam, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = (K[0, 0] * p[:, 0] + K[0, 1] * p[:, 1]) / p[:, 2] + K[0, 2]
        v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    return u, v, p[:, 2]


def inside(u, v, h, w):
    return (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)


def z_buffer(u, v, z, h, w):
    """(h, w) float32 smallest z per pixel floor(u + 0.5), floor(v + 0.5); 0 = none."""
    pu = np.floor(u + 0.5).astype(np.int64)
    pv = np.floor(v + 0.5).astype(np.int64)
    d = np.full(h * w, np.inf, np.float32)
    np.minimum.at(d, pv * w + pu, z.astype(np.float32))
    d[np.isinf(d)] = 0.0
    return d.reshape(h, w)


def camera_points(xyz_lidar, T_C_L, K, h, w, min_range, max_range, fov=None):
    """(cam_points (M,3) float32, index (M,), depth (h,w) float32): F_p of paper Eq. 6 in the network image.

    fov = (H, fov_up_deg, fov_down_deg): also drop the points outside that range image's
    vertical field of view (the sensor rule); None keeps them (the clipping rule).
    """
    xyz_lidar = np.asarray(xyz_lidar)[:, :3]
    r = np.linalg.norm(xyz_lidar.astype(np.float64), axis=1)
    pc = apply(T_C_L, xyz_lidar)
    u, v, z = pinhole(pc, K)
    keep = (r >= min_range) & (r <= max_range) & (z > 0) & inside(u, v, h, w)
    if fov is not None:
        keep &= spherical(xyz_lidar, fov[0], 8, fov[1], fov[2])[0] >= 0
    idx = np.flatnonzero(keep)
    pts = pc[idx].astype(np.float32)
    return pts, idx, z_buffer(u[idx], v[idx], pts[:, 2], h, w)


def crop_box(Hr, Wr, h, w):
    """Bottom band, full width, aspect w/h (docs/paper-notes.md §9)."""
    ch = int(round(Wr * h / w))
    return 0, Hr - ch, Wr, Hr


def net_intrinsics(K, box, h, w):
    x0, y0, x1, y1 = box
    sx, sy = w / (x1 - x0), h / (y1 - y0)
    Kn = np.array(K, dtype=np.float64)
    Kn[0] *= sx
    Kn[1] *= sy
    Kn[0, 2] = (K[0, 2] - x0 + 0.5) * sx - 0.5
    Kn[1, 2] = (K[1, 2] - y0 + 0.5) * sy - 0.5
    return Kn


# ---------------------------------------------------------------------------------------------
# pair labels
def inv(T):
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def visible_columns(cam_points, T_L2_C1, range_t2, fov_up_deg, fov_down_deg, epsilon, clip=False):
    """(W,) int64 visible points per column (per-point visibility, docs/paper-notes.md §5).

    A point outside the vertical field of view at t2 is not visible, unless ``clip`` compares
    it with the border row it is clipped into (the paper read literally).
    """
    H, W = range_t2.shape
    row, col, r = spherical(apply(T_L2_C1, cam_points), H, W, fov_up_deg, fov_down_deg, clip)
    has = row >= 0
    d = np.where(has, range_t2[row, col], 0.0).astype(np.float64)
    vis = has & (r > 0) & (d > 0) & (np.abs(d - r) < epsilon)
    return np.bincount(col[vis], minlength=W)


def not_hidden(u, v, z, depth, margin, window):
    """(Q,) bool: the z-buffer pixel nearest to (u, v) within the window is not nearer than z - margin."""
    h, w = depth.shape
    if window < 0:
        return np.ones(len(u), bool)
    pu = np.floor(u + 0.5).astype(np.int64)
    pv = np.floor(v + 0.5).astype(np.int64)
    off = np.arange(-window, window + 1)
    dv, du = (a.reshape(-1) for a in np.meshgrid(off, off, indexing="ij"))  # row-major
    order = np.argsort(dv**2 + du**2, kind="stable")  # ties: nearer the own pixel, then row-major
    dv, du = dv[order], du[order]
    uu = pu[:, None] + du
    vv = pv[:, None] + dv
    ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    d = np.where(ok, depth[np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)], 0.0).astype(np.float64)
    q = np.where(d > 0, (uu - u[:, None]) ** 2 + (vv - v[:, None]) ** 2, np.inf)
    k = np.argmin(q, axis=1)
    nearest = d[np.arange(len(u)), k]
    return ~((nearest > 0) & (nearest < z - margin))


def correspondence_candidates(range_t2, range_xyz_t2, T_C1_L2, K, h, w):
    """Returns of D_t2 inside image t1 (z > 0), row-major: u, v, z (float64), rows, cols."""
    rows, cols = np.nonzero(range_t2 > 0)
    u, v, z = pinhole(apply(T_C1_L2, range_xyz_t2[rows, cols]), K)
    ok = (z > 0) & inside(u, v, h, w)
    return u[ok], v[ok], z[ok], rows[ok], cols[ok]


def correspondences(range_t2, range_xyz_t2, T_C1_L2, K, depth_t1, margin, window, corr_cap=None, seed=0):
    """(uv (Q,2) float32, rc (Q,2) int32) in row-major range-pixel order, hidden points removed,
    then (if corr_cap is given) at most corr_cap of them drawn as `sample`."""
    h, w = depth_t1.shape
    u, v, z, rows, cols = correspondence_candidates(range_t2, range_xyz_t2, T_C1_L2, K, h, w)
    keep = not_hidden(u, v, z, depth_t1, margin, window)
    if corr_cap is not None:
        chosen = np.zeros(len(u), bool)
        chosen[sample(keep, corr_cap, seed)] = True
        keep = chosen
    uv = np.stack([u[keep], v[keep]], 1).astype(np.float32)
    rc = np.stack([rows[keep], cols[keep]], 1).astype(np.int32)
    return uv, rc


MASK64 = (1 << 64) - 1


def splitmix64(state):
    """One SplitMix64 step on Python ints: (next state, output)."""
    state = (state + 0x9E3779B97F4A7C15) & MASK64
    z = state
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return state, z ^ (z >> 31)


def sample(visible, corr_cap, seed):
    """Sorted indices of the first corr_cap visible candidates in a Fisher-Yates order driven by SplitMix64(seed)."""
    q = len(visible)
    perm = list(range(q))
    state = int(seed) & MASK64
    taken = []
    for k in range(q):
        if len(taken) >= corr_cap:
            break
        state, out = splitmix64(state)
        j = k + min(int(math.floor(float(out >> 11) * 2.0**-53 * (q - k))), q - k - 1)
        perm[k], perm[j] = perm[j], perm[k]
        if visible[perm[k]]:
            taken.append(perm[k])
    return np.sort(np.asarray(taken, dtype=np.int64))


def view_similarity(vc, n, L, stride):
    """S[..., j] = sum of vc over columns (stride j + i) mod W, i < L, divided by n (0 where n = 0)."""
    vc = np.asarray(vc, dtype=np.float64)
    W = vc.shape[-1]
    out = np.zeros(vc.shape[:-1] + (W // stride,))
    n = np.broadcast_to(np.asarray(n, dtype=np.float64), vc.shape[:-1])
    for j in range(W // stride):
        cols = (stride * j + np.arange(L)) % W
        s = vc[..., cols].sum(axis=-1)
        out[..., j] = np.where(n > 0, s / np.where(n > 0, n, 1), 0)
    return out.astype(np.float32)


def mine_pairs(positions, max_distance):
    """Brute force over all N^2 ordered pairs."""
    p = np.asarray(positions, dtype=np.float64)
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    t1, t2 = np.nonzero(d <= max_distance)
    return np.stack([t1, t2], 1), d[t1, t2]


def pair_labels_from_scans(scan1, scan2, image_shape, T_W_C2_t1, T_W_C2_t2, calib, cfg, with_correspondences, seed):
    """Every label of one pair from the raw scans, nothing reused from other pairs.

    Returns dict(visible_columns (W,), camera_points, corr_image_uv, corr_range_rc, view_similarity).
    """
    rc, ic, pc = cfg.range, cfg.image, cfg.pair
    box = crop_box(image_shape[0], image_shape[1], ic.height, ic.width)
    K = net_intrinsics(calib.P2[:, :3], box, ic.height, ic.width)
    T_C2_L = calib.T_C2_C0 @ calib.T_C0_L
    T_L_C2 = inv(T_C2_L)
    clip = pc.fov_rule == "clip"
    cam1, _, depth1 = camera_points(
        scan1,
        T_C2_L,
        K,
        ic.height,
        ic.width,
        rc.min_range,
        rc.max_range,
        None if clip else (rc.height, rc.fov_up_deg, rc.fov_down_deg),
    )
    T_L2_C1 = T_L_C2 @ inv(T_W_C2_t2) @ T_W_C2_t1
    D2, D2_xyz, _ = range_image(
        scan2[:, :3], rc.height, rc.width, rc.fov_up_deg, rc.fov_down_deg, rc.min_range, rc.max_range, clip
    )
    # D'_t2, the range image of the moved camera points, as the overlap scripts build it; the
    # label itself counts per point (docs/paper-notes.md §5), so D' only says where any landed.
    moved = apply(T_L2_C1, cam1)
    Dp, _, _ = range_image(moved, rc.height, rc.width, rc.fov_up_deg, rc.fov_down_deg, 0.0, np.inf, clip)
    vc = visible_columns(cam1, T_L2_C1, D2, rc.fov_up_deg, rc.fov_down_deg, pc.epsilon, clip)
    assert vc.sum() == 0 or (Dp > 0).any()
    out = dict(
        visible_columns=vc,
        camera_points=len(cam1),
        view_similarity=view_similarity(vc, len(cam1), cfg.view.width, cfg.view.stride),
    )
    if with_correspondences:
        out["corr_image_uv"], out["corr_range_rc"] = correspondences(
            D2, D2_xyz, inv(T_L2_C1), K, depth1, pc.occlusion_margin, pc.occlusion_window, pc.corr_cap, seed
        )
    return out


# ---------------------------------------------------------------------------------------------
# a tiny analytic LiDAR simulator
def kitti_like_calib():
    """Calibration with KITTI-like numbers: camera 2 6 cm from camera 0 along x, LiDAR 27 cm behind."""
    from kitti_xmodal.readers import Calibration

    K = np.array([[720.0, 0.0, 620.0], [0.0, 720.0, 188.0], [0.0, 0.0, 1.0]])
    P2 = np.hstack([K, K @ np.array([[0.06], [0.0], [0.0]])])
    Tr = np.eye(4)
    Tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    Tr[:3, 3] = [0.0, -0.08, -0.27]
    return Calibration(P2=P2, T_C0_L=Tr)


def lidar_pose(x=0.0, y=0.0, yaw=0.0, height=1.73):
    """T_W_L of a LiDAR at (x, y, height) turned by yaw about the world z axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, height]
    return T


#: HDL-64E-like beam elevations, degrees: +2 ... -24.8 (64 beams).
HDL64_ELEVATIONS = np.linspace(2.0, -24.8, 64)


def street_scene(seed=0, length=120.0):
    """Axis-aligned boxes (x0, y0, z0, x1, y1, z1) along a street on the world x axis, ground at z = 0.

    Buildings at |y| 8-20 m with gaps, poles and parked cars nearer the road, all seeded.
    """
    rng = np.random.default_rng(seed)
    boxes = []
    for side in (-1, 1):
        x = -length / 2
        while x < length / 2:
            L = rng.uniform(6, 15)
            y0 = rng.uniform(7, 10)
            boxes.append((x, side * y0, 0.0, x + L, side * (y0 + 10), rng.uniform(5, 15)))
            x += L + rng.uniform(1, 5)
        for px in rng.uniform(-length / 2, length / 2, 12):
            boxes.append((px, side * 4.5, 0.0, px + 0.3, side * 4.8, 4.0))
        for cx in rng.uniform(-length / 2, length / 2, 6):
            boxes.append((cx, side * 3.0, 0.0, cx + 4.2, side * 4.6, 1.5))
    b = np.array(boxes, dtype=np.float64)
    lo = np.minimum(b[:, :3], b[:, 3:])
    hi = np.maximum(b[:, :3], b[:, 3:])
    return np.concatenate([lo, hi], axis=1)


def raycast_scan(T_W_L, boxes, azimuths=1800, elevations=HDL64_ELEVATIONS, max_range=80.0, seed=0, noise=0.0):
    """Scan (N, 4) float32 (x, y, z, 0) in the LiDAR frame of pose T_W_L: first hit of each beam.

    Beams that hit nothing within max_range give no point; the ground is the plane z = 0 (world).
    """
    rng = np.random.default_rng(seed)
    az = np.arange(azimuths) * (2 * np.pi / azimuths) + rng.uniform(0, 2 * np.pi / azimuths)
    el = np.radians(np.asarray(elevations))
    A, E = np.meshgrid(az, el)
    d_l = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    R, o = T_W_L[:3, :3], T_W_L[:3, 3]
    d = d_l @ R.T
    t_best = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -o[2] / d[:, 2]
        t_best = np.where((tg > 0), tg, np.inf)
        for lo_hi in boxes:
            lo, hi = lo_hi[:3], lo_hi[3:]
            t1 = (lo - o) / d
            t2 = (hi - o) / d
            tn = np.nanmax(np.minimum(t1, t2), axis=1)
            tf = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tn <= tf) & (tf > 0)
            t = np.where(tn > 0, tn, tf)
            t_best = np.where(hit & (t < t_best), t, t_best)
    ok = t_best < max_range
    t = t_best[ok]
    if noise > 0:
        t = t + rng.normal(0, noise, len(t))
    pts = d_l[ok] * t[:, None]
    return np.concatenate([pts, np.zeros((len(pts), 1))], 1).astype(np.float32)
