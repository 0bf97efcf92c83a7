"""Reader for the KITTI-360 layout (real KITTI-360 and `xmodal-synth --layout kitti360` alike).

Under ``ROOT``, for drive ``D = 2013_05_28_drive_<seq>_sync``::

    data_3d_raw/D/velodyne_points/data/%010d.bin   float32 x, y, z, reflectance (Velodyne frame)
    data_2d_raw/D/image_00/data_rect/%010d.png     rectified perspective camera 0, RGB
    data_poses/D/cam0_to_world.txt                 frame number + 16 numbers: 4x4 T_W_C0rect
    data_poses/D/poses.txt                         frame number + 12 numbers: 3x4 T_W_IMU (not used)
    calibration/perspective.txt                    S_rect_00 (width height), R_rect_00, P_rect_00, ...
    calibration/calib_cam_to_velo.txt              12 numbers: 3x4 T_L_C0 (unrectified camera 0 -> Velodyne)
    calibration/calib_cam_to_pose.txt              image_00..03: 3x4 camera -> IMU (not used)

Frame conventions (data_spec.md §3.1, as in autonomousvision/kitti360Scripts):

- ``R_rect_00`` rotates unrectified camera 0 into rectified camera 0: p_rect = R_rect_00 · p_cam0.
- ``cam0_to_world`` is already rectified: T_W_C0rect (kitti360Scripts derives the same from
  ``poses.txt`` as T_W_IMU · T_IMU_C0 · R_rect_00⁻¹).
- ``calib_cam_to_velo`` is *unrectified* camera 0 -> Velodyne, so
  T_C0rect_L = R_rect_00 · T_L_C0⁻¹, and a LiDAR point projects into the image as
  P_rect_00 · R_rect_00 · T_L_C0⁻¹ · p.

The image camera is rectified camera 0 (colour on KITTI-360). In the store's vocabulary it takes
the place of KITTI's camera 2 ("C2": the camera whose images the store holds): `Calibration` gets
P2 = P_rect_00 (no baseline offset) and T_C0_L = T_C0rect_L, so T_C0_C2 is the identity.

The network image is cut to KITTI camera 2's horizontal field (81.6° of camera 0's 104°), about
the optical axis, at the network aspect, in the band that looks as high above the Velodyne's level
as KITTI's does (`Kitti360Sequence.network_crop`; KITTI keeps its full-width bottom band, which is
that crop of its own camera): a model trained on KITTI sees the same angular scale and the street
at the same rows, and the camera spans the same range columns as on KITTI (about 204 of 900,
against L = 200).

Which frames a drive has: the frames of ``cam0_to_world.txt``. KITTI-360 has no pose while the car
stands, so scans and images without a pose are normal and are not used (their count is recorded
in the sequence attributes); a frame with a pose but no scan or image is an error naming the file
(or, with ``--skip-bad``, a skipped frame).
"""

from __future__ import annotations

import hashlib
import re
from functools import cached_property
from pathlib import Path

import numpy as np

from ..config import KITTI_CAMERA2_FIELD_DEG, KITTI_CAMERA2_TOP_ELEVATION_DEG, ImageConfig, PrepConfig
from ..errors import InputError
from ..geometry.pinhole import camera_pitch_deg, field_crop_box, horizontal_field_deg
from ..geometry.transforms import invert_se3
from .calib import Calibration, _check_projection, _check_rigid, _need, parse_calib_text
from .kitti import FileRecord, SequenceBase

DRIVE_DATE = "2013_05_28"
CALIB_FILES = ("perspective.txt", "calib_cam_to_velo.txt")
#: The name of the crop rule in the ``image_crop`` attribute: the network image spans KITTI camera 2's
#: field, in the band that looks as high above the LiDAR's level as KITTI camera 2's.
CROP_RULE = "kitti_camera2_view"


def drive_name(seq: str) -> str:
    """``"0000"`` (or ``"0"``, or the drive folder name itself) -> ``2013_05_28_drive_0000_sync``."""
    return f"{DRIVE_DATE}_drive_{sequence_number(seq)}_sync"


