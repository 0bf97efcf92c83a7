"""Small KITTI-layout sequences for the tests and benchmarks (not a substitute for `synth`).

The scans come from an analytic ray-cast of a fixed world (a ground plane and vertical poles
along the route), so nearby frames see the same surfaces and the labels behave like real ones
(overlap high at the same place, falling with distance). Images are cheap deterministic patterns:
the labels never look at image content. Everything is seeded.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..readers.calib import format_odometry_calib

LIDAR_HEIGHT = 1.73  # metres above the ground, as on the KITTI car


def kitti_like_calib(image_width: int = 1241) -> tuple[list[np.ndarray], np.ndarray]:
    """P0..P3 and Tr shaped like KITTI odometry 00, scaled to an image of this width."""
    s = image_width / 1241.0
    K = np.array([[718.856 * s, 0, 607.1928 * s], [0, 718.856 * s, 185.2157 * s], [0, 0, 1]])
    P = []
    for tx in (0.0, -386.1448, 45.3776, -337.2877):  # baselines of cams 0..3 (fx·t), as in KITTI 00
        Pi = np.zeros((3, 4))
        Pi[:, :3] = K
        Pi[0, 3] = tx * s
        Pi[1, 3] = (-0.2 if tx == 45.3776 else 0.0) * s  # a small y offset, so cam0 vs cam2 mistakes show
        P.append(Pi)
    Tr = np.eye(4)
    Tr[:3, :3] = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # LiDAR x fwd -> camera z fwd
    Tr[:3, 3] = [-0.0119, -0.0540, -0.2921]
    return P, Tr


def straight_route(n: int, step: float = 1.5, revisit: bool = True) -> np.ndarray:
    """T_W_C0 poses: forward along camera z, then (if revisit) back along the same road."""
    T = np.tile(np.eye(4), (n, 1, 1))
    half = n // 2 if revisit else n
    for i in range(n):
        k = i if i < half else (n - 1 - i) + 0.5  # the way back is offset by half a step
        T[i, 2, 3] = k * step
        if i >= half:
            T[i, :3, :3] = np.diag([-1.0, 1.0, -1.0])  # facing back: a 180° turn about camera y
    return T


def make_world(route_xyz: np.ndarray, seed: int, spacing: float = 4.0) -> np.ndarray:
    """Poles (x, y, radius, height) in the ground plane's coordinates, on both sides of the route."""
    rng = np.random.default_rng(seed)
    pts = [route_xyz[0]]
    for p in route_xyz[1:]:
        if np.linalg.norm(p - pts[-1]) >= spacing:
            pts.append(p)
    poles = []
    for p in pts:
        for side in (-1.0, 1.0):
            off = side * rng.uniform(4.0, 12.0)
            poles.append((p[0] + rng.normal(0, 2.0), p[1] + off, rng.uniform(0.3, 1.5), rng.uniform(2.0, 8.0)))
    return np.asarray(poles, dtype=np.float64)


def raycast(
    T_W_L: np.ndarray,
    world: np.ndarray,
    frame_up: np.ndarray,
    ground_level: float,
    rays: tuple[int, int],
    rng: np.random.Generator,
    max_range: float = 80.0,
) -> np.ndarray:
    """HDL-64E-like scan (N, 4) float32 of the world, seen from LiDAR pose ``T_W_L``."""
    n_el, n_az = rays
    el = np.radians(np.linspace(2.0, -24.8, n_el))
    az = np.linspace(-np.pi, np.pi, n_az, endpoint=False) + rng.uniform(0, 2 * np.pi / n_az)
    E, A = np.meshgrid(el, az, indexing="ij")
    d_L = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    R, o = T_W_L[:3, :3], T_W_L[:3, 3]
    d = d_L @ R.T
    up = frame_up / np.linalg.norm(frame_up)
    e1 = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    h0 = float(o @ up) - ground_level  # height of the sensor above the ground
    dz = d @ up
    t = np.full(len(d), np.inf)
    down = dz < -1e-6
    t[down] = -h0 / dz[down]
    o2 = np.array([o @ e1, o @ e2])
    d2 = np.stack([d @ e1, d @ e2], -1)
    near = world[np.hypot(world[:, 0] - o2[0], world[:, 1] - o2[1]) < max_range]
    for cx, cy, r, height in near:
        f = o2 - (cx, cy)
        a = (d2**2).sum(1)
        b = 2 * (d2 @ f)
        c = f @ f - r * r
        disc = b * b - 4 * a * c
        hit = (disc > 0) & (a > 1e-12)
        th = np.full(len(d), np.inf)
        th[hit] = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
        z = h0 + th * dz
        th[(th <= 0) | (z < 0) | (z > height)] = np.inf
        t = np.minimum(t, th)
    keep = np.isfinite(t) & (t < max_range)
    t = t[keep] + rng.normal(0, 0.01, keep.sum())
    pts = d_L[keep] * t[:, None]
    refl = rng.uniform(0, 1, len(pts))
    return np.concatenate([pts, refl[:, None]], 1).astype(np.float32)


