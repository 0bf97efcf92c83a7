"""The synthetic town in the KITTI-360 layout (`xmodal-synth --layout kitti360`).

Written under ROOT for drive ``D = 2013_05_28_drive_<seq>_sync`` (the layout
`kitti_xmodal.readers.kitti360` documents, as KITTI-360 ships it)::

    calibration/perspective.txt, calib_cam_to_velo.txt, calib_cam_to_pose.txt
    data_3d_raw/D/velodyne_points/data/%010d.bin
    data_2d_raw/D/image_00/data_rect/%010d.png      1408x376, rectified camera 0
    data_poses/D/cam0_to_world.txt                  frame + 4x4 T_W_C0rect, posed frames only
    data_poses/D/poses.txt                          frame + 3x4 T_W_IMU, posed frames only

The rig is KITTI-360-like: its perspective camera 0 (focal length 552.55 px, 1408x376) with a
small rectifying rotation, and the Velodyne about 0.8 m behind and 0.18 m above the camera,
pitched by about 5° relative to it. As on KITTI-360's car, the Velodyne is the level sensor and
the camera looks down: the route gives the car's level frame at camera 0, and the road is
built under it (`kitti360_rig`). (The numbers are of the order of KITTI-360's published
calibration; they are the toolkit's own, not a copy of it.) Its camera spans 103.7° across the
1408 px; `xmodal-prep kitti360` cuts the network image to KITTI camera 2's 81.6°, as for a real
drive (`kitti_xmodal.readers.kitti360.Kitti360Sequence.network_crop`): 953x191 px of it, in the
band that looks as high above the Velodyne's level as KITTI's (the camera looks 4.8° down).

**Stops.** KITTI-360 has no pose while the car stands. The route stops once, after route frame
``stop_at`` (default: the middle), for ``stop_frames`` frames: those frames get a scan and an
image, taken from the same place with fresh sensor noise, and no pose, so frame numbers jump by
``stop_frames`` after the stop. Posed frame k of the drive is route frame k, rendered exactly as
the KITTI layout renders route frame k: the same town written in both layouts with the same
mounting (``rig=kitti_sensor_rig()``) gives byte-identical scans and images.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..atomic import replace_together
from ..geometry.transforms import invert_se3
from ..readers.kitti360 import drive_name, sequence_number
from .sensors import Rig

KITTI360_WIDTH, KITTI360_HEIGHT = 1408, 376
KITTI360_K = np.array([[552.55, 0.0, 682.05], [0.0, 552.55, 238.77], [0.0, 0.0, 1.0]])
KITTI360_BASELINE = 0.60  # m between perspective cameras 0 and 1 (written for the loaders; not rendered)


def _rot(axis: int, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


#: R_rect_00: unrectified -> rectified camera 0, a rotation of a few tenths of a degree.
KITTI360_R_RECT = _rot(2, 0.41) @ _rot(0, -0.19)
#: Unrectified camera 0 -> Velodyne (calib_cam_to_velo.txt): camera axes (x right, y down, z
#: forward) to the Velodyne's (x forward, y left, z up), pitched 5° down, the camera 0.80 m ahead
#: of the Velodyne, 0.30 m to its left and 0.18 m below it.
_CAM_AXES_IN_VELO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
KITTI360_T_L_C0 = np.eye(4)
KITTI360_T_L_C0[:3, :3] = _rot(1, 5.0) @ _CAM_AXES_IN_VELO @ _rot(1, 2.5)
KITTI360_T_L_C0[:3, 3] = [0.80, 0.30, -0.18]
#: Unrectified camera 0 -> IMU/GPS ("pose") frame (x forward, y right, z down), camera 1.55 m
#: ahead of the IMU and 0.65 m above it.
KITTI360_T_IMU_C0 = np.eye(4)
KITTI360_T_IMU_C0[:3, :3] = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]) @ _rot(0, -5.0)
KITTI360_T_IMU_C0[:3, 3] = [1.55, 0.0, -0.65]


#: The IMU's axes (x forward, y right, z down) as a route frame's (x right, y down, z forward).
_IMU_AXES_IN_ROUTE = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def kitti360_rig() -> Rig:
    """The KITTI-360-like rig: rectified camera 0 takes the images, mounted on a level car.

    The route gives the car's level frame at camera 0 (the IMU's axes, `Rig.T_R_C0`), so the
    car and the Velodyne on it drive level, as in KITTI-360, and camera 0 looks 5° down from it.
    """
    T_R_C0 = np.eye(4)
    T_R_C0[:3, :3] = _IMU_AXES_IN_ROUTE @ KITTI360_T_IMU_C0[:3, :3] @ KITTI360_R_RECT.T
    return Rig(
        K=KITTI360_K.copy(),
        width=KITTI360_WIDTH,
        height=KITTI360_HEIGHT,
        T_C0_L=kitti360_rectified_T_C_L(KITTI360_T_L_C0, KITTI360_R_RECT),
        T_C0_C=np.eye(4),
        T_R_C0=T_R_C0,
    )


def kitti360_rectified_T_C_L(T_L_C0: np.ndarray, R_rect: np.ndarray) -> np.ndarray:
    """Velodyne -> rectified camera 0: R_rect_00 · (camera 0 -> Velodyne)⁻¹ (data_spec.md §3.1)."""
    R = np.eye(4)
    R[:3, :3] = R_rect
    return R @ invert_se3(T_L_C0)


def _row(values) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(values, dtype=np.float64).reshape(-1))


def calibration_files(rig: Rig, R_rect: np.ndarray | None = None) -> dict[str, str]:
    """The three calibration files of a rig, as KITTI-360's devkit reads them.

    The image camera is rectified camera 0; ``R_rect`` (default KITTI-360-like, identity for a
    rig whose camera needs none) makes unrectified camera 0, and calib_cam_to_velo is written for
    that one, so T_C0rect_L = R_rect · calib_cam_to_velo⁻¹ holds exactly.
    """
    R_rect = KITTI360_R_RECT if R_rect is None else np.asarray(R_rect, dtype=np.float64)
    R4 = np.eye(4)
    R4[:3, :3] = R_rect
    T_C_L = invert_se3(rig.T_C0_C) @ rig.T_C0_L  # Velodyne -> rectified image camera
    T_L_Cu = invert_se3(T_C_L) @ R4  # unrectified camera 0 -> Velodyne
    K = np.asarray(rig.K, dtype=np.float64)
    P0 = np.c_[K, np.zeros(3)]
    P1 = np.c_[K, [-K[0, 0] * KITTI360_BASELINE, 0.0, 0.0]]
    persp = [
        "calib_time: 09-Jan-2014 00:00:00",
        f"S_rect_00: {float(rig.width):.12e} {float(rig.height):.12e}",
        f"R_rect_00: {_row(R_rect)}",
        f"P_rect_00: {_row(P0)}",
        f"S_rect_01: {float(rig.width):.12e} {float(rig.height):.12e}",
        f"R_rect_01: {_row(R_rect)}",
        f"P_rect_01: {_row(P1)}",
    ]
    cam1 = np.eye(4)
    cam1[0, 3] = KITTI360_BASELINE
    pose_lines = []
    for k, T in enumerate((np.eye(4), cam1, np.eye(4), cam1)):  # 02/03 (fisheyes) are not rendered
        pose_lines.append(f"image_{k:02d}: {_row((KITTI360_T_IMU_C0 @ T)[:3])}")
    return {
        "perspective.txt": "\n".join(persp) + "\n",
        "calib_cam_to_velo.txt": _row(T_L_Cu[:3]) + "\n",
        "calib_cam_to_pose.txt": "\n".join(pose_lines) + "\n",
    }


def stop_plan(n_route: int, stop_at: int | None, stop_frames: int) -> list[tuple[int, int | None, int]]:
    """Frames of the drive: ``(route index, noise key or None, frame number)``, and which have a pose.

    Returns a list of (route index, noise key, frame number, posed). Route frames are posed; the
    stop's frames repeat route frame ``stop_at`` with noise keys past the route, unposed.
    """
    if stop_at is None:
        stop_at = n_route // 2
    out = []
    fid = 0
    for i in range(n_route):
        out.append((i, i, fid, True))
        fid += 1
        if i == stop_at:
            for j in range(stop_frames):
                out.append((i, n_route + j, fid, False))
                fid += 1
    return out


def write_layout(world, tmp: Path, seq: str, frames_plan, R_rect, progress: bool, workers: int, write_frames) -> Path:
    """Write the drive into ``tmp`` (a staging root); returns the staged drive name."""
    seq = sequence_number(seq)
    drive = drive_name(seq)
    calib = tmp / "calibration"
    calib.mkdir(parents=True)
    for name, text in calibration_files(world.rig, R_rect).items():
        (calib / name).write_text(text)
    scan_dir = tmp / "data_3d_raw" / drive / "velodyne_points" / "data"
    image_dir = tmp / "data_2d_raw" / drive / "image_00" / "data_rect"
    poses_dir = tmp / "data_poses" / drive
    for d in (scan_dir, image_dir, poses_dir):
        d.mkdir(parents=True)
    posed = [(i, fid) for i, _, fid, ok in frames_plan if ok]
    T_W_C = world.T_W_C0 @ world.T_C0_C2  # rectified image camera = KITTI-360's camera 0
    R4 = np.eye(4)
    R4[:3, :3] = KITTI360_R_RECT if R_rect is None else R_rect
    T_W_IMU = T_W_C @ R4 @ invert_se3(KITTI360_T_IMU_C0)  # inverse of T_W_IMU · T_IMU_C0 · R_rect⁻¹
    (poses_dir / "cam0_to_world.txt").write_text("".join(f"{fid} {_row(T_W_C[i])}\n" for i, fid in posed))
    (poses_dir / "poses.txt").write_text("".join(f"{fid} {_row(T_W_IMU[i][:3])}\n" for i, fid in posed))
    jobs = [
        (i, key, str(scan_dir / f"{fid:010d}.bin"), str(image_dir / f"{fid:010d}.png"))
        for i, key, fid, _ in frames_plan
    ]
    write_frames(world, jobs, progress, workers)
    return drive


def install(tmp: Path, root: Path, drive: str) -> None:
    """Move the staged drive into ``root``, replacing an old copy of it only now; calibration is
    shared by every drive of a KITTI-360 root, so it is replaced too."""
    moves = [(tmp / "calibration", root / "calibration")]
    for top in ("data_3d_raw", "data_2d_raw", "data_poses"):
        (root / top).mkdir(parents=True, exist_ok=True)
        moves.append((tmp / top / drive, root / top / drive))
    replace_together(moves, tmp / "old")
    shutil.rmtree(tmp / "old", ignore_errors=True)


def occupied(root: Path, seq: str) -> list[Path]:
    drive = drive_name(seq)
    return [
        p
        for p in (root / "data_3d_raw" / drive, root / "data_2d_raw" / drive, root / "data_poses" / drive)
        if p.exists()
    ]


TOP_LEVEL = ("calibration", "data_3d_raw", "data_2d_raw", "data_poses")
