"""Scene geometry for the synthetic world: triangle meshes, object records, and the town builder.

Everything here lives in the *scene frame* S: metres, x/y horizontal, z up (gravity along -z).
The KITTI world frame W (camera 0 at frame 0: x right, y down, z forward) is related to S by the
fixed rotation ``R_S_W`` (see `kitti_xmodal.synth.routes`). Building the town in a z-up frame keeps
heights, terrain and facades simple; the sensors convert poses, never the geometry.

A `Scene` is plain NumPy data (picklable). Its open3d ``RaycastingScene`` objects, which cannot
be pickled, are built lazily, once per *epoch*: the static town plus the parked cars of that
epoch. Epochs are how objects differ between two passes of the same street (cars move) while the
town is still built only once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .ground import path_coords  # the materials kernel inlines the same function

# Object kinds: what a surface is made of. Sensors map kinds (plus the per-object parameters)
# to colour, LiDAR reflectance and dropout.
GROUND, FACADE, TRUNK, FOLIAGE, POLE, SIGN, CAR_BODY, CAR_GLASS, WALL, FENCE = range(10)
KIND_NAMES = ("ground", "facade", "trunk", "foliage", "pole", "sign", "car_body", "car_glass", "wall", "fence")

#: Lateral distances (m) from the driven path that shape the street cross-section.
ROAD_HALF_WIDTH = 5.5
SIDEWALK_OUTER = 8.0
#: Nothing solid may come closer to any part of the driven path than this (m): the vehicle is about
#: 1.8 m wide, so 2.6 m leaves room for mirrors and pose noise.
PATH_CLEARANCE = 2.6


@dataclass
class MeshBuilder:
    """Accumulates triangles and the object records they belong to.

    Object records: ``kind`` (int), ``color`` (3 floats, linear RGB albedo in [0, 1]),
    ``params`` (8 floats, kind-specific: facade pattern, reflectance), ``frame`` (cx, cy, yaw,
    base_z) so textures can be computed in object-local coordinates.
    """

    vertices: list = field(default_factory=list)
    triangles: list = field(default_factory=list)
    tri_object: list = field(default_factory=list)
    kinds: list = field(default_factory=list)
    colors: list = field(default_factory=list)
    params: list = field(default_factory=list)
    frames: list = field(default_factory=list)
    _nv: int = 0

    def new_object(self, kind: int, color, params=(), frame=(0.0, 0.0, 0.0, 0.0)) -> int:
        p = np.zeros(8, dtype=np.float32)
        p[: len(params)] = params
        self.kinds.append(int(kind))
        self.colors.append(np.asarray(color, dtype=np.float32))
        self.params.append(p)
        self.frames.append(np.asarray(frame, dtype=np.float64))
        return len(self.kinds) - 1

    def add_mesh(self, verts: np.ndarray, tris: np.ndarray, obj: int) -> None:
        verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
        tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
        self.vertices.append(verts)
        self.triangles.append(tris + self._nv)
        self.tri_object.append(np.full(len(tris), obj, dtype=np.int32))
        self._nv += len(verts)

    # --- primitives -------------------------------------------------------------------------
    def add_box(self, obj: int, center_xy, base_z: float, size, yaw: float = 0.0) -> None:
        """Box of ``size`` = (length along local x, width along local y, height), standing on base_z."""
        lx, ly, h = (float(s) for s in size)
        x = np.array([-1, 1, 1, -1, -1, 1, 1, -1]) * lx / 2
        y = np.array([-1, -1, 1, 1, -1, -1, 1, 1]) * ly / 2
        z = np.array([0, 0, 0, 0, 1, 1, 1, 1]) * h + base_z
        c, s = np.cos(yaw), np.sin(yaw)
        v = np.stack([center_xy[0] + c * x - s * y, center_xy[1] + s * x + c * y, z], axis=1)
        t = [
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ]
        self.add_mesh(v, t, obj)

    def add_gable(self, obj: int, center_xy, base_z: float, size, yaw: float = 0.0) -> None:
        """Triangular roof prism on a (length, width) footprint, ridge along local x, ``size[2]`` tall."""
        lx, ly, h = (float(s) for s in size)
        x = np.array([-1, 1, 1, -1, -1, 1]) * lx / 2
        y = np.array([-1, -1, 1, 1, 0, 0]) * ly / 2
        z = np.array([0, 0, 0, 0, 1, 1]) * h + base_z
        c, s = np.cos(yaw), np.sin(yaw)
        v = np.stack([center_xy[0] + c * x - s * y, center_xy[1] + s * x + c * y, z], axis=1)
        t = [[0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5], [0, 4, 3], [1, 2, 5]]
        self.add_mesh(v, t, obj)

    def add_cylinder(self, obj: int, center_xy, base_z: float, radius: float, height: float, sides: int = 8) -> None:
        a = np.arange(sides) * 2 * np.pi / sides
        ring = np.stack([center_xy[0] + radius * np.cos(a), center_xy[1] + radius * np.sin(a)], axis=1)
        v = np.concatenate(
            [
                np.c_[ring, np.full(sides, base_z)],
                np.c_[ring, np.full(sides, base_z + height)],
                [[center_xy[0], center_xy[1], base_z + height]],
            ]
        )
        t = []
        for i in range(sides):
            j = (i + 1) % sides
            t += [[i, j, sides + j], [i, sides + j, sides + i], [sides + i, sides + j, 2 * sides]]
        self.add_mesh(v, t, obj)

    def add_blob(self, obj: int, center, radii, rng: np.random.Generator, jitter: float = 0.12) -> None:
        """Lumpy ellipsoid (subdivided icosahedron with radial jitter): tree crowns and bushes."""
        v, t = _icosphere()
        v = v * (1.0 + jitter * rng.uniform(-1, 1, (len(v), 1)))
        self.add_mesh(v * np.asarray(radii) + np.asarray(center), t, obj)

    def build(self) -> MeshData:
        if self.vertices:
            V = np.concatenate(self.vertices).astype(np.float32)
            T = np.concatenate(self.triangles).astype(np.uint32)
            O = np.concatenate(self.tri_object).astype(np.int32)
        else:
            V, T, O = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32), np.zeros(0, np.int32)
        return MeshData(V, T, O)


@dataclass
class MeshData:
    vertices: np.ndarray  # (V, 3) float32, scene frame, metres
    triangles: np.ndarray  # (T, 3) uint32
    tri_object: np.ndarray  # (T,) int32 object id of each triangle


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    """Unit icosahedron subdivided once (42 vertices, 80 faces)."""
    p = (1 + 5**0.5) / 2
    v = [
        [-1, p, 0],
        [1, p, 0],
        [-1, -p, 0],
        [1, -p, 0],
        [0, -1, p],
        [0, 1, p],
        [0, -1, -p],
        [0, 1, -p],
        [p, 0, -1],
        [p, 0, 1],
        [-p, 0, -1],
        [-p, 0, 1],
    ]
    f = [
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ]
    verts = [np.array(x, float) / np.linalg.norm(x) for x in v]
    mid: dict = {}

    def midpoint(a, b):
        key = (min(a, b), max(a, b))
        if key not in mid:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            mid[key] = len(verts) - 1
        return mid[key]

    faces = []
    for a, b, c in f:
        ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
        faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.array(verts), np.array(faces)


@dataclass
class GroundMap:
    """Raster over the ground plane telling, for any (x, y), which driven-path sample is nearest.

    From the nearest sample's position and heading a hit point gets its lateral offset from the
    path (road, lane markings, sidewalk, grass) and its distance along it (dashes), in O(1) per
    point: a KD-tree query per camera pixel would cost more than the ray casting itself.
    """

    origin: np.ndarray  # (2,) x, y of raster cell (0, 0)'s corner
    resolution: float  # metres per cell
    nearest: np.ndarray  # (H, W) int32 index into the samples
    positions: np.ndarray  # (M, 2) float64 path samples (ground points)
    tangents: np.ndarray  # (M, 2) float64 unit headings
    arclength: np.ndarray  # (M,) float64 metres along the path

    def lookup(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lateral offset, +left, m; along-path coordinate, m) for (K, 2) points."""
        return path_coords(np.ascontiguousarray(xy, dtype=np.float64), *self.arrays())

    def arrays(self) -> tuple:
        """(origin, resolution, nearest, positions, tangents, arclength) as the kernels take them."""
        return (
            np.asarray(self.origin, np.float64),
            float(self.resolution),
            np.ascontiguousarray(self.nearest),
            np.asarray(self.positions, np.float64),
            np.asarray(self.tangents, np.float64),
            np.asarray(self.arclength, np.float64),
        )


