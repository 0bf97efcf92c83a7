"""Reader for the KITTI odometry layout (real KITTI and `xmodal-synth` output alike).

``ROOT/sequences/SEQ/{velodyne/%06d.bin, image_2/%06d.png, calib.txt, times.txt}`` and
``ROOT/poses/SEQ.txt`` (or ``sequences/SEQ/poses.txt``, or any file passed as ``poses=``, for
sequences 11-21 with SemanticKITTI poses). Every check names the file and the problem.
"""
from __future__ import annotations

import hashlib
from functools import cached_property
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from ..errors import InputError
from .calib import Calibration, load_odometry_calib

#: A scan with fewer than this share of its points below LOWER_BLOCK_DEG is missing the
#: HDL-64E's lower laser block (KITTI raw 2011_09_26 frame 77 is such a scan: nothing below -11.4°).
LOWER_BLOCK_DEG = -12.0
LOWER_BLOCK_MIN_SHARE = 0.01


@runtime_checkable
class SequenceReader(Protocol):
    """What the pipeline needs of a sequence; other datasets implement the same."""

    name: str
    calib: Calibration

    def __len__(self) -> int: ...
    @property
    def frame_ids(self) -> np.ndarray: ...
    @property
    def poses_cam0(self) -> np.ndarray: ...
    @property
    def poses(self) -> np.ndarray: ...
    def load_scan(self, i: int) -> np.ndarray: ...
    def load_image(self, i: int) -> np.ndarray: ...
    def fingerprint(self) -> str: ...


