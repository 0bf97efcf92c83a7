"""kitti-xmodal: camera-to-LiDAR place recognition on KITTI-format data."""

__version__ = "0.1.0"
