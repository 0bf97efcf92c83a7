"""Sensor models: an HDL-64E-like LiDAR and KITTI's colour camera 2, both ray cast with open3d.

Poses passed here are poses *in the scene frame* (z up), 4x4, sensor -> scene:
``T_S_L`` for the LiDAR (x forward, y left, z up) and ``T_S_C2`` for camera 2 (x right, y down,
z forward, OpenCV pixels: centre of pixel (u, v) at integer coordinates). Any `Scene` works,
including small hand-built ones in tests.

The rig is KITTI's: the calibration of odometry sequence 00 is embedded below (the shared sample
files are not shipped to users), so the synthetic data exercise the same cam0/cam2 and LiDAR/camera
conventions as the real data.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .scene import (CAR_BODY, CAR_GLASS, FACADE, FENCE, FOLIAGE, GROUND, POLE, ROAD_HALF_WIDTH, SIDEWALK_OUTER,
                    SIGN, TRUNK, WALL, Scene)

# KITTI odometry sequence 00 calib.txt (3x4 projections of the rectified cameras, and Tr = T_C0_L).
KITTI00_P = np.array([
    [7.188560000000e+02, 0.0, 6.071928000000e+02, 0.0, 0.0, 7.188560000000e+02, 1.852157000000e+02, 0.0, 0.0, 0.0, 1.0, 0.0],
    [7.188560000000e+02, 0.0, 6.071928000000e+02, -3.861448000000e+02, 0.0, 7.188560000000e+02, 1.852157000000e+02, 0.0, 0.0, 0.0, 1.0, 0.0],
    [7.188560000000e+02, 0.0, 6.071928000000e+02, 4.538225000000e+01, 0.0, 7.188560000000e+02, 1.852157000000e+02, -1.130887000000e-01, 0.0, 0.0, 1.0, 3.779761000000e-03],
    [7.188560000000e+02, 0.0, 6.071928000000e+02, -3.372877000000e+02, 0.0, 7.188560000000e+02, 1.852157000000e+02, 2.369057000000e+00, 0.0, 0.0, 1.0, 4.915215000000e-03],
]).reshape(4, 3, 4)
KITTI00_TR = np.array([
    4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02,
    -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02,
    9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01,
]).reshape(3, 4)
IMAGE_WIDTH, IMAGE_HEIGHT = 1241, 376
#: Camera 0 height above the road (m), KITTI's 1.65; the LiDAR then sits Tr's 5.4 cm higher.
CAMERA_HEIGHT = 1.65


def kitti_rig() -> tuple[np.ndarray, np.ndarray]:
    """(P (4, 3, 4) projections P0..P3, Tr (4, 4) = T_C0_L), copies of the embedded KITTI-00 calibration."""
    Tr = np.eye(4)
    Tr[:3] = KITTI00_TR
    return KITTI00_P.copy(), Tr


def t_c2_c0(P2: np.ndarray) -> np.ndarray:
    """T_C2_C0 = [I | K^-1 P2[:, 3]]: camera 2 is camera 0 shifted by P2's baseline offset."""
    T = np.eye(4)
    T[:3, 3] = np.linalg.solve(P2[:, :3], P2[:, 3])
    return T


@dataclass(frozen=True)
class LidarModel:
    """HDL-64E-like spinning LiDAR.

    Elevations follow the sensor's two laser blocks: 32 upper beams from +2.0° to -8.33° and 32
    lower ones from -8.83° to -24.9°. ``columns`` firings per revolution (2000 = 0.18° apart).
    """

    columns: int = 2000
    max_range: float = 120.0
    min_range: float = 2.0  # the car's own roof and bonnet
    range_noise: float = 0.02  # m, Gaussian along the beam
    dropout: float = 0.015  # share of returns lost anywhere
    glass_dropout: float = 0.4  # glass mostly transmits or reflects the beam away
    elevations_deg: tuple = field(default_factory=lambda: tuple(
        np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)].round(4)))

    def noiseless(self) -> "LidarModel":
        return LidarModel(self.columns, self.max_range, self.min_range, 0.0, 0.0, 0.0, self.elevations_deg)

    def directions(self) -> np.ndarray:
        """(64 * columns, 3) unit beam directions in the LiDAR frame, beam-major, azimuth from +x to the left."""
        el = np.radians(np.asarray(self.elevations_deg))
        # Each laser of the real sensor fires at a slightly different azimuth; a fixed offset per
        # beam keeps the columns from being perfectly aligned, as in KITTI scans.
        offs = (np.arange(len(el)) % 4 - 1.5) * (2 * np.pi / self.columns) / 4
        az = np.arange(self.columns) * (2 * np.pi / self.columns)
        A = az[None, :] + offs[:, None]
        E = np.broadcast_to(el[:, None], A.shape)
        return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)


