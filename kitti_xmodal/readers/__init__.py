"""Dataset readers behind one small interface (`SequenceReader`)."""
from .calib import Calibration, load_odometry_calib, load_raw_calib, parse_calib_text
from .kitti import KittiOdometrySequence, SequenceReader, load_poses, read_scan_file, read_image_file

__all__ = [
    "Calibration",
    "KittiOdometrySequence",
    "SequenceReader",
    "load_odometry_calib",
    "load_poses",
    "load_raw_calib",
    "parse_calib_text",
    "read_image_file",
    "read_scan_file",
]