def sequence_number(seq: str | int) -> str:
    """The four-digit drive number of a sequence argument: ``0``, ``"0000"``, ``"2013_05_28_drive_0000_sync"``."""
    s = str(seq)
    m = re.fullmatch(r"(?:\d{4}_\d{2}_\d{2}_drive_)?(\d{1,4})(?:_sync)?", s)
    if not m:
        raise InputError(
            None,
            f"KITTI-360 sequence {s!r} is not a drive number (e.g. 0000, 0002) or a drive "
            f"folder name ({DRIVE_DATE}_drive_0000_sync)",
        )
    return f"{int(m.group(1)):04d}"


def load_kitti360_calib(calib_dir: str | Path) -> tuple[Calibration, tuple[int, int], dict]:
    """Read ``perspective.txt`` and ``calib_cam_to_velo.txt`` of a KITTI-360 ``calibration/`` folder.

    Returns the `Calibration` of rectified camera 0 (P2 = P_rect_00, T_C0_L = R_rect_00 · T_L_C0⁻¹),
    the image size (height, width) from ``S_rect_00``, and the raw matrices (``R_rect_00``,
    ``T_L_C0unrect``) for the sequence attributes.
    """
    d = Path(calib_dir)
    persp, c2v = d / "perspective.txt", d / "calib_cam_to_velo.txt"
    for p in (persp, c2v):
        if not p.is_file():
            raise InputError(p, "calibration file is missing" if not p.exists() else "calibration path is not a file")
    values = parse_calib_text(persp.read_text(), persp)
    for key, size in (("P_rect_00", 12), ("R_rect_00", 9), ("S_rect_00", 2)):
        _need(values, key, size, persp)
    P = values["P_rect_00"].reshape(3, 4)
    _check_projection(P, persp)
    if np.abs(P[:, 3]).max() > 1e-9:
        raise InputError(persp, "P_rect_00 has a non-zero fourth column: camera 0 is the rectified reference camera")
    R_rect = np.eye(4)
    R_rect[:3, :3] = values["R_rect_00"].reshape(3, 3)
    _check_rigid(R_rect, "R_rect_00", persp)
    w, h = (float(v) for v in values["S_rect_00"])
    if w != int(w) or h != int(h) or w < 1 or h < 1:
        raise InputError(persp, f"S_rect_00 must be two whole numbers (width height), got {w:g} {h:g}")
    nums = _numbers(c2v)
    if nums.size != 12:
        raise InputError(c2v, f"holds {nums.size} numbers, expected 12 (a 3x4 camera 0 -> Velodyne transform)")
    T_L_C0 = np.eye(4)
    T_L_C0[:3, :] = nums.reshape(3, 4)
    _check_rigid(T_L_C0, "camera-to-Velodyne transform", c2v)
    T_C0rect_L = R_rect @ invert_se3(T_L_C0)
    calib = Calibration(P2=P, T_C0_L=T_C0rect_L)
    return calib, (int(h), int(w)), {"R_rect_00": R_rect[:3, :3], "T_L_C0unrect": T_L_C0}


def _numbers(path: Path) -> np.ndarray:
    try:
        vals = np.array([float(v) for v in path.read_text().split()], dtype=np.float64)
    except ValueError:
        raise InputError(path, "holds something that is not a number") from None
    if not np.all(np.isfinite(vals)):
        raise InputError(path, "holds NaN or infinite numbers")
    return vals