@dataclass
class Scene:
    """Static town + per-epoch dynamic objects + object records. Picklable; casters are built lazily.

    Attributes: ``static`` / ``dynamic[e]`` meshes; ``kinds`` (O,) int, ``colors`` (O, 3),
    ``params`` (O, 8), ``frames`` (O, 4) per object; ``ground`` an optional `GroundMap` (custom
    test scenes may have none: their ground is then plain asphalt).
    """

    static: MeshData
    dynamic: list
    kinds: np.ndarray
    colors: np.ndarray
    params: np.ndarray
    frames: np.ndarray
    ground: GroundMap | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_builder(
        cls,
        static: MeshBuilder,
        dynamic: list | None = None,
        ground: GroundMap | None = None,
        objects: MeshBuilder | None = None,
    ) -> Scene:
        """``objects`` holds the object records (defaults to ``static``); dynamic builders share it."""
        rec = objects or static
        return cls(
            static=static.build(),
            dynamic=[d.build() for d in (dynamic or [])],
            kinds=np.asarray(rec.kinds, dtype=np.int32),
            colors=np.asarray(rec.colors, dtype=np.float32).reshape(-1, 3),
            params=np.asarray(rec.params, dtype=np.float32).reshape(-1, 8),
            frames=np.asarray(rec.frames, dtype=np.float64).reshape(-1, 4),
            ground=ground,
        )

    @property
    def epochs(self) -> int:
        return max(1, len(self.dynamic))

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_cache"] = {}  # open3d RaycastingScene cannot be pickled: rebuilt in each process
        return state

    def caster(self, epoch: int = 0):
        """(open3d RaycastingScene, tri_object (T,) int32) of the static town plus epoch's objects."""
        epoch = int(epoch) % self.epochs
        if epoch not in self._cache:
            import open3d as o3d
            import open3d.core as o3c

            parts = [self.static] + ([self.dynamic[epoch]] if self.dynamic else [])
            V = np.concatenate([p.vertices for p in parts]).astype(np.float32)
            offs = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
            T = np.concatenate([p.triangles.astype(np.int64) + o for p, o in zip(parts, offs)]).astype(np.uint32)
            O = np.concatenate([p.tri_object for p in parts]).astype(np.int32)
            if len(T) == 0:
                raise ValueError("scene has no triangles")
            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(o3c.Tensor(np.ascontiguousarray(V)), o3c.Tensor(np.ascontiguousarray(T)))
            # Keep at most one epoch alive: frames visit epochs in order, and each caster holds a BVH.
            self._cache.clear()
            self._cache[epoch] = (rc, O)
        return self._cache[epoch]