def pattern_image(height: int, width: int, i: int) -> np.ndarray:
    """A cheap RGB pattern that differs per frame (BGR order does not matter for a pattern)."""
    y, x = np.mgrid[0:height, 0:width]
    img = np.stack(
        [(x * 255 // max(1, width - 1)), (y * 255 // max(1, height - 1)), ((x // 16 + y // 16 + i) % 2) * 200], -1
    )
    return img.astype(np.uint8)


def write_sequence(
    root: str | Path,
    seq: str = "00",
    n: int = 12,
    poses_cam0: np.ndarray | None = None,
    seed: int = 0,
    image_size: tuple[int, int] = (188, 620),
    rays: tuple[int, int] = (64, 300),
    write_poses: bool = True,
) -> Path:
    """Write ``root/sequences/seq`` (velodyne, image_2, calib.txt, times.txt) and ``root/poses/seq.txt``."""
    root = Path(root)
    seq_dir = root / "sequences" / seq
    (seq_dir / "velodyne").mkdir(parents=True, exist_ok=True)
    (seq_dir / "image_2").mkdir(parents=True, exist_ok=True)
    T_W_C0 = straight_route(n) if poses_cam0 is None else np.asarray(poses_cam0)[:n]
    P, Tr = kitti_like_calib(image_size[1])
    (seq_dir / "calib.txt").write_text(format_odometry_calib(P, Tr))
    (seq_dir / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(len(T_W_C0))))
    T_W_L = T_W_C0 @ Tr
    up = T_W_L[0, :3, :3] @ np.array([0.0, 0.0, 1.0])
    ground = float(T_W_L[0, :3, 3] @ up) - LIDAR_HEIGHT
    e1 = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    route2 = np.stack([T_W_L[:, :3, 3] @ e1, T_W_L[:, :3, 3] @ e2], -1)
    world = make_world(route2, seed)
    rng = np.random.default_rng(seed + 1)
    for i in range(len(T_W_C0)):
        scan = raycast(T_W_L[i], world, up, ground, rays, rng)
        scan.tofile(seq_dir / "velodyne" / f"{i:06d}.bin")
        cv2.imwrite(str(seq_dir / "image_2" / f"{i:06d}.png"), pattern_image(*image_size, i))
    if write_poses:
        (root / "poses").mkdir(exist_ok=True)
        np.savetxt(root / "poses" / f"{seq}.txt", T_W_C0[:, :3, :].reshape(len(T_W_C0), 12), fmt="%.9e")
    return seq_dir


def link_sequence(
    root: str | Path, seq: str, poses_cam0: np.ndarray, scans: list[Path], images: list[Path], calib_text: str
) -> Path:
    """A KITTI-layout sequence along ``poses_cam0`` whose frames are hard links to a few sample files.

    For benchmarks of the pipeline (not of the labels' meaning): real-sized inputs at any length
    without the disk space of real copies.
    """
    root = Path(root)
    seq_dir = root / "sequences" / seq
    (seq_dir / "velodyne").mkdir(parents=True, exist_ok=True)
    (seq_dir / "image_2").mkdir(parents=True, exist_ok=True)
    (seq_dir / "calib.txt").write_text(calib_text)
    for i in range(len(poses_cam0)):
        for src, dst in (
            (scans[i % len(scans)], seq_dir / "velodyne" / f"{i:06d}.bin"),
            (images[i % len(images)], seq_dir / "image_2" / f"{i:06d}.png"),
        ):
            if not dst.exists():
                try:
                    os.link(src, dst)
                except OSError:  # another filesystem: fall back to a symlink
                    os.symlink(os.path.abspath(src), dst)
    (root / "poses").mkdir(exist_ok=True)
    np.savetxt(root / "poses" / f"{seq}.txt", np.asarray(poses_cam0)[:, :3, :].reshape(len(poses_cam0), 12), fmt="%.9e")
    return seq_dir


def assert_same_store(a, b) -> None:
    """Assert that two label stores hold the same sequences, arrays (NaN equal to NaN, as in the
    fill of arrays not computed) and sequence attributes: what "a resumed or repaired run equals
    a clean run" means."""
    from ..store import open_store, schema

    sa, sb = open_store(a), open_store(b)
    assert sa.sequences == sb.sequences
    for seq in sa.sequences:
        for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS):
            x, y = np.asarray(sa[seq][name][:]), np.asarray(sb[seq][name][:])
            assert x.shape == y.shape and x.dtype == y.dtype, name
            assert np.array_equal(x, y, equal_nan=True), f"{seq}/{name} differs"
        assert dict(sa[seq].attrs) == dict(sb[seq].attrs)


