"""CF-style attributes of the store's arrays, and the angles of the range image's rows and columns.

One table for every labelled view of a store: the xarray Dataset of `kitti_xmodal.open_dataset`
and the netCDF-4 / HDF5 export (`kitti_xmodal.store.export.export_h5`). ``units`` are UDUNITS
strings as CF asks ("1" for counts and ratios); identifiers and indices (frame numbers, rows,
pixel indices, digests) have none, as CF leaves them. ``long_name`` is the schema's description
(`schema.ArraySpec.units`), which also says what a fill value means.
"""

from __future__ import annotations

import numpy as np

from . import schema

#: CF ``units`` of each array; absent = an identifier or index, no units.
CF_UNITS = {
    "pose": "m",  # the translation column; the rotation block is dimensionless
    "range": "m",
    "image": "1",  # 8-bit RGB values
    "camera_points": "1",
    "pair_distance": "m",
    "visible_columns": "1",
    "view_similarity": "1",
    "lidar_overlap": "1",
    "lidar_yaw": "rad",
    "corr_count": "1",
    "corr_image_uv": "1",  # network-image pixels (UDUNITS has no pixel)
}


def cf_attrs(name: str) -> dict[str, str]:
    """``long_name`` and, where it has one, ``units`` of array ``name``."""
    spec = schema.BY_NAME.get(name)
    if spec is None:  # the done-masks
        return {"long_name": "block written (prep bookkeeping)"}
    out = {"long_name": spec.units}
    if name in CF_UNITS:
        out["units"] = CF_UNITS[name]
    return out


def column_azimuth_deg(width: int) -> np.ndarray:
    """(W,) float64: the azimuth of each range column's centre, degrees clockwise from the
    LiDAR's forward axis (+x) seen from above, in (−180, 180): §3.2's yaw = (2(c + ½)/W − 1)·180°,
    so column W/2 looks (just right of) forward and columns grow clockwise."""
    return (2.0 * (np.arange(width) + 0.5) / width - 1.0) * 180.0


def row_elevation_deg(height: int, fov_up_deg: float, fov_down_deg: float) -> np.ndarray:
    """(H,) float64: the elevation of each range row's centre, degrees above the LiDAR's
    horizontal plane: fov_down + (1 − (r + ½)/H)(fov_up − fov_down), row 0 the top (§3.2)."""
    r = np.arange(height) + 0.5
    return fov_down_deg + (1.0 - r / height) * (fov_up_deg - fov_down_deg)
