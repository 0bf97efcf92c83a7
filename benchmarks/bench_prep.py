"""KITTI-00-sized prep run on distinct frames: time, throughput, store size and peak memory, against the run's floor.

**Inputs.** By default (``--inputs drive``) a synthetic drive along the real poses of KITTI odometry
00 (4541 frames, ~394k pairs within 20 m, ~54k within 3 m), made by ``xmodal-synth --trajectory``:
every frame has its own scan (~118k points, 1.9 MB) and its own image (0.84 MB PNG), and each
scan's geometry is what the LiDAR saw at that pose, so the pair kernels meet as many distinct
geometries as on a real drive and the labels mean something. Synthesis takes ~10 minutes on two
cores; the drive is kept in ``--inputs-dir`` (default ``~/.cache/kitti-xmodal/bench-prep``) and
reused by later runs. Without ../shared (no real poses) the drive follows the synthesiser's own
route instead.

``--inputs linked`` is the older mode: the frames are hard links to the ten real scans and images
of ``../shared/kitti-samples/raw``. It costs nothing to build, but it hides two things: every read
after the first ten hits the page cache, and the kernels reuse ten geometries that stay in the
CPU's caches, so both the prep and its floor run faster than on a real drive.

    python benchmarks/bench_prep.py [--frames 4541] [--workers 2] [--compare 1500] [--repeat 1]
    python benchmarks/bench_prep.py --frames 1500      # the first 1500 poses of the route
    python benchmarks/bench_prep.py --inputs linked    # the hard-link mode

``--compare N`` also runs the first N frames, to show that peak memory does not grow with length.
An untimed 70-frame prep runs first, so that every timed run finds Numba's cache warm.

**Page cache.** Before the prep and again before the floor, dirty pages are flushed (``sync``), so
that neither pays for writing back what an earlier step wrote (a just-synthesised drive is 12 GB,
and writing it back slowed a prep right after it by 18 %). ``--page-cache warm`` (default): every
input file is then read through once, so both find the inputs in memory and neither pays the
disk (12 GB of KITTI-00-sized inputs fit in 24 GB). ``--page-cache cold`` drops the page cache before
each instead (needs root), so both read every input from disk.

**The floor.** In the same run, on the same inputs, the bench measures what no prep can avoid:
reading every scan and decoding every image once, on all cores at once (wall time of a process
pool of ``--workers``), plus the label kernels' compute divided by the cores. The kernels are
timed in CPU time on a uniform sample of ``--floor-blocks`` of the prep's own pair blocks (4096
pairs each): every frame a block touches is computed (``compute_frame`` with the real image,
timed per frame), then the block is labelled as a prep's pair block labels it, in one call of
the block kernel (``visible_columns_block``, in its cache-friendly order) and the view
similarity, plus ``pair_correspondences`` for the block's pairs within ``corr_distance``. The
per-frame, per-pair and per-correspondence costs are scaled to the whole sequence's counts. The
frames are distinct, so their geometry is as cold in the CPU's caches as a real drive's. The
pool's workers each time a share at once, so that a core is as fast as it is during a prep,
when the other cores are busy too. The prep's wall time over the floor is the ratio the
pipeline is judged by (its target: at most 1.5); on a shared machine the prep's CPU time over
the cores is printed beside it.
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


def build_linked(root: Path, frames: int) -> str:
    """Frames hard-linked to the ten real KITTI samples along the real poses (module docstring)."""
    import numpy as np

    from kitti_xmodal.readers import load_poses
    from kitti_xmodal.testing.drives import shared_poses
    from kitti_xmodal.testing.fixtures import link_sequence, write_sequence

    poses_file = shared_poses(REPO)
    raw = SHARED / "raw" / "2011_09_26"
    if poses_file is not None and raw.is_dir():
        poses = load_poses(poses_file)[:frames]
        scans = [raw / "velodyne_points" / "data" / f"{i:010d}.bin" for i in range(10)]
        images = [raw / "image_02" / "data" / f"{i:010d}.png" for i in range(10)]
        calib = (SHARED / "odometry" / "sequences" / "00" / "calib.txt").read_text()
        link_sequence(root, "00", poses, scans, images, calib)
        return "LINKED: real KITTI scans/images (raw 2011_09_26, 10 frames hard-linked) along poses/00.txt"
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
    return "LINKED, SYNTHETIC fallback (../shared missing): straight route, 10 synthetic frames hard-linked"


def run_once(root: Path, frames: int, workers: int, work: Path) -> dict:
    """One prep run in a fresh child process, so its peak memory is its own."""
    import subprocess

    out_json = work / f"result_{frames}.json"
    shutil.rmtree(work / f"store_{frames}.zarr", ignore_errors=True)  # a repeat must not find it complete
    code = f"""
