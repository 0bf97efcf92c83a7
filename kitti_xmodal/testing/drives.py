"""A benchmark drive of distinct frames, and the page cache settled before a timed phase.

`benchmarks/bench_prep.py` and `benchmarks/profile_prep.py` both prepare this drive: a synthetic
sequence along a real route, every frame with its own scan and image, made once and kept.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

#: The town's seed of the benchmark drive: one no demo or test uses.
DRIVE_SEED = 47


def shared_poses(repo: Path, seq: str = "00") -> Path | None:
    """The real KITTI poses file ``seq`` of the samples beside the checkout ``repo`` (``$XMODAL_SHARED``
    or ``repo/../shared``), or None where they are absent (a user's machine)."""
    shared = Path(os.environ.get("XMODAL_SHARED", Path(repo).parent / "shared"))
    path = shared / "kitti-samples" / "odometry" / "poses" / f"{seq}.txt"
    return path if path.is_file() else None


#: Where the drives are kept between runs.
DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "kitti-xmodal" / "bench-prep"


def build_drive(cache: Path, frames: int, workers: int, poses: Path | None) -> tuple[Path, str]:
    """A synthetic drive of ``frames`` distinct frames along the KITTI poses file ``poses`` (None:
    the synthesiser's own route), made once and kept in ``cache`` (a folder per route, length and
    seed; complete when its ``.complete`` marker exists). Returns its KITTI root and a line saying
    what it is."""
    from ..synth import generate

    route = f"{poses.parent.name}/{poses.name}" if poses is not None else "the synthesiser's route"
    tag = f"kitti{poses.stem}" if poses is not None else "synth"
    root = Path(cache) / f"drive-{tag}-{frames}-seed{DRIVE_SEED}"
    what = f"DISTINCT: {frames} synthetic frames (xmodal-synth, seed {DRIVE_SEED}) along {route}"
    if (root / ".complete").is_file():
        return root, what + f", reused from {root}"
    shutil.rmtree(root, ignore_errors=True)
    t = time.perf_counter()
    generate(root, "00", frames, DRIVE_SEED, trajectory=poses, overwrite=True, progress=True, workers=workers)
    (root / ".complete").write_text("")
    return root, what + f", synthesised in {time.perf_counter() - t:.0f} s into {root}"


def settle_page_cache(root: Path, frames: int, mode: str) -> str:
    """Put the page cache of the first ``frames`` inputs of ``root``'s sequence 00 in the state
    ``mode`` names before a timed phase: "warm" reads every input through once, "cold" drops the
    page cache (root only). Returns a line saying what was done."""
    from ..prep.plan import make_reader

    # Dirty pages of earlier writes (the drive's synthesis, an earlier run's store) would be
    # written back during the timed phase, on its cores: flush them first, in either mode.
    os.sync()
    if mode == "cold":
        try:
            Path("/proc/sys/vm/drop_caches").write_text("3\n")
        except OSError as exc:
            raise SystemExit(
                f"--page-cache cold: cannot drop the page cache ({exc}); run as root or use warm"
            ) from None
        return "page cache dropped"
    reader = make_reader(
        {"root": str(root), "seq": "00", "poses": None, "start": None, "stop": frames, "skip_bad": False}
    )
    t, n = time.perf_counter(), 0
    for f in reader.frame_ids:
        for path in (reader.scan_path(int(f)), reader.image_path(int(f))):
            with open(path, "rb") as fh:
                while chunk := fh.read(1 << 22):
                    n += len(chunk)
    return f"inputs read through once ({n / 2**30:.1f} GiB in {time.perf_counter() - t:.1f} s)"
