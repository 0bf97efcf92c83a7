"""Where a prep's core-seconds go, phase by phase, on distinct frames: floor and overhead apart.

Runs ``prepare(..., workers=1)`` in this process under cProfile (one worker runs every task
inline, so every second is on one core and the profile sees all of it) on the first ``--frames``
frames of the drive `bench_prep.py` builds (synthesised once into its ``--inputs-dir``), then
sorts the time into the rows below. Each row is the cumulative time of the functions it names;
none of them calls another row's, so the rows add up. "floor" marks what `bench_prep.py`'s floor
counts (reading and decoding every input once, the label kernels); everything else is what the
pipeline adds around them.

    python benchmarks/profile_prep.py [--frames 1500] [--top 25]

cProfile adds a few µs to every Python call, so the "rest" row (Python glue) is overstated by
roughly that; the compiled kernels are single calls and are timed as they are.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

#: (row, floor?, functions whose cumulative time the row sums, functions it subtracts (called inside those)).
#: A function is (file suffix, name); "~" names a built-in.
DECODE = [("readers/png.py", "decode_rgb")]
CHECKS = [("readers/png.py", "problem"), ("readers/_scan_checks.py", "scan_counts")]
DIGEST = [("readers/kitti.py", "_crc32c")]
ROWS: list[tuple[str, bool, list[tuple[str, str]], list[tuple[str, str]]]] = [
    ("PNG decode (`png.decode_rgb`)", True, DECODE, []),
    (
        "reading the input files",
        True,
        [("readers/kitti.py", "read_scan_record"), ("readers/kitti.py", "read_image_record")],
        DECODE + CHECKS + DIGEST,
    ),
    ("input checks (PNG chunks and CRCs, scan values)", False, CHECKS, []),
    ("input digests (CRC-32C)", False, DIGEST, []),
    ("compute_frame (range image, resize, P'_t)", True, [("labels/frame.py", "compute_frame")], []),
    ("visible columns: the block kernel", True, [("labels/block.py", "_visible_block")], []),
    (
        "visible columns: stacking the block's frames",
        False,
        [("labels/block.py", "visible_columns_block")],
        [("labels/block.py", "_visible_block")],
    ),
    ("correspondences", True, [("labels/pairs.py", "pair_correspondences")], []),
    ("view similarity", True, [("labels/views.py", "view_similarity")], []),
    ("scratch: encode a frame's geometry", False, [("prep/scratch.py", "encode")], []),
    ("scratch: write the block files", False, [("prep/scratch.py", "save_block")], []),
    ("scratch: frames read back in the pair blocks", False, [("prep/tasks.py", "_frame")], []),
    ("store: frame blocks (encode, write)", False, [("store/writer.py", "write_frame_block")], []),
    ("store: pair blocks (encode, write)", False, [("store/writer.py", "write_pair_block")], []),
    (
        "store: pair block reads (pairs, corr_pair)",
        False,
        [("prep/tasks.py", "_gather_pair_block")],
        [("prep/tasks.py", "_frame")],
    ),
    ("plan: reader, fingerprints, first frame", False, [("prep/plan.py", "make_plan")], []),
    ("pair mining and the pair index", False, [("prep/run.py", "_pairs")], []),
    ("finalise (consolidate, checks)", False, [("prep/run.py", "_finalise")], []),
]


def _matches(key, suffix: str, name: str) -> bool:
    file, _, func = key
    if suffix == "~":
        return file == "~" and func == name
    return func == name and file.replace(os.sep, "/").endswith(suffix)


def _cum(table, funcs) -> float:
    return sum(v[3] for k, v in table.items() if any(_matches(k, s, n) for s, n in funcs))


def categorise(stats: pstats.Stats) -> tuple[list[tuple[str, bool, float]], float]:
    """Seconds of each row, and of the whole profile, from ``stats``."""
    table = stats.stats  # type: ignore[attr-defined]
    total = max(v[3] for v in table.values())  # the outermost call's cumulative time
    return [(label, floor, _cum(table, add) - _cum(table, sub)) for label, floor, add, sub in ROWS], total


def main() -> None:
    from kitti_xmodal.testing.drives import DEFAULT_CACHE, build_drive, settle_page_cache, shared_poses

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1500)
    ap.add_argument(
        "--inputs-dir", type=Path, default=DEFAULT_CACHE, help="where the drive is kept (as bench_prep.py's)"
    )
    ap.add_argument("--top", type=int, default=0, help="also print the top N functions by own time")
    ap.add_argument("--dump", type=Path, default=None, help="write the raw profile here (pstats)")
    args = ap.parse_args()
    root, what = build_drive(args.inputs_dir, args.frames, 2, shared_poses(Path(__file__).resolve().parents[1]))
    print(f"inputs: {what}")
    from kitti_xmodal.config import PrepConfig
    from kitti_xmodal.prep import PrepOptions, prepare

    work = Path(tempfile.mkdtemp(prefix="profile_prep_"))
    try:
        # Numba's cache and the imports first, outside the profile.
        prepare(
            root,
            ["00"],
            work / "warm.zarr",
            config=PrepConfig(),
            options=PrepOptions(workers=1, stop=40, progress=False),
        )
        print(f"page cache: {settle_page_cache(root, args.frames, 'warm')}")
        prof = cProfile.Profile()
        t = time.perf_counter()
        prof.enable()
        res = prepare(
            root,
            ["00"],
            work / "p.zarr",
            config=PrepConfig(),
            options=PrepOptions(workers=1, stop=args.frames, progress=False),
        )
        prof.disable()
        wall = time.perf_counter() - t
        st = res.stats
        stats = pstats.Stats(prof)
        if args.dump:
            stats.dump_stats(str(args.dump))
        rows, total = categorise(stats)
        print(
            f"{args.frames} frames, one worker: {wall:.1f} s under the profiler "
            f"(frame blocks {st['frames_s']:.1f} s, pair blocks {st['pairs_s']:.1f} s)"
        )
        print(f"{'where':<48} {'core-s':>8} {'%':>6}  kind")
        named = 0.0
        for label, floor, secs in rows:
            named += secs
            print(f"{label:<48} {secs:8.2f} {100 * secs / total:6.1f}  {'floor' if floor else 'overhead'}")
        print(
            f"{'the rest (Python glue, imports, zarr calls)':<48} {total - named:8.2f} {100 * (total - named) / total:6.1f}  overhead"
        )
        fl = sum(s for _, f, s in rows if f)
        print(f"floor rows {fl:.1f} core-s, overhead {total - fl:.1f} core-s: ratio {total / fl:.2f} (profiled)")
        if args.top:
            stats.sort_stats("tottime").print_stats(args.top)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
