"""Items per second of `PairDataset` (and `FrameDataset`) in one process, against the 200/s floor
and against the per-item reads the Datasets made before format version 3.

    NUMBA_THREADING_LAYER=workqueue .venv/bin/python benchmarks/bench_datasets.py \
        [--store demo_out/stores/train.zarr] [--seq 00] [--items 400] [--repeats 3]

Without ``--store`` it synthesises the demo's first training town (80 frames, seed 11, the
demo's settings) and prepares it with the demo's `PrepConfig()` in a temporary folder (a few
minutes on two cores). Items are drawn in a seeded random order over the whole sequence, one
process, no DataLoader workers; the time is wall time, best of ``--repeats``.

"before" is the earlier item code run on the same store in the same process, alternating with
the current one so that both see the same load: every array read through zarr per item, the
small arrays (pair distance, poses) included, and ``visible_columns`` from a copy stored as
format version 2 stored it (one chunk per pair block, 4096 x W), so that reading one row decodes
the whole block. The items of both are compared, so the speed-up cannot come from reading less.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import zarr  # noqa: E402

from kitti_xmodal.data import FrameDataset, PairDataset  # noqa: E402
from kitti_xmodal.data import labels_from_store as L  # noqa: E402
from kitti_xmodal.store import schema  # noqa: E402

FLOOR = 200.0  # items/s, one process


def demo_store(tmp: Path) -> Path:
    from kitti_xmodal.config import PrepConfig
    from kitti_xmodal.demo import DemoConfig
    from kitti_xmodal.prep import PrepOptions, prepare
    from kitti_xmodal.synth import generate

    cfg = DemoConfig()
    print(f"synthesising the demo's training town 00 ({cfg.train_frames} frames, seed {cfg.train_seed}) ...")
    generate(tmp / "root", seq="00", frames=cfg.train_frames, seed=cfg.train_seed, progress=False, workers=1)
    print("preparing it with the demo's settings ...")
    return prepare(
        tmp / "root", ["00"], tmp / "train.zarr", config=PrepConfig(), options=PrepOptions(progress=False)
    ).store


def version2_columns(ds: PairDataset, tmp: Path) -> zarr.Array:
    """``visible_columns`` as format version 2 stored it: one chunk per pair block, same codecs."""
    src = ds.sq["visible_columns"]
    spec, cfg = schema.BY_NAME["visible_columns"], ds.sq.config
    g = zarr.open_group(tmp / "v2.zarr", mode="w")
    a = g.create_array(
        "visible_columns",
        shape=src.shape,
        dtype=spec.dtype,
        chunks=(cfg.pairs_per_block, src.shape[1]),
        compressors=schema.compressors_for(spec.dtype, True, spec.name),
        fill_value=0,
    )
    a[:] = src[:]
    return a


def before_item(ds: PairDataset, vc2: zarr.Array, i: int) -> dict:
    """The item as the Datasets read it before: every array through zarr, every time."""
    sq, p = ds.sq, int(ds.rows[i])
    t1, t2 = (int(v) for v in ds.pairs[p])
    rng = np.asarray(sq["range"][t2], np.float32)
    vis = np.asarray(vc2[p], np.int64)
    uv = np.full((ds.cap, 2), -1.0, np.float32)
    rc = np.full((ds.cap, 2), -1, np.int64)
    q = int(ds.pair_corr[p])
    n = int(ds.corr_count[q]) if q >= 0 else 0
    if n:
        uv[:n] = sq["corr_image_uv"][q, :n]
        rc[:n] = sq["corr_range_rc"][q, :n]
    img = torch.from_numpy(np.ascontiguousarray(np.asarray(sq["image"][t1]).transpose(2, 0, 1))).float().div_(255.0)
    S = L.view_similarity_from_columns(vis, ds.camera_points[t1], ds.view_width, ds.view_stride)
    out = {
        "image0": img,
        "range1": torch.from_numpy(rng)[None],
        "pose0": torch.from_numpy(np.asarray(sq["pose"][t1], np.float64)),
        "pose1": torch.from_numpy(np.asarray(sq["pose"][t2], np.float64)),
        "distance": torch.tensor(float(sq["pair_distance"][p]), dtype=torch.float32),
        "visible_columns": torch.from_numpy(vis),
        "view_similarity": torch.from_numpy(S.astype(np.float32)),
        "corr_uv0": torch.from_numpy(uv),
        "corr_rc1": torch.from_numpy(rc),
    }
    for name in ds.optional:
        out[name] = torch.tensor(float(sq.group[name][p]), dtype=torch.float32)
    return out


def rate(get, order) -> float:
    t = time.perf_counter()
    for i in order:
        get(int(i))
    return len(order) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--seq", default="00")
    ap.add_argument("--items", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="bench_datasets_") as tmp:
        tmp = Path(tmp)
        store = args.store or demo_store(tmp)
        t = time.perf_counter()
        ds = PairDataset(store, args.seq)
        build = time.perf_counter() - t
        vc2 = version2_columns(ds, tmp)
        order = np.random.default_rng(0).integers(0, len(ds), args.items)
        for i in order[:50]:  # the same items either way
            a, b = ds[int(i)], before_item(ds, vc2, int(i))
            for k, v in b.items():
                np.testing.assert_array_equal(a[k].numpy(), v.numpy(), err_msg=k)  # NaN = NaN
        now, before = [], []
        for _ in range(args.repeats):
            now.append(rate(ds.__getitem__, order))
            before.append(rate(lambda i: before_item(ds, vc2, i), order))
        frames = FrameDataset(store, args.seq)
        f_order = np.random.default_rng(1).integers(0, len(frames), args.items)
        f_rate = max(rate(frames.__getitem__, f_order) for _ in range(args.repeats))
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    best, old = max(now), max(before)
    print(f"store {store} sequence {args.seq}: {len(ds)} pairs, {len(frames)} frames; CPU {cpu}")
    print(f"PairDataset built in {build * 1e3:.0f} ms (the small arrays read once)")
    print(
        f"PairDataset: {best:7.1f} items/s ({1e3 / best:.2f} ms an item), floor {FLOOR:.0f}/s: {'OK' if best >= FLOOR else 'BELOW'}"
    )
    print(f"  before   : {old:7.1f} items/s ({1e3 / old:.2f} ms an item); {best / old:.1f}x as many now")
    print(f"FrameDataset: {f_rate:7.1f} items/s ({1e3 / f_rate:.2f} ms an item)")


if __name__ == "__main__":
    main()
