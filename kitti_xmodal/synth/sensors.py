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
from functools import lru_cache

import numpy as np

from ..geometry.transforms import invert_se3
from .scene import Scene
from .shading import compact_hits, materials, ray_array, shade_pixels

# KITTI odometry sequence 00 calib.txt (3x4 projections of the rectified cameras, and Tr = T_C0_L).
KITTI00_P = np.array(
    [
        [
            7.188560000000e02,
            0.0,
            6.071928000000e02,
            0.0,
            0.0,
            7.188560000000e02,
            1.852157000000e02,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
        ],
        [
            7.188560000000e02,
            0.0,
            6.071928000000e02,
            -3.861448000000e02,
            0.0,
            7.188560000000e02,
            1.852157000000e02,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
        ],
        [
            7.188560000000e02,
            0.0,
            6.071928000000e02,
            4.538225000000e01,
            0.0,
            7.188560000000e02,
            1.852157000000e02,
            -1.130887000000e-01,
            0.0,
            0.0,
            1.0,
            3.779761000000e-03,
        ],
        [
            7.188560000000e02,
            0.0,
            6.071928000000e02,
            -3.372877000000e02,
            0.0,
            7.188560000000e02,
            1.852157000000e02,
            2.369057000000e00,
            0.0,
            0.0,
            1.0,
            4.915215000000e-03,
        ],
    ]
).reshape(4, 3, 4)
KITTI00_TR = np.array(
    [
        4.276802385584e-04,
        -9.999672484946e-01,
        -8.084491683471e-03,
        -1.198459927713e-02,
        -7.210626507497e-03,
        8.081198471645e-03,
        -9.999413164504e-01,
        -5.403984729748e-02,
        9.999738645903e-01,
        4.859485810390e-04,
        -7.206933692422e-03,
        -2.921968648686e-01,
    ]
).reshape(3, 4)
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
class Rig:
    """Where the sensors sit, relative to the reference camera whose poses the route gives.

    ``T_C0_L``: LiDAR -> reference camera 0 (rectified); ``T_C0_C``: image camera -> camera 0;
    ``K``, ``width``, ``height``: the image camera's intrinsics and image size.
    ``T_R_C0``: camera 0 -> the route's frame R, the car's level frame in camera axes (x right, y
    down, z forward) whose poses a route gives, and under which the road is built. None: camera
    0 is R, as KITTI's camera 0 looks level along the car; a camera mounted looking down (as
    KITTI-360's) has its pitch here, so that the car, and the LiDAR on it, stay level.
    """

    K: np.ndarray
    width: int
    height: int
    T_C0_L: np.ndarray
    T_C0_C: np.ndarray
    T_R_C0: np.ndarray | None = None


def kitti_sensor_rig() -> Rig:
    """KITTI-00's rig: camera 2's image (1241x376), the LiDAR at Tr."""
    P, Tr = kitti_rig()
    return Rig(
        K=P[2][:, :3].copy(), width=IMAGE_WIDTH, height=IMAGE_HEIGHT, T_C0_L=Tr, T_C0_C=invert_se3(t_c2_c0(P[2]))
    )


