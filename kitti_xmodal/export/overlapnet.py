"""OverlapNet's ground truth and input images, computed the way PRBonn/OverlapNet computes them.

OverlapNet (Chen et al., RSS 2020) trains on, per sequence folder: ``depth/``, ``normal/`` (and
optionally ``intensity/``) images of each scan, and npz files of [current frame, reference
frame, overlap, yaw bin] rows. Its own scripts make them as follows (data_spec.md §8.2 has the
side-by-side table with the store's `lidar_overlap`, §3.6):

- **Projection** of a raw scan (every point, not one return per pixel): points with
  0 < r < ``max_range`` (50 m) kept; col = ⌊½(−atan2(y, x)/π + 1)·W⌋ and
  row = ⌊(1 − (asin(z/r) + |fov_down|)/fov)·H⌋, fov = |fov_up| + |fov_down|, both **clipped**
  into the image (a return above +3° lands in row 0); the nearest point wins a pixel; −1 = none.
  64 × 900, +3° / −25° by default. The images are projected from the float32 scan as read
  from the ``.bin``; the overlap from float64 points (OverlapNet's ``load_vertex``), as there.
- **Overlap** of current frame c with reference frame r: every raw point of scan r is moved
  into LiDAR c (T_W_Lr, then T_W_Lc⁻¹) and projected; a pixel matches when the moved image has a
  return there and |moved − D_c| < 1 m (an empty D_c pixel, −1, never matches); overlap =
  matches / pixels of D_c with a return. Every frame is paired with every frame, itself
  included.
- **Yaw**: the z angle of the Slabaugh Euler decomposition of T_Lc_Lr's rotation, binned as
  ⌊−yaw/π · B/2⌋ + B/2 (B = 360, the orientation head's width).
- **Poses** in the LiDAR frame: Tr⁻¹ · P₀⁻¹ · P_i · Tr from the camera-0 poses file and the
  sequence's ``calib.txt`` (P₀ its first pose).
- **Normals** (``normal/``): at a pixel p with returns at p, at its right neighbour u (columns
  wrap) and at the pixel below v, the unit vector of (v − p)/|v − p| × (u − p)/|u − p|; −1 in
  all three channels elsewhere, and in the bottom row.

This module is an independent implementation of those rules; ``tests/test_export_overlapnet.py``
checks it against a second one written as OverlapNet's scripts loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from ..errors import InputError, StoreError
from ..progress import Bars

#: A moved pixel matches the current one within this many metres (fixed in OverlapNet).
MATCH_THRESHOLD = 1.0
YAW_BINS = 360
EMPTY = -1.0
#: Overlap bins of OverlapNet's ``normalize_data``: the five below 0.5 are resampled to the size
#: of [0.4, 0.5); the rest are kept as they are.
BALANCE_EDGES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


@dataclass(frozen=True)
class Projection:
    """OverlapNet's range-image parameters (its ``range_projection`` defaults)."""

    height: int = 64
    width: int = 900
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0
    max_range: float = 50.0

    def __post_init__(self):
        if self.height < 1 or self.width < 1:
            raise ValueError(f"range image size {self.height}x{self.width} must be at least 1x1")
        # OverlapNet spans the rows by |fov_up| + |fov_down| and offsets by |fov_down|: the same as
        # fov_up - fov_down only when the span contains the horizon, so that is required.
        if not (self.fov_down_deg <= 0.0 <= self.fov_up_deg and self.fov_up_deg > self.fov_down_deg):
            raise ValueError(
                f"fov_up={self.fov_up_deg}, fov_down={self.fov_down_deg}: need fov_down <= 0 <= fov_up, fov_up > fov_down"
            )
        if not self.max_range > 0:
            raise ValueError(f"max_range={self.max_range} must be > 0")

    def angles(self) -> tuple[float, float]:
        """(|fov_down|, fov) in radians, as OverlapNet forms them (Python floats)."""
        up = self.fov_up_deg / 180.0 * math.pi
        down = self.fov_down_deg / 180.0 * math.pi
        return abs(down), abs(down) + abs(up)


DEFAULT = Projection()


