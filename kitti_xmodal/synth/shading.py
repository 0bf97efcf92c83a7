"""Compiled kernels of the synthetic sensors: rays, hit compaction, materials, camera light.

The NumPy formulation of these steps (whole-array passes, one per texture rule) cost four times
the ray casting itself and two thirds of a synthetic frame; one loop per hit does the same
arithmetic with one pass over memory. The arithmetic keeps NumPy's precisions step by step
(float32 where NumPy computed a float32 array with a Python scalar, float64 where it promoted),
because a material rule that flips at a cell boundary would otherwise flip on different hits:
``kitti_xmodal/testing/synth_shading_reference.py`` holds the whole-array formulation, and test_synth_shading.py compares.

Object kinds and the street cross-section come from `kitti_xmodal.synth.scene`, a ground point's
place beside the driven path from `kitti_xmodal.synth.ground`; lighting parameters arrive as
plain arrays so that the kernels need no Python objects.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .ground import _path_coords
from .scene import (
    CAR_BODY,
    CAR_GLASS,
    FACADE,
    FENCE,
    FOLIAGE,
    GROUND,
    POLE,
    ROAD_HALF_WIDTH,
    SIDEWALK_OUTER,
    SIGN,
    TRUNK,
    WALL,
)

_M32 = 0xFFFFFFFF
_F = np.float32
# Texture amplitude per kind (fine grain of the albedo); WALL and SIGN are flat.
_GRAIN = np.zeros(16)
for _kind, _amp in ((FOLIAGE, 0.45), (TRUNK, 0.3), (FENCE, 0.2), (POLE, 0.1), (CAR_BODY, 0.08)):
    _GRAIN[_kind] = _amp
_HAS_GRAIN = np.zeros(16, dtype=np.bool_)
for _kind in (FOLIAGE, TRUNK, FENCE, POLE, CAR_BODY, WALL, SIGN):
    _HAS_GRAIN[_kind] = True
_EDGE_LINE = ROAD_HALF_WIDTH - 0.3
_KERB_OUTER = ROAD_HALF_WIDTH + 0.25


# --- hashing ---------------------------------------------------------------------------------
# A 32-bit mixing hash of integer grid cells, kept in int64 with explicit masks: Numba widens
# small unsigned integers, and mixing signed with unsigned would turn the arithmetic into floats.


@njit(cache=True, inline="always")
def _mix(h, v, prime):
    h ^= ((v & _M32) * prime) & _M32
    h = ((h << 13) & _M32) | (h >> 19)
    return (h * 5 + 0xE6546B64) & _M32


@njit(cache=True, inline="always")
def _finish(h):
    h ^= h >> 16
    h = (h * 0x7FEB352D) & _M32
    h ^= h >> 15
    return (h >> 8) / 16777216.0


@njit(cache=True, inline="always")
def _hash2(a, b, salt):
    h = (0x9E3779B9 ^ salt) & _M32
    h = _mix(h, a, 0x85EBCA6B)
    return _finish(_mix(h, b, 0xC2B2AE35))


@njit(cache=True, inline="always")
def _hash3(a, b, c, salt):
    h = (0x9E3779B9 ^ salt) & _M32
    h = _mix(h, a, 0x85EBCA6B)
    h = _mix(h, b, 0xC2B2AE35)
    return _finish(_mix(h, c, 0x27D4EB2F))


@njit(cache=True, inline="always")
def _value_noise(x, y, scale, salt):
    """Smooth value noise in [0, 1) with cells of ``scale`` metres at float32 (x, y)."""
    s = np.float32(scale)
    gx, gy = x / s, y / s
    ix, iy = np.floor(gx), np.floor(gy)
    fx, fy = gx - ix, gy - iy
    fx = fx * fx * (np.float32(3.0) - np.float32(2.0) * fx)
    fy = fy * fy * (np.float32(3.0) - np.float32(2.0) * fy)
    i, j = np.int64(ix), np.int64(iy)
    v00, v10 = _hash2(i, j, salt), _hash2(i + 1, j, salt)
    v01, v11 = _hash2(i, j + 1, salt), _hash2(i + 1, j + 1, salt)
    gx1, gy1 = np.float32(1.0) - fx, np.float32(1.0) - fy
    return (v00 * gx1 + v10 * fx) * gy1 + (v01 * gx1 + v11 * fx) * fy


# --- rays and hits ---------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def ray_array(origin, R, d):
    """(K, 6) float32 rays [origin, R d_k] for sensor-frame directions d (K, 3), rotated in float64."""
    K = d.shape[0]
    rays = np.empty((K, 6), np.float32)
    for k in range(K):
        for i in range(3):
            rays[k, i] = origin[i]
            rays[k, 3 + i] = R[i, 0] * d[k, 0] + R[i, 1] * d[k, 1] + R[i, 2] * d[k, 2]
    return rays


@njit(cache=True, nogil=True)
def compact_hits(t_hit, prim, normals, rays, tri_object):
    """Rays that hit: (index, t, object, normal facing the ray, hit point), in ray order."""
    K = t_hit.shape[0]
    m = 0
    for k in range(K):
        if np.isfinite(t_hit[k]):
            m += 1
    index = np.empty(m, np.int64)
    t = np.empty(m, np.float32)
    obj = np.empty(m, np.int32)
    nrm = np.empty((m, 3), np.float32)
    point = np.empty((m, 3), np.float32)
    j = 0
    for k in range(K):
        tk = t_hit[k]
        if not np.isfinite(tk):
            continue
        index[j], t[j], obj[j] = k, tk, tri_object[prim[k]]
        n0, n1, n2 = normals[k, 0], normals[k, 1], normals[k, 2]
        if n0 * rays[k, 3] + n1 * rays[k, 4] + n2 * rays[k, 5] > 0:
            n0, n1, n2 = -n0, -n1, -n2
        nrm[j, 0], nrm[j, 1], nrm[j, 2] = n0, n1, n2
        for c in range(3):
            point[j, c] = rays[k, c] + rays[k, 3 + c] * tk
        j += 1
    return index, t, obj, nrm, point


# --- materials -----------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _ground(x, y, lat, along, fine, grass, out):
    """Asphalt with patches and lane markings, tiled sidewalk and kerb, grass; returns reflectance."""
    alat = abs(lat)
    grain = 0.85 + 0.3 * fine
    if alat < ROAD_HALF_WIDTH:
        patch = _value_noise(x, y, 6.0, 11)
        g = (0.16 + 0.06 * patch) * grain
        out[0], out[1], out[2] = g, g, g
        r = 0.12 + 0.08 * patch
        centre = abs(lat - 1.75) < 0.07 and (along % 12.0) < 4.0
        if centre or abs(alat - _EDGE_LINE) < 0.08:
            out[0], out[1], out[2] = 0.85, 0.85, 0.85
            r = 0.75
    elif alat < SIDEWALK_OUTER:
        tiles = (np.floor(along * 2) + np.floor(lat * 2)) % 2
        g = (0.48 + 0.06 * tiles) * grain
        out[0], out[1], out[2] = g * 1.0, g * 0.98, g * 0.94
        if alat < _KERB_OUTER:
            out[0], out[1], out[2] = 0.62, 0.62, 0.62
        r = 0.32
    else:
        n1 = _value_noise(x, y, 3.0, 21)
        n2 = _value_noise(x, y, 0.5, 22)
        s = 0.6 + 0.5 * n1 + 0.3 * n2
        out[0], out[1], out[2] = grass[0] * s, grass[1] * s, grass[2] * s
        r = 0.22 + 0.15 * n2
    return r


@njit(cache=True, nogil=True)
def materials(
    obj,
    P,
    N,
    kinds,
    colors,
    params,
    frames,
    has_ground,
    g_origin,
    g_res,
    g_nearest,
    g_pos,
    g_tan,
    g_arc,
    grass,
    albedo,
    refl,
    glass,
):
    """Albedo (linear RGB), LiDAR reflectance and glass of each hit, into ``albedo``, ``refl``, ``glass``.

    Textures are functions of the hit position and the object record, so the camera and the
    LiDAR see the same markings, windows and paint.
    """
    c = np.empty(3)
    for k in range(obj.shape[0]):
        o = obj[k]
        albedo[k, 0] = albedo[k, 1] = albedo[k, 2] = 0.0
        refl[k], glass[k] = 0.0, False
        if o < 0:
            continue
        kind = kinds[o]
        px, py, pz = P[k, 0], P[k, 1], P[k, 2]
        fine = _hash3(
            np.int64(np.floor(px / _F(0.07))), np.int64(np.floor(py / _F(0.07))), np.int64(np.floor(pz / _F(0.07))), 7
        )
        r = np.float64(params[o, 5])
        if kind == GROUND:
            if has_ground:
                lat, along = _path_coords(
                    np.float64(px), np.float64(py), g_origin, g_res, g_nearest, g_pos, g_tan, g_arc
                )
            else:
                lat, along = 0.0, np.float64(px)
            r = _ground(px, py, lat, along, fine, grass, c)
            for ch in range(3):
                albedo[k, ch] = c[ch]
        elif kind == FACADE:
            pr = params[o]
            cx, cy0, yaw, base = frames[o, 0], frames[o, 1], frames[o, 2], frames[o, 3]
            dx, dy = px - cx, py - cy0
            cy, sy = np.cos(yaw), np.sin(yaw)
            lx, ly = cy * dx + sy * dy, -sy * dx + cy * dy
            nlx = cy * N[k, 0] + sy * N[k, 1]
            u = (ly if abs(nlx) > 0.7 else lx) + pr[6]
            v = pz - base
            vertical = abs(N[k, 2]) < 0.5
            storey = np.floor(v / pr[0])
            fu = (u / pr[1]) % 1.0
            fv = (v / pr[0]) % 1.0
            win = vertical and abs(fu - 0.5) < pr[2] / _F(2.0) and abs(fv - 0.55) < pr[3] / _F(2.0) and storey >= 1
            shop = vertical and pr[4] > 0.5 and storey == 0 and v > 0.5 and v < pr[0] * _F(0.85) and fu > 0.08
            f = 0.9 + 0.2 * fine
            for ch in range(3):
                c[ch] = colors[o, ch] * f
            if win or shop:
                lit = _hash3(np.int64(np.floor(u / pr[1])), np.int64(storey), np.int64(o), 3)
                s = 0.6 + 0.8 * lit
                c[0] = np.float64(_F(0.10) + _F(0.25) * pr[7]) * s
                c[1] = (0.13 + 0.15 * lit) * s
                c[2] = np.float64(_F(0.18) + _F(0.1) * pr[7]) * s
                glass[k] = True
                r = np.float64(_F(0.06))
            elif not vertical and pr[0] < 50:
                g = 0.32 + 0.1 * fine
                c[0], c[1], c[2] = g, g, g
            for ch in range(3):
                albedo[k, ch] = c[ch]
        else:
            for ch in range(3):
                albedo[k, ch] = colors[o, ch]
            if _HAS_GRAIN[kind]:
                amp = _GRAIN[kind]
                f = (1 - amp / 2) + amp * fine
                for ch in range(3):
                    albedo[k, ch] = np.float64(albedo[k, ch]) * f
            if kind == FENCE:
                yaw = frames[o, 2]
                if ((np.cos(yaw) * px + np.sin(yaw) * py) / 0.15) % 1.0 < 0.3:
                    for ch in range(3):
                        albedo[k, ch] *= _F(0.5)
            elif kind == CAR_BODY and (pz - frames[o, 3]) < 0.55:
                albedo[k, 0] = albedo[k, 1] = albedo[k, 2] = _F(0.04)
            elif kind == CAR_GLASS:
                glass[k] = True
        for ch in range(3):
            albedo[k, ch] = min(max(albedo[k, ch], _F(0.0)), _F(1.0))
        refl[k] = min(max(_F(r), _F(0.0)), _F(1.0))


# --- camera --------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def shade_pixels(
    d_S,
    index,
    t,
    nrm,
    albedo,
    glass,
    sun,
    sun_col32,
    ambient,
    sky_h32,
    haze_d,
    haze_c32,
    sky_h64,
    sky_z64,
    sun_col64,
    gain,
    lut,
    noise,
    noise_off,
    rgb,
):
    """Camera pixels from their hits: sun and sky light, glass glint, haze; sky where nothing was hit;
    then exposure and white balance (``gain``), the tone table and the sensor-noise window."""
    n_pix = d_S.shape[0]
    col = np.empty(3, np.float32)
    j = 0
    nidx = index.shape[0]
    for p in range(n_pix):
        if j < nidx and index[j] == p:
            n0, n1, n2 = nrm[j, 0], nrm[j, 1], nrm[j, 2]
            ndl = max(n0 * sun[0] + n1 * sun[1] + n2 * sun[2], _F(0.0))
            amb = _F(0.75) + _F(0.25) * n2
            fog = _F(1.0) - np.exp(-t[j] / haze_d)
            for ch in range(3):
                v = albedo[j, ch] * (ambient[ch] * amb + ndl * sun_col32[ch])
                if glass[j]:
                    v += _F(0.12) * sky_h32[ch]
                col[ch] = v + fog * (_F(0.9) * haze_c32[ch] - v)
            j += 1
        else:
            up = min(max(d_S[p, 2], _F(0.0)), _F(1.0)) ** _F(0.6)
            glow = min(max(d_S[p, 0] * sun[0] + d_S[p, 1] * sun[1] + d_S[p, 2] * sun[2], _F(0.0)), _F(1.0))
            for _ in range(6):  # glow ** 64 by squaring
                glow = glow * glow
            down = _F(1.0) - up
            half = _F(0.5) * glow
            for ch in range(3):
                col[ch] = _F(sky_h64[ch] * down + sky_z64[ch] * up + half * sun_col64[ch])
        for ch in range(3):
            v = col[ch] * gain[ch]
            q = np.int32(np.sqrt(min(max(v, _F(0.0)), _F(8.0)) / _F(8.0)) * _F(65535.0))
            s = lut[q]
            if noise.shape[0]:
                s += noise[noise_off + 3 * p + ch]
            rgb[p, ch] = np.uint8(min(max(np.rint(s), _F(0.0)), _F(255.0)))
