"""Dataset readers behind one small interface (`SequenceReader`)."""

from .calib import Calibration, load_odometry_calib, load_raw_calib, parse_calib_text
from .kitti import (
    FileRecord,
    KittiOdometrySequence,
    SequenceReader,
    content_digest,
    file_digest,
    load_poses,
    read_image_file,
    read_image_record,
    read_scan_file,
    read_scan_record,
)
from .kitti360 import Kitti360Sequence, load_cam0_to_world, load_kitti360_calib
from .registry import LAYOUTS, canonical_sequence, make_reader

__all__ = [
    "Calibration",
    "FileRecord",
    "content_digest",
    "file_digest",
    "read_image_record",
    "read_scan_record",
    "Kitti360Sequence",
    "KittiOdometrySequence",
    "LAYOUTS",
    "canonical_sequence",
    "load_cam0_to_world",
    "load_kitti360_calib",
    "make_reader",
    "SequenceReader",
    "load_odometry_calib",
    "load_poses",
    "load_raw_calib",
    "parse_calib_text",
    "read_image_file",
    "read_scan_file",
]