def _pixels(xyz: np.ndarray, depth: np.ndarray, proj: Projection) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of points kept by the range limit, in the dtype of ``xyz`` (float32 stays float32:
    Python-float constants do not widen NumPy arrays)."""
    abs_down, fov = proj.angles()
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    col = np.floor(0.5 * (-np.arctan2(y, x) / np.pi + 1.0) * proj.width)
    row = np.floor((1.0 - (np.arcsin(z / depth) + abs_down) / fov) * proj.height)
    return (
        np.clip(row, 0, proj.height - 1).astype(np.int64),
        np.clip(col, 0, proj.width - 1).astype(np.int64),
    )


def project_scan(points: np.ndarray, proj: Projection = DEFAULT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OverlapNet's images of one scan: (range (H, W), vertex (H, W, 3), intensity (H, W)), float32,
    −1 where no point lands. ``points``: (N, 4) [x, y, z, reflectance] (N, 3 gives intensity −1)."""
    pts = np.asarray(points)
    xyz = pts[:, :3]
    depth = np.sqrt(np.add.reduce(xyz * xyz, axis=1))  # the reduction np.linalg.norm(axis=1) does
    keep = (depth > 0) & (depth < proj.max_range)
    pts, xyz, depth = pts[keep], xyz[keep], depth[keep]
    row, col = _pixels(xyz, depth, proj)
    pix = row * proj.width + col
    order = np.lexsort((depth, pix))  # by pixel, nearest first
    first = np.ones(len(order), bool)
    first[1:] = pix[order[1:]] != pix[order[:-1]]
    win = order[first]
    n = proj.height * proj.width
    rng = np.full(n, EMPTY, np.float32)
    vertex = np.full((n, 3), EMPTY, np.float32)
    intensity = np.full(n, EMPTY, np.float32)
    rng[pix[win]] = depth[win]
    vertex[pix[win]] = xyz[win]
    if pts.shape[1] > 3:
        intensity[pix[win]] = pts[win, 3]
    shape = (proj.height, proj.width)
    return rng.reshape(shape), vertex.reshape(*shape, 3), intensity.reshape(shape)