def read_scan_file(path: str | Path, check_coverage: bool = True) -> np.ndarray:
    """Read a Velodyne ``.bin`` as (N, 4) float32 [x, y, z, reflectance] and validate it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "scan file is missing")
    size = path.stat().st_size
    if size % 16:
        raise InputError(path, f"truncated or odd-sized scan: {size} bytes is not a multiple of 16 (4 float32 per point)")
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    if len(pts) == 0:
        raise InputError(path, "empty scan (0 points)")
    # Fast path first: the per-point count is only needed for the message (prep reads every scan,
    # and the per-row reduction costs as much as the file read).
    if not np.isfinite(pts).all():
        bad = ~np.isfinite(pts).all(axis=1)
        raise InputError(path, f"{int(bad.sum())} of {len(pts)} points are NaN or infinite")
    if check_coverage:
        # pitch < LOWER_BLOCK_DEG  <=>  z < sin(LOWER_BLOCK_DEG)·r  (asin is monotone): same test,
        # without an arcsin per point.
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        r = np.sqrt(x * x + y * y + z * z)
        ok = r > 1e-6
        n_ok = int(ok.sum())
        below = (z < np.float32(np.sin(np.radians(LOWER_BLOCK_DEG))) * r) & ok
        share = float(below.sum()) / n_ok if n_ok else 0.0
        if share < LOWER_BLOCK_MIN_SHARE:
            raise InputError(
                path,
                f"scan looks cut short: {share:.2%} of its {len(pts)} points lie below {LOWER_BLOCK_DEG:.0f}° "
                f"elevation (the lower laser block is missing)",
            )
    return pts


def read_image_file(path: str | Path) -> np.ndarray:
    """Read a colour image as (H, W, 3) uint8 RGB."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image file is missing")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "image cannot be decoded")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI poses file (12 numbers a line, a 3x4 T_W_C0) as (N, 4, 4) float64."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "poses file is missing")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise InputError(path, f"line {lineno} holds something that is not a number") from None
        if len(vals) != 12:
            raise InputError(path, f"line {lineno} has {len(vals)} numbers, expected 12 (a 3x4 pose)")
        rows.append(vals)
    if not rows:
        raise InputError(path, "poses file is empty")
    arr = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise InputError(path, "poses hold NaN or infinite numbers")
    T = np.tile(np.eye(4), (len(arr), 1, 1))
    T[:, :3, :] = arr.reshape(-1, 3, 4)
    R = T[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    if (err > 1e-3).any():
        i = int(np.argmax(err > 1e-3))
        raise InputError(path, f"pose on line {i + 1} is not a rigid transform")
    return T


class KittiOdometrySequence:
    """One sequence in the KITTI odometry layout.

    Parameters
    ----------
    root: the folder holding ``sequences/`` and ``poses/``.
    seq: sequence name, e.g. ``"00"``.
    poses: optional poses file (SemanticKITTI poses for 11-21); defaults to
        ``sequences/SEQ/poses.txt`` if present, else ``poses/SEQ.txt``.
    start, stop: optional frame range [start, stop).
    """

    def __init__(self, root: str | Path, seq: str, poses: str | Path | None = None,
                 start: int | None = None, stop: int | None = None, check_coverage: bool = True,
                 require_images: bool = True):
        self.root = Path(root)
        self.name = str(seq)
        self.seq_dir = self.root / "sequences" / self.name
        self.check_coverage = check_coverage
        if not self.seq_dir.is_dir():
            raise InputError(self.seq_dir, "sequence folder is missing")
        self.velo_dir = self.seq_dir / "velodyne"
        self.image_dir = self.seq_dir / "image_2"
        if not self.velo_dir.is_dir():
            raise InputError(self.velo_dir, "velodyne folder is missing")
        if not self.image_dir.is_dir():
            raise InputError(self.image_dir, "image_2 folder is missing")
        self.calib = load_odometry_calib(self.seq_dir / "calib.txt")
        if poses is None:
            local = self.seq_dir / "poses.txt"
            poses = local if local.is_file() else self.root / "poses" / f"{self.name}.txt"
        self.poses_path = Path(poses)
        scans = sorted(self.velo_dir.glob("*.bin"))
        if not scans:
            raise InputError(self.velo_dir, "no .bin scans")
        ids = []
        for p in scans:
            if not p.stem.isdigit():
                raise InputError(p, "scan name is not a frame number")
            ids.append(int(p.stem))
        all_ids = np.asarray(ids, dtype=np.int64)
        all_poses = load_poses(self.poses_path)
        if all_ids.max() >= len(all_poses):
            raise InputError(
                self.poses_path,
                f"{len(all_poses)} poses for scans up to frame {int(all_ids.max())}: fewer poses than scans",
            )
        sel = slice(start, stop)
        self._ids = all_ids[sel]
        if len(self._ids) == 0:
            raise InputError(self.velo_dir, f"no frames in range [{start}, {stop})")
        self._poses_cam0 = all_poses[self._ids]
        self._all_pose_count = len(all_poses)
        # require_images=False (prep --skip-bad) defers a missing image to load_image, which
        # raises InputError for that frame alone, so the frame can be recorded as skipped.
        for i in (self._ids if require_images else ()):
            img = self.image_path(int(i))
            if not img.is_file():
                raise InputError(img, f"image missing for scan {self.scan_path(int(i)).name}")

    def __len__(self) -> int:
        return len(self._ids)

    def scan_path(self, frame_id: int) -> Path:
        return self.velo_dir / f"{frame_id:06d}.bin"

    def image_path(self, frame_id: int) -> Path:
        return self.image_dir / f"{frame_id:06d}.png"

    @property
    def frame_ids(self) -> np.ndarray:
        return self._ids

    @property
    def poses_cam0(self) -> np.ndarray:
        """(N, 4, 4) T_W_C0 as stored in the poses file."""
        return self._poses_cam0

    @cached_property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) T_W_C2: pose of the colour camera that took each image."""
        return self._poses_cam0 @ self.calib.T_C0_C2

    @cached_property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the raw images (read from the first one)."""
        img = cv2.imread(str(self.image_path(int(self._ids[0]))), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(self.image_path(int(self._ids[0])), "image cannot be decoded")
        return int(img.shape[0]), int(img.shape[1])

    def load_scan(self, i: int) -> np.ndarray:
        """Scan of the i-th frame of this reader (not frame id i), (N, 4) float32."""
        return read_scan_file(self.scan_path(int(self._ids[i])), check_coverage=self.check_coverage)

    def load_image(self, i: int) -> np.ndarray:
        return read_image_file(self.image_path(int(self._ids[i])))

    def fingerprint(self) -> str:
        """Hash of the calibration, the poses used, and every input file's name and size."""
        h = hashlib.sha256()
        h.update((self.seq_dir / "calib.txt").read_bytes())
        h.update(np.ascontiguousarray(self._poses_cam0).tobytes())
        for i in self._ids:
            for p in (self.scan_path(int(i)), self.image_path(int(i))):
                size = p.stat().st_size if p.is_file() else -1  # -1: missing (only with require_images=False)
                h.update(f"{p.name}:{size};".encode())
        return h.hexdigest()
