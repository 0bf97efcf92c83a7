"""KITTI-00-sized prep run: time, throughput, store size and peak memory.

The sequence follows the real poses of KITTI odometry 00 (4541 frames, ~394k pairs within 20 m,
~54k within 3 m) with the real calibration of 00; its frames are hard links to the ten real
scans and images of ``../shared/kitti-samples/raw`` (real sizes and point counts, so the kernels
cost what they cost on KITTI; the labels themselves are meaningless, since the scans do not
match the poses). This measures the pipeline, not the synthetic world. Without ../shared, a
small synthetic sequence is linked instead (and the numbers are not comparable).

    python benchmarks/bench_prep.py [--frames 4541] [--workers 2] [--compare 1500] [--repeat 1]
    python benchmarks/bench_prep.py --frames 600      # a few minutes: the first 600 frames of the route

``--compare N`` also runs the first N frames, to show that peak memory does not grow with length.
An untimed 70-frame prep runs first, so that every timed run finds Numba's cache warm.
Page cache: ten distinct input files stay cached, so this excludes disk reads of real inputs.

**The floor.** In the same run, on the same inputs, the bench measures what no prep can avoid:
reading every scan and decoding every image once, on all cores at once (wall time of a process
pool of ``--workers``), plus the label kernels' compute (``compute_frame`` for every frame,
``pair_labels`` for every pair, with correspondences for the pairs within ``corr_distance``)
divided by the cores. The kernels are timed in CPU time on the distinct inputs (frames linking
the same files have the same FrameData, so they are computed once) along the real poses, on a
uniform sample of ``--floor-pairs`` pairs, and scaled to the counts; they too run on all cores
at once (each worker of the pool times a share), so that a core is as fast as it is during a
prep, when the other cores are busy too. The prep's wall time over
the floor is the ratio the pipeline is judged by (its target: at most 1.5); on a shared machine the
prep's CPU time over the cores is printed beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("XMODAL_SHARED", REPO.parent / "shared")) / "kitti-samples"


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def build_inputs(root: Path, frames: int) -> str:
    import numpy as np

    from kitti_xmodal.readers import load_poses
    from kitti_xmodal.testing.fixtures import link_sequence, write_sequence

    poses_file = SHARED / "odometry" / "poses" / "00.txt"
    raw = SHARED / "raw" / "2011_09_26"
    if poses_file.is_file() and raw.is_dir():
        poses = load_poses(poses_file)[:frames]
        scans = [raw / "velodyne_points" / "data" / f"{i:010d}.bin" for i in range(10)]
        images = [raw / "image_02" / "data" / f"{i:010d}.png" for i in range(10)]
        calib = (SHARED / "odometry" / "sequences" / "00" / "calib.txt").read_text()
        link_sequence(root, "00", poses, scans, images, calib)
        return "real KITTI scans/images (raw 2011_09_26, 10 frames linked) along poses/00.txt"
    src = root / "_src"
    write_sequence(src, "00", n=10, seed=0, image_size=(376, 1241), rays=(64, 1800))
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 2, 3] = np.arange(frames) * 0.9
    seq = src / "sequences" / "00"
    link_sequence(
        root,
        "00",
        poses,
        sorted((seq / "velodyne").glob("*.bin")),
        sorted((seq / "image_2").glob("*.png")),
        (seq / "calib.txt").read_text(),
    )
    return "SYNTHETIC fallback (../shared missing): straight route, 10 synthetic frames linked"


def run_once(frames: int, workers: int, work: Path) -> dict:
    """One prep run in a fresh child process, so its peak memory is its own."""
    import subprocess

    out_json = work / f"result_{frames}.json"
    shutil.rmtree(work / f"store_{frames}.zarr", ignore_errors=True)  # a repeat must not find it complete
    code = f"""
import json, os, resource, time
from kitti_xmodal.config import PrepConfig
from kitti_xmodal.prep import PrepOptions, prepare
t = time.perf_counter()
stats = prepare({str(work / "root")!r}, ['00'], {str(work / f"store_{frames}.zarr")!r}, config=PrepConfig(),
                options=PrepOptions(workers={workers}, stop={frames}, progress=False)).stats
