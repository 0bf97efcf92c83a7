"""A second implementation of PRBonn/OverlapNet's ground truth and images, in the style of its own
scripts (src/utils: the spherical projection, the overlap / yaw loop over reference frames, the
normal image's per-pixel loop), written from their description to check `kitti_xmodal.export.overlapnet`.

It differs from the module on purpose where the result must not: the nearest point wins a pixel
by writing all points far-to-near (the last write stays) instead of grouping by pixel; points are
moved as homogeneous 4-vectors by matrix products; the Euler angles come from a scalar branch;
normals are a loop over pixels.
"""

from __future__ import annotations

import math

import numpy as np


def project(points, H=64, W=900, up_deg=3.0, down_deg=-25.0, max_range=50.0):
    """(range, vertex (H, W, 4), intensity) float32, -1 = none; ``points`` (N, 4), any float dtype."""
    up, down = up_deg / 180.0 * np.pi, down_deg / 180.0 * np.pi
    fov = abs(down) + abs(up)
    r = np.linalg.norm(points[:, :3], 2, axis=1)
    sel = (r > 0) & (r < max_range)
    pts, r = points[sel], r[sel]
    yaw = -np.arctan2(pts[:, 1], pts[:, 0])
    pitch = np.arcsin(pts[:, 2] / r)
    u = 0.5 * (yaw / np.pi + 1.0)
    u *= W
    v = 1.0 - (pitch + abs(down)) / fov
    v *= H
    u = np.maximum(0, np.minimum(W - 1, np.floor(u))).astype(np.int32)
    v = np.maximum(0, np.minimum(H - 1, np.floor(v))).astype(np.int32)
    far_to_near = np.argsort(r, kind="stable")[::-1]
    pts, r, u, v = pts[far_to_near], r[far_to_near], u[far_to_near], v[far_to_near]
    rng = np.full((H, W), -1, np.float32)
    vert = np.full((H, W, 4), -1, np.float32)
    inten = np.full((H, W), -1, np.float32)
    rng[v, u] = r
    vert[v, u] = np.stack([pts[:, 0], pts[:, 1], pts[:, 2], np.ones(len(r))], axis=1)
    inten[v, u] = pts[:, 3]
    return rng, vert, inten


def homogeneous(points):
    """float64 (N, 4) [x, y, z, 1] of a raw (N, 4) float32 scan."""
    out = np.ones((len(points), 4))
    out[:, :3] = points[:, :3]
    return out


def euler_yaw(R):
    near = lambda a, b: abs(a - b) <= 1e-8 + 1e-5 * abs(b)  # noqa: E731
    if near(R[2, 0], -1.0) or near(R[2, 0], 1.0):
        return 0.0
    theta = -math.asin(R[2, 0])
    c = math.cos(theta)
    return math.atan2(R[1, 0] / c, R[0, 0] / c)


def overlap_yaw(scans, poses, current, bins=360, **proj):
    """Rows [current, reference, overlap, yaw bin] of one current frame against every frame
    (indices into ``scans``, raw float32 (N, 4); ``poses``: T_W_L)."""
    cur_rng = project(homogeneous(scans[current]), **proj)[0]
    valid = np.count_nonzero(cur_rng > 0)
    rows = []
    for ref in range(len(scans)):
        world = poses[ref].dot(homogeneous(scans[ref]).T).T
        moved = np.linalg.inv(poses[current]).dot(world.T).T
        ref_rng = project(moved, **proj)[0]
        has = ref_rng > 0
        overlap = np.count_nonzero(abs(ref_rng[has] - cur_rng[has]) < 1) / valid
        rel = np.linalg.inv(poses[current]).dot(poses[ref])
        yaw = euler_yaw(rel[:3, :3])
        rows.append([current, ref, overlap, int(-(yaw / np.pi) * bins // 2 + bins // 2)])
    return np.array(rows, np.float64)


def normals(rng, vert):
    H, W = rng.shape
    out = np.full((H, W, 3), -1, np.float32)
    for x in range(W):
        for y in range(H - 1):
            if rng[y, x] <= 0:
                continue
            xr = x + 1 if x + 1 < W else 0
            if rng[y, xr] <= 0 or rng[y + 1, x] <= 0:
                continue
            p, u, v = vert[y, x, :3], vert[y, xr, :3], vert[y + 1, x, :3]
            a = (u - p) / np.linalg.norm(u - p)
            b = (v - p) / np.linalg.norm(v - p)
            n = np.cross(b, a)
            if np.linalg.norm(n) > 0:
                out[y, x] = n / np.linalg.norm(n)
    return out


def lidar_poses(poses_cam0, Tr):
    """T_W_L from the poses file's camera-0 poses (all of them, from its first line) and Tr."""
    inv0 = np.linalg.inv(poses_cam0[0])
    inv_tr = np.linalg.inv(Tr)
    return np.array([inv_tr.dot(inv0).dot(P).dot(Tr) for P in poses_cam0])
