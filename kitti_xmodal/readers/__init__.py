"""Dataset readers behind one small interface (`SequenceReader`)."""
from .calib import Calibration, load_odometry_calib, load_raw_calib, parse_calib_text
from .kitti import (FileRecord, KittiOdometrySequence, SequenceReader, content_digest, file_digest, load_poses,
                    read_image_file, read_image_record, read_scan_file, read_scan_record)

__all__ = [
    "Calibration",
    "FileRecord",
    "content_digest",
    "file_digest",
    "read_image_record",
    "read_scan_record",
    "KittiOdometrySequence",
    "SequenceReader",
    "load_odometry_calib",
    "load_poses",
    "load_raw_calib",
    "parse_calib_text",
    "read_image_file",
    "read_scan_file",
]
