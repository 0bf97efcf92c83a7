"""One training step of the demo's `tiny` model, and the loader behind it, against the earlier code paths.

Model: forward, joint loss, backward and AdamW on one fixed batch of 4 (the demo's model settings),
with the compiled-loop selective scan ("numba", what "auto" picks on CPU), the rsqrt channel
normalisation and upsampling by matrix products, against the pure-PyTorch doubling scan
("assoc"), F.normalize and F.interpolate, which the model used before. The two alternate step by step, so a busy machine slows both alike.

Loader: items per second of `XModalDataset` over a prepared store with 80 % spliced items (the
demo's setting), read through the chunk cache (one zarr read per row of a single-row-chunk
store) against `preload=True` (every array read whole once, then served from memory). The first
pass, which fills the preload, is reported separately.

    python benchmarks/bench_train_step.py [--store demo_out/stores/train.zarr] [--threads 2] [--repeats 10]

Without a store (the demo writes one), only the model part runs.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
import torch.nn.functional as F

import kitti_xmodal.model.net as net
import kitti_xmodal.model.vmamba as vmamba
from kitti_xmodal.model import ModelConfig, build_model
from kitti_xmodal.train.losses import joint_loss

DEMO_MODEL = ["loss_scale=8", "loss_batch_negatives=true", "loss_distinct_sequences=true"]


def _batch(cfg, batch=4, n_s=256):
    g = torch.Generator().manual_seed(0)
    rng = lambda: (
        (torch.rand(batch, 1, *cfg.range_size, generator=g) * 50)
        * (torch.rand(batch, 1, *cfg.range_size, generator=g) > 0.1)
    )
    return {
        "image": torch.rand(batch, 3, *cfg.image_size, generator=g),
        "range_pos": rng(),
        "range_neg": rng(),
        "view_sim": torch.rand(batch, 90, generator=g),
        "corr_image_uv": torch.rand(batch, n_s, 2, generator=g) * torch.tensor([599.0, 119.0]),
        "corr_range_rc": (torch.rand(batch, n_s, 2, generator=g) * torch.tensor([48.0, 900.0])).long(),
        "corr_valid": torch.ones(batch, n_s, dtype=torch.bool),
        "xyz_t1": torch.arange(batch, dtype=torch.float32)[:, None].repeat(1, 3) * 30,
        "xyz_t2": torch.arange(batch, dtype=torch.float32)[:, None].repeat(1, 3) * 30,
        "xyz_t3": torch.arange(batch, dtype=torch.float32)[:, None].repeat(1, 3) * 30 + 500,
        "seq": ["00"] * batch,
    }


def _stepper(backend):
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny").with_overrides(DEMO_MODEL + [f"scan_backend={backend}"])
    model = build_model(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4)
    b = _batch(cfg)

    def step():
        out_pos = model.encode_range(torch.cat([b["range_pos"], b["range_neg"]]), 200, 10)
        pos = {k: v[:4] for k, v in out_pos.items()}
        neg = {k: v[4:] for k, v in out_pos.items()}
        loss = joint_loss(model.encode_image(b["image"]), pos, neg, b, cfg)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def model_part(repeats):
    fast = _stepper("auto")
    old_scan = _stepper("assoc")
    unit, up = net.unit_channels, vmamba.upsample

    def old():
        net.unit_channels = lambda x: F.normalize(x, dim=1)
        vmamba.upsample = vmamba.interpolate_bilinear
        try:
            old_scan()
        finally:
            net.unit_channels, vmamba.upsample = unit, up

    fast(), old()  # warm-up (and the scan's compile or cache load)
    t_new, t_old = [], []
    for _ in range(repeats):
        for fn, acc in ((fast, t_new), (old, t_old)):
            t = time.perf_counter()
            fn()
            acc.append((time.perf_counter() - t) * 1e3)
    a, b = statistics.median(t_new), statistics.median(t_old)
    print(
        f"model step (batch 4, n_s 256, Δ 10): {a:.0f} ms now, {b:.0f} ms with the doubling scan, "
        f"F.normalize and F.interpolate: {b / a:.2f}x"
    )


def loader_part(store, items):
    from kitti_xmodal.data import XModalDataset
    from kitti_xmodal.train.config import TrainConfig

    cfg = TrainConfig(view_width=200, view_stride=10, n_s=256, yaw_roll=True, splice=0.8, seed=0, min_correspondences=1)
    sizes = dict(image_size=(60, 300), range_size=(24, 450))
    cached = XModalDataset(store, cfg, **sizes)
    pre = XModalDataset(store, TrainConfig(**{**cfg.to_dict(), "preload": True}), **sizes)
    n = min(items, len(cached))
    t = time.perf_counter()
    for i in range(n):
        pre[i]
    fill = time.perf_counter() - t
    times = {}
    for name, ds in (("chunk cache", cached), ("preload", pre)):
        t = time.perf_counter()
        for i in range(n):
            ds[i]
        times[name] = (time.perf_counter() - t) / n * 1e3
    print(
        f"loader ({n} items, 80% spliced): {times['chunk cache']:.1f} ms/item through the chunk cache, "
        f"{times['preload']:.1f} ms/item preloaded: {times['chunk cache'] / times['preload']:.1f}x "
        f"(the first pass, filling the preload: {fill:.1f} s)"
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=Path, default=Path("demo_out/stores/train.zarr"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--items", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"CPU, {torch.get_num_threads()} threads; torch {torch.__version__}")
    model_part(args.repeats)
    if args.store.exists():
        loader_part(args.store, args.items)
    else:
        print(f"loader: skipped, no store at {args.store} (run `make demo` first, or pass --store)")


if __name__ == "__main__":
    main()
