"""Cost of the LiDAR-to-LiDAR overlap label (lidar_overlap / lidar_yaw) in prep, same process.

    NUMBA_THREADING_LAYER=workqueue .venv/bin/python benchmarks/bench_overlap.py [--frames 150]

Runs the same prep twice (``pair.lidar_overlap`` on, then off) on the first N frames of the
KITTI-00-shaped sequence of ``bench_prep.py`` (real scans linked along the real poses of 00,
or its synthetic fallback without ../shared), one worker, and prints the CPU time of each run
and of its pair phase, and the per-pair cost of the overlap kernel against the pair labels
(``pair_labels``: visible columns of Eq. 8) on the same frames. CPU times, best of the repeats:
the machine may be shared, so the ratios are what to compare.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

import numpy as np  # noqa: E402


def prep_cpu(root: Path, out: Path, frames: int, on: bool) -> dict:
    from kitti_xmodal.config import PrepConfig
    from kitti_xmodal.prep import PrepOptions, prepare

    cfg = PrepConfig().with_overrides([f"pair.lidar_overlap={'true' if on else 'false'}"])
    t = time.process_time()
    stats = prepare(
        str(root),
        ["00"],
        str(out),
        config=cfg,
        options=PrepOptions(workers=1, stop=frames, progress=False, overwrite=True),
    ).stats
    stats["cpu_s"] = time.process_time() - t
    return stats


def per_pair(root: Path, frames: int, repeats: int) -> tuple[float, float, int]:
    from kitti_xmodal.config import PrepConfig
    from kitti_xmodal.labels import compute_frame, pair_labels
    from kitti_xmodal.labels.overlap import lidar_overlap_yaw
    from kitti_xmodal.readers import KittiOdometrySequence

    cfg = PrepConfig()
    r = KittiOdometrySequence(root, "00")
    n = min(frames, 40)
    img = np.zeros((*r.load_image(0).shape[:2], 3), np.uint8)
    fs = [compute_frame(r.load_scan(i), img, r.calib, cfg, network_image=False) for i in range(n)]
    pos = r.poses[:n, :3, 3]
    pairs = [(a, b) for a in range(n) for b in range(n) if np.linalg.norm(pos[a] - pos[b]) <= cfg.pair.max_distance]
    T_L_C2 = np.ascontiguousarray(r.calib.T_L_C2)

    def lab(p):
        pair_labels(fs[p[0]], fs[p[1]], r.poses[p[0]], r.poses[p[1]], r.calib, cfg)

    def ov(p):
        lidar_overlap_yaw(fs[p[0]], fs[p[1]], r.poses[p[0]], r.poses[p[1]], r.calib, cfg, T_L_C2)

    lab(pairs[0]), ov(pairs[0])  # compile / load the cache
    best = [np.inf, np.inf]
    for _ in range(repeats):
        for k, fn in enumerate((lab, ov)):
            t = time.thread_time()
            for p in pairs:
                fn(p)
            best[k] = min(best[k], (time.thread_time() - t) / len(pairs))
    return best[0], best[1], len(pairs)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)
    from bench_prep import build_inputs

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        what = build_inputs(tmp / "root", args.frames)
        print(f"inputs: {what}; first {args.frames} frames, one worker")
        t_lab, t_ov, n = per_pair(tmp / "root", args.frames, args.repeats)
        print(
            f"per pair ({n} pairs): pair_labels {t_lab * 1e3:.3f} ms, lidar_overlap_yaw {t_ov * 1e3:.3f} ms "
            f"(overlap / pair labels = {t_ov / t_lab:.2f})"
        )
        prep_cpu(tmp / "root", tmp / "warm.zarr", min(args.frames, 20), True)  # compile once
        runs = {}
        for _ in range(args.repeats):
            for on in (True, False):
                s = prep_cpu(tmp / "root", tmp / f"s{int(on)}.zarr", args.frames, on)
                old = runs.get(on)
                if old is None or s["cpu_s"] < old["cpu_s"]:
                    runs[on] = s
        on, off = runs[True], runs[False]
        print(
            f"prep CPU: overlap on {on['cpu_s']:.1f} s (pair blocks {on['pairs_s']:.1f} s wall), "
            f"off {off['cpu_s']:.1f} s (pair blocks {off['pairs_s']:.1f} s wall)"
        )
        print(
            f"overlap's share of prep time: {(on['cpu_s'] - off['cpu_s']) / on['cpu_s']:.1%} "
            f"(of the pair phase: {(on['pairs_s'] - off['pairs_s']) / on['pairs_s']:.1%})"
        )


if __name__ == "__main__":
    main()
