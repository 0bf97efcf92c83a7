"""What the CRC-32C on every chunk costs: prep time and per-item read time, with against without.

    NUMBA_THREADING_LAYER=workqueue .venv/bin/python benchmarks/bench_checksum.py [--frames 24] [--repeats 3]

Both stores are written in this process from the same synthetic KITTI-sized sequence (HDL-64E-
like scans, 1241x376 images, default settings), alternately, so that both see the same load; the
store without checksums differs only in its codec chains (``checksum=False``). Times are CPU time
of this process (``time.process_time``; prep runs inline, one worker), best of ``--repeats``:
the machine may be shared, so read the ratios, not the absolute numbers. The per-item reads are
what a training step does: one frame's range image and network image, and one pair's labels
with its correspondences (``SequenceStore.pair``).
"""

from __future__ import annotations

import argparse
import functools
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

import numpy as np  # noqa: E402

from kitti_xmodal.config import PrepConfig  # noqa: E402
from kitti_xmodal.prep import PrepOptions, prepare  # noqa: E402
from kitti_xmodal.store import open_store, schema  # noqa: E402
from kitti_xmodal.testing.fixtures import straight_route, write_sequence  # noqa: E402


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


class _without_checksums:
    """Codec chains without the crc32c codec, for the reference store only."""

    def __enter__(self):
        self._saved = schema.storage_codecs, schema.done_mask_compressors
        schema.storage_codecs = functools.partial(self._saved[0], checksum=False)
        schema.done_mask_compressors = functools.partial(self._saved[1], checksum=False)

    def __exit__(self, *exc):
        schema.storage_codecs, schema.done_mask_compressors = self._saved


def prep_cpu(root: Path, out: Path, checksum: bool) -> float:
    shutil.rmtree(out, ignore_errors=True)
    t = time.process_time()
    if checksum:
        prepare(root, ["00"], out, config=PrepConfig(), options=PrepOptions(progress=False))
    else:
        with _without_checksums():
            prepare(root, ["00"], out, config=PrepConfig(), options=PrepOptions(progress=False))
    return time.process_time() - t


def read_cpu(store: Path, frames: np.ndarray, pairs: np.ndarray) -> tuple[float, float]:
    """CPU seconds per frame read (range + image) and per pair read (labels + correspondences)."""
    q = open_store(store)["00"]
    rng, img = q.group["range"], q.group["image"]
    t = time.process_time()
    for i in frames.tolist():
        np.asarray(rng[i]), np.asarray(img[i])
    per_frame = (time.process_time() - t) / len(frames)
    t = time.process_time()
    for i in pairs.tolist():
        q.pair(i)
    per_pair = (time.process_time() - t) / len(pairs)
    return per_frame, per_pair


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24, help="frames of the synthetic sequence")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reads", type=int, default=200, help="items read per repeat")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_checksum_"))
    try:
        root = work / "root"
        write_sequence(
            root,
            "00",
            n=args.frames,
            poses_cam0=straight_route(args.frames, step=0.9),
            seed=0,
            image_size=(376, 1241),
            rays=(64, 1800),
        )
        print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start (may be shared)")
        stores = {True: work / "crc.zarr", False: work / "plain.zarr"}
        prep = {True: np.inf, False: np.inf}
        prep_cpu(root, stores[True], True)  # warm-up: Numba compilation, page cache
        for _ in range(args.repeats):
            for checksum in (False, True):
                prep[checksum] = min(prep[checksum], prep_cpu(root, stores[checksum], checksum))
        q = open_store(stores[True])["00"]
        rs = np.random.default_rng(0)
        with_corr = np.flatnonzero(np.asarray(q.group["pair_corr"][:]) >= 0)
        frames = rs.integers(0, q.n_frames, args.reads)
        pairs = rs.choice(with_corr, args.reads)
        print(f"sequence: {q.n_frames} frames, {q.n_pairs} pairs, {q.n_corr_pairs} with correspondences")
        reads = {True: [np.inf, np.inf], False: [np.inf, np.inf]}
        for _ in range(args.repeats):
            for checksum in (False, True):
                f, p = read_cpu(stores[checksum], frames, pairs)
                reads[checksum] = [min(reads[checksum][0], f), min(reads[checksum][1], p)]
        size = {c: _du(s) for c, s in stores.items()}
        print(f"{'':28s}{'no checksum':>14s}{'crc32c':>14s}{'ratio':>8s}")
        rows = [
            ("prep, CPU s", prep[False], prep[True], 1.0),
            ("read one frame, CPU ms", reads[False][0], reads[True][0], 1e3),
            ("read one pair, CPU ms", reads[False][1], reads[True][1], 1e3),
            ("store size, MB", size[False], size[True], 2.0**-20),
        ]
        for name, a, b, scale in rows:
            print(f"{name:28s}{a * scale:14.3f}{b * scale:14.3f}{b / a:8.3f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
