"""What a training step of the LIP-Loc-style baseline costs at a few batch sizes, against the main model's.

Model: forward, loss, backward and AdamW on fixed synthetic batches: the baseline
(`model.method=liploc`, `tiny` sizes, InfoNCE) at each ``--batches`` size against the demo's
`tiny` XModalNet step at batch 4 (the demo's model settings, far cloud t3 not encoded). The
runs alternate step by step, so a busy machine slows all of them alike.

Loader: ms per item of `XModalDataset` over a prepared store, preloaded, with the baseline's
settings (no splicing, no yaw roll) and the main model's (80 % spliced, yaw roll). A step's
cost is about the model's plus batch x the item's (the demo loads in the training process).

    python benchmarks/bench_liploc_step.py [--store demo_out/stores/train.zarr] [--batches 16 32 64]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from kitti_xmodal.model import ModelConfig, build_model
from kitti_xmodal.model.liploc import LipLocStep, liploc_loss
from kitti_xmodal.train.losses import joint_loss

DEMO_MODEL = ["loss_scale=8", "loss_batch_negatives=true", "loss_distinct_sequences=true", "loss_scene=false"]


def _batch(cfg, batch: int, n_s: int = 256, towns: int = 6):
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(batch, 3, generator=g) * 40
    return {
        "image": torch.rand(batch, 3, *cfg.image_size, generator=g),
        "range_pos": torch.rand(batch, 1, *cfg.range_size, generator=g) * 50,
        "view_sim": torch.rand(batch, 90, generator=g),
        "corr_image_uv": torch.rand(batch, n_s, 2, generator=g) * torch.tensor([599.0, 119.0]),
        "corr_range_rc": (torch.rand(batch, n_s, 2, generator=g) * torch.tensor([48.0, 900.0])).long(),
        "corr_valid": torch.ones(batch, n_s, dtype=torch.bool),
        "xyz_t1": xyz,
        "xyz_t2": xyz,
        "xyz_t3": xyz + 500,
        "seq": [f"{i % towns:02d}" for i in range(batch)],
    }


def _xmodal_stepper():
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny").with_overrides(DEMO_MODEL)
    model = build_model(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, fused=True)
    b = _batch(cfg, 4)

    def step():
        out = model.encode_image(b["image"]), model.encode_range(b["range_pos"], 200, 10), None
        loss = joint_loss(*out, b, cfg)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def _liploc_stepper(batch: int):
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny").with_overrides(
        ["method=liploc", "camera_columns=[349,554]", "loss_distinct_sequences=true"]
    )
    step_mod = LipLocStep(build_model(cfg))
    opt = torch.optim.AdamW(step_mod.parameters(), lr=3e-4, fused=True)
    b = _batch(cfg, batch)

    def step():
        loss = liploc_loss(step_mod(b["image"], b["range_pos"]), b, cfg, 3.0, 20.0)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def model_part(batches: list[int], repeats: int) -> dict[str, float]:
    runs = {"xmodal@4": _xmodal_stepper(), **{f"liploc@{b}": _liploc_stepper(b) for b in batches}}
    wall: dict[str, list[float]] = {k: [] for k in runs}
    cpu: dict[str, list[float]] = {k: [] for k in runs}
    for fn in runs.values():
        fn()  # warm-up (and the scan's compile or cache load)
    for _ in range(repeats):
        for name, fn in runs.items():
            t, c = time.perf_counter(), time.process_time()
            fn()
            wall[name].append((time.perf_counter() - t) * 1e3)
            cpu[name].append((time.process_time() - c) * 1e3)
    med = {k: statistics.median(v) for k, v in wall.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    # CPU time as well: on a machine shared with other jobs, wall time mostly measures the wait.
    for k, v in med.items():
        print(
            f"model step {k}: {v:.0f} ms wall ({v / med['xmodal@4']:.2f}x the main model's), "
            f"{med_cpu[k]:.0f} ms CPU ({med_cpu[k] / med_cpu['xmodal@4']:.2f}x)"
        )
    return med


def loader_part(store: Path, items: int) -> dict[str, float]:
    from kitti_xmodal.data import XModalDataset
    from kitti_xmodal.train.config import TrainConfig

    sizes = dict(image_size=(60, 300), range_size=(24, 450))
    common = dict(view_width=200, view_stride=10, n_s=256, seed=0, min_correspondences=1, preload=True)
    sets = {
        "liploc": TrainConfig(**common),
        "xmodal": TrainConfig(**common, yaw_roll=True, splice=0.8),
    }
    out = {}
    for name, cfg in sets.items():
        ds = XModalDataset(store, cfg, **sizes)
        n = min(items, len(ds))
        for i in range(n):  # fills the preload
            ds[i]
        t, c = time.perf_counter(), time.process_time()
        for i in range(n):
            ds[i]
        out[name] = (time.perf_counter() - t) / n * 1e3
        c = (time.process_time() - c) / n * 1e3
        print(f"loader, {name} settings: {out[name]:.1f} ms/item wall, {c:.1f} ms CPU ({n} items, preloaded)")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=Path, default=Path("demo_out/stores/train.zarr"))
    ap.add_argument("--batches", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--items", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"CPU, {torch.get_num_threads()} threads; torch {torch.__version__}")
    med = model_part(args.batches, args.repeats)
    if not args.store.exists():
        print(f"loader: skipped, no store at {args.store} (run `make demo` first, or pass --store)")
        return
    per_item = loader_part(args.store, args.items)
    base = med["xmodal@4"] + 4 * per_item["xmodal"]
    print(f"step with loading, xmodal@4: {base:.0f} ms")
    for b in args.batches:
        t = med[f"liploc@{b}"] + b * per_item["liploc"]
        print(f"step with loading, liploc@{b}: {t:.0f} ms ({t / base:.2f}x)")


if __name__ == "__main__":
    main()