# --- the town --------------------------------------------------------------------------------

PALETTE_WALL = np.array(
    [
        [0.78, 0.72, 0.60],
        [0.70, 0.70, 0.68],
        [0.60, 0.30, 0.22],
        [0.85, 0.83, 0.78],
        [0.80, 0.70, 0.45],
        [0.45, 0.50, 0.58],
        [0.55, 0.45, 0.38],
        [0.90, 0.88, 0.80],
        [0.62, 0.55, 0.45],
        [0.35, 0.35, 0.38],
        [0.75, 0.55, 0.45],
        [0.60, 0.68, 0.62],
    ]
)
PALETTE_CAR = np.array(
    [
        [0.05, 0.05, 0.06],
        [0.85, 0.85, 0.86],
        [0.55, 0.56, 0.58],
        [0.60, 0.08, 0.06],
        [0.08, 0.15, 0.45],
        [0.20, 0.30, 0.22],
        [0.75, 0.70, 0.55],
        [0.30, 0.30, 0.32],
        [0.90, 0.60, 0.10],
    ]
)
PALETTE_ROOF = np.array([[0.45, 0.18, 0.12], [0.25, 0.25, 0.28], [0.40, 0.30, 0.25], [0.30, 0.35, 0.40]])
PALETTE_SIGN = np.array([[0.80, 0.08, 0.06], [0.05, 0.20, 0.65], [0.95, 0.80, 0.10], [0.95, 0.95, 0.95]])

# District types along the path: what a few hundred metres of street look like.
CITY, SUBURB, PARK, INDUSTRIAL = range(4)


