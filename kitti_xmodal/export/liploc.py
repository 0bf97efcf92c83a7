"""LIP-Loc's inputs, prepared exactly as its KITTI loader prepares them (data_spec.md §8.4).

LIP-Loc (Shubodh et al., "LiDAR Image Pretraining for Cross-Modal Visual Place Recognition",
repository Shubodh/lidar-image-pretrain-VPR, ``dataloaders/KittiDataset.py`` and
``utils/rangeimage_utils.py``) trains on pairs of, per KITTI frame:

- **camera**: the whole ``image_2`` frame (e.g. 1241 x 376), RGB, resized to 224 x 224 with
  bilinear interpolation (OpenCV's INTER_LINEAR, albumentations' ``Resize``): no crop, the
  aspect ratio is not kept;
- **lidar**: the raw scan's range image in OverlapNet's projection (64 x 900, +3° / −25°,
  0 < r < 50 m, rows clipped, nearest point per pixel, −1 = none: `overlapnet.project_scan`),
  turned into 8 bits as uint8(r · 5.1) (truncated; the −1 of an empty pixel wraps to 251 on
  x86, as LIP-Loc's own casts do), repeated into 3 channels, cropped to rows 0..31 and columns
  W//3 .. 2·(W//3) − 1 (300..599: the 120° around the forward direction, the upper half of the
  rows; ``crop=False`` keeps all of it), then resized to 224 x 224 like the camera image;
- both then normalised with ImageNet's mean and standard deviation (pixel / 255, per channel)
  and put channel-first: what ``kitti_xmodal.data.liploc.LipLocDataset`` does when it reads
  the export. LIP-Loc's training transform adds a random ``CoarseDropout`` after that; that is
  an augmentation, not part of the data, and is left to the ``transform=`` hook.

The export keeps the two resized uint8 images (the part that needs the raw files), so the
normalisation stays a cheap step at load time and the files stay a quarter of the float size.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import InputError, StoreError
from .overlapnet import DEFAULT, project_scan

SIZE = 224
CROP_ROWS = 32
#: What uint8(−1 · 5.1) gives on x86: the value of an empty range pixel in LIP-Loc's images.
EMPTY_U8 = 251
RANGE_SCALE = 5.1
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
MAX_PIXEL = 255.0
FORMAT = "kitti-xmodal liploc 1"


def range_image_u8(scan: np.ndarray, crop: bool = True) -> np.ndarray:
    """LIP-Loc's 8-bit range image (32, 300, 3) uint8 of a raw (N, 4) float32 scan ((64, 900, 3)
    without the crop), before its resize."""
    rng = project_scan(scan, DEFAULT)[0]
    # float32 times a Python float stays float32, as in LIP-Loc; truncation toward zero is the cast.
    img = np.where(rng > 0, np.trunc(rng * RANGE_SCALE), EMPTY_U8).astype(np.uint8)
    if crop:
        third = img.shape[1] // 3
        img = img[:CROP_ROWS, third : 2 * third]
    return np.repeat(img[:, :, None], 3, axis=2)


def resized(img: np.ndarray, size: int = SIZE) -> np.ndarray:
    """albumentations' ``Resize(size, size)``: OpenCV bilinear to size x size (a no-op at that size)."""
    if img.shape[:2] == (size, size):
        return img
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_LINEAR)


def normalised(img: np.ndarray) -> np.ndarray:
    """albumentations' ``Normalize()`` (ImageNet mean / std, max pixel 255), float32, (H, W, C)."""
    mean = np.asarray(MEAN, np.float32) * np.float32(MAX_PIXEL)
    inv_std = np.reciprocal(np.asarray(STD, np.float32) * np.float32(MAX_PIXEL))
    return (img.astype(np.float32) - mean) * inv_std


def export_liploc(
    store_path: str | Path,
    seq: str,
    out_dir: str | Path,
    root: str | Path,
    crop: bool = True,
    size: int = SIZE,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write ``out_dir/<seq>/{camera,lidar}.npy`` ((N, size, size, 3) uint8, RGB / range),
    ``frame_id.npy`` (N,) int64, ``pose.npy`` (N, 4, 4) T_W_C2 and ``liploc.json`` for the
    store's frames with ``frame_ok``, from the raw files under ``root`` (KITTI odometry layout).
    """
    from ..readers.kitti import KittiOdometrySequence, read_image_file, read_scan_file
    from ..store.reader import open_store
    from ._folder import staged_folder

    if size < 1:
        raise ValueError(f"size={size} must be >= 1")
    if "/" in seq:
        raise InputError(Path(root), f"--root reads the KITTI odometry layout; {seq} is another layout")
    q = open_store(store_path)[seq]
    ok = np.asarray(q["frame_ok"][:], bool)
    fid = np.asarray(q["frame_id"][:], np.int64)[ok]
    if len(fid) == 0:
        raise StoreError(f"{store_path}: sequence {seq} has no usable frame")
    pose = np.asarray(q["pose"][:], np.float64)[ok]
    reader = KittiOdometrySequence(root, seq, require_files=False)
    shape = (len(fid), size, size, 3)
    with staged_folder(out_dir, seq, overwrite, "LIP-Loc") as tmp:
        cam = np.lib.format.open_memmap(tmp / "camera.npy", "w+", np.uint8, shape)
        lid = np.lib.format.open_memmap(tmp / "lidar.npy", "w+", np.uint8, shape)
        for k, f in enumerate(fid.tolist()):
            cam[k] = resized(read_image_file(reader.image_path(f)), size)
            lid[k] = resized(range_image_u8(read_scan_file(reader.scan_path(f), check_coverage=False), crop), size)
        cam.flush()
        lid.flush()
        del cam, lid
        np.save(tmp / "frame_id.npy", fid)
        np.save(tmp / "pose.npy", pose)
        meta = {
            "format": FORMAT,
            "sequence": seq,
            "frames": len(fid),
            "size": size,
            "crop": crop,
            "mean": MEAN,
            "std": STD,
            "max_pixel_value": MAX_PIXEL,
            "pose": "T_W_C2, metres (the store's pose)",
        }
        (tmp / "liploc.json").write_text(json.dumps(meta, indent=1) + "\n")
    return {"dir": Path(out_dir) / seq, "frames": len(fid), "size": size, "crop": crop}
