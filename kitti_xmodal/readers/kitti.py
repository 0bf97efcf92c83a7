"""Reader for the KITTI odometry layout (real KITTI and `xmodal-synth` output alike).

``ROOT/sequences/SEQ/{velodyne/%06d.bin, image_2/%06d.png, calib.txt, times.txt}`` and
``ROOT/poses/SEQ.txt`` (or ``sequences/SEQ/poses.txt``, or any file passed as ``poses=``, for
sequences 11-21 with SemanticKITTI poses). Every check names the file and the problem.

The frames of a sequence are the lines of its poses file (line k is frame k, as in KITTI's own
devkit); ``times.txt``, where present, must hold as many lines, and every frame must have its
scan and its image. A scan or an image beyond the last pose is an error too: nothing the
sequence holds is dropped without a word (data_spec.md §5).
"""

from __future__ import annotations

import hashlib
import os
import zlib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from ..errors import InputError
from . import png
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
    def read_scan(self, i: int) -> tuple[np.ndarray, FileRecord]: ...
    def read_image(self, i: int) -> tuple[np.ndarray, FileRecord]: ...
    def input_paths(self, i: int) -> tuple[Path, Path]: ...
    def input_stats(self) -> np.ndarray: ...
    def fingerprint(self) -> str: ...


@dataclass(frozen=True)
class FileRecord:
    """What a read saw of one input file: size and mtime (from the open file) and a content digest.

    The digest is the CRC-32C of the bytes the reader decoded, computed from the same buffer (no
    second read); the store keeps it per frame so that a file edited in place, even to the same
    size, is told apart from the one the store was made from. A CRC rather than a cryptographic
    hash: it guards against accidental edits, not adversaries. CRC-32C (Castagnoli, the
    hardware-accelerated one the store's chunks use) rather than zlib's CRC-32: 0.05 ms per MB
    instead of 0.45 (benchmarks/bench_digest.py); stores made before record zlib's (`DIGESTS`).
    """

    size: int
    mtime_ns: int
    digest: int  # unsigned 32-bit


#: The content digests a store may record, by the name in its signature's ``input_digest``
#: (absent: ``crc32``, the digest of stores made before CRC-32C).
DIGESTS = {
    "crc32c": lambda data: _crc32c(data),
    "crc32": lambda data: zlib.crc32(data) & 0xFFFFFFFF,
}
#: The digest this toolkit records.
DIGEST = "crc32c"


def _crc32c(data) -> int:
    import google_crc32c

    return int(google_crc32c.value(data))


def content_digest(data, algorithm: str = DIGEST) -> int:
    """The CRC-32C (or ``algorithm`` of `DIGESTS`) of a buffer (bytes, a NumPy array), unsigned."""
    return DIGESTS[algorithm](data)


def file_digest(path: str | Path, algorithm: str = DIGEST) -> int:
    """`content_digest` of a file's bytes (for checks of a file that no decoder reads)."""
    with open(path, "rb") as f:
        return content_digest(f.read(), algorithm)


def _read_whole(path: Path, what: str) -> tuple[np.ndarray, FileRecord]:
    """The file's bytes in a writable uint8 buffer, and its record (one open, one read)."""
    if not path.exists():
        raise InputError(path, f"{what} file is missing")
    if not path.is_file():
        raise InputError(
            path, f"{what} path is not a file ({'a directory' if path.is_dir() else 'not a regular file'})"
        )
    try:
        with open(path, "rb", buffering=0) as f:
            st = os.fstat(f.fileno())
            buf = np.empty(st.st_size, np.uint8)
            n = f.readinto(buf.data)
    except OSError as exc:
        raise InputError(path, f"{what} file cannot be read ({exc.strerror or exc})") from None
    if n != st.st_size:
        raise InputError(path, f"{what} file changed size while being read ({n} of {st.st_size} bytes)")
    return buf, FileRecord(int(st.st_size), int(st.st_mtime_ns), content_digest(buf))


def read_scan_file(path: str | Path, check_coverage: bool = True) -> np.ndarray:
    """Read a Velodyne ``.bin`` as (N, 4) float32 [x, y, z, reflectance] and validate it."""
    return read_scan_record(path, check_coverage)[0]