def _densify(points: np.ndarray, step: float) -> np.ndarray:
    """Insert points so consecutive ones are at most ``step`` apart; repeated points are dropped."""
    keep = np.r_[True, np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-3]
    p = points[keep]
    out = [p[:1]]
    for a, b in zip(p[:-1], p[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def _heights_along(ground_xyz: np.ndarray, dense_xy: np.ndarray) -> np.ndarray:
    """Height of the path's ground at densified path points (nearest original sample)."""
    _, j = cKDTree(ground_xyz[:, :2]).query(dense_xy)
    return ground_xyz[j, 2]


def build_ground_map(ground_xyz: np.ndarray, margin: float, resolution: float = 0.25) -> GroundMap:
    """Nearest-path-sample raster covering the path's bounding box plus ``margin`` metres."""
    dense = _densify(ground_xyz[:, :2], 0.5)
    if len(dense) < 2:
        dense = np.vstack([dense, dense[-1] + [0.5, 0.0]])
    tang = np.gradient(dense, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))]
    lo = dense.min(axis=0) - margin
    hi = dense.max(axis=0) + margin
    W, H = np.ceil((hi - lo) / resolution).astype(int) + 1
    seeds = np.full((H, W), -1, dtype=np.int32)
    ij = np.floor((dense - lo) / resolution).astype(int)
    # Later samples overwrite earlier ones in the same cell; a fixed order keeps it deterministic.
    seeds[ij[:, 1], ij[:, 0]] = np.arange(len(dense), dtype=np.int32)
    idx = np.zeros((2, H, W), dtype=np.int32)
    ndimage.distance_transform_edt(seeds < 0, return_distances=False, return_indices=True, indices=idx)
    nearest = seeds[idx[0], idx[1]]
    return GroundMap(lo, resolution, nearest, dense, tang, arc)


