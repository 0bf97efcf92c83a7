"""The synthetic camera's hit handling, materials and light as whole-array NumPy passes: the
formulation `kitti_xmodal.synth.shading` compiled into per-hit loops, kept as its test oracle.

One NumPy pass per texture rule, in the order the rules override each other; dtypes follow
NumPy 2's promotion (a Python scalar does not widen a float32 array). The ground's path
coordinates come from `GroundMap.lookup`, the kernels' own function, checked on a known street
in test_synth.py.
"""

from __future__ import annotations

import numpy as np

from ..synth.scene import (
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
    Scene,
)
from ..synth.sensors import (
    _TONE_LUT,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    Appearance,
    _noise_table,
    cast_raw,
    pixel_rays,
    rotate,
)


def cast_reference(scene: Scene, origin: np.ndarray, directions: np.ndarray, epoch: int = 0) -> dict:
    """`kitti_xmodal.synth.sensors.cast` with the hits picked out by NumPy fancy indexing."""
    rays, out, tri_object = cast_raw(scene, origin, directions, epoch)
    t_all = out["t_hit"]
    idx = np.nonzero(np.isfinite(t_all))[0]
    t = t_all[idx]
    obj = tri_object[out["primitive_ids"][idx]]
    n = out["primitive_normals"][idx]
    d = rays[idx, 3:]
    n[np.einsum("ij,ij->i", n, d) > 0] *= -1
    point = rays[idx, :3] + d * t[:, None]
    return {"index": idx, "t": t, "object": obj, "normal": n, "point": point, "count": len(rays)}


def _hash(*ints, salt: int = 0) -> np.ndarray:
    """Deterministic per-cell hash in [0, 1) from integer grid coordinates (uint32 mixing)."""
    h = np.full(np.shape(ints[0]), (0x9E3779B9 ^ salt) & 0xFFFFFFFF, dtype=np.uint32)
    primes = (0x85EBCA6B, 0xC2B2AE35, 0x27D4EB2F)
    for k, v in enumerate(ints):
        h ^= (np.asarray(v).astype(np.int64) & 0xFFFFFFFF).astype(np.uint32) * np.uint32(primes[k % 3])
        h = (h << np.uint32(13)) | (h >> np.uint32(19))
        h = h * np.uint32(5) + np.uint32(0xE6546B64)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float64) / float(1 << 24)


def _value_noise(x: np.ndarray, y: np.ndarray, scale: float, salt: int) -> np.ndarray:
    """Smooth 2-D value noise in [0, 1) with cells of ``scale`` metres."""
    gx, gy = x / scale, y / scale
    ix, iy = np.floor(gx), np.floor(gy)
    fx, fy = gx - ix, gy - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    v00, v10 = _hash(ix, iy, salt=salt), _hash(ix + 1, iy, salt=salt)
    v01, v11 = _hash(ix, iy + 1, salt=salt), _hash(ix + 1, iy + 1, salt=salt)
    return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy


