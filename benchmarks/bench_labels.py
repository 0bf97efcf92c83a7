"""Label kernels against the plain NumPy per-pair reference (kitti_xmodal/testing/numpy_reference.py), same process.

    NUMBA_THREADING_LAYER=workqueue .venv/bin/python benchmarks/bench_labels.py [--pairs N] [--quick]

Scans: a synthetic street (HDL-64E-like, ~114k points a scan, KITTI-like calibration), frames
every metre along it, so pairs within 20 m have real overlap; plus, where ../shared is present,
the real KITTI raw scans for the per-frame cost. Times are CPU time of the calling thread
(time.thread_time, with OpenCV held to one thread), best of several repeats: the machine is
shared, and wall time there measures the neighbours as much as the code. Prints per-item times, speed-ups, and the projected cost of KITTI-00
(4541 frames, 394,461 pairs within 20 m, 54,483 within 3 m) on one core.

The kernels read what `compute_frame` computes once per frame (range image, P'_t, z-buffer, and
the range-block boxes the correspondence kernel culls with, ``FrameData.range_bounds``); the
per-pair NumPy reference recomputes everything from the raw scans for every pair, and the
"cached NumPy" rows reuse the same per-frame arrays as the kernels.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")
ROOT = Path(__file__).resolve().parents[1]

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from kitti_xmodal.config import PrepConfig  # noqa: E402
from kitti_xmodal.geometry import (
    camera_t1_from_lidar_t2,
    correspondences,
    count_visible_columns,  # noqa: E402
    lidar_t2_from_camera_t1,
)
from kitti_xmodal.labels import compute_frame, pair_labels, view_similarity  # noqa: E402
from kitti_xmodal.testing import numpy_reference as ref  # noqa: E402

KITTI00 = dict(frames=4541, pairs=394_461, corr_pairs=54_483)


def best_of(fn, items, repeats):
    """Smallest mean CPU time per item over `repeats` passes over `items`, seconds."""
    best = np.inf
    for _ in range(repeats):
        t = time.thread_time()
        for it in items:
            fn(it)
        best = min(best, (time.thread_time() - t) / len(items))
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=12, help="pairs timed for the NumPy reference")
    ap.add_argument("--quick", action="store_true", help="fewer frames and repeats (smoke run)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)  # pipeline workers are single-threaded too; and thread_time sees one thread
    cfg = PrepConfig()
    calib = ref.kitti_like_calib()
    n_frames = 6 if args.quick else 21
    reps = 2 if args.quick else 5
    boxes = ref.street_scene(0)
    poses_L = [ref.lidar_pose(float(i), 0.2 * np.sin(i / 3.0), 0.02 * i) for i in range(n_frames)]
    poses_C = [T @ calib.T_L_C2 for T in poses_L]
    scans = [ref.raycast_scan(T, boxes, seed=i) for i, T in enumerate(poses_L)]
    img_shape = (376, 1241)
    image = np.random.default_rng(0).integers(0, 256, img_shape + (3,), dtype=np.uint8)
    print(f"synthetic street: {n_frames} scans, {np.mean([len(s) for s in scans]):.0f} points a scan")

    # warm-up (compilation / cache load) outside the timings
    frames = [compute_frame(s, image, calib, cfg) for s in scans]
    pair_labels(frames[0], frames[1], poses_C[0], poses_C[1], calib, cfg, True, 0)
    print(f"camera points |P'_t|: {np.mean([f.camera_points for f in frames]):.0f} a frame")

    rows = []

    # ---- per frame
    t_frame = best_of(lambda s: compute_frame(s, image, calib, cfg), scans, reps)
    rc, ic = cfg.range, cfg.image

    def ref_frame(s):
        ref.range_image(s[:, :3], rc.height, rc.width, rc.fov_up_deg, rc.fov_down_deg, rc.min_range, rc.max_range)
        box = ref.crop_box(*img_shape, ic.height, ic.width)
        Kn = ref.net_intrinsics(calib.P2[:, :3], box, ic.height, ic.width)
        ref.camera_points(
            s,
            calib.T_C2_C0 @ calib.T_C0_L,
            Kn,
            ic.height,
            ic.width,
            rc.min_range,
            rc.max_range,
            (rc.height, rc.fov_up_deg, rc.fov_down_deg),
        )

    t_frame_ref = best_of(ref_frame, scans[:4], max(2, reps // 2))
    rows.append(("compute_frame (range image, crop, P'_t, z-buffer)", t_frame, t_frame_ref))
    # Like for like: the reference makes no network image (OpenCV's INTER_AREA resize, about a
    # third of a frame), so the labels alone are what its time compares with.
    t_frame_labels = best_of(lambda s: compute_frame(s, image, calib, cfg, network_image=False), scans, reps)
    frame_like = ("compute_frame, labels only (what the reference does)", t_frame_labels, t_frame_ref)

    real = ROOT.parent / "shared" / "kitti-samples" / "raw" / "2011_09_26"
    if real.is_dir():
        from kitti_xmodal.readers import load_raw_calib, read_image_file, read_scan_file

        rcalib = load_raw_calib(real)
        rscans = [read_scan_file(real / "velodyne_points" / "data" / f"{i:010d}.bin") for i in range(10)]
        rimg = read_image_file(real / "image_02" / "data" / "0000000000.png")
        t_real = best_of(lambda s: compute_frame(s, rimg, rcalib, cfg), rscans, reps)
        print(
            f"real KITTI raw scans: compute_frame {t_real * 1e3:.2f} ms "
            f"({np.mean([len(s) for s in rscans]):.0f} points a scan)"
        )

    # ---- per pair: every (t1, t2) within the sequence (all within 20 m here)
    pairs = [(i, j) for i in range(n_frames) for j in range(n_frames)]
    rng = np.random.default_rng(0)
    ref_pairs = [pairs[k] for k in rng.choice(len(pairs), size=min(args.pairs, len(pairs)), replace=False)]
    close = [(i, j) for i, j in pairs if abs(i - j) <= 3]
    ref_close = [close[k] for k in rng.choice(len(close), size=min(args.pairs, len(close)), replace=False)]

    def fast_vis(ij):
        i, j = ij
        p = pair_labels(frames[i], frames[j], poses_C[i], poses_C[j], calib, cfg, False, 0)
        view_similarity(p.visible_columns, frames[i].camera_points, cfg.view.width, cfg.view.stride)

    def slow_vis(ij):
        i, j = ij
        ref.pair_labels_from_scans(scans[i], scans[j], img_shape, poses_C[i], poses_C[j], calib, cfg, False, 0)

    def fast_corr(ij):
        i, j = ij
        pair_labels(frames[i], frames[j], poses_C[i], poses_C[j], calib, cfg, True, i * 100003 + j)

    def slow_corr(ij):
        i, j = ij
        ref.pair_labels_from_scans(
            scans[i], scans[j], img_shape, poses_C[i], poses_C[j], calib, cfg, True, i * 100003 + j
        )

    t_vis = best_of(fast_vis, pairs, reps)
    t_vis_ref = best_of(slow_vis, ref_pairs, 1)
    rows.append(("pair: visible_columns + view similarity", t_vis, t_vis_ref))
    t_corr = best_of(fast_corr, close, reps)
    t_corr_ref = best_of(slow_corr, ref_close, 1)
    rows.append(("pair: + correspondences (pairs within 3 m)", t_corr, t_corr_ref))

    # ---- the same per-frame-cached algorithm in NumPy: what the Numba kernels alone buy
    T_L2 = {ij: lidar_t2_from_camera_t1(poses_C[ij[0]], poses_C[ij[1]], calib.T_L_C2) for ij in pairs}
    T_C1 = {ij: camera_t1_from_lidar_t2(poses_C[ij[0]], poses_C[ij[1]], calib.T_L_C2) for ij in close}

    def k_vis(ij):
        count_visible_columns(
            frames[ij[0]].cam_points, T_L2[ij], frames[ij[1]].range, rc.fov_up_deg, rc.fov_down_deg, cfg.pair.epsilon
        )

    def n_vis(ij):
        ref.visible_columns(
            frames[ij[0]].cam_points, T_L2[ij], frames[ij[1]].range, rc.fov_up_deg, rc.fov_down_deg, cfg.pair.epsilon
        )

    def k_corr(ij):
        f1, f2 = frames[ij[0]], frames[ij[1]]
        correspondences(
            f2.range,
            f2.range_xyz,
            T_C1[ij],
            f1.K_net,
            f1.cam_depth,
            cfg.pair.occlusion_margin,
            cfg.pair.occlusion_window,
            f2.range_bounds,
        )

    def n_corr(ij):
        f1, f2 = frames[ij[0]], frames[ij[1]]
        ref.correspondences(
            f2.range,
            f2.range_xyz,
            T_C1[ij],
            f1.K_net,
            f1.cam_depth,
            cfg.pair.occlusion_margin,
            cfg.pair.occlusion_window,
        )

    rows.append(
        ("kernel count_visible_columns vs cached NumPy", best_of(k_vis, pairs, reps), best_of(n_vis, ref_pairs, 2))
    )
    rows.append(
        (
            "kernel correspondences (all, no cap) vs cached NumPy",
            best_of(k_corr, close, reps),
            best_of(n_corr, ref_close, 2),
        )
    )

    # ---- what the field-of-view rule costs: the store's rule against the clipped projection
    clip_cfg = dataclasses.replace(cfg, pair=dataclasses.replace(cfg.pair, fov_rule="clip"))

    def k_vis_clip(ij):
        count_visible_columns(
            frames[ij[0]].cam_points,
            T_L2[ij],
            frames[ij[1]].range,
            rc.fov_up_deg,
            rc.fov_down_deg,
            cfg.pair.epsilon,
            True,
        )

    fov_rows = [
        (
            "compute_frame",
            best_of(lambda s: compute_frame(s, image, calib, cfg), scans, reps),
            best_of(lambda s: compute_frame(s, image, calib, clip_cfg), scans, reps),
        ),
        ("kernel count_visible_columns", best_of(k_vis, pairs, reps), best_of(k_vis_clip, pairs, reps)),
    ]

    rows.append(frame_like)
    print()
    print(f"{'what':56s} {'numba':>10s} {'numpy':>10s} {'speed-up':>9s}")
    for name, fast, slow in rows:
        print(f"{name:56s} {fast * 1e3:8.3f}ms {slow * 1e3:8.2f}ms {slow / fast:8.0f}x")
    print(f"\n{'pair.fov_rule':56s} {'sensor':>10s} {'clip':>10s} {'ratio':>9s}")
    for name, sensor, clip in fov_rows:
        print(f"{name:56s} {sensor * 1e3:8.3f}ms {clip * 1e3:8.3f}ms {sensor / clip:9.3f}")
    core_s = KITTI00["frames"] * t_frame + KITTI00["pairs"] * t_vis + KITTI00["corr_pairs"] * (t_corr - t_vis)
    print(
        f"\nKITTI-00 label compute (no I/O): {core_s:.0f} core-seconds, {core_s / 2:.0f} s on 2 cores "
        f"(frames {KITTI00['frames'] * t_frame:.0f} s, pairs {KITTI00['pairs'] * t_vis:.0f} s, "
        f"correspondences {KITTI00['corr_pairs'] * (t_corr - t_vis):.0f} s)"
    )
    ratio_vis, ratio_corr = rows[1][2] / rows[1][1], rows[2][2] / rows[2][1]
    print(
        f"per-pair speed-up vs the per-pair NumPy reference: {ratio_vis:.0f}x (visibility), "
        f"{ratio_corr:.0f}x (with correspondences); target >= 200x"
    )


if __name__ == "__main__":
    main()