class _Footprints:
    """Occupancy raster (0.5 m cells) of every footprint placed, so objects never overlap each other."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, res: float = 0.5):
        self.lo, self.res = lo, res
        shape = (np.ceil((hi - lo) / res).astype(int) + 1)[::-1]
        self.occ = np.zeros(shape, dtype=bool)

    def _cells(self, center, length, width, yaw):
        r = 0.5 * np.hypot(length, width)
        x0, y0 = np.floor((np.asarray(center) - r - self.lo) / self.res).astype(int)
        x1, y1 = np.ceil((np.asarray(center) + r - self.lo) / self.res).astype(int)
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.occ.shape[1] - 1), min(y1, self.occ.shape[0] - 1)
        if x1 < x0 or y1 < y0:
            return None
        gx, gy = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        px = self.lo[0] + (gx + 0.5) * self.res - center[0]
        py = self.lo[1] + (gy + 0.5) * self.res - center[1]
        c, s = np.cos(yaw), np.sin(yaw)
        u, v = c * px + s * py, -s * px + c * py
        inside = (np.abs(u) <= length / 2 + self.res) & (np.abs(v) <= width / 2 + self.res)
        return gy[inside], gx[inside]

    def free(self, center, length, width, yaw) -> bool:
        cells = self._cells(center, length, width, yaw)
        return cells is not None and not self.occ[cells].any()

    def mark(self, center, length, width, yaw) -> None:
        cells = self._cells(center, length, width, yaw)
        if cells is not None:
            self.occ[cells] = True


def _rect_points(center, length, width, yaw, n: int = 5) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, n) * length, np.linspace(-0.5, 0.5, n) * width)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([center[0] + c * u.ravel() - s * v.ravel(), center[1] + s * u.ravel() + c * v.ravel()], axis=1)


def build_town(ground_xyz: np.ndarray, seed: int, epochs: int = 3, flat: bool = False) -> Scene:
    """Build a town along a driven path.

    Parameters
    ----------
    ground_xyz: (N, 3) ground points under the vehicle, scene frame, metres, in driving order.
    seed: town seed (layout, sizes, colours, parked cars).
    epochs: number of parked-car layouts; frame i of n sees layout ``epoch_of(i, n, epochs)``.
    flat: keep the terrain exactly flat away from the road too (test scenes).

    Only a corridor of about 90 m around the path gets geometry: the LiDAR reaches 120 m but
    buildings along the street hide almost everything behind them. Every step draws from the
    town's one generator in this order, so a seed always gives the same town.
    """
    site = _TownSite.along(ground_xyz, seed)
    _add_terrain(site, flat)
    site.plan_districts()
    _add_buildings(site)
    _add_lamp_posts(site)
    _add_signs(site)
    _add_trees(site)
    _add_fences(site)
    slots = _parking_slots(site)
    dynamic = [_parked_cars(site.objects, slots, seed, e) for e in range(epochs)]
    return Scene.from_builder(site.static, dynamic=dynamic, ground=site.gmap, objects=site.objects)


@dataclass
class _TownSite:
    """What the steps of `build_town` share: the path, its ground, the generator and the footprints taken."""

    rng: np.random.Generator
    gmap: GroundMap
    dense: np.ndarray  # (M, 2) path samples of the ground map
    dense_z: np.ndarray  # (M,) ground height under each
    tree: cKDTree  # over ``dense``
    lo: np.ndarray  # corner of the corridor's bounding box
    hi: np.ndarray
    margin: float
    occ: _Footprints
    objects: MeshBuilder  # object records for every part of the scene, static and dynamic
    cuts: list = field(default_factory=list)  # arc lengths where a district starts
    district_of_cut: np.ndarray | None = None

    @classmethod
    def along(cls, ground_xyz: np.ndarray, seed: int, margin: float = 90.0) -> _TownSite:
        rng = np.random.default_rng([int(seed), 0x70FA])
        ground_xyz = np.asarray(ground_xyz, dtype=np.float64)
        gmap = build_ground_map(ground_xyz, margin=margin)
        dense = gmap.positions
        dense_z = _heights_along(ground_xyz, dense)
        lo, hi = dense.min(axis=0) - margin, dense.max(axis=0) + margin
        return cls(rng, gmap, dense, dense_z, cKDTree(dense), lo, hi, margin, _Footprints(lo, hi), MeshBuilder())

    @property
    def static(self) -> MeshBuilder:
        return self.objects

    @property
    def total(self) -> float:
        return self.gmap.arclength[-1]

    def ground_z(self, xy) -> float:
        dd, kk = self.tree.query(np.atleast_2d(xy), k=6)
        ww = 1.0 / np.maximum(dd, 0.5) ** 2
        return float(((ww * self.dense_z[kk]).sum(axis=1) / ww.sum(axis=1)).min())

    def clear_of_path(self, points, clearance) -> bool:
        return bool(self.tree.query(points)[0].min() > clearance)

    def plan_districts(self) -> None:
        """District along the path: changes every 60-160 m so that places differ in character."""
        cuts, s = [0.0], 0.0
        while s < self.total:
            s += self.rng.uniform(60, 160)
            cuts.append(s)
        self.cuts = cuts
        self.district_of_cut = self.rng.choice(4, size=len(cuts), p=[0.4, 0.3, 0.15, 0.15])

    def district(self, s_val) -> int:
        return int(self.district_of_cut[np.searchsorted(self.cuts, s_val, side="right") - 1])

    def pose_at(self, s_val):
        j = int(np.clip(np.searchsorted(self.gmap.arclength, s_val), 0, len(self.dense) - 1))
        return self.dense[j], self.gmap.tangents[j]


def _add_terrain(site: _TownSite, flat: bool) -> None:
    """Terrain: a 2 m height field; under and near the road it follows the path's ground heights
    (inverse-distance weights of nearby samples, so crossings and loops meet smoothly), further
    out it rolls gently so that the skyline is not a perfect plane."""
    rng, static, tree, dense_z = site.rng, site.static, site.tree, site.dense_z
    lo, hi, margin = site.lo, site.hi, site.margin
    step = 2.0
    gx = np.arange(lo[0], hi[0] + step, step)
    gy = np.arange(lo[1], hi[1] + step, step)
    XX, YY = np.meshgrid(gx, gy)
    pts = np.stack([XX.ravel(), YY.ravel()], axis=1)
    dist, nn = tree.query(pts, k=6)
    w = 1.0 / np.maximum(dist, 0.5) ** 2
    base = (w * dense_z[nn]).sum(axis=1) / w.sum(axis=1)
    d0 = dist[:, 0]
    if flat:
        hills = np.zeros_like(d0)
    else:
        phase = rng.uniform(0, 2 * np.pi, 4)
        hills = np.sin(XX.ravel() / 37.0 + phase[0]) * np.sin(YY.ravel() / 29.0 + phase[1]) + 0.5 * np.sin(
            XX.ravel() / 13.0 + phase[2]
        ) * np.cos(YY.ravel() / 17.0 + phase[3])
        hills = 1.2 * hills * np.clip((d0 - 14.0) / 25.0, 0, 1)
    Z = (base + hills).reshape(XX.shape)
    # Terrain only within the corridor: cells further than the margin from every part of the path
    # would never be seen past the buildings, and a full bounding box of a looping route is mostly those.
    keep_cell = d0.reshape(XX.shape) < margin - 10.0
    ny, nx = XX.shape
    ii, jj = np.nonzero(keep_cell[:-1, :-1] | keep_cell[1:, 1:])
    vid = lambda i, j: i * nx + j  # noqa: E731
    a, b, c, d = vid(ii, jj), vid(ii, jj + 1), vid(ii + 1, jj + 1), vid(ii + 1, jj)
    ground_obj = static.new_object(GROUND, (0.3, 0.3, 0.3))
    static.add_mesh(
        np.stack([XX.ravel(), YY.ravel(), Z.ravel()], axis=1),
        np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]),
        ground_obj,
    )


def _add_buildings(site: _TownSite) -> None:
    """Buildings, both sides, walking along the path."""
    rng, static, occ = site.rng, site.static, site.occ
    ground_z, clear_of_path, pose_at, total = site.ground_z, site.clear_of_path, site.pose_at, site.total
    district = site.district
    for side in (-1.0, 1.0):
        s = rng.uniform(0, 8)
        while s < total:
            kind = district(s)
            if kind == PARK:
                s += rng.uniform(10, 30)
                continue
            if kind == CITY:
                L, D, Hh, setback, gap = (
                    rng.uniform(10, 28),
                    rng.uniform(10, 18),
                    rng.uniform(10, 28),
                    rng.uniform(9, 11),
                    rng.uniform(0, 3),
                )
            elif kind == SUBURB:
                L, D, Hh, setback, gap = (
                    rng.uniform(8, 13),
                    rng.uniform(8, 11),
                    rng.uniform(5, 8),
                    rng.uniform(11, 16),
                    rng.uniform(4, 12),
                )
            else:
                L, D, Hh, setback, gap = (
                    rng.uniform(25, 50),
                    rng.uniform(15, 30),
                    rng.uniform(6, 12),
                    rng.uniform(12, 20),
                    rng.uniform(3, 15),
                )
            p, t = pose_at(s + L / 2)
            nrm = np.array([-t[1], t[0]]) * side
            center = p + nrm * (setback + D / 2)
            yaw = float(np.arctan2(t[1], t[0]))
            if occ.free(center, L, D, yaw) and clear_of_path(_rect_points(center, L, D, yaw), setback - 1.0):
                occ.mark(center, L, D, yaw)
                z0 = ground_z(_rect_points(center, L, D, yaw, 3)) - 0.3
                wall = PALETTE_WALL[rng.integers(len(PALETTE_WALL))] * rng.uniform(0.85, 1.1)
                floor_h = rng.uniform(2.8, 3.6)
                # params: floor height, window pitch, window width share, window height share,
                # shop ground floor (0/1), LiDAR reflectance, pattern phase, window tint
                params = (
                    floor_h,
                    rng.uniform(1.8, 3.5),
                    rng.uniform(0.35, 0.7),
                    rng.uniform(0.35, 0.65),
                    float(kind == CITY and rng.random() < 0.6),
                    rng.uniform(0.2, 0.55),
                    rng.uniform(0, 10),
                    rng.uniform(0, 1),
                )
                obj = static.new_object(FACADE, np.clip(wall, 0, 1), params, (center[0], center[1], yaw, z0))
                static.add_box(obj, center, z0, (L, D, Hh + 0.3), yaw)
                if kind == SUBURB and rng.random() < 0.8:
                    roof = static.new_object(
                        FACADE,
                        PALETTE_ROOF[rng.integers(len(PALETTE_ROOF))],
                        (100.0, 100.0, 0, 0, 0, 0.3, 0, 0),
                        (center[0], center[1], yaw, z0),
                    )
                    static.add_gable(roof, center, z0 + Hh + 0.3, (L + 0.6, D + 0.6, rng.uniform(2, 4)), yaw)
            s += L + gap


def _add_lamp_posts(site: _TownSite) -> None:
    """Street furniture: lamp posts on one side (the side changes every 300 m)."""
    rng, static, occ = site.rng, site.static, site.occ
    ground_z, clear_of_path, pose_at, total = site.ground_z, site.clear_of_path, site.pose_at, site.total
    s = rng.uniform(0, 10)
    while s < total:
        p, t = pose_at(s)
        side = 1.0 if (int(s // 300) % 2) else -1.0
        nrm = np.array([-t[1], t[0]]) * side
        q = p + nrm * rng.uniform(6.0, 6.8)
        if occ.free(q, 0.6, 0.6, 0.0) and clear_of_path(q[None], 5.0):
            occ.mark(q, 0.6, 0.6, 0.0)
            obj = static.new_object(POLE, (0.45, 0.46, 0.48), (0, 0, 0, 0, 0, 0.45))
            h = rng.uniform(6, 8.5)
            z = ground_z(q)
            static.add_cylinder(obj, q, z - 0.2, 0.12, h, sides=6)
            static.add_box(obj, q - nrm * 0.8, z + h - 0.4, (0.3, 1.8, 0.2), float(np.arctan2(nrm[1], nrm[0])))
        s += rng.uniform(22, 40)


def _add_signs(site: _TownSite) -> None:
    """Street furniture: signs now and then, either side."""
    rng, static, occ = site.rng, site.static, site.occ
    ground_z, clear_of_path, pose_at, total = site.ground_z, site.clear_of_path, site.pose_at, site.total
    s = rng.uniform(0, 30)
    while s < total:
        p, t = pose_at(s)
        side = rng.choice([-1.0, 1.0])
        nrm = np.array([-t[1], t[0]]) * side
        q = p + nrm * rng.uniform(5.8, 6.5)
        if occ.free(q, 0.5, 0.5, 0.0) and clear_of_path(q[None], 5.0):
            occ.mark(q, 0.5, 0.5, 0.0)
            z = ground_z(q)
            pole = static.new_object(POLE, (0.55, 0.55, 0.57), (0, 0, 0, 0, 0, 0.4))
            static.add_cylinder(pole, q, z - 0.2, 0.05, 2.6, sides=6)
            sign = static.new_object(SIGN, PALETTE_SIGN[rng.integers(len(PALETTE_SIGN))], (0, 0, 0, 0, 0, 0.95))
            static.add_box(sign, q, z + 2.0, (0.08, 0.7, 0.7), float(np.arctan2(t[1], t[0])))
        s += rng.uniform(40, 120)


def _add_trees(site: _TownSite) -> None:
    """Street furniture: trees where the district has them."""
    rng, static, occ = site.rng, site.static, site.occ
    ground_z, clear_of_path, pose_at, total = site.ground_z, site.clear_of_path, site.pose_at, site.total
    district = site.district
    s = rng.uniform(0, 5)
    while s < total:
        kind = district(s)
        p, t = pose_at(s)
        if kind in (SUBURB, PARK) or (kind == CITY and rng.random() < 0.3):
            for side in (-1.0, 1.0):
                nrm = np.array([-t[1], t[0]]) * side
                off = rng.uniform(6.5, 8.0) if kind != PARK or rng.random() < 0.5 else rng.uniform(9, 30)
                q = p + nrm * off + t * rng.uniform(-2, 2)
                if occ.free(q, 1.0, 1.0, 0.0) and clear_of_path(q[None], 5.5):
                    occ.mark(q, 1.2, 1.2, 0.0)
                    _add_tree(static, rng, q, ground_z(q))
        s += rng.uniform(7, 15) if kind != CITY else rng.uniform(12, 30)


def _add_fences(site: _TownSite) -> None:
    """Fences and hedges along parks and industry: long low surfaces at the sidewalk's edge."""
    rng, static, occ = site.rng, site.static, site.occ
    ground_z, clear_of_path, pose_at, total = site.ground_z, site.clear_of_path, site.pose_at, site.total
    district = site.district
    s = 0.0
    while s < total:
        kind = district(s)
        if kind in (PARK, INDUSTRIAL) and rng.random() < 0.6:
            length = rng.uniform(10, 30)
            p, t = pose_at(s + length / 2)
            side = rng.choice([-1.0, 1.0])
            nrm = np.array([-t[1], t[0]]) * side
            q = p + nrm * 8.6
            yaw = float(np.arctan2(t[1], t[0]))
            if occ.free(q, length, 0.3, yaw) and clear_of_path(_rect_points(q, length, 0.3, yaw), 7.5):
                occ.mark(q, length, 0.3, yaw)
                hedge = rng.random() < 0.5
                obj = static.new_object(
                    FOLIAGE if hedge else FENCE,
                    (0.12, 0.30, 0.08) if hedge else (0.55, 0.52, 0.45),
                    (0, 0, 0, 0, 0, 0.3),
                    (q[0], q[1], yaw, 0.0),
                )
                static.add_box(obj, q, ground_z(q) - 0.2, (length, 0.4 if hedge else 0.08, rng.uniform(1.0, 1.8)), yaw)
            s += length + rng.uniform(5, 20)
        else:
            s += 20.0


