"""Per-frame labels: range image, network image, intrinsics and the camera's points P'_t."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..config import FOV_RULES, PrepConfig
from ..geometry.correspondences import range_block_bounds
from ..geometry.pinhole import adjust_intrinsics, camera_fov_points, crop_and_resize, crop_box
from ..geometry.spherical import range_projection
from ..readers.calib import Calibration


@dataclass
class FrameData:
    """What one (scan, image) frame contributes to every pair it takes part in.

    range: (H, W) float32 metres, 0 = no return, nearest return per pixel.
    range_xyz: (H, W, 3) float32, LiDAR frame, the point behind each range pixel (0 where none).
    image: (h, w, 3) uint8 RGB network image (crop, then resize); None if not asked for.
    K_net: (3, 3) float64 camera-2 intrinsics of the network image.
    crop_box: (x0, y0, x1, y1) raw pixels, x1/y1 exclusive.
    cam_points: (M, 3) float32, P'_t in the camera-2 frame: points in front of camera 2 whose
        projection lands in the network image (and whose LiDAR range is within the range limits).
    cam_depth: (h, w) float32 metres, z-buffer of cam_points in the network image, 0 = none.
    camera_points: M = |P'_t|.
    range_bounds: (ceil(H/8), ceil(W/16), 6) float32, the box of the returns of each block of
        8 x 16 range pixels (`kitti_xmodal.geometry.correspondences.range_block_bounds`): the
        correspondence kernel culls with it the blocks that cannot land in image t1. None (a
        FrameData made by hand) makes `pair_labels` compute it for each pair.
    """

    range: np.ndarray
    range_xyz: np.ndarray
    image: np.ndarray | None
    K_net: np.ndarray
    crop_box: tuple[int, int, int, int]
    cam_points: np.ndarray
    cam_depth: np.ndarray
    camera_points: int
    range_bounds: np.ndarray | None = None


def fov_clip(cfg: PrepConfig) -> bool:
    """The kernels' ``fov_clip`` flag for ``cfg.pair.fov_rule`` (see `kitti_xmodal.config.PairConfig`)."""
    rule = cfg.pair.fov_rule
    if rule not in FOV_RULES:
        raise ValueError(f"pair.fov_rule must be one of {', '.join(FOV_RULES)}, got {rule!r}")
    return rule == "clip"


@njit(cache=True)
def _xyz_copy(scan):
    out = np.empty((scan.shape[0], 3), np.float32)
    for i in range(scan.shape[0]):
        out[i, 0] = scan[i, 0]
        out[i, 1] = scan[i, 1]
        out[i, 2] = scan[i, 2]
    return out


def _points_of(scan: np.ndarray) -> np.ndarray:
    scan = np.asarray(scan)
    if scan.ndim != 2 or scan.shape[1] < 3:
        raise ValueError(f"scan must be (N, 3) or (N, 4), got shape {scan.shape}")
    if scan.dtype == np.float32 and scan.shape[1] == 4 and scan.flags.c_contiguous:
        # NumPy's strided copy of three of four columns costs 1.3 ms a KITTI scan, ten times this.
        return _xyz_copy(scan)
    return np.ascontiguousarray(scan[:, :3], dtype=np.float32)


def compute_frame(
    scan: np.ndarray,
    image: np.ndarray,
    calib: Calibration,
    cfg: PrepConfig,
    *,
    network_image: bool = True,
    crop: tuple[int, int, int, int] | None = None,
) -> FrameData:
    """Labels of one frame.

    scan: (N, 4) float32 [x, y, z, reflectance] (or (N, 3)), LiDAR frame, metres.
    image: (Hr, Wr, 3) uint8 raw RGB image of camera 2.
    network_image: False skips the crop and resize (``image`` field None): pair labels need
        only the image's size, and the resize is a quarter of a frame's cost.
    crop: the raw-pixel box (x0, y0, x1, y1) the layout's reader prescribes (KITTI-360's
        `network_crop`); None: `crop_box`, the full-width band of ``cfg.image``.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got shape {image.shape} dtype {image.dtype}")
    xyz = _points_of(scan)
    rc, ic = cfg.range, cfg.image
    clip = fov_clip(cfg)
    rng, rng_xyz, _ = range_projection(
        xyz, rc.height, rc.width, rc.fov_up_deg, rc.fov_down_deg, rc.min_range, rc.max_range, clip
    )
    if crop is None:
        box = crop_box(image.shape[0], image.shape[1], ic.height, ic.width, ic.anchor)
    else:
        x0, y0, x1, y1 = tuple(int(v) for v in crop)
        box = (x0, y0, x1, y1)
        if not (0 <= x0 < x1 <= image.shape[1] and 0 <= y0 < y1 <= image.shape[0]):
            raise ValueError(f"crop {box} does not lie in the {image.shape[1]}x{image.shape[0]} image")
    net = crop_and_resize(image, box, ic.height, ic.width) if network_image else None
    K_net = adjust_intrinsics(calib.K, box, ic.height, ic.width)
    # Under the sensor rule P'_t holds only what the range image can hold, so that a cloud paired
    # with its own image can reach S = 1 (data_spec.md §3.2).
    cam_points, _, cam_depth = camera_fov_points(
        xyz,
        np.ascontiguousarray(calib.T_C2_L),
        K_net,
        ic.height,
        ic.width,
        rc.min_range,
        rc.max_range,
        0 if clip else rc.height,
        rc.fov_up_deg,
        rc.fov_down_deg,
    )
    return FrameData(
        range=rng,
        range_xyz=rng_xyz,
        image=net,
        K_net=K_net,
        crop_box=box,
        cam_points=cam_points,
        cam_depth=cam_depth,
        camera_points=int(cam_points.shape[0]),
        range_bounds=range_block_bounds(rng, rng_xyz),
    )
