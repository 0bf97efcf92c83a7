"""Pure geometry kernels (Numba, no I/O): spherical and pinhole projection, transforms, visibility, correspondences.

Every kernel is serial (`@njit(cache=True)`): the pipeline parallelises over processes, and a
threaded Numba kernel run before forked DataLoader workers start would kill them.
"""

from .correspondences import candidates, correspondences, depth_test, sample_visible_correspondences, seed_state
from .pinhole import (
    adjust_intrinsics,
    camera_fov_points,
    camera_pitch_deg,
    crop_and_resize,
    crop_box,
    field_crop_box,
    fov_mask,
    horizontal_field_deg,
    in_image,
    project_pinhole,
)
from .spherical import atan2_fast, project_block, range_projection, spherical_pixel, spherical_project, spherical_row
from .transforms import camera_t1_from_lidar_t2, invert_se3, lidar_t2_from_camera_t1, pair_transforms, transform_points
from .visibility import count_visible_columns, visible_mask

__all__ = [
    "adjust_intrinsics",
    "atan2_fast",
    "candidates",
    "sample_visible_correspondences",
    "seed_state",
    "camera_fov_points",
    "camera_pitch_deg",
    "camera_t1_from_lidar_t2",
    "correspondences",
    "count_visible_columns",
    "crop_and_resize",
    "crop_box",
    "depth_test",
    "field_crop_box",
    "fov_mask",
    "horizontal_field_deg",
    "in_image",
    "invert_se3",
    "lidar_t2_from_camera_t1",
    "pair_transforms",
    "project_block",
    "project_pinhole",
    "range_projection",
    "spherical_pixel",
    "spherical_project",
    "spherical_row",
    "transform_points",
    "visible_mask",
]
