"""One synthetic frame (LiDAR sweep and 1241x376 camera image) with the compiled shading kernels
against the whole-array NumPy formulation they replaced (kitti_xmodal/testing/synth_shading_reference.py).

Both paths cast the same rays with open3d; they differ in what happens to the hits (compaction,
materials, light, tone). The two alternate frame by frame, so a busy machine slows both alike.
CPU seconds of this process are reported beside wall time: open3d's ray casting is threaded.

    python benchmarks/bench_synth.py [--frames 12] [--seed 11]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

import numpy as np  # noqa: E402

from kitti_xmodal.synth import build_world  # noqa: E402
from kitti_xmodal.synth.sensors import LidarModel, cast, cast_lidar, pixel_rays, render_camera, rotate  # noqa: E402
from kitti_xmodal.testing import synth_shading_reference as ref  # noqa: E402


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    world = build_world("00", frames=80, seed=args.seed)
    rays = pixel_rays(world.K)
    frames = np.linspace(0, 79, args.frames).round().astype(int)

    def new(i):
        e = world.epoch(i)
        cast_lidar(world.scene, world.T_S_L(i), np.random.default_rng(i), world.lidar, epoch=e)
        render_camera(
            world.scene, world.T_S_C2(i), world.K, world.appearance, rng=np.random.default_rng(i), epoch=e, rays=rays
        )

    def old(i):
        e = world.epoch(i)
        T = world.T_S_L(i)
        hits = ref.cast_reference(world.scene, T[:3, 3], rotate(T[:3, :3], LidarModel().directions()), e)
        ref.surface_reference(world.scene, hits)  # the LiDAR's share of the old path (its noise draws are the same)
        ref.render_camera_reference(
            world.scene, world.T_S_C2(i), world.K, world.appearance, rng=np.random.default_rng(i), epoch=e, rays=rays
        )

    def cast_only(i):
        e = world.epoch(i)
        T = world.T_S_C2(i)
        cast(world.scene, T[:3, 3], rotate(T[:3, :3], rays).astype(np.float32), e)

    new(0), old(0), cast_only(0)  # compile, build the casters
    rows = {"kernels": [], "numpy": [], "camera rays alone": []}
    for i in frames:
        rows["kernels"].append(_timed(lambda: new(i)))
        rows["numpy"].append(_timed(lambda: old(i)))
        rows["camera rays alone"].append(_timed(lambda: cast_only(i)))
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in rows.items()}
    print(f"{args.frames} frames of an 80-frame town (seed {args.seed}), median per frame:")
    print(f"{'path':22s} {'wall':>9s} {'CPU':>9s}")
    for k, (w, c) in med.items():
        print(f"{k:22s} {w * 1e3:7.0f}ms {c * 1e3:7.0f}ms")
    (wn, cn), (wo, co) = med["kernels"], med["numpy"]
    print(f"speed-up per frame: {wo / wn:.2f}x wall, {co / cn:.2f}x CPU")


if __name__ == "__main__":
    main()