def read_scan_record(path: str | Path, check_coverage: bool = True) -> tuple[np.ndarray, FileRecord]:
    """`read_scan_file` and the file's `FileRecord` (size, mtime, digest of the bytes read)."""
    path = Path(path)
    buf, rec = _read_whole(path, "scan")
    size = rec.size
    if size % 16:
        raise InputError(
            path, f"truncated or odd-sized scan: {size} bytes is not a multiple of 16 (4 float32 per point)"
        )
    pts = buf.view(np.float32).reshape(-1, 4)
    if len(pts) == 0:
        raise InputError(path, "empty scan (0 points)")
    from ._scan_checks import scan_counts

    # pitch < LOWER_BLOCK_DEG  <=>  z < sin(LOWER_BLOCK_DEG)·r  (asin is monotone): same test,
    # without an arcsin per point.
    bad, n_ok, n_below = scan_counts(pts, np.float32(np.sin(np.radians(LOWER_BLOCK_DEG))))
    if bad:
        raise InputError(path, f"{bad} of {len(pts)} points are NaN or infinite")
    if check_coverage:
        share = n_below / n_ok if n_ok else 0.0
        if share < LOWER_BLOCK_MIN_SHARE:
            raise InputError(
                path,
                f"scan looks cut short: {share:.2%} of its {len(pts)} points lie below {LOWER_BLOCK_DEG:.0f}° "
                f"elevation (the lower laser block is missing)",
            )
    return pts, rec


def read_image_file(path: str | Path) -> np.ndarray:
    """Read a colour image as (H, W, 3) uint8 RGB."""
    return read_image_record(path)[0]


def read_image_record(path: str | Path) -> tuple[np.ndarray, FileRecord]:
    """`read_image_file` and the file's `FileRecord`; decodes the bytes it hashed (`png.decode_rgb`)."""
    path = Path(path)
    buf, rec = _read_whole(path, "image")
    if png.is_png(buf):
        why = png.problem(buf)  # before libpng, which would print its own line first
        if why is not None:
            raise InputError(path, why)
    img = png.decode_rgb(buf) if rec.size else None
    if img is None:
        raise InputError(path, "image cannot be decoded")
    return img, rec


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


class SequenceBase:
    """What the readers of every layout share: the frames by position (``_ids``, ``_poses_cam0``),
    their scans and images with their `FileRecord`, and the per-frame input records the store keeps
    (``input_digest`` / ``input_stat``): the (scan, image) paths of a frame and their sizes and
    mtimes. A layout sets ``_ids``, ``_poses_cam0`` and ``check_coverage`` and names its files
    (`scan_path`, `image_path`)."""

    _ids: np.ndarray
    _poses_cam0: np.ndarray
    _stats: np.ndarray  # input_stats(), once taken
    check_coverage: bool
    velo_dir: Path
    image_dir: Path
    #: digits of a frame's file name (000042.bin in KITTI odometry, 0000000042.bin in KITTI-360)
    id_digits: int = 6

    def scan_path(self, frame_id: int) -> Path:
        return self.velo_dir / f"{int(frame_id):0{self.id_digits}d}.bin"

    def image_path(self, frame_id: int) -> Path:
        return self.image_dir / f"{int(frame_id):0{self.id_digits}d}.png"

    @property
    def poses_cam0(self) -> np.ndarray:
        """(N, 4, 4) camera-0 poses as the layout's poses file stores them (T_W_C0; KITTI-360:
        T_W_C0rect, as in ``cam0_to_world.txt``)."""
        return self._poses_cam0

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def frame_ids(self) -> np.ndarray:
        return self._ids

    def load_scan(self, i: int) -> np.ndarray:
        """Scan of the i-th frame of this reader (not frame id i), (N, 4) float32."""
        return self.read_scan(i)[0]

    def load_image(self, i: int) -> np.ndarray:
        return self.read_image(i)[0]

    def read_scan(self, i: int) -> tuple[np.ndarray, FileRecord]:
        """`load_scan` and the `FileRecord` of the bytes it decoded."""
        return read_scan_record(self.scan_path(int(self._ids[i])), check_coverage=self.check_coverage)

    def read_image(self, i: int) -> tuple[np.ndarray, FileRecord]:
        return read_image_record(self.image_path(int(self._ids[i])))

    def _hash_inputs(self, h) -> None:
        """Feed every input file's name and size to the hash ``h`` (-1: missing, only with
        require_files=False), in the order of the store's per-frame records."""
        stats = self.input_stats()
        for i in range(len(self._ids)):
            for k, p in enumerate(self.input_paths(i)):
                h.update(f"{p.name}:{int(stats[i, k, 0])};".encode())

    def input_paths(self, i: int) -> tuple[Path, Path]:
        """(scan, image) of the i-th frame: the order of the store's per-frame input records."""
        fid = int(self._ids[i])
        return self.scan_path(fid), self.image_path(fid)

    def _require_inputs(self, scans: set, images: set, defined_by: str) -> None:
        """Refuse a frame of ``_ids`` whose scan or image is absent from the listed frame numbers
        (``scans``, ``images``) or is not a regular file; ``defined_by`` says why the frame exists."""
        for fid in self._ids.tolist():
            for have, path, what in ((scans, self.scan_path(fid), "scan"), (images, self.image_path(fid), "image")):
                if fid not in have:
                    raise InputError(
                        path,
                        f"{what} file is missing for frame {fid}, {defined_by}; "
                        "pass --skip-bad to record such frames as skipped",
                    )
                if not path.is_file():
                    raise InputError(
                        path,
                        f"{what} path is not a file ({'a directory' if path.is_dir() else 'not a regular file'})",
                    )

    def input_stats(self) -> np.ndarray:
        """(N, 2, 2) int64: [size, mtime_ns] of each frame's (scan, image); -1 where missing."""
        out = getattr(self, "_stats", None)
        if out is None:
            out = np.full((len(self._ids), 2, 2), -1, np.int64)
            for i in range(len(self._ids)):
                for k, p in enumerate(self.input_paths(i)):
                    try:
                        st = p.stat()
                    except OSError:
                        continue
                    out[i, k] = (st.st_size, st.st_mtime_ns)
            self._stats = out
        return out