@dataclass(frozen=True)
class Appearance:
    """Per-sequence lighting: sun, exposure, haze, sky and white balance (colour alone is no shortcut)."""

    sun_dir: tuple = (0.4, 0.3, 0.866)  # unit vector towards the sun, scene frame
    sun_color: tuple = (1.0, 0.95, 0.85)
    ambient: tuple = (0.35, 0.38, 0.45)
    exposure: float = 1.0
    haze_distance: float = 400.0  # m at which 63% of the colour is haze
    haze_color: tuple = (0.70, 0.74, 0.80)
    sky_zenith: tuple = (0.25, 0.45, 0.80)
    sky_horizon: tuple = (0.75, 0.80, 0.88)
    white_balance: tuple = (1.0, 1.0, 1.0)
    grass: tuple = (0.20, 0.32, 0.10)

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Appearance":
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(12, 65))
        sun = (np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el))
        warm = rng.uniform(0, 1) * (1 - np.sin(el))  # low sun is warmer
        overcast = rng.uniform(0, 1) < 0.3
        sun_strength = rng.uniform(0.25, 0.45) if overcast else rng.uniform(0.8, 1.1)
        haze_c = np.clip(np.array([0.72, 0.76, 0.82]) + rng.uniform(-0.08, 0.08, 3), 0, 1)
        return cls(
            sun_dir=tuple(sun),
            sun_color=tuple(sun_strength * np.array([1.0, 0.93 - 0.15 * warm, 0.85 - 0.3 * warm])),
            ambient=tuple(np.array([0.30, 0.33, 0.40]) * (rng.uniform(1.4, 1.8) if overcast else rng.uniform(0.8, 1.1))),
            exposure=float(rng.uniform(0.65, 1.4)),
            haze_distance=float(rng.uniform(90, 700)),
            haze_color=tuple(haze_c),
            sky_zenith=tuple(np.array([0.55, 0.58, 0.62]) if overcast else np.array([0.2, 0.4, 0.8]) * rng.uniform(0.8, 1.2)),
            sky_horizon=tuple(haze_c),
            white_balance=tuple(1.0 + rng.uniform(-0.12, 0.12, 3)),
            grass=tuple(np.clip(np.array([0.20, 0.32, 0.10]) + rng.uniform(-0.06, 0.08, 3) * [1.5, 0.6, 0.5], 0, 1)),
        )


