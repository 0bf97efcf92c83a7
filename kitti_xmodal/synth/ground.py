"""Where a ground point lies beside the driven path: its lateral offset and its coordinate along
the path, from the nearest path sample in the raster of `scene.GroundMap`.

Compiled, and shared by the ground map's own lookup and the materials kernel (which inlines it),
so that both give a hit the same road, lane marking or sidewalk.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _path_coords(x, y, origin, res, nearest, pos, tan, arc):
    """(lateral offset, +left; along-path coordinate) of ground point (x, y), metres, from the
    nearest driven-path sample in the raster (`scene.GroundMap`)."""
    H, W = nearest.shape
    ix = min(max(np.int64(np.floor((x - origin[0]) / res)), 0), W - 1)
    iy = min(max(np.int64(np.floor((y - origin[1]) / res)), 0), H - 1)
    j = nearest[iy, ix]
    dx, dy = x - pos[j, 0], y - pos[j, 1]
    return tan[j, 0] * dy - tan[j, 1] * dx, arc[j] + (tan[j, 0] * dx + tan[j, 1] * dy)


@njit(cache=True)
def path_coords(xy, origin, res, nearest, pos, tan, arc):
    """`_path_coords` of every row of ``xy`` (K, 2) float64: (lateral (K,), along (K,))."""
    lat, along = np.empty(xy.shape[0]), np.empty(xy.shape[0])
    for k in range(xy.shape[0]):
        lat[k], along[k] = _path_coords(xy[k, 0], xy[k, 1], origin, res, nearest, pos, tan, arc)
    return lat, along