class KittiOdometrySequence(SequenceBase):
    """One sequence in the KITTI odometry layout.

    Parameters
    ----------
    root: the folder holding ``sequences/`` and ``poses/``.
    seq: sequence name, e.g. ``"00"``.
    poses: optional poses file (SemanticKITTI poses for 11-21); defaults to
        ``sequences/SEQ/poses.txt`` if present, else ``poses/SEQ.txt``.
    start, stop: optional frame range [start, stop) (indices into the poses file's frames).
    require_files: check at once that every frame in the range has its scan and its image (the
        default); False (prep ``--skip-bad``) leaves a missing file to `read_scan` /
        `read_image`, which raise InputError for that frame alone, so it can be recorded as
        skipped. Files beyond the last pose, and a ``times.txt`` of another length, are errors
        of the whole sequence either way.
    """

    def __init__(
        self,
        root: str | Path,
        seq: str,
        poses: str | Path | None = None,
        start: int | None = None,
        stop: int | None = None,
        check_coverage: bool = True,
        require_files: bool = True,
        require_images: bool | None = None,
    ):
        if require_images is not None:  # the older name of require_files
            require_files = require_images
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
        all_poses = load_poses(self.poses_path)
        n = len(all_poses)
        scan_ids = _frame_numbers(self.velo_dir, ".bin", "scan")
        image_ids = _frame_numbers(self.image_dir, ".png", "image")
        for ids, kind, path_of in ((scan_ids, "scans", self.scan_path), (image_ids, "images", self.image_path)):
            beyond = [i for i in ids if i >= n]
            if beyond:
                raise InputError(
                    self.poses_path,
                    f"{n} poses (frames 0..{n - 1}), but {len(beyond)} {kind} lie beyond them, from "
                    f"{path_of(beyond[0])}: fewer poses than {kind}",
                )
        times = self.seq_dir / "times.txt"
        if times.exists():
            n_times = _count_lines(times)
            if n_times != n:
                raise InputError(
                    times,
                    f"{n_times} timestamps, but the poses file {self.poses_path} holds {n} poses "
                    f"(one line per frame in both)",
                )
        self._ids = np.arange(n, dtype=np.int64)[slice(start, stop)]
        if len(self._ids) == 0:
            raise InputError(self.poses_path, f"no frames in range [{start}, {stop}) of its {n} poses")
        self._poses_cam0 = all_poses[self._ids]
        self._all_pose_count = n
        if require_files:
            self._require_inputs(set(scan_ids), set(image_ids), f"which the poses file defines (frames 0..{n - 1})")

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

    def fingerprint(self) -> str:
        """Hash of the calibration, the poses used, and every input file's name and size.

        Content edits that keep a file's size are caught by the per-frame digests instead
        (data_spec.md §5), which cost nothing extra because they are taken from the bytes the
        frame blocks decode anyway.
        """
        h = hashlib.sha256()
        h.update((self.seq_dir / "calib.txt").read_bytes())
        h.update(np.ascontiguousarray(self._poses_cam0).tobytes())
        self._hash_inputs(h)
        return h.hexdigest()


def _frame_numbers(folder: Path, suffix: str, what: str) -> list[int]:
    """Frame numbers of the ``%06d<suffix>`` entries of a folder (directories included: a
    directory named like a scan is reported as such when it is read, not taken as absent)."""
    ids = []
    for p in folder.iterdir():
        if p.suffix != suffix:
            continue
        if not p.stem.isdigit():
            raise InputError(p, f"{what} name is not a frame number")
        ids.append(int(p.stem))
    return sorted(ids)


def _count_lines(path: Path) -> int:
    return sum(1 for line in path.read_text().splitlines() if line.strip())