def load_cam0_to_world(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``cam0_to_world.txt``: (frame ids (N,) int64, T_W_C0rect (N, 4, 4) float64).

    Each line is a frame number and 16 numbers (the 4x4 row by row); frame numbers must increase.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "poses file is missing" if not path.exists() else "poses path is not a file")
    ids, rows = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise InputError(path, f"line {lineno} holds something that is not a number") from None
        if len(vals) != 17:
            raise InputError(
                path, f"line {lineno} has {len(vals)} numbers, expected 17 (a frame number and a 4x4 pose)"
            )
        if vals[0] != int(vals[0]) or vals[0] < 0:
            raise InputError(path, f"line {lineno}: frame number {vals[0]:g} is not a whole number >= 0")
        ids.append(int(vals[0]))
        rows.append(vals[1:])
    if not rows:
        raise InputError(path, "poses file is empty")
    ids_a = np.asarray(ids, dtype=np.int64)
    if (np.diff(ids_a) <= 0).any():
        k = int(np.argmax(np.diff(ids_a) <= 0))
        raise InputError(path, f"frame numbers must increase: frame {ids_a[k + 1]} follows frame {ids_a[k]}")
    T = np.asarray(rows, dtype=np.float64).reshape(-1, 4, 4)
    if not np.isfinite(T).all():
        raise InputError(path, "poses hold NaN or infinite numbers")
    R = T[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bottom = np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1)
    bad = (err > 1e-3) | (bottom > 1e-9)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(path, f"pose of frame {ids_a[i]} is not a rigid transform")
    return ids_a, T