def normal_image(rng: np.ndarray, vertex: np.ndarray) -> np.ndarray:
    """OverlapNet's normal image (H, W, 3) float32 from a range image and its vertex image."""
    h, w = rng.shape
    out = np.full((h, w, 3), EMPTY, np.float32)
    p, v = vertex[:-1], vertex[1:]
    u = np.roll(vertex, -1, axis=1)[:-1]
    ok = (rng[:-1] > 0) & (np.roll(rng, -1, axis=1)[:-1] > 0) & (rng[1:] > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        du, dv = u - p, v - p
        un = du / np.sqrt(np.add.reduce(du * du, axis=-1))[..., None]
        vn = dv / np.sqrt(np.add.reduce(dv * dv, axis=-1))[..., None]
        n = np.cross(vn, un)
        norm = np.sqrt(np.add.reduce(n * n, axis=-1))
        ok &= norm > 0  # coincident neighbours give NaN, which fails this too
        out[:-1][ok] = (n / norm[..., None])[ok]
    return out


def yaw_of(R: np.ndarray) -> np.ndarray:
    """Yaw (radians) of rotation matrices (..., 3, 3), Slabaugh's decomposition as OverlapNet's
    ``euler_angles_from_rotation_matrix``: 0 at gimbal lock (R₂₀ = ±1), else
    atan2(R₁₀/cos θ, R₀₀/cos θ) with θ = −asin(R₂₀)."""
    R = np.asarray(R, np.float64)
    r20 = R[..., 2, 0]
    lock = (np.abs(r20 + 1.0) <= 1e-8 + 1e-5) | (np.abs(r20 - 1.0) <= 1e-8 + 1e-5)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.cos(-np.arcsin(np.clip(r20, -1.0, 1.0)))
        yaw = np.arctan2(R[..., 1, 0] / c, R[..., 0, 0] / c)
    return np.where(lock, 0.0, yaw)


def yaw_bin(yaw: np.ndarray, bins: int = YAW_BINS) -> np.ndarray:
    """OverlapNet's bin ⌊−yaw/π · bins/2⌋ + bins/2, wrapped into 0..bins−1 (its formula gives
    ``bins`` for yaw = −π exactly, the direction of bin 0)."""
    from ..store.export import overlapnet_yaw_index

    return overlapnet_yaw_index(yaw, bins)


def lidar_poses(poses_cam0: np.ndarray, first_pose: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """T_W_L as OverlapNet forms them: Tr⁻¹ · P₀⁻¹ · P_i · Tr (P₀ the poses file's first pose)."""
    T_velo_cam = np.linalg.inv(Tr)
    head = T_velo_cam @ np.linalg.inv(first_pose)
    return np.stack([head @ P @ Tr for P in np.asarray(poses_cam0, np.float64)])


@njit(cache=True)
def _range_image(x, y, z, height, width, abs_down, fov, max_range):
    """OverlapNet's range image (height, width) of float64 points, nearest per pixel, −1 = none;
    float32 like its images (the nearest is chosen in float64: rounding keeps the order)."""
    out = np.full((height, width), -1.0)
    for k in range(x.shape[0]):
        d = math.sqrt(x[k] * x[k] + y[k] * y[k] + z[k] * z[k])
        if not (d > 0.0 and d < max_range):
            continue
        col = math.floor(0.5 * (-math.atan2(y[k], x[k]) / math.pi + 1.0) * width)
        row = math.floor((1.0 - (math.asin(z[k] / d) + abs_down) / fov) * height)
        c = min(max(int(col), 0), width - 1)
        r = min(max(int(row), 0), height - 1)
        if out[r, c] < 0.0 or d < out[r, c]:
            out[r, c] = d
    return out.astype(np.float32)


def _homogeneous(xyz: np.ndarray) -> np.ndarray:
    out = np.ones((len(xyz), 4))
    out[:, :3] = xyz
    return out


@njit(cache=True)
def _matches(current, moved, threshold):
    n = 0
    for i in range(current.shape[0]):
        for j in range(current.shape[1]):
            m = moved[i, j]
            if m > 0.0 and abs(m - current[i, j]) < threshold:
                n += 1
    return n


def overlap_matrix(
    load_xyz: Callable[[int], np.ndarray],
    poses_L: np.ndarray,
    current: Sequence[int],
    proj: Projection = DEFAULT,
    progress: Callable[[int], None] | None = None,
    scratch: Path | None = None,
    name_of: Callable[[int], str | Path] = str,
) -> np.ndarray:
    """(len(current), N) OverlapNet overlaps of each current frame (indices into the N frames)
    with every frame. ``load_xyz(i)``: frame i's raw points (M, 3); ``poses_L``: (N, 4, 4) T_W_L.

    OverlapNet's range images are float32 whatever the points' precision, so pixels and ranges are
    computed in float64 and the ranges compared in float32, as there.

    Each scan is read twice in all: once for the current images (kept in a memmap
    under ``scratch`` when given), then once as the reference of every current frame. A pair
    whose reference scan cannot reach within ``max_range`` of the current LiDAR (its origin
    farther than its farthest point plus ``max_range``) has no moved return: overlap 0, skipped.
    """
    abs_down, fov = proj.angles()
    n, nc = len(poses_L), len(current)
    shape = (nc, proj.height, proj.width)
    cur: np.ndarray  # a memmap under `scratch`, else in memory
    if scratch is not None:
        cur = np.lib.format.open_memmap(Path(scratch) / "current_range.npy", "w+", np.float32, shape)
    else:
        cur = np.empty(shape, np.float32)
    valid = np.empty(nc, np.int64)
    for k, i in enumerate(current):
        xyz = load_xyz(i)
        cur[k] = _range_image(xyz[:, 0], xyz[:, 1], xyz[:, 2], proj.height, proj.width, abs_down, fov, proj.max_range)
        valid[k] = int(np.count_nonzero(cur[k] > 0))
        if valid[k] == 0:
            raise InputError(name_of(i), f"no return within {proj.max_range} m: OverlapNet's overlap is undefined")
    inv_cur = np.stack([np.linalg.inv(poses_L[i]) for i in current])
    out = np.zeros((nc, n), np.float64)
    for j in range(n):
        xyz = load_xyz(j)
        reach = float(np.sqrt((xyz * xyz).sum(1)).max()) + proj.max_range + 1.0
        origin = inv_cur[:, :3, :3] @ poses_L[j][:3, 3] + inv_cur[:, :3, 3]
        near = np.flatnonzero(np.linalg.norm(origin, axis=1) < reach)
        if len(near):
            # Moved as OverlapNet moves them: homogeneous points, to the world, then into the
            # current frame, two matrix products (the same BLAS rounding, so a point on a pixel
            # boundary, or a (0, 0, 0) point that moves to ~1e-15 m, lands where it does there).
            world = poses_L[j].dot(_homogeneous(xyz).T)
        for k in near.tolist():
            m = inv_cur[k].dot(world)
            moved = _range_image(m[0], m[1], m[2], proj.height, proj.width, abs_down, fov, proj.max_range)
            out[k, j] = _matches(cur[k], moved, MATCH_THRESHOLD) / valid[k]
        if progress is not None:
            progress(1)
    return out


def mapping_rows(
    overlaps: np.ndarray, poses_L: np.ndarray, current: Sequence[int], frame_ids: np.ndarray, bins: int = YAW_BINS
) -> np.ndarray:
    """(len(current)·N, 4) float64 rows [current frame id, reference frame id, overlap, yaw bin],
    current-major, references in frame order (OverlapNet's ``com_overlap_yaw`` per current frame)."""
    n = len(poses_L)
    rows = np.zeros((len(current) * n, 4), np.float64)
    for k, i in enumerate(current):
        rel = np.linalg.inv(poses_L[i]) @ poses_L
        s = slice(k * n, (k + 1) * n)
        rows[s, 0] = frame_ids[i]
        rows[s, 1] = frame_ids
        rows[s, 2] = overlaps[k]
        rows[s, 3] = yaw_bin(yaw_of(rel[:, :3, :3]), bins)
    return rows


def balance(rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """OverlapNet's ``normalize_data``: the pairs of each overlap bin below 0.5 ([0, 0.1), …,
    [0.4, 0.5)) drawn with replacement to as many as [0.4, 0.5) holds; the bins from 0.5 up
    (the last, [0.9, 1], closed) kept whole. Raises ValueError when a lower bin is empty but
    [0.4, 0.5) is not (OverlapNet's own fails there too)."""
    ov = rows[:, 2]
    edges = (*BALANCE_EDGES, math.inf)
    parts = [
        rows[(ov >= lo) & (ov < hi) if hi != math.inf else (ov >= lo) & (ov <= 1.0)] for lo, hi in zip(edges, edges[1:])
    ]
    target = len(parts[4])
    for b in range(5):
        if len(parts[b]) == 0 and target > 0:
            raise ValueError(
                f"no pair has an overlap in [{BALANCE_EDGES[b]:.1f}, {BALANCE_EDGES[b] + 0.1:.1f}), so the "
                f"balancing cannot draw {target} from it (export more frames, or without --balance)"
            )
        parts[b] = parts[b][rng.integers(0, len(parts[b]), target)] if target else parts[b][:0]
    return np.concatenate(parts)


def write_ground_truth(
    folder: Path, full: np.ndarray, train_pool: np.ndarray, seq_dir: str, val_fraction: float, seed: int
):
    """``folder/{train_set,validation_set,ground_truth_overlap_yaw}.npz`` in OverlapNet's layout
    (``overlaps`` (n, 4) float64, ``seq`` (n, 2) object array of the sequence folder name):
    a seeded random ``val_fraction`` of ``train_pool`` for validation, the rest for training, and
    ``full`` as the complete mapping. Returns (n_train, n_validation)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction={val_fraction} must lie in [0, 1)")
    order = np.random.default_rng(seed).permutation(len(train_pool))
    n_val = int(len(train_pool) * val_fraction)
    val, train = train_pool[np.sort(order[:n_val])], train_pool[np.sort(order[n_val:])]
    folder.mkdir(parents=True, exist_ok=True)
    for name, rows in (("train_set", train), ("validation_set", val), ("ground_truth_overlap_yaw", full)):
        seq = np.empty((len(rows), 2), dtype=object)
        seq[:] = seq_dir
        np.savez_compressed(folder / f"{name}.npz", overlaps=rows, seq=seq)
    return len(train), len(val)


def export_overlapnet_exact(
    store_path: str | Path,
    seq: str,
    out_dir: str | Path,
    root: str | Path,
    proj: Projection = DEFAULT,
    yaw_bins: int = YAW_BINS,
    every: int = 1,
    balanced: bool = False,
    val_fraction: float = 0.1,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """OverlapNet's whole ``data_root_folder`` entry for one KITTI odometry sequence, its way.

    Frames: those of the store's sequence with ``frame_ok``, read from ``root`` (the KITTI
    odometry root the store was made from: scans, ``calib.txt``, the poses file). Writes
    ``out_dir/<seq>/{depth,normal,intensity}/%06d.npy`` and ``ground_truth/*.npz``: every
    ``every``-th frame as the current frame, paired with every frame; with ``balanced`` the
    train / validation sets are drawn from OverlapNet's rebalanced pairs (`balance`, seeded),
    as its demo does; ``ground_truth_overlap_yaw.npz`` always holds every pair.
    """
    from ..readers.kitti import KittiOdometrySequence, load_poses, read_scan_file
    from ..store.reader import open_store
    from ._folder import staged_folder

    if every < 1:
        raise ValueError(f"every={every} must be >= 1")
    if yaw_bins < 2 or yaw_bins % 2:
        raise ValueError(f"yaw_bins={yaw_bins} must be an even number >= 2")
    if "/" in seq:
        raise InputError(Path(root), f"--root reads KITTI odometry scans; {seq} is another layout")
    q = open_store(store_path)[seq]
    ok = np.asarray(q["frame_ok"][:], bool)
    fid = np.asarray(q["frame_id"][:], np.int64)[ok]
    if len(fid) == 0:
        raise StoreError(f"{store_path}: sequence {seq} has no usable frame")
    reader = KittiOdometrySequence(root, seq, require_files=False)
    all_poses = load_poses(reader.poses_path)
    beyond = fid[fid >= len(all_poses)]
    if len(beyond):
        raise InputError(reader.poses_path, f"has no pose for frame {int(beyond[0])} of the store")
    poses_L = lidar_poses(all_poses[fid], all_poses[0], reader.calib.T_C0_L)
    paths = [reader.scan_path(int(f)) for f in fid]

    def load_xyz(i: int) -> np.ndarray:
        return read_scan_file(paths[i], check_coverage=False)[:, :3].astype(np.float64)

    current = list(range(0, len(fid), every))
    with Bars(progress) as bars, staged_folder(out_dir, seq, overwrite, "OverlapNet") as tmp:
        task = bars.add(f"OverlapNet {seq}", len(fid) * 2)

        def advance(n: int) -> None:
            bars.advance(task, n)

        for sub in ("depth", "normal", "intensity"):
            (tmp / sub).mkdir()
        for f, path in zip(fid, paths):
            rng, vertex, intensity = project_scan(read_scan_file(path, check_coverage=False), proj)
            np.save(tmp / "depth" / f"{int(f):06d}.npy", rng)
            np.save(tmp / "normal" / f"{int(f):06d}.npy", normal_image(rng, vertex))
            np.save(tmp / "intensity" / f"{int(f):06d}.npy", intensity)
            advance(1)
        ov = overlap_matrix(load_xyz, poses_L, current, proj, advance, scratch=tmp, name_of=lambda i: paths[i])
        (tmp / "current_range.npy").unlink()
        rows = mapping_rows(ov, poses_L, current, fid, yaw_bins)
        pool = balance(rows, np.random.default_rng(seed)) if balanced else rows
        n_train, n_val = write_ground_truth(tmp / "ground_truth", rows, pool, seq, val_fraction, seed)
    return {
        "dir": Path(out_dir) / seq,
        "frames": len(fid),
        "current": len(current),
        "pairs": len(rows),
        "train": n_train,
        "validation": n_val,
        "depth_shape": (proj.height, proj.width),
        "recomputed": True,
    }
