"""The per-point checks of a scan in one pass (`kitti_xmodal.readers.kitti.read_scan_record`).

NumPy's version makes five temporaries of the scan's size and costs ~1 ms a KITTI scan, five
times reading the file; prep reads every scan. Kept out of the reader module so that reading a
scan elsewhere does not import Numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def scan_counts(pts: np.ndarray, sin_lower: np.float32):
    """(points with a NaN or infinite value, points with r > 1e-6, of those the ones below the
    elevation whose sine is ``sin_lower``) of an (N, 4) float32 scan.

    The arithmetic is NumPy's float32 arithmetic of the same expressions: r = sqrt(x·x + y·y +
    z·z) and z < sin_lower·r, evaluated in the same order.
    """
    bad = 0
    ok = 0
    below = 0
    tiny = np.float32(1e-6)
    for i in range(pts.shape[0]):
        x = pts[i, 0]
        y = pts[i, 1]
        z = pts[i, 2]
        w = pts[i, 3]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z) and np.isfinite(w)):
            bad += 1
            continue
        r = np.sqrt(x * x + y * y + z * z)
        if r > tiny:
            ok += 1
            if z < sin_lower * r:
                below += 1
    return bad, ok, below