@dataclass(frozen=True)
class LidarModel:
    """HDL-64E-like spinning LiDAR.

    Elevations follow the sensor's two laser blocks: 32 upper beams from +2.0° to -8.33° and 32
    lower ones from -8.83° to -24.9°. ``columns`` firings per revolution (2000 = 0.18° apart).
    Every beam starts at the sensor's centre, so every return lies inside the store's default
    vertical field of view (+3° ... -25°, data_spec.md §3.2) and the store drops none of them;
    real HDL-64E scans also hold returns above +3° within a few metres (their lasers sit off the
    centre), which the store drops.
    """

    columns: int = 2000
    max_range: float = 120.0
    min_range: float = 2.0  # the car's own roof and bonnet
    range_noise: float = 0.02  # m, Gaussian along the beam
    dropout: float = 0.015  # share of returns lost anywhere
    glass_dropout: float = 0.4  # glass mostly transmits or reflects the beam away
    elevations_deg: tuple = field(
        default_factory=lambda: tuple(np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)].round(4))
    )

    def noiseless(self) -> LidarModel:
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
    def random(cls, rng: np.random.Generator) -> Appearance:
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(12, 65))
        sun = (np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el))
        warm = rng.uniform(0, 1) * (1 - np.sin(el))  # low sun is warmer
        overcast = rng.uniform(0, 1) < 0.3
        sun_strength = rng.uniform(0.25, 0.45) if overcast else rng.uniform(0.8, 1.1)
        haze_c = np.clip(np.array([0.72, 0.76, 0.82]) + rng.uniform(-0.08, 0.08, 3), 0, 1)
        return cls(
            sun_dir=tuple(sun),
            sun_color=tuple(sun_strength * np.array([1.0, 0.93 - 0.15 * warm, 0.85 - 0.3 * warm])),
            ambient=tuple(
                np.array([0.30, 0.33, 0.40]) * (rng.uniform(1.4, 1.8) if overcast else rng.uniform(0.8, 1.1))
            ),
            exposure=float(rng.uniform(0.65, 1.4)),
            haze_distance=float(rng.uniform(90, 700)),
            haze_color=tuple(haze_c),
            sky_zenith=tuple(
                np.array([0.55, 0.58, 0.62]) if overcast else np.array([0.2, 0.4, 0.8]) * rng.uniform(0.8, 1.2)
            ),
            sky_horizon=tuple(haze_c),
            white_balance=tuple(1.0 + rng.uniform(-0.12, 0.12, 3)),
            grass=tuple(np.clip(np.array([0.20, 0.32, 0.10]) + rng.uniform(-0.06, 0.08, 3) * [1.5, 0.6, 0.5], 0, 1)),
        )


def rotate(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(K, 3) vectors rotated by R. einsum, not ``@``: a tall (K, 3) matmul goes to multi-threaded
    BLAS, which on a busy 2-core machine is 20x slower than this single-threaded loop."""
    return np.einsum("ij,kj->ki", R, v)


def cast_raw(
    scene: Scene, origin: np.ndarray, directions: np.ndarray, epoch: int = 0, rotation: np.ndarray | None = None
) -> tuple[np.ndarray, dict, np.ndarray]:
    """open3d's answer for K rays from one origin: (rays (K, 6) float32, its output as NumPy arrays,
    tri_object (T,) of the epoch's caster). With ``rotation`` (3, 3), ``directions`` are in the
    sensor frame and are rotated into the scene frame here."""
    import open3d.core as o3c

    rc, tri_object = scene.caster(epoch)
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    if rotation is not None:
        rays = ray_array(origin, np.asarray(rotation, dtype=np.float64), np.asarray(directions, dtype=np.float64))
    else:
        rays = np.empty((len(directions), 6), dtype=np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = directions
    out = {
        k: v.numpy()
        for k, v in rc.cast_rays(o3c.Tensor(rays)).items()
        if k in ("t_hit", "primitive_ids", "primitive_normals")
    }
    return rays, out, tri_object


def cast(
    scene: Scene, origin: np.ndarray, directions: np.ndarray, epoch: int = 0, rotation: np.ndarray | None = None
) -> dict:
    """Cast K rays from one origin (3,) along ``directions`` (K, 3) (unit: distances in metres),
    given in the scene frame, or in a sensor frame with its ``rotation`` (3, 3) into the scene.

    Returns, for the M rays that hit: ``index`` (M,) into the rays, ``t`` (M,) float32 distance,
    ``object`` (M,) int32 object id, ``normal`` (M, 3) float32 unit normal facing the ray,
    ``point`` (M, 3) float32 hit point; ``count`` = K; and ``rays`` (K, 6) float32, origin and
    scene-frame direction of every ray.
    """
    rays, out, tri_object = cast_raw(scene, origin, directions, epoch, rotation)
    idx, t, obj, n, point = compact_hits(out["t_hit"], out["primitive_ids"], out["primitive_normals"], rays, tri_object)
    return {"index": idx, "t": t, "object": obj, "normal": n, "point": point, "count": len(rays), "rays": rays}


# --- surfaces --------------------------------------------------------------------------------


def surface(
    scene: Scene, hits: dict, appearance: Appearance | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Material of hit points: (albedo (K, 3) linear RGB, LiDAR reflectance (K,), glass (K,) bool).

    Textures are functions of the hit position and the object's record, so the camera and the
    LiDAR see the same markings, windows and paint (rules: `kitti_xmodal.synth.shading.materials`).
    """
    app = appearance or Appearance()
    obj = np.ascontiguousarray(hits["object"], dtype=np.int32)
    K = len(obj)
    albedo = np.empty((K, 3), dtype=np.float32)
    refl = np.empty(K, dtype=np.float32)
    glass = np.empty(K, dtype=bool)
    g = scene.ground
    if g is not None:
        ground = (True, *g.arrays())
    else:
        ground = (False, np.zeros(2), 1.0, np.zeros((1, 1), np.int32), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1))
    materials(
        obj,
        np.ascontiguousarray(hits["point"], np.float32),
        np.ascontiguousarray(hits["normal"], np.float32),
        scene.kinds,
        scene.colors,
        scene.params,
        scene.frames,
        *ground,
        np.asarray(app.grass, np.float64),
        albedo,
        refl,
        glass,
    )
    return albedo, refl, glass


