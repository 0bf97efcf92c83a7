"""Pinhole camera: the network crop, its resize, adjusted intrinsics, projection and the FOV filter.

Pixel convention (docs/CONTRACTS.md): OpenCV's. (u, v) = (column, row), pixel centres at
integer coordinates, the top-left pixel's centre at (0, 0), so pixel (i, j) covers
u in [i - 0.5, i + 0.5) and the integer pixel of u is floor(u + 0.5).

The crop (docs/paper-notes.md §9) is a band of the raw image with the aspect of the network input
(w/h, 5:1 by default) at full width, anchored at the bottom (or centre); `field_crop_box` cuts it
to a given horizontal field of view instead, optionally in the band whose top edge looks a given
angle above the level (KITTI-360: KITTI camera 2's field and band, `camera_pitch_deg`). Resizing the crop by
s_x = w / crop_w, s_y = h / crop_h with cv2.INTER_AREA maps a raw pixel centre u to
(u - x0 + 0.5) s_x - 0.5, hence fx' = fx s_x, cx' = (cx - x0 + 0.5) s_x - 0.5 (same for y).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit

from .spherical import spherical_row


def crop_box(
    raw_height: int, raw_width: int, net_height: int, net_width: int, anchor: str = "bottom"
) -> tuple[int, int, int, int]:
    """Crop (x0, y0, x1, y1) in raw pixels, x1/y1 exclusive, with the network aspect.

    Full width when the image is wide enough (KITTI: 1241x376 -> (0, 128, 1241, 376));
    otherwise full height, centred horizontally.
    """
    if min(raw_height, raw_width, net_height, net_width) <= 0:
        raise ValueError(
            f"image sizes must be positive, got raw {raw_width}x{raw_height}, net {net_width}x{net_height}"
        )
    if anchor not in ("bottom", "center"):
        raise ValueError(f"image anchor must be 'bottom' or 'center', got {anchor!r}")
    crop_h = int(round(raw_width * net_height / net_width))
    if crop_h <= raw_height:
        x0, x1 = 0, raw_width
        y0 = raw_height - crop_h if anchor == "bottom" else (raw_height - crop_h) // 2
        return x0, y0, x1, y0 + crop_h
    crop_w = int(round(raw_height * net_width / net_height))
    x0 = (raw_width - crop_w) // 2
    return x0, 0, x0 + crop_w, raw_height


def horizontal_field_deg(K: np.ndarray, x0: float, x1: float) -> float:
    """Horizontal field of view, degrees, of raw columns x0 <= u < x1 on the principal row.

    From the left edge of column x0 (u = x0 − ½) to the right edge of column x1 − 1
    (u = x1 − ½): atan((cx − x0 + ½)/fx) + atan((x1 − ½ − cx)/fx) (skew is 0 on that row).
    """
    fx, cx = float(K[0, 0]), float(K[0, 2])
    return math.degrees(math.atan((cx - x0 + 0.5) / fx) + math.atan((x1 - 0.5 - cx) / fx))


def field_crop_box(
    K: np.ndarray,
    raw_height: int,
    raw_width: int,
    net_height: int,
    net_width: int,
    field_deg: float,
    anchor: str = "bottom",
    *,
    top_elevation_deg: float | None = None,
    pitch_deg: float = 0.0,
) -> tuple[int, int, int, int]:
    """Crop (x0, y0, x1, y1) in raw pixels whose horizontal field of view is ``field_deg``.

    Closed form, from the intrinsics K: the crop's edges lie at θ/2 either side of the optical
    axis, u = cx ∓ fx·tan(θ/2), where both fit in the image; where one would leave it, that edge
    is the image's and the other lies at the rest of θ from the axis (a camera whose principal
    point is off-centre: KITTI's own camera 2 spans exactly its full width). Each edge is rounded
    to the nearest pixel boundary, so the field is within half a pixel per edge of θ (within
    0.06° for KITTI-360's camera 0). The crop's height is round(width·h/w) (the network aspect,
    as `crop_box`), the band anchored at the bottom (or centre), or, with ``top_elevation_deg``
    (ε), placed so that its top edge looks ε above the level for a camera whose axis points
    ``pitch_deg`` (p) below it: the edge at v = cy − fy·tan(ε + p) on the principal column, rounded
    to the nearest pixel boundary, y0 = ⌊v + 1⌋. A ValueError says why there is no such crop: a
    camera narrower than θ, or an image too low for the band, or a band that would leave it.
    """
    if not 0.0 < field_deg < 180.0:
        raise ValueError(f"a crop's horizontal field must lie in (0°, 180°), got {field_deg:g}°")
    if anchor not in ("bottom", "center"):
        raise ValueError(f"image anchor must be 'bottom' or 'center', got {anchor!r}")
    fx, cx = float(K[0, 0]), float(K[0, 2])
    theta = math.radians(field_deg)
    lo, hi = -0.5, raw_width - 0.5  # the image's edges
    left, right = cx - fx * math.tan(theta / 2), cx + fx * math.tan(theta / 2)
    if left < lo:
        left, right = lo, cx + fx * math.tan(theta - math.atan((cx - lo) / fx))
    elif right > hi:
        left, right = cx - fx * math.tan(theta - math.atan((hi - cx) / fx)), hi
    x0, x1 = int(math.floor(left + 1.0)), int(math.floor(right + 1.0))  # nearest boundary u = x − ½
    if x0 < 0 or x1 > raw_width:
        full = horizontal_field_deg(K, 0, raw_width)
        raise ValueError(
            f"the camera spans {full:.2f}° across its {raw_width} px, less than the {field_deg:.2f}° asked"
        )
    crop_h = int(round((x1 - x0) * net_height / net_width))
    if crop_h > raw_height:
        raise ValueError(
            f"a {x1 - x0} px wide crop at the network aspect {net_width}:{net_height} needs {crop_h} rows, "
            f"the image has {raw_height}"
        )
    if top_elevation_deg is None:
        y0 = raw_height - crop_h if anchor == "bottom" else (raw_height - crop_h) // 2
        return x0, y0, x1, y0 + crop_h
    fy, cy = float(K[1, 1]), float(K[1, 2])
    angle = top_elevation_deg + pitch_deg
    if not -90.0 < angle < 90.0:
        raise ValueError(
            f"a band's top edge {top_elevation_deg:g}° above the level of a camera pitched {pitch_deg:g}° down lies outside its view"
        )
    y0 = int(math.floor(cy - fy * math.tan(math.radians(angle)) + 1.0))
    if y0 < 0 or y0 + crop_h > raw_height:
        raise ValueError(
            f"the {crop_h}-row band whose top edge looks {top_elevation_deg:.2f}° above the level (a camera "
            f"pitched {pitch_deg:.2f}° down) would span rows {y0} to {y0 + crop_h - 1}, outside the image's "
            f"0 to {raw_height - 1}"
        )
    return x0, y0, x1, y0 + crop_h


def camera_pitch_deg(T_L_C: np.ndarray) -> float:
    """How far the optical axis of a camera at pose ``T_L_C`` (camera to LiDAR, 4x4) points below
    the LiDAR's horizontal plane, degrees (negative: above it)."""
    axis = np.asarray(T_L_C, dtype=np.float64)[:3, 2]
    return -math.degrees(math.asin(float(np.clip(axis[2] / np.linalg.norm(axis), -1.0, 1.0))))


def crop_and_resize(image: np.ndarray, box: tuple[int, int, int, int], net_height: int, net_width: int) -> np.ndarray:
    """(Hr, Wr, 3) uint8 raw image -> (h, w, 3) uint8 network image (crop, then INTER_AREA)."""
    x0, y0, x1, y1 = box
    crop = image[y0:y1, x0:x1]
    return cv2.resize(np.ascontiguousarray(crop), (net_width, net_height), interpolation=cv2.INTER_AREA)


def adjust_intrinsics(K: np.ndarray, box: tuple[int, int, int, int], net_height: int, net_width: int) -> np.ndarray:
    """(3, 3) float64 intrinsics of the network image, from raw intrinsics K and the crop box."""
    x0, y0, x1, y1 = box
    sx = net_width / (x1 - x0)
    sy = net_height / (y1 - y0)
    K = np.asarray(K, dtype=np.float64)
    out = K.copy()
    out[0, 0] = K[0, 0] * sx
    out[0, 1] = K[0, 1] * sx
    out[0, 2] = (K[0, 2] - x0 + 0.5) * sx - 0.5
    out[1, 1] = K[1, 1] * sy
    out[1, 2] = (K[1, 2] - y0 + 0.5) * sy - 0.5
    return out


@njit(cache=True)
def project_pinhole(xyz_cam: np.ndarray, K: np.ndarray):
    """Project camera-frame points.

    xyz_cam: (N, 3) float32/float64, camera frame (x right, y down, z forward), metres.
    K: (3, 3) float64 (skew allowed).
    Returns uv (N, 2) float64 pixels and z (N,) float64 metres; uv is NaN where z <= 0.
    """
    n = xyz_cam.shape[0]
    uv = np.empty((n, 2), np.float64)
    zz = np.empty(n, np.float64)
    for i in range(n):
        x = float(xyz_cam[i, 0])
        y = float(xyz_cam[i, 1])
        z = float(xyz_cam[i, 2])
        zz[i] = z
        if z > 0.0:
            uv[i, 0] = (K[0, 0] * x + K[0, 1] * y) / z + K[0, 2]
            uv[i, 1] = K[1, 1] * y / z + K[1, 2]
        else:
            uv[i, 0] = np.nan
            uv[i, 1] = np.nan
    return uv, zz


@njit(cache=True, inline="always")
def in_image(u: float, v: float, height: int, width: int) -> bool:
    """u in [-0.5, w - 0.5) and v in [-0.5, h - 0.5): the pixel floor(u + 0.5) exists."""
    return u >= -0.5 and u < width - 0.5 and v >= -0.5 and v < height - 0.5


@njit(cache=True)
def fov_mask(uv: np.ndarray, z: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N,) bool: in front of the camera (z > 0) and inside the (network) image bounds."""
    n = uv.shape[0]
    out = np.zeros(n, np.bool_)
    for i in range(n):
        out[i] = z[i] > 0.0 and in_image(uv[i, 0], uv[i, 1], height, width)
    return out


#: Points per block of `camera_fov_points`: the block's temporaries stay in L1 cache.
BLOCK = 512


@njit(cache=True, error_model="numpy")
def _camera_block(flat, s0, n, T, K, height, width, min_range, max_range, X, Y, Z, U, V, ok):
    """Camera coordinates X, Y, Z, pixel u, v and "in range, in front and in the image" of points
    s0 .. s0+n-1 of ``flat`` (the (N, 3) points as one C-contiguous 1-D array).

    One branch-free loop over a slice indexed from 0, so LLVM vectorises it; the arithmetic is
    the per-point loop's, expression for expression, so the same points pass with the same values
    (a NaN fails every comparison, as it failed the per-point tests)."""
    t00, t01, t02, t03 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    t10, t11, t12, t13 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    t20, t21, t22, t23 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    k00, k01, k02, k11, k12 = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    u_hi = width - 0.5
    v_hi = height - 0.5
    f = flat[3 * s0 : 3 * (s0 + n)]
    for k in range(n):
        x = float(f[3 * k])
        y = float(f[3 * k + 1])
        z = float(f[3 * k + 2])
        r = math.sqrt(x * x + y * y + z * z)
        cx = t00 * x + t01 * y + t02 * z + t03
        cy = t10 * x + t11 * y + t12 * z + t13
        cz = t20 * x + t21 * y + t22 * z + t23
        u = (k00 * cx + k01 * cy) / cz + k02
        v = k11 * cy / cz + k12
        X[k] = cx
        Y[k] = cy
        Z[k] = cz
        U[k] = u
        V[k] = v
        ok[k] = (r >= min_range) & (r <= max_range) & (cz > 0.0) & (u >= -0.5) & (u < u_hi) & (v >= -0.5) & (v < v_hi)


@njit(cache=True)
def camera_fov_points(
    xyz_lidar: np.ndarray,
    T_C_L: np.ndarray,
    K: np.ndarray,
    height: int,
    width: int,
    min_range: float,
    max_range: float,
    range_height: int = 0,
    fov_up_deg: float = 3.0,
    fov_down_deg: float = -25.0,
):
    """The camera FOV filter F_p (paper Eq. 6) and the camera's z-buffer, in one pass.

    xyz_lidar: (N, 3) LiDAR-frame points, metres; T_C_L: (4, 4) LiDAR -> camera;
    K: (3, 3) intrinsics of the image of size (height, width) the filter is for (the network image).
    Points whose LiDAR range lies outside [min_range, max_range] are dropped, as they are from
    the range image (the vehicle body and ghosts would otherwise count as unseen points).
    With range_height > 0, points outside the vertical field of view of that range image
    (rows outside [0, range_height) for fov_up_deg/fov_down_deg, the row `range_projection`
    gives) are dropped too, for the same reason: the range image drops them under the store's
    field-of-view rule. range_height = 0 keeps them (the clipping rule, where the range image
    keeps them in its border rows).
    Returns
      cam_points (M, 3) float32, camera frame, in scan order;
      index (M,) int32, their rows in ``xyz_lidar``;
      depth (height, width) float32 z-buffer: smallest camera z per pixel, 0 = none.
    """
    n = xyz_lidar.shape[0]
    keep = np.empty(n, np.int32)
    pts = np.empty((n, 3), np.float32)
    depth = np.zeros((height, width), np.float32)
    fu = math.radians(fov_up_deg)
    fd = math.radians(fov_down_deg)
    flat = np.ascontiguousarray(xyz_lidar[:, :3]).reshape(-1)
    X = np.empty(BLOCK)
    Y = np.empty(BLOCK)
    Z = np.empty(BLOCK)
    U = np.empty(BLOCK)
    V = np.empty(BLOCK)
    ok = np.empty(BLOCK, np.bool_)
    m = 0
    for s0 in range(0, n, BLOCK):
        nb = min(BLOCK, n - s0)
        _camera_block(flat, s0, nb, T_C_L, K, height, width, min_range, max_range, X, Y, Z, U, V, ok)
        for k in range(nb):
            if not ok[k]:
                continue
            i = s0 + k
            if range_height > 0:
                x = float(flat[3 * i])
                y = float(flat[3 * i + 1])
                z = float(flat[3 * i + 2])
                r = math.sqrt(x * x + y * y + z * z)
                row = spherical_row(x, y, z, r, range_height, fu, fd)
                if row < 0 or row >= range_height:
                    continue
            keep[m] = i
            pts[m, 0] = X[k]
            pts[m, 1] = Y[k]
            pts[m, 2] = Z[k]
            m += 1
            pu = int(math.floor(U[k] + 0.5))
            pv = int(math.floor(V[k] + 0.5))
            zf = np.float32(Z[k])
            d = depth[pv, pu]
            if d == 0.0 or zf < d:
                depth[pv, pu] = zf
    return pts[:m].copy(), keep[:m].copy(), depth