stats['wall_s'] = time.perf_counter() - t
me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
stats['driver_maxrss_mb'] = me.ru_maxrss / 1024
stats['worker_maxrss_mb'] = kids.ru_maxrss / 1024
stats['cpu_s'] = me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime
json.dump(stats, open({str(out_json)!r}, 'w'))
"""
    subprocess.run([sys.executable, "-c", code], check=True)
    stats = json.loads(out_json.read_text())
    store = work / f"store_{frames}.zarr"
    from kitti_xmodal.store import open_store

    q = open_store(store)["00"]
    stats.update(
        {
            "frames": q.n_frames,
            "pairs": q.n_pairs,
            "corr_pairs": q.n_corr_pairs,
            "store_bytes": _du(store),
            "workers": workers,
        }
    )
    # Peak of the whole run, counted generously: the driver plus every worker at its own peak.
    stats["peak_total_mb"] = stats["driver_maxrss_mb"] + workers * stats["worker_maxrss_mb"]
    return stats


def _read_decode(paths: list[tuple[str, str]]) -> float:
    """Read and decode ``paths``; returns the CPU seconds it took."""
    import cv2
    import numpy as np

    cv2.setNumThreads(1)
    t = time.process_time()
    for scan, image in paths:
        np.fromfile(scan, dtype=np.float32)
        if cv2.imread(image, cv2.IMREAD_COLOR) is None:
            raise RuntimeError(f"{image}: cannot decode")
    return time.process_time() - t


def _kernel_share(job: tuple) -> dict:
    """CPU time of the label kernels on this worker's share of the floor's inputs (`measure_floor`)."""
    import cv2
    import numpy as np

    from kitti_xmodal.config import PrepConfig
    from kitti_xmodal.labels import compute_frame, pair_labels
    from kitti_xmodal.prep.plan import make_reader, mine
    from kitti_xmodal.prep.tasks import pair_seed

    root, frames, share, workers, n_pairs, seed, repeats = job
    cv2.setNumThreads(1)
    cfg = PrepConfig()
    reader = make_reader(
        {"root": str(root), "seq": "00", "poses": None, "start": None, "stop": frames, "skip_bad": False}
    )
    n = len(reader)
    paths = [(reader.scan_path(int(f)), reader.image_path(int(f))) for f in reader.frame_ids]
    key = [(os.stat(a).st_ino, os.stat(b).st_ino) for a, b in paths]
    distinct: dict = {}
    for row, k in enumerate(key):
        distinct.setdefault(k, row)
    inputs = {k: (reader.load_scan(row), reader.load_image(row)) for k, row in distinct.items()}
    fd = {k: compute_frame(scan, img, reader.calib, cfg) for k, (scan, img) in inputs.items()}  # warm
    t = time.thread_time()
    for _ in range(repeats):
        for scan, img in inputs.values():
            compute_frame(scan, img, reader.calib, cfg)
    frame_cpu = (time.thread_time() - t) / (repeats * len(inputs)) * n
    pairs, dist, corr = mine(reader.poses, np.ones(n, bool), cfg)
    with_corr = np.zeros(len(pairs), bool)
    with_corr[corr] = True
    rng = np.random.default_rng(seed)
    sample = np.sort(rng.choice(len(pairs), size=min(n_pairs, len(pairs)), replace=False))
    mine_share = sample[share::workers]
    poses, fids = reader.poses, reader.frame_ids
    t = time.thread_time()
    for i in mine_share.tolist():
        t1, t2 = int(pairs[i, 0]), int(pairs[i, 1])
        sd = pair_seed(cfg.seed, "00", fids[t1], fids[t2]) if with_corr[i] else 0
        pair_labels(fd[key[t1]], fd[key[t2]], poses[t1], poses[t2], reader.calib, cfg, bool(with_corr[i]), sd)
    return {
        "frame_cpu": frame_cpu,
        "pair_cpu": time.thread_time() - t,
        "pairs": len(pairs),
        "sampled": len(sample),
        "distinct": len(distinct),
    }


def measure_floor(root: Path, frames: int, workers: int, n_pairs: int, seed: int = 0) -> dict:
    """The floor of a prep of the first ``frames`` frames of ``root``'s sequence 00 (module docstring).

    Everything runs on all cores at once, as a prep does: the read+decode on a pool of
    ``workers`` processes, then the kernels on the same pool, each process timing (in its own
    CPU time) a share of the sampled pairs and every distinct frame. Measured so, a core's
    speed is the speed it has while the other cores are busy too (shared caches and memory
    bandwidth, clock), which is what the prep's workers get.
    """
    from concurrent.futures import ProcessPoolExecutor

    from kitti_xmodal.prep.plan import make_reader

    reader = make_reader(
        {"root": str(root), "seq": "00", "poses": None, "start": None, "stop": frames, "skip_bad": False}
    )
    paths = [(str(reader.scan_path(int(f))), str(reader.image_path(int(f)))) for f in reader.frame_ids]
    parts = [paths[i::workers] for i in range(workers)]
    jobs = [(root, frames, share, workers, n_pairs, seed, 3) for share in range(workers)]
    with ProcessPoolExecutor(workers) as pool:
        # Start the workers and pay their imports, the Numba cache and first calls first.
        list(pool.map(_read_decode, [p[:2] for p in parts]))
        list(pool.map(_kernel_share, [(root, min(frames, 40), s, workers, 50, seed, 1) for s in range(workers)]))
        # 1. Read and decode every input once, on all cores.
        t = time.perf_counter()
        io_cpu = sum(pool.map(_read_decode, parts))
        io_s = time.perf_counter() - t
        # 2. The kernels, on all cores.
        shares = list(pool.map(_kernel_share, jobs))
    frame_cpu = sum(s["frame_cpu"] for s in shares) / workers  # every share timed every frame
    pair_cpu = sum(s["pair_cpu"] for s in shares) * shares[0]["pairs"] / max(shares[0]["sampled"], 1)
    floor = io_s + (frame_cpu + pair_cpu) / workers
    # The same in CPU time throughout: on a shared machine, wall time measures the neighbours too.
    floor_cpu = (io_cpu + frame_cpu + pair_cpu) / workers
    return {
        "io_s": io_s,
        "io_cpu_s": io_cpu,
        "floor_cpu_s": floor_cpu,
        "frame_kernels_cpu_s": frame_cpu,
        "pair_kernels_cpu_s": pair_cpu,
        "floor_s": floor,
        "floor_pairs_sampled": int(shares[0]["sampled"]),
        "floor_distinct_frames": int(shares[0]["distinct"]),
    }


def report_floor(s: dict, f: dict, workers: int) -> None:
    print(
        f"  floor {f['floor_s']:.1f} s = read+decode every input once on {workers} cores {f['io_s']:.1f} s "
        f"+ kernels ({f['frame_kernels_cpu_s']:.1f} frame + {f['pair_kernels_cpu_s']:.1f} pair core-s) / {workers}"
    )
    print(
        f"  prep {s['wall_s']:.1f} s / floor {f['floor_s']:.1f} s = ratio {s['wall_s'] / f['floor_s']:.2f} (wall time; target 1.5)"
    )
    print(
        f"  in CPU time: prep {s['cpu_s'] / workers:.1f} s / floor {f['floor_cpu_s']:.1f} s per core "
        f"(read+decode {f['io_cpu_s']:.1f} core-s) = ratio {s['cpu_s'] / workers / f['floor_cpu_s']:.2f} "
        f"(what the wall-time ratio is on an otherwise idle machine)"
    )


def report(s: dict) -> None:
    print(f"  frames {s['frames']}, pairs {s['pairs']}, corr pairs {s['corr_pairs']}, workers {s['workers']}")
    print(
        f"  wall {s['wall_s']:.1f} s  (plan {s['plan_s']:.1f}, frame blocks {s['frames_s']:.1f}, "
        f"pair blocks {s['pairs_s']:.1f}, finalise {s['finalise_s']:.1f})"
    )
    print(
        f"  CPU {s['cpu_s']:.0f} s in all: {s['cpu_s'] / s['wall_s']:.2f} cores busy on average "
        f"(2 = the run had both cores to itself; the machine is shared)"
    )
    print(
        f"  {s['frames'] / s['wall_s']:.1f} frames/s, {s['pairs'] / s['wall_s']:.0f} pairs/s overall; "
        f"pair phase {s['pairs'] / max(s['pairs_s'], 1e-9):.0f} pairs/s"
    )
    print(
        f"  frames recomputed by pair blocks: {s['frames_computed_in_pair_blocks']} "
        f"({s['frames_computed_in_pair_blocks'] / s['frames']:.2f} per frame)"
    )
    print(
        f"  store {s['store_bytes'] / 2**30:.2f} GiB; peak RSS driver {s['driver_maxrss_mb']:.0f} MB, "
        f"worker {s['worker_maxrss_mb']:.0f} MB, total <= {s['peak_total_mb']:.0f} MB"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4541)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--compare", type=int, default=0, help="also run the first N frames (memory vs length)")
    ap.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one, removed)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--repeat", type=int, default=1, help="prep runs of the full length; the fastest counts")
    ap.add_argument("--floor-pairs", type=int, default=6000, help="pairs sampled to time the pair kernels")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_prep_"))
    try:
        t = time.perf_counter()
        what = build_inputs(work / "root", args.frames)
        print(f"inputs: {what}; {args.frames} frames written in {time.perf_counter() - t:.1f} s")
        print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start")
        # Numba compiles each kernel once per checkout (its on-disk cache is keyed by the source
        # path): a small prep first, untimed, so that the timed runs and the floor both find the
        # cache warm, as every run after a user's first does.
        t = time.perf_counter()
        run_once(min(args.frames, 70), args.workers, work)
        print(f"warm-up: a {min(args.frames, 70)}-frame prep (Numba cache) in {time.perf_counter() - t:.1f} s, untimed")
        results = {}
        for n in ([args.compare] if args.compare else []) + [args.frames]:
            runs = []
            for r in range(args.repeat if n == args.frames else 1):
                print(f"run: first {n} frames" + (f" ({r + 1} of {args.repeat})" if args.repeat > 1 else ""))
                runs.append(run_once(n, args.workers, work))
                report(runs[-1])
            results[n] = min(runs, key=lambda s: s["wall_s"])
        full = results[args.frames]
        print(f"floor: first {args.frames} frames (load average {os.getloadavg()[0]:.1f})")
        floor = measure_floor(work / "root", args.frames, args.workers, args.floor_pairs)
        full["floor"] = floor
        report_floor(full, floor, args.workers)
        ok_time = full["wall_s"] < 300 if args.frames >= 4541 else True
        print(f"  uncontended 2-core estimate: {full['cpu_s'] / 2:.0f} s (CPU time / 2)")
        ok_mem = full["peak_total_mb"] < 4096
        print(
            f"KITTI-00 target: < 300 s ({'met' if ok_time else 'MISSED'}), < 4 GB peak ({'met' if ok_mem else 'MISSED'})"
        )
        if args.json:
            args.json.write_text(json.dumps({"inputs": what, "results": results}, indent=2))
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