import json, os, resource, time
from kitti_xmodal.config import PrepConfig
from kitti_xmodal.prep import PrepOptions, prepare
t = time.perf_counter()
stats = prepare({str(root)!r}, ['00'], {str(work / f"store_{frames}.zarr")!r}, config=PrepConfig(),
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
    """Read ``paths`` and decode the images as the readers do (`png.decode_rgb`); returns the CPU seconds."""
    import cv2
    import numpy as np

    from kitti_xmodal.readers.png import decode_rgb

    cv2.setNumThreads(1)
    t = time.process_time()
    for scan, image in paths:
        np.fromfile(scan, dtype=np.float32)
        if decode_rgb(np.fromfile(image, dtype=np.uint8)) is None:
            raise RuntimeError(f"{image}: cannot decode")
    return time.process_time() - t


def _kernel_share(job: tuple) -> dict:
    """CPU time of the label kernels on this worker's share of the floor's pair blocks (`measure_floor`)."""
    import cv2
    import numpy as np

    from kitti_xmodal.config import PrepConfig
    from kitti_xmodal.labels import (
        compute_frame,
        pair_correspondences,
        pair_seeds,
        view_similarity,
        visible_columns_block,
    )
    from kitti_xmodal.prep.plan import make_reader, mine

    root, frames, blocks = job
    cv2.setNumThreads(1)
    cfg = PrepConfig()
    reader = make_reader(
        {"root": str(root), "seq": "00", "poses": None, "start": None, "stop": frames, "skip_bad": False}
    )
    pairs, _, corr = mine(reader.poses, np.ones(len(reader), bool), cfg)
    with_corr = np.zeros(len(pairs), bool)
    with_corr[corr] = True
    poses, fids = reader.poses, np.asarray(reader.frame_ids, np.int64)
    T_L_C2 = np.ascontiguousarray(reader.calib.T_L_C2, np.float64)
    out = {"frame_cpu": 0.0, "frames_timed": 0, "pair_cpu": 0.0, "pairs_timed": 0, "corr_cpu": 0.0, "corr_timed": 0}
    for b in blocks:
        s, e = b * cfg.pairs_per_block, min((b + 1) * cfg.pairs_per_block, len(pairs))
        blk = np.asarray(pairs[s:e], np.int64)
        uniq = np.unique(blk)
        fd = []
        for f in uniq.tolist():
            scan, image = reader.load_scan(f), reader.load_image(f)  # untimed: the floor's read+decode
            t = time.thread_time()
            fd.append(compute_frame(scan, image, reader.calib, cfg))
            out["frame_cpu"] += time.thread_time() - t
        out["frames_timed"] += len(uniq)
        local = np.searchsorted(uniq, blk)
        cam = np.array([f.camera_points for f in fd], np.int64)[local[:, 0]]
        t = time.thread_time()  # what a pair block computes: the block kernel, then view similarity
        vc = visible_columns_block(fd, local, blk, poses, T_L_C2, cfg)
        view_similarity(vc, cam, cfg.view.width, cfg.view.stride)
        out["pair_cpu"] += time.thread_time() - t
        out["pairs_timed"] += e - s
        rows = np.flatnonzero(with_corr[s:e])
        seeds = pair_seeds(cfg.seed, "00", fids[blk[rows, 0]], fids[blk[rows, 1]])
        t = time.thread_time()
        for r, sd in zip(rows.tolist(), seeds.tolist()):
            a, c = local[r]
            pair_correspondences(fd[a], fd[c], poses[blk[r, 0]], poses[blk[r, 1]], reader.calib, cfg, sd)
        out["corr_cpu"] += time.thread_time() - t
        out["corr_timed"] += len(rows)
    return {**out, "pairs": len(pairs), "corr_pairs": len(corr), "n": len(reader)}


def measure_floor(root: Path, frames: int, workers: int, n_blocks: int, seed: int = 0) -> dict:
    """The floor of a prep of the first ``frames`` frames of ``root``'s sequence 00 (module docstring).

    Everything runs on all cores at once, as a prep does: the read+decode on a pool of
    ``workers`` processes, then the kernels on the same pool, each process timing (in its own
    CPU time) a share of the sampled pair blocks. Measured so, a core's speed is the speed it
    has while the other cores are busy too (shared caches and memory bandwidth, clock), which
    is what the prep's workers get.
    """
    from concurrent.futures import ProcessPoolExecutor

    import numpy as np

    from kitti_xmodal.config import PrepConfig
    from kitti_xmodal.prep.plan import make_reader, mine

    reader = make_reader(
        {"root": str(root), "seq": "00", "poses": None, "start": None, "stop": frames, "skip_bad": False}
    )
    n = len(reader)
    paths = [(str(reader.scan_path(int(f))), str(reader.image_path(int(f)))) for f in reader.frame_ids]
    parts = [paths[i::workers] for i in range(workers)]
    n_pairs = len(mine(reader.poses, np.ones(n, bool), PrepConfig())[0])
    total_blocks = -(-n_pairs // PrepConfig().pairs_per_block)
    # A uniform sample of whole blocks, without the last (shorter) one.
    pool_of = max(total_blocks - 1, 1)
    blocks = np.sort(np.random.default_rng(seed).choice(pool_of, size=min(n_blocks, pool_of), replace=False))
    jobs = [(root, frames, blocks[share::workers].tolist()) for share in range(workers)]
    with ProcessPoolExecutor(workers) as pool:
        # Start the workers and pay their imports, the Numba cache and first calls first.
        list(pool.map(_read_decode, [p[:2] for p in parts]))
        list(pool.map(_kernel_share, [(root, min(frames, 40), [0]) for _ in range(workers)]))
        # 1. Read and decode every input once, on all cores.
        t = time.perf_counter()
        io_cpu = sum(pool.map(_read_decode, parts))
        io_s = time.perf_counter() - t
        # 2. The kernels, on all cores.
        shares = list(pool.map(_kernel_share, jobs))

    def total(key):
        return sum(s[key] for s in shares)

    frame_ms = 1e3 * total("frame_cpu") / max(total("frames_timed"), 1)
    pair_ms = 1e3 * total("pair_cpu") / max(total("pairs_timed"), 1)
    corr_ms = 1e3 * total("corr_cpu") / max(total("corr_timed"), 1)
    frame_cpu = frame_ms * n / 1e3
    pair_cpu = (pair_ms * n_pairs + corr_ms * shares[0]["corr_pairs"]) / 1e3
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
        "floor_blocks": len(blocks),
        "floor_pairs_timed": total("pairs_timed"),
        "floor_corr_timed": total("corr_timed"),
        "floor_frames_timed": total("frames_timed"),
        "frame_ms": frame_ms,
        "pair_ms": pair_ms,
        "corr_ms": corr_ms,
    }


def report_floor(s: dict, f: dict, workers: int) -> None:
    print(
        f"  floor {f['floor_s']:.1f} s = read+decode every input once on {workers} cores {f['io_s']:.1f} s "
        f"+ kernels ({f['frame_kernels_cpu_s']:.1f} frame + {f['pair_kernels_cpu_s']:.1f} pair core-s) / {workers}"
    )
    print(
        f"  kernels timed on {f['floor_blocks']} pair blocks: {f['floor_frames_timed']} frames at "
        f"{f['frame_ms']:.2f} ms, {f['floor_pairs_timed']} pairs at {f['pair_ms']:.3f} ms, "
        f"{f['floor_corr_timed']} correspondence pairs at {f['corr_ms']:.3f} ms more (CPU time)"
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
    from kitti_xmodal.testing.drives import DEFAULT_CACHE, build_drive, settle_page_cache, shared_poses

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4541)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--inputs", choices=("drive", "linked"), default="drive", help="distinct synthetic frames, or hard links"
    )
    ap.add_argument(
        "--inputs-dir",
        type=Path,
        default=DEFAULT_CACHE,
        help="where the synthetic drive is kept between runs",
    )
    ap.add_argument("--page-cache", choices=("warm", "cold"), default="warm")
    ap.add_argument("--compare", type=int, default=0, help="also run the first N frames (memory vs length)")
    ap.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one, removed)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--repeat", type=int, default=1, help="prep runs of the full length; the fastest counts")
    ap.add_argument("--floor-blocks", type=int, default=8, help="pair blocks sampled to time the kernels")
    ap.add_argument("--no-floor", action="store_true", help="time the prep alone")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_prep_"))
    try:
        t = time.perf_counter()
        if args.inputs == "drive":
            root, what = build_drive(args.inputs_dir, args.frames, args.workers, shared_poses(REPO))
        else:
            root = work / "root"
            what = build_linked(root, args.frames)
        print(f"inputs: {what}; ready in {time.perf_counter() - t:.1f} s")
        print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start")
        # Numba compiles each kernel once per checkout (its on-disk cache is keyed by the source
        # path): a small prep first, untimed, so that the timed runs and the floor both find the
        # cache warm, as every run after a user's first does.
        t = time.perf_counter()
        run_once(root, min(args.frames, 70), args.workers, work)
        print(f"warm-up: a {min(args.frames, 70)}-frame prep (Numba cache) in {time.perf_counter() - t:.1f} s, untimed")
        results = {}
        for n in ([args.compare] if args.compare else []) + [args.frames]:
            runs = []
            for r in range(args.repeat if n == args.frames else 1):
                print(f"page cache: {settle_page_cache(root, n, args.page_cache)}")
                print(f"run: first {n} frames" + (f" ({r + 1} of {args.repeat})" if args.repeat > 1 else ""))
                runs.append(run_once(root, n, args.workers, work))
                report(runs[-1])
            results[n] = min(runs, key=lambda s: s["wall_s"])
        full = results[args.frames]
        if not args.no_floor:
            print(f"page cache: {settle_page_cache(root, args.frames, args.page_cache)}")
            print(f"floor: first {args.frames} frames (load average {os.getloadavg()[0]:.1f})")
            floor = measure_floor(root, args.frames, args.workers, args.floor_blocks)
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