# --- LiDAR -----------------------------------------------------------------------------------


@lru_cache(maxsize=4)
def _beam_directions(model: LidarModel) -> np.ndarray:
    """`LidarModel.directions`, computed once per model (read-only): every sweep uses the same beams."""
    d = model.directions()
    d.setflags(write=False)
    return d


def cast_lidar(
    scene: Scene, T_S_L: np.ndarray, rng: np.random.Generator | None, model: LidarModel = LidarModel(), epoch: int = 0
) -> dict:
    """One LiDAR sweep.

    Returns ``points`` (N, 4) float32 [x, y, z, reflectance] in the LiDAR frame (metres,
    reflectance in [0, 1] in steps of 0.01 like KITTI's), ``object`` (N,) int32 object ids and
    ``beam`` (N,) int beam index (0 = top). With ``rng=None`` no noise or dropout is applied.
    """
    d_L = _beam_directions(model)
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


def render_camera(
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
    """Render one image by casting a ray through every pixel centre.

    Returns ``rgb`` (H, W, 3) uint8, ``object`` (H, W) int32 (-1 = sky) and ``distance`` (H, W)
    float32 metres along the ray from the camera centre (inf = sky). ``rng`` adds sensor noise.
    """
    app = appearance or Appearance()
    d_C = pixel_rays(K, width, height) if rays is None else rays
    T = np.asarray(T_S_C, dtype=np.float64)
    hits = cast(scene, T[:3, 3], d_C, epoch, rotation=T[:3, :3])
    d_S = hits["rays"][:, 3:]
    h = hits["index"]
    albedo, _, glass = surface(scene, hits, app)
    f32 = lambda v: np.asarray(v, np.float32)  # noqa: E731
    # Sensor noise: a window at a random offset into a fixed noise table, as fresh-looking per
    # frame as new draws but without generating 1.4M normals each time.
    n = 3 * len(d_S)
    noise, off = (_noise_table(n), int(rng.integers(0, n))) if rng is not None else (np.zeros(0, np.float32), 0)
    rgb = np.empty((len(d_S), 3), dtype=np.uint8)
    shade_pixels(
        d_S,
        h,
        hits["t"],
        hits["normal"],
        albedo,
        glass,
        f32(app.sun_dir),
        f32(app.sun_color),
        f32(app.ambient),
        f32(app.sky_horizon),
        np.float32(app.haze_distance),
        f32(app.haze_color),
        np.asarray(app.sky_horizon, np.float64),
        np.asarray(app.sky_zenith, np.float64),
        np.asarray(app.sun_color, np.float64),
        app.exposure * f32(app.white_balance),
        _TONE_LUT,
        noise,
        off,
        rgb,
    )
    rgb = rgb.reshape(height, width, 3)
    obj = np.full(len(d_S), -1, dtype=np.int32)
    obj[h] = hits["object"]
    dist = np.full(len(d_S), np.inf, dtype=np.float32)
    dist[h] = hits["t"]
    return {"rgb": rgb, "object": obj.reshape(height, width), "distance": dist.reshape(height, width)}