def surface_reference(
    scene: Scene, hits: dict, appearance: Appearance | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Material of hit points: (albedo (K, 3) linear RGB, LiDAR reflectance (K,), glass (K,) bool).

    Textures are functions of the hit position and the object's record, so the camera and the
    LiDAR see the same markings, windows and paint.
    """
    app = appearance or Appearance()
    obj, P, N = hits["object"], hits["point"], hits["normal"]
    K = len(obj)
    albedo = np.zeros((K, 3), dtype=np.float32)
    refl = np.zeros(K, dtype=np.float32)
    glass = np.zeros(K, dtype=bool)
    ok = obj >= 0
    kind = np.full(K, -1)
    kind[ok] = scene.kinds[obj[ok]]
    albedo[ok] = scene.colors[obj[ok]]
    refl[ok] = scene.params[obj[ok], 5]
    fine = _hash(np.floor(P[:, 0] / 0.07), np.floor(P[:, 1] / 0.07), np.floor(P[:, 2] / 0.07), salt=7)

    g = np.nonzero(kind == GROUND)[0]
    if len(g):
        albedo[g], refl[g] = _ground_surface(scene, P[g], fine[g], app)

    f = np.nonzero(kind == FACADE)[0]
    if len(f):
        albedo[f], glass[f], refl[f] = _facade_surface(scene, obj[f], P[f], N[f], fine[f], albedo[f], refl[f])

    for kd, amp in (
        (FOLIAGE, 0.45),
        (TRUNK, 0.3),
        (FENCE, 0.2),
        (POLE, 0.1),
        (CAR_BODY, 0.08),
        (WALL, 0.0),
        (SIGN, 0.0),
    ):
        m = np.nonzero(kind == kd)[0]
        if len(m):
            albedo[m] *= (1 - amp / 2 + amp * fine[m])[:, None]
    fence = np.nonzero(kind == FENCE)[0]
    if len(fence):
        fr = scene.frames[obj[fence]]
        slat = ((np.cos(fr[:, 2]) * P[fence, 0] + np.sin(fr[:, 2]) * P[fence, 1]) / 0.15) % 1.0 < 0.3
        albedo[fence[slat]] *= 0.5
    cb = np.nonzero(kind == CAR_BODY)[0]
    if len(cb):
        wheel = (P[cb, 2] - scene.frames[obj[cb], 3]) < 0.55
        albedo[cb[wheel]] = 0.04
    glass |= kind == CAR_GLASS
    return np.clip(albedo, 0, 1), np.clip(refl, 0, 1), glass


def _ground_surface(scene: Scene, Pg: np.ndarray, fine_g: np.ndarray, app: Appearance) -> tuple[np.ndarray, np.ndarray]:
    """Albedo and reflectance of ground hits: road with lane markings, sidewalk tiles, kerb, grass."""
    x, y = Pg[:, 0], Pg[:, 1]
    if scene.ground is not None:
        lat, along = scene.ground.lookup(Pg[:, :2])
    else:
        lat, along = np.zeros(len(Pg)), x
    alat = np.abs(lat)
    grain = 0.85 + 0.3 * fine_g
    road = alat < ROAD_HALF_WIDTH
    side = (alat >= ROAD_HALF_WIDTH) & (alat < SIDEWALK_OUTER)
    grass = alat >= SIDEWALK_OUTER
    c = np.zeros((len(Pg), 3))
    r = np.zeros(len(Pg))
    ir, isd, ig = np.nonzero(road)[0], np.nonzero(side)[0], np.nonzero(grass)[0]
    patch = _value_noise(x[ir], y[ir], 6.0, 11)
    c[ir] = (0.16 + 0.06 * patch)[:, None] * grain[ir, None]
    r[ir] = 0.12 + 0.08 * patch
    tiles = (np.floor(along[isd] * 2) + np.floor(lat[isd] * 2)) % 2
    c[isd] = (0.48 + 0.06 * tiles)[:, None] * grain[isd, None] * [1.0, 0.98, 0.94]
    r[isd] = 0.32
    kerb = (alat >= ROAD_HALF_WIDTH) & (alat < ROAD_HALF_WIDTH + 0.25)
    c[kerb] = 0.62
    n1 = _value_noise(x[ig], y[ig], 3.0, 21)
    n2 = _value_noise(x[ig], y[ig], 0.5, 22)
    c[ig] = np.asarray(app.grass) * (0.6 + 0.5 * n1[:, None] + 0.3 * n2[:, None])
    r[ig] = 0.22 + 0.15 * n2
    # Lane markings: dashed centre line 1.75 m left of the path, solid edge lines near the kerb.
    centre = (np.abs(lat - 1.75) < 0.07) & ((along % 12.0) < 4.0)
    edge = np.abs(alat - (ROAD_HALF_WIDTH - 0.3)) < 0.08
    mark = road & (centre | edge)
    c[mark] = 0.85
    r[mark] = 0.75
    return c, r


def _facade_surface(scene, obj_f, Pf, Nf, fine_f, albedo_f, refl_f) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Albedo, glass and reflectance of facade hits: windows by floor, shop fronts, roofs."""
    pr = scene.params[obj_f]
    fr = scene.frames[obj_f]
    dx, dy = Pf[:, 0] - fr[:, 0], Pf[:, 1] - fr[:, 1]
    cy, sy = np.cos(fr[:, 2]), np.sin(fr[:, 2])
    lx, ly = cy * dx + sy * dy, -sy * dx + cy * dy
    nlx = cy * Nf[:, 0] + sy * Nf[:, 1]
    u = np.where(np.abs(nlx) > 0.7, ly, lx) + pr[:, 6]
    v = Pf[:, 2] - fr[:, 3]
    vertical = np.abs(Nf[:, 2]) < 0.5
    floor = np.floor(v / pr[:, 0])
    fu = (u / pr[:, 1]) % 1.0
    fv = (v / pr[:, 0]) % 1.0
    win = vertical & (np.abs(fu - 0.5) < pr[:, 2] / 2) & (np.abs(fv - 0.55) < pr[:, 3] / 2) & (floor >= 1)
    shop = vertical & (pr[:, 4] > 0.5) & (floor == 0) & (v > 0.5) & (v < pr[:, 0] * 0.85) & (fu > 0.08)
    lit = _hash(np.floor(u / pr[:, 1]), floor, obj_f, salt=3)
    c = albedo_f * (0.9 + 0.2 * fine_f[:, None])
    wc = np.stack([0.10 + 0.25 * pr[:, 7], 0.13 + 0.15 * lit, 0.18 + 0.1 * pr[:, 7]], axis=1) * (
        0.6 + 0.8 * lit[:, None]
    )
    c[win | shop] = wc[win | shop]
    roof = ~vertical
    c[roof & (pr[:, 0] < 50)] = 0.32 + 0.1 * fine_f[roof & (pr[:, 0] < 50), None]
    return c, win | shop, np.where(win | shop, 0.06, refl_f)


def render_camera_reference(
    scene: Scene,
    T_S_C: np.ndarray,
    K: np.ndarray,
    appearance: Appearance | None = None,
    rng: np.random.Generator | None = None,
    epoch: int = 0,
    width: int = IMAGE_WIDTH,
    height: int = IMAGE_HEIGHT,
    rays: np.ndarray | None = None,
) -> dict:
    """`kitti_xmodal.synth.sensors.render_camera`, its light and tone applied as whole-array passes."""
    app = appearance or Appearance()
    R, origin = np.asarray(T_S_C, dtype=np.float64)[:3, :3], np.asarray(T_S_C, dtype=np.float64)[:3, 3]
    d_S = rotate(R, pixel_rays(K, width, height) if rays is None else rays).astype(np.float32)
    hits = cast_reference(scene, origin, d_S, epoch)
    h = hits["index"]
    albedo, _, glass = surface_reference(scene, hits, app)
    sun = np.asarray(app.sun_dir, dtype=np.float32)
    nrm = hits["normal"]
    ndl = np.clip(np.einsum("ij,j->i", nrm, sun), 0, None)
    light = (
        np.asarray(app.ambient, np.float32)[None] * (0.75 + 0.25 * nrm[:, 2:3])
        + ndl[:, None] * np.asarray(app.sun_color, np.float32)[None]
    )
    col_hit = albedo * light
    # Glass mirrors a little sky: windows and windscreens are not flat dark holes.
    col_hit[glass] += 0.12 * np.asarray(app.sky_horizon, np.float32)
    fog = (1.0 - np.exp(-hits["t"] / np.float32(app.haze_distance)))[:, None]
    col_hit += fog * (0.9 * np.asarray(app.haze_color, np.float32)[None] - col_hit)
    hit = np.zeros(len(d_S), dtype=bool)
    hit[h] = True
    col = np.empty((len(d_S), 3), dtype=np.float32)
    col[h] = col_hit
    m = np.nonzero(~hit)[0]
    if len(m):
        dm = d_S[m]
        up = np.clip(dm[:, 2], 0, 1)[:, None] ** 0.6
        sky = np.asarray(app.sky_horizon)[None] * (1 - up) + np.asarray(app.sky_zenith)[None] * up
        glow = np.clip(np.einsum("ij,j->i", dm, sun), 0, 1)
        for _ in range(6):  # glow ** 64 by squaring: a float power per pixel is slow
            glow = glow * glow
        sky += 0.5 * glow[:, None] * np.asarray(app.sun_color)[None]
        col[m] = sky
    col *= (app.exposure * np.asarray(app.white_balance, np.float32))[None]
    # Tone curve (soft shoulder, then sRGB-like gamma) through a table: a power per pixel costs more
    # than the ray casting.
    idx = (np.sqrt(np.clip(col, 0, 8.0) / 8.0) * 65535).astype(np.int32)
    srgb = _TONE_LUT[idx]
    if rng is not None:
        # Sensor noise: a window at a random offset into a fixed noise table, as fresh-looking per
        # frame as new draws but without generating 1.4M normals each time.
        n = srgb.size
        table = _noise_table(n)
        off = int(rng.integers(0, n))
        srgb += table[off : off + n].reshape(srgb.shape)
    rgb = np.clip(np.rint(srgb), 0, 255).astype(np.uint8).reshape(height, width, 3)
    obj = np.full(len(d_S), -1, dtype=np.int32)
    obj[h] = hits["object"]
    dist = np.full(len(d_S), np.inf, dtype=np.float32)
    dist[h] = hits["t"]
    return {"rgb": rgb, "object": obj.reshape(height, width), "distance": dist.reshape(height, width)}
