"""Cost of the per-frame input digests (data_spec.md §5) against the frame they guard.

Times, on real KITTI raw files, one frame's reads the old way (np.fromfile + cv2.imread, no
digest) and the new way (one read into a buffer, CRC-32C of it, decode from the buffer), and
`compute_frame` on the same inputs; prints the digests' share of a frame, and zlib's CRC-32
(the digest of stores made before) beside the CRC-32C. Ratios only mean
something within one run.

    python benchmarks/bench_digest.py [--repeat 20]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np

from kitti_xmodal.config import PrepConfig
from kitti_xmodal.labels import compute_frame
from kitti_xmodal.readers import content_digest, load_raw_calib, read_image_record, read_scan_record

SHARED = Path(os.environ.get("XMODAL_SHARED", Path(__file__).resolve().parents[2] / "shared"))
RAW = SHARED / "kitti-samples" / "raw" / "2011_09_26"


def _medians(fns, repeat: int) -> list[float]:
    """Median time of each function, run interleaved so that load from other jobs hits all alike."""
    for fn in fns:
        fn()  # warm the page cache and any JIT
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeat):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in times]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    scan = sorted((RAW / "velodyne_points" / "data").glob("*.bin"))[0]
    image = sorted((RAW / "image_02" / "data").glob("*.png"))[0]
    calib = load_raw_calib(RAW)
    cfg = PrepConfig()

    def old_reads():
        pts = np.fromfile(scan, np.float32).reshape(-1, 4)
        img = cv2.cvtColor(cv2.imread(str(image), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        return pts, img

    def new_reads():
        return read_scan_record(scan, check_coverage=False)[0], read_image_record(image)[0]

    pts, img = old_reads()
    raw = [np.fromfile(scan, np.uint8), np.fromfile(image, np.uint8)]
    t_old, t_new, t_frame, t_crc, t_zlib = _medians(
        [
            old_reads,
            new_reads,
            lambda: compute_frame(pts, img, calib, cfg),
            lambda: [content_digest(b) for b in raw],
            lambda: [content_digest(b, "crc32") for b in raw],
        ],
        args.repeat,
    )
    extra = t_new - t_old
    print(f"scan {scan.stat().st_size / 1e6:.2f} MB, image {image.stat().st_size / 1e6:.2f} MB")
    print(f"reads without digests      {1e3 * t_old:7.2f} ms")
    print(f"reads with digests         {1e3 * t_new:7.2f} ms  (+{1e3 * extra:.2f} ms)")
    print(f"compute_frame              {1e3 * t_frame:7.2f} ms")
    print(
        f"CRC-32C of both files      {1e3 * t_crc:7.2f} ms  (zlib's CRC-32: {1e3 * t_zlib:.2f} ms, {t_zlib / t_crc:.1f}x)"
    )
    print(
        f"CRC-32C / (reads + frame)  {t_crc / (t_old + t_frame):7.1%}   (reads with - without: {extra / (t_old + t_frame):.1%})"
    )


if __name__ == "__main__":
    main()