class Kitti360Sequence(SequenceBase):
    """One KITTI-360 drive, behind the same interface as `KittiOdometrySequence` (`SequenceReader`).

    Parameters
    ----------
    root: the KITTI-360 folder (holds ``calibration/``, ``data_poses/``, ``data_2d_raw/``, ``data_3d_raw/``).
    seq: drive number, e.g. ``"0000"``.
    poses: optional ``cam0_to_world``-format file instead of ``data_poses/D/cam0_to_world.txt``.
    start, stop: optional range [start, stop) of the *posed* frames (indices into the poses file).
    require_files: check at once that every posed frame has its scan and its image (the
        default); False (prep ``--skip-bad``) leaves a missing file to `read_scan` / `read_image`.
    """

    id_digits = 10

    layout = "kitti360"

    def __init__(
        self,
        root: str | Path,
        seq: str,
        poses: str | Path | None = None,
        start: int | None = None,
        stop: int | None = None,
        check_coverage: bool = True,
        require_files: bool = True,
    ):
        self.root = Path(root)
        self.name = sequence_number(seq)
        self.drive = drive_name(self.name)
        self.check_coverage = check_coverage
        self.seq_dir = self.root / "data_3d_raw" / self.drive
        self.velo_dir = self.seq_dir / "velodyne_points" / "data"
        self.image_dir = self.root / "data_2d_raw" / self.drive / "image_00" / "data_rect"
        self.calib_dir = self.root / "calibration"
        self.calib, self.declared_image_size, self.calib_raw = load_kitti360_calib(self.calib_dir)
        for folder, what in ((self.velo_dir, "Velodyne scan folder"), (self.image_dir, "image_00/data_rect folder")):
            if not folder.is_dir():
                raise InputError(folder, f"{what} is missing")
        self.poses_path = (
            Path(poses) if poses is not None else self.root / "data_poses" / self.drive / "cam0_to_world.txt"
        )
        all_ids, all_poses = load_cam0_to_world(self.poses_path)
        sel = slice(start, stop)
        self._ids = all_ids[sel]
        if len(self._ids) == 0:
            raise InputError(self.poses_path, f"no frames in range [{start}, {stop}) of its {len(all_ids)} poses")
        self._poses_cam0 = all_poses[sel]
        scans, images = set(_frame_numbers(self.velo_dir, ".bin")), set(_frame_numbers(self.image_dir, ".png"))
        posed = set(all_ids.tolist())
        #: Scans and images of frames without a pose (the car stood still): not used, counted.
        self.unposed_frames = len((scans | images) - posed)
        if require_files:
            self._require_inputs(scans, images, f"which has a pose in {self.poses_path}")

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) pose of the image camera: rectified camera 0 itself."""
        return self._poses_cam0

    @cached_property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the images, from ``S_rect_00`` (each image is checked against it)."""
        return self.declared_image_size

    def read_image(self, i: int) -> tuple[np.ndarray, FileRecord]:
        """The image and its `FileRecord`, refused where its size is not the calibration's."""
        img, rec = super().read_image(i)
        path = self.image_path(int(self._ids[i]))
        h, w = self.declared_image_size
        if img.shape[:2] != (h, w):
            raise InputError(
                path,
                f"image is {img.shape[1]}x{img.shape[0]} px, but S_rect_00 in "
                f"{self.calib_dir / 'perspective.txt'} says {w}x{h}",
            )
        return img, rec

    def fingerprint(self) -> str:
        """Hash of the two calibration files, the poses used, and every input file's name and size."""
        h = hashlib.sha256(b"kitti360")
        for name in CALIB_FILES:
            h.update((self.calib_dir / name).read_bytes())
        h.update(self._ids.tobytes())
        h.update(np.ascontiguousarray(self._poses_cam0).tobytes())
        self._hash_inputs(h)
        return h.hexdigest()

    @property
    def camera_pitch_deg(self) -> float:
        """How far camera 0's axis points below the Velodyne's level (4.8° on KITTI-360)."""
        return camera_pitch_deg(self.calib.T_L_C2)

    def network_crop(self, image: ImageConfig) -> tuple[int, int, int, int]:
        """The raw-pixel crop (x0, y0, x1, y1) of the network image: KITTI camera 2's horizontal
        field (`KITTI_CAMERA2_FIELD_DEG`) about the optical axis, at the network aspect, in the
        band whose top edge looks `KITTI_CAMERA2_TOP_ELEVATION_DEG` above the Velodyne's level
        (`field_crop_box`, closed form in the intrinsics and the camera's pitch; data_spec.md §3.1).

        Camera 0's full 1408 px span 104°; at KITTI's 81.6° a model trained on KITTI sees objects
        at the scale it learned, and the camera spans the range columns it spans on KITTI. Camera 0
        looks 4.8° further down than KITTI's camera 2: in the image's bottom band the street
        would sit about 21 network rows higher than in every image the model was trained on.
        """
        h, w = self.declared_image_size
        try:
            return field_crop_box(
                self.calib.K,
                h,
                w,
                image.height,
                image.width,
                KITTI_CAMERA2_FIELD_DEG,
                top_elevation_deg=KITTI_CAMERA2_TOP_ELEVATION_DEG,
                pitch_deg=self.camera_pitch_deg,
            )
        except ValueError as exc:
            # the field comes from perspective.txt, the pitch from calib_cam_to_velo.txt
            raise InputError(
                self.calib_dir, f"no network crop looks as KITTI camera 2 does ({', '.join(CALIB_FILES)}): {exc}"
            ) from None

    def extra_attrs(self, cfg: PrepConfig) -> dict:
        """What the store records of a KITTI-360 drive beyond KITTI's attributes."""
        x0, _, x1, _ = self.network_crop(cfg.image)
        return {
            "layout": self.layout,
            "drive": self.drive,
            "unposed_frames": int(self.unposed_frames),
            "R_rect_00": self.calib_raw["R_rect_00"].tolist(),
            "T_L_C0unrect": self.calib_raw["T_L_C0unrect"].tolist(),
            "image_crop": {
                "rule": CROP_RULE,
                "field_deg": KITTI_CAMERA2_FIELD_DEG,
                "crop_field_deg": horizontal_field_deg(self.calib.K, x0, x1),
                "camera_field_deg": horizontal_field_deg(self.calib.K, 0, self.declared_image_size[1]),
                "top_elevation_deg": KITTI_CAMERA2_TOP_ELEVATION_DEG,
                "camera_pitch_deg": self.camera_pitch_deg,
            },
        }


def _frame_numbers(folder: Path, suffix: str) -> list[int]:
    return sorted(int(p.stem) for p in folder.iterdir() if p.suffix == suffix and p.stem.isdigit())