def rotate(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(K, 3) vectors rotated by R. einsum, not ``@``: a tall (K, 3) matmul goes to multi-threaded
    BLAS, which on a busy 2-core machine is 20x slower than this single-threaded loop."""
    return np.einsum("ij,kj->ki", R, v)


def cast(scene: Scene, origin: np.ndarray, directions: np.ndarray, epoch: int = 0) -> dict:
    """Cast K rays from one origin (3,) along ``directions`` (K, 3) (unit: distances in metres).

    Returns, for the M rays that hit: ``index`` (M,) into the rays, ``t`` (M,) float32 distance,
    ``object`` (M,) int32 object id, ``normal`` (M, 3) float32 unit normal facing the ray,
    ``point`` (M, 3) float32 hit point; and ``count`` = K.
    """
    import open3d.core as o3c

    rc, tri_object = scene.caster(epoch)
    K = len(directions)
    rays = np.empty((K, 6), dtype=np.float32)
    rays[:, :3] = np.asarray(origin, dtype=np.float64).reshape(3)
    rays[:, 3:] = directions
    out = rc.cast_rays(o3c.Tensor(rays))
    t_all = out["t_hit"].numpy()
    idx = np.nonzero(np.isfinite(t_all))[0]
    t = t_all[idx]
    obj = tri_object[out["primitive_ids"].numpy()[idx]]
    n = out["primitive_normals"].numpy()[idx]
    d = rays[idx, 3:]
    n[np.einsum("ij,ij->i", n, d) > 0] *= -1
    point = rays[idx, :3] + d * t[:, None]
    return {"index": idx, "t": t, "object": obj, "normal": n, "point": point, "count": K}


# --- surfaces --------------------------------------------------------------------------------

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


def surface(scene: Scene, hits: dict, appearance: Appearance | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
        x, y = P[g, 0], P[g, 1]
        if scene.ground is not None:
            lat, along = scene.ground.lookup(P[g, :2])
        else:
            lat, along = np.zeros(len(g)), x
        alat = np.abs(lat)
        grain = 0.85 + 0.3 * fine[g]
        road = alat < ROAD_HALF_WIDTH
        side = (alat >= ROAD_HALF_WIDTH) & (alat < SIDEWALK_OUTER)
        grass = alat >= SIDEWALK_OUTER
        c = np.zeros((len(g), 3))
        r = np.zeros(len(g))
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
        albedo[g], refl[g] = c, r

    f = np.nonzero(kind == FACADE)[0]
    if len(f):
        pr = scene.params[obj[f]]
        fr = scene.frames[obj[f]]
        dx, dy = P[f, 0] - fr[:, 0], P[f, 1] - fr[:, 1]
        cy, sy = np.cos(fr[:, 2]), np.sin(fr[:, 2])
        lx, ly = cy * dx + sy * dy, -sy * dx + cy * dy
        nlx = cy * N[f, 0] + sy * N[f, 1]
        u = np.where(np.abs(nlx) > 0.7, ly, lx) + pr[:, 6]
        v = P[f, 2] - fr[:, 3]
        vertical = np.abs(N[f, 2]) < 0.5
        floor = np.floor(v / pr[:, 0])
        fu = (u / pr[:, 1]) % 1.0
        fv = (v / pr[:, 0]) % 1.0
        win = vertical & (np.abs(fu - 0.5) < pr[:, 2] / 2) & (np.abs(fv - 0.55) < pr[:, 3] / 2) & (floor >= 1)
        shop = vertical & (pr[:, 4] > 0.5) & (floor == 0) & (v > 0.5) & (v < pr[:, 0] * 0.85) & (fu > 0.08)
        lit = _hash(np.floor(u / pr[:, 1]), floor, obj[f], salt=3)
        c = albedo[f] * (0.9 + 0.2 * fine[f, None])
        wc = np.stack([0.10 + 0.25 * pr[:, 7], 0.13 + 0.15 * lit, 0.18 + 0.1 * pr[:, 7]], axis=1) * (0.6 + 0.8 * lit[:, None])
        c[win | shop] = wc[win | shop]
        roof = ~vertical
        c[roof & (pr[:, 0] < 50)] = 0.32 + 0.1 * fine[f][roof & (pr[:, 0] < 50), None]
        albedo[f] = c
        glass[f] = win | shop
        refl[f] = np.where(win | shop, 0.06, refl[f])

    for kd, amp in ((FOLIAGE, 0.45), (TRUNK, 0.3), (FENCE, 0.2), (POLE, 0.1), (CAR_BODY, 0.08), (WALL, 0.0), (SIGN, 0.0)):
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


# --- LiDAR -----------------------------------------------------------------------------------

def cast_lidar(scene: Scene, T_S_L: np.ndarray, rng: np.random.Generator | None, model: LidarModel = LidarModel(),
               epoch: int = 0) -> dict:
    """One LiDAR sweep.

    Returns ``points`` (N, 4) float32 [x, y, z, reflectance] in the LiDAR frame (metres,
    reflectance in [0, 1] in steps of 0.01 like KITTI's), ``object`` (N,) int32 object ids and
    ``beam`` (N,) int beam index (0 = top). With ``rng=None`` no noise or dropout is applied.
    """
    d_L = model.directions()
    T = np.asarray(T_S_L, dtype=np.float64)
    d_S = rotate(T[:3, :3], d_L)
    hits = cast(scene, T[:3, 3], d_S, epoch)
    idx, t = hits["index"], hits["t"].astype(np.float64)
    _, refl, glass = surface(scene, hits)
    cos_inc = np.abs(np.einsum("ij,ij->i", hits["normal"], d_S[idx]))
    keep = (t <= model.max_range) & (t >= model.min_range)
    if rng is not None:
        # Draw for every beam, hit or not, so a scene change in one place does not reshuffle
        # the noise of every other beam.
        noise = rng.standard_normal(len(d_L))[idx]
        u = rng.random(len(d_L))[idx]
        rnoise = rng.standard_normal(len(d_L))[idx]
        p_drop = model.dropout + model.glass_dropout * glass + 0.3 * (t / model.max_range) ** 2 * (refl < 0.2)
        keep &= u >= p_drop
        t = t + model.range_noise * noise
    else:
        rnoise = np.zeros(len(t))
    # Lambertian-ish return strength: material reflectance scaled by the incidence angle.
    r = refl * (0.35 + 0.65 * cos_inc) + 0.02 * rnoise
    r = np.round(np.clip(r, 0.0, 0.99) * 100) / 100
    k = np.nonzero(keep)[0]
    pts = np.empty((len(k), 4), dtype=np.float32)
    pts[:, :3] = d_L[idx[k]] * t[k, None]
    pts[:, 3] = r[k]
    return {"points": pts, "object": hits["object"][k], "beam": idx[k] // model.columns}


# --- camera ----------------------------------------------------------------------------------

# Indexed by sqrt(linear / 8), so the darks, where gamma stretches most, get the finest steps.
_lin = (np.arange(65536) / 65535.0) ** 2 * 8.0
_TONE_LUT = (np.clip(_lin / (1.0 + 0.25 * _lin), 0, 1) ** (1 / 2.2) * 255).astype(np.float32)


_NOISE: dict = {}


def _noise_table(n: int) -> np.ndarray:
    """(2n,) float32 Gaussian noise, sigma = 2 grey levels, the same in every process."""
    if n not in _NOISE:
        _NOISE.clear()
        _NOISE[n] = np.random.default_rng(0x5EED).standard_normal(2 * n, dtype=np.float32) * np.float32(2.0)
    return _NOISE[n]


def pixel_rays(K: np.ndarray, width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT) -> np.ndarray:
    """(H*W, 3) unit ray directions in the camera frame through the pixel centres (OpenCV convention)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    d = np.linalg.solve(K, pix.T).T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def render_camera(scene: Scene, T_S_C: np.ndarray, K: np.ndarray, appearance: Appearance | None = None,
                  rng: np.random.Generator | None = None, epoch: int = 0,
                  width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT, rays: np.ndarray | None = None) -> dict:
    """Render one image by casting a ray through every pixel centre.

    Returns ``rgb`` (H, W, 3) uint8, ``object`` (H, W) int32 (-1 = sky) and ``distance`` (H, W)
    float32 metres along the ray from the camera centre (inf = sky). ``rng`` adds sensor noise.
    """
    app = appearance or Appearance()
    d_C = pixel_rays(K, width, height) if rays is None else rays
    T = np.asarray(T_S_C, dtype=np.float64)
    d_S = rotate(T[:3, :3], d_C).astype(np.float32)
    hits = cast(scene, T[:3, 3], d_S, epoch)
    h = hits["index"]
    albedo, _, glass = surface(scene, hits, app)
    sun = np.asarray(app.sun_dir, dtype=np.float32)
    nrm = hits["normal"]
    ndl = np.clip(np.einsum("ij,j->i", nrm, sun), 0, None)
    light = np.asarray(app.ambient, np.float32)[None] * (0.75 + 0.25 * nrm[:, 2:3]) + ndl[:, None] * np.asarray(app.sun_color, np.float32)[None]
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
        glow = np.clip(np.einsum('ij,j->i', dm, sun), 0, 1)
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
        srgb += table[off:off + n].reshape(srgb.shape)
    rgb = np.clip(np.rint(srgb), 0, 255).astype(np.uint8).reshape(height, width, 3)
    obj = np.full(len(d_S), -1, dtype=np.int32)
    obj[h] = hits["object"]
    dist = np.full(len(d_S), np.inf, dtype=np.float32)
    dist[h] = hits["t"]
    return {"rgb": rgb, "object": obj.reshape(height, width), "distance": dist.reshape(height, width)}