def _parking_slots(site: _TownSite) -> list:
    """Parking slots along the street: (position, yaw, tangent, ground height) each, footprints taken.

    Each slot holds a car in some epochs, a different one in others (`_parked_cars`), so a street
    looks different when it is driven again.
    """
    rng, occ = site.rng, site.occ
    ground_z, clear_of_path, pose_at, total = site.ground_z, site.clear_of_path, site.pose_at, site.total
    district = site.district
    slots = []
    s = rng.uniform(0, 6)
    while s < total:
        kind = district(s)
        if kind != PARK:
            for side in (-1.0, 1.0):
                p, t = pose_at(s)
                nrm = np.array([-t[1], t[0]]) * side
                q = p + nrm * 4.3
                yaw = float(np.arctan2(t[1], t[0]))
                if occ.free(q, 4.6, 2.0, yaw) and clear_of_path(_rect_points(q, 4.6, 2.0, yaw), PATH_CLEARANCE):
                    occ.mark(q, 5.2, 2.0, yaw)
                    slots.append((q, yaw, t, ground_z(q)))
        s += rng.uniform(5.5, 7.5)
    return slots


def _parked_cars(objects: MeshBuilder, slots: list, seed: int, e: int) -> MeshBuilder:
    """Epoch ``e``'s parked cars (a generator of its own per epoch); their records go into ``objects``."""
    erng = np.random.default_rng([int(seed), 0xCA75, e])
    dyn = _SharedRecords(objects)
    for q, yaw, t, z in slots:
        if erng.random() < 0.55:
            shift = t * erng.uniform(-0.6, 0.6)
            _add_car(dyn, erng, q + shift, z, yaw + erng.uniform(-0.05, 0.05))
    return dyn