def write_kitti360_drive(
    root: str | Path,
    seq: str = "0000",
    n: int = 12,
    seed: int = 0,
    image_size: tuple[int, int] = (376, 1408),
    rays: tuple[int, int] = (64, 300),
    unposed: tuple[int, ...] = (),
    step: float = 1.5,
) -> Path:
    """A small drive in the KITTI-360 layout (`kitti_xmodal.readers.kitti360`) with the
    KITTI-360-like rig of `kitti_xmodal.synth.kitti360`, scans ray cast analytically as above.

    ``n`` posed frames along `straight_route`; ``unposed`` lists frame numbers that get a scan and
    an image (taken where the previous posed frame stood) but no pose, as where KITTI-360's car
    stands. Returns the root.
    """
    from ..readers.kitti360 import drive_name, sequence_number
    from ..synth.kitti360 import calibration_files, kitti360_rig
    from ..synth.sensors import Rig

    root = Path(root)
    seq = sequence_number(seq)
    drive = drive_name(seq)
    base = kitti360_rig()
    h, w = image_size
    s = w / base.width
    K = base.K * [[s], [h / base.height], [1.0]]
    rig = Rig(K=K, width=w, height=h, T_C0_L=base.T_C0_L, T_C0_C=base.T_C0_C)
    (root / "calibration").mkdir(parents=True, exist_ok=True)
    for name, text in calibration_files(rig).items():
        (root / "calibration" / name).write_text(text)
    scan_dir = root / "data_3d_raw" / drive / "velodyne_points" / "data"
    image_dir = root / "data_2d_raw" / drive / "image_00" / "data_rect"
    poses_dir = root / "data_poses" / drive
    for d in (scan_dir, image_dir, poses_dir):
        d.mkdir(parents=True, exist_ok=True)
    T_W_C = straight_route(n, step=step)
    T_W_L = T_W_C @ rig.T_C0_L
    up = T_W_C[0, :3, :3] @ np.array([0.0, -1.0, 0.0])
    ground = float(T_W_C[0, :3, 3] @ up) - 1.65
    e1 = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    world = make_world(np.stack([T_W_L[:, :3, 3] @ e1, T_W_L[:, :3, 3] @ e2], -1), seed)
    rng = np.random.default_rng(seed + 1)
    lines, fid, k = [], 0, 0
    unposed = set(int(u) for u in unposed)
    while k < n:
        i = k if fid not in unposed else k - 1
        scan = raycast(T_W_L[max(i, 0)], world, up, ground, rays, rng)
        scan.tofile(scan_dir / f"{fid:010d}.bin")
        cv2.imwrite(str(image_dir / f"{fid:010d}.png"), pattern_image(h, w, fid))
        if fid not in unposed:
            lines.append(f"{fid} " + " ".join(f"{v:.12e}" for v in T_W_C[k].reshape(-1)) + "\n")
            k += 1
        fid += 1
    (poses_dir / "cam0_to_world.txt").write_text("".join(lines))
    return root


def small_blocks_config():
    """Settings with tiny blocks (4 frames, 24 pairs, 5 correspondence pairs), so that a 16-frame
    sequence has several blocks of each kind to damage, resume or repair."""
    from ..config import PrepConfig

    return PrepConfig(frames_per_block=4, pairs_per_block=24, corr_pairs_per_block=5)


def write_straight_sequence(root: Path, n: int, seq: str = "00") -> Path:
    """Sequence ``seq`` of ``n`` frames 3 m apart on a straight road (seed 3, 64 x 240 rays)."""
    write_sequence(root, seq, n=n, poses_cam0=straight_route(n, step=3.0), seed=3, rays=(64, 240))
    return root