class _SharedRecords(MeshBuilder):
    """A mesh builder whose object records go into another builder (ids unique across epochs)."""

    def __init__(self, records: MeshBuilder):
        super().__init__()
        self._records = records

    def new_object(self, *a, **k) -> int:
        return self._records.new_object(*a, **k)


def _add_tree(b: MeshBuilder, rng, q, z) -> None:
    h = rng.uniform(2.0, 3.5)
    trunk = b.new_object(TRUNK, np.array([0.30, 0.22, 0.15]) * rng.uniform(0.8, 1.2), (0, 0, 0, 0, 0, 0.3))
    b.add_cylinder(trunk, q, z - 0.2, rng.uniform(0.12, 0.25), h + 0.6, sides=6)
    green = np.array([0.12, 0.28, 0.08]) * rng.uniform(0.7, 1.3) + rng.uniform(-0.03, 0.03, 3)
    crown = b.new_object(FOLIAGE, np.clip(green, 0, 1), (0, 0, 0, 0, 0, rng.uniform(0.25, 0.45)))
    r = rng.uniform(1.5, 3.2)
    b.add_blob(crown, (q[0], q[1], z + h + r * 0.8), (r, r, r * rng.uniform(0.9, 1.4)), rng)


def _add_car(b: MeshBuilder, rng, q, z, yaw) -> None:
    length, width = rng.uniform(3.9, 4.7), rng.uniform(1.7, 1.9)
    color = PALETTE_CAR[rng.integers(len(PALETTE_CAR))]
    body = b.new_object(CAR_BODY, color, (0, 0, 0, 0, 0, rng.uniform(0.15, 0.6)), (q[0], q[1], yaw, z))
    b.add_box(body, q, z + 0.2, (length, width, 0.8), yaw)
    glass = b.new_object(CAR_GLASS, (0.05, 0.06, 0.08), (0, 0, 0, 0, 0, 0.05), (q[0], q[1], yaw, z))
    back = rng.uniform(-0.4, 0.0)
    c, s = np.cos(yaw), np.sin(yaw)
    b.add_box(glass, (q[0] + c * back, q[1] + s * back), z + 1.0, (length * 0.55, width * 0.9, 0.5), yaw)


def epoch_of(frame: int, frames: int, epochs: int) -> int:
    """Parked-car layout seen by ``frame`` of ``frames``: consecutive equal time slices."""
    return min(epochs - 1, int(frame) * epochs // max(int(frames), 1))
