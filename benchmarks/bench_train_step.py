"""One training step of the demo's `tiny` model: where its time goes, the head's grid, earlier code paths; the loader.

All model parts run the demo's recipe (the `tiny` preset with `DemoConfig.model_overrides`, batch 4,
n_s 256, training stride Δ 10) on one fixed batch, with fused AdamW as the training loop uses it.

Profile: one step cut into its parts, each timed forward and backward: the image and range
pyramids (up to the fused features at the stem grid), the final upsampling to input pixels with
the channel normalisation, the xNetVLAD head of the image and the views of the range image, the
pixel and view terms of the loss, and the optimiser. Each part's inputs are detached copies, so
its backward is timed alone; the gradients are the same as the whole step's. Once per
``model.head_grid``.

Head grid: the whole step with ``model.head_grid=pixel`` (xNetVLAD on input pixels) against
``stem`` (on the stem grid, no final upsampling), the two alternating step by step so that a busy
machine slows both alike.

Earlier code paths: the step with the compiled-loop selective scan ("numba", what "auto" picks on
CPU), the rsqrt channel normalisation and upsampling by matrix products, against the pure-PyTorch
doubling scan ("assoc"), F.normalize and F.interpolate, which the model used before.

Loader: items per second of `XModalDataset` over a prepared store with 80 % spliced items (the
demo's setting), read through the chunk cache (one zarr read per row of a single-row-chunk
store) against `preload=True` (every array read whole once, then served from memory). The first
pass, which fills the preload, is reported separately.

    python benchmarks/bench_train_step.py [--parts profile grid paths loader] [--store demo_out/stores/train.zarr]
        [--threads 2] [--repeats 10]

Without a store (the demo writes one), the loader part is skipped.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

import torch
import torch.nn.functional as F

import kitti_xmodal.model.net as net
import kitti_xmodal.model.vmamba as vmamba
from kitti_xmodal.demo import DemoConfig
from kitti_xmodal.model import build_model
from kitti_xmodal.train.losses import joint_loss, pixel_loss, view_loss

BATCH, N_S, VIEW_WIDTH, VIEW_STRIDE = 4, DemoConfig.n_s, 200, 10


def _cfg(*overrides):
    return DemoConfig().train_configs()[0].with_overrides(list(overrides))


def _batch(cfg, batch=BATCH, n_s=N_S):
    g = torch.Generator().manual_seed(0)
    (hs, ws), (hr, wr) = cfg.store_image_size, cfg.store_range_size
    rng = lambda: (
        (torch.rand(batch, 1, *cfg.range_size, generator=g) * 50)
        * (torch.rand(batch, 1, *cfg.range_size, generator=g) > 0.1)
    )
    return {
        "image": torch.rand(batch, 3, *cfg.image_size, generator=g),
        "range_pos": rng(),
        "range_neg": rng(),
        "view_sim": torch.rand(batch, wr // VIEW_STRIDE, generator=g),
        "corr_image_uv": torch.rand(batch, n_s, 2, generator=g) * torch.tensor([ws - 1.0, hs - 1.0]),
        "corr_range_rc": (torch.rand(batch, n_s, 2, generator=g) * torch.tensor([float(hr), float(wr)])).long(),
        "corr_valid": torch.ones(batch, n_s, dtype=torch.bool),
        "xyz_t1": torch.arange(batch, dtype=torch.float32)[:, None].repeat(1, 3) * 30,
        "xyz_t2": torch.arange(batch, dtype=torch.float32)[:, None].repeat(1, 3) * 30,
        "xyz_t3": torch.arange(batch, dtype=torch.float32)[:, None].repeat(1, 3) * 30 + 500,
        "seq": ["00"] * batch,
    }


def _setup(*overrides):
    torch.manual_seed(0)
    cfg = _cfg(*overrides)
    model = build_model(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, fused=True)
    return model, cfg, opt, _batch(cfg)


def _clouds(cfg, b):
    """The range images a step encodes: t2, and t3 where the scene term needs it (as the training loop)."""
    return torch.cat([b["range_pos"], b["range_neg"]]) if cfg.loss_scene else b["range_pos"]


def _split(out, n):
    return {k: v[:n] for k, v in out.items()}, ({k: v[n:] for k, v in out.items()} if n < len(out["views"]) else None)


def _stepper(*overrides):
    model, cfg, opt, b = _setup(*overrides)

    def step():
        out_pos, out_neg = _split(model.encode_range(_clouds(cfg, b), VIEW_WIDTH, VIEW_STRIDE), BATCH)
        loss = joint_loss(model.encode_image(b["image"]), out_pos, out_neg, b, cfg)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


class _Parts:
    """Forward and backward milliseconds per named part of a step cut at detached tensors."""

    def __init__(self):
        self.fwd, self.bwd = defaultdict(float), defaultdict(float)
        self.cuts: dict[str, list] = defaultdict(list)

    @contextmanager
    def part(self, name, into=None):
        t = time.perf_counter()
        yield
        (into if into is not None else self.fwd)[name] += (time.perf_counter() - t) * 1e3

    def cut(self, name, tensors: dict):
        """Detached leaf copies of a part's outputs; `backward` later runs that part's graph alone."""
        leaves = {k: v.detach().requires_grad_() for k, v in tensors.items()}
        self.cuts[name] += [(tensors[k], leaves[k]) for k in tensors]
        return leaves

    def backward(self, roots: dict):
        for name, loss in roots.items():
            with self.part(name, self.bwd):
                loss.backward()
        for name in reversed(list(self.cuts)):  # later parts first: their leaves' gradients are complete
            pairs = [(x, leaf.grad) for x, leaf in self.cuts[name] if leaf.grad is not None]
            with self.part(name, self.bwd):
                torch.autograd.backward([x for x, _ in pairs], [g for _, g in pairs])


def _profiled_step(model, cfg, opt, b, parts: _Parts):
    clouds = _clouds(cfg, b)
    with parts.part("image pyramid"):
        fi = parts.cut("image pyramid", {"f": model.image_backbone.fused(model.image_input(b["image"]))})["f"]
    with parts.part("range pyramid"):
        fr = parts.cut("range pyramid", {"f": model.range_backbone.fused(model.range_input(clouds))})["f"]
    with parts.part("final upsampling"):
        img = parts.cut("final upsampling", model.head_input(fi, cfg.image_size, False))
        rng = parts.cut("final upsampling", model.head_input(fr, cfg.range_size, cfg.circular_range))
    with parts.part("xNetVLAD image"):
        img["global"] = parts.cut("xNetVLAD image", {"g": model.image_vlad(img.pop("grid"))})["g"]
    with parts.part("xNetVLAD views"):
        width, stride = cfg.view_geometry(VIEW_WIDTH, VIEW_STRIDE, grid="head")
        rng["views"] = parts.cut("xNetVLAD views", {"v": model.range_views(rng.pop("grid"), width, stride)})["v"]
    out_pos, out_neg = _split(rng, BATCH)
    with parts.part("pixel term"):
        pixel = pixel_loss(img, out_pos, out_neg, b, cfg)
    with parts.part("view term"):
        view = view_loss(img, out_pos, out_neg, b, cfg)
    opt.zero_grad()
    parts.backward({"pixel term": pixel, "view term": view})
    with parts.part("optimiser"):
        opt.step()


def profile_part(repeats):
    """Median forward / backward ms per part, for each head grid (alternating step by step), as a table."""
    grids = ("pixel", "stem")
    setups = {grid: _setup(f"head_grid={grid}") for grid in grids}
    runs = {grid: [] for grid in grids}
    for i in range(repeats + 1):  # the first round warms up
        for grid in grids:
            parts = _Parts()
            _profiled_step(*setups[grid], parts)
            if i:
                runs[grid].append(parts)
    print(f"where a step goes (ms, median of {repeats}; forward / backward; head_grid pixel | stem):")
    total = dict.fromkeys(grids, 0.0)
    for name in runs["pixel"][0].fwd:
        cells = []
        for grid in grids:
            f, bw = (statistics.median(getattr(r, kind)[name] for r in runs[grid]) for kind in ("fwd", "bwd"))
            total[grid] += f + bw
            cells.append(f"{f:7.1f} / {bw:7.1f}" if name != "optimiser" else f"{f:7.1f}" + " " * 10)
        print(f"  {name:17s} {cells[0]}  | {cells[1]}")
    print(f"  {'sum':17s} {total['pixel']:17.1f}  | {total['stem']:7.1f}")


def _alternate(fns: dict, repeats):
    """Median ms of each function, called in turn so that load changes hit all alike."""
    for fn in fns.values():
        fn()  # warm-up (and the scan's compile or cache load)
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def grid_part(repeats):
    t = _alternate({g: _stepper(f"head_grid={g}") for g in ("pixel", "stem")}, repeats)
    print(
        f"model step (batch {BATCH}, n_s {N_S}, Δ {VIEW_STRIDE}): head_grid=pixel {t['pixel']:.0f} ms, "
        f"stem {t['stem']:.0f} ms: {t['pixel'] / t['stem']:.2f}x"
    )


def paths_part(repeats):
    fast = _stepper("head_grid=pixel")
    old_scan = _stepper("head_grid=pixel", "scan_backend=assoc")
    unit, up = net.unit_channels, net.upsample

    def old():
        net.unit_channels = lambda x: F.normalize(x, dim=1)
        net.upsample = vmamba.upsample = vmamba.interpolate_bilinear
        try:
            old_scan()
        finally:
            net.unit_channels, net.upsample, vmamba.upsample = unit, up, up

    t = _alternate({"now": fast, "old": old}, repeats)
    print(
        f"model step, head_grid=pixel: {t['now']:.0f} ms now, {t['old']:.0f} ms with the doubling scan, "
        f"F.normalize and F.interpolate: {t['old'] / t['now']:.2f}x"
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


def _cpu_name():
    from kitti_xmodal.machine import cpu_name

    return cpu_name("unknown CPU")


PARTS = ("profile", "grid", "paths", "loader")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    ap.add_argument("--store", type=Path, default=Path("demo_out/stores/train.zarr"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--items", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"{_cpu_name()}, {torch.get_num_threads()} threads; torch {torch.__version__}")
    if "profile" in args.parts:
        profile_part(args.repeats)
    if "grid" in args.parts:
        grid_part(args.repeats)
    if "paths" in args.parts:
        paths_part(args.repeats)
    if "loader" not in args.parts:
        return
    if args.store.exists():
        loader_part(args.store, args.items)
    else:
        print(f"loader: skipped, no store at {args.store} (run `make demo` first, or pass --store)")


if __name__ == "__main__":
    main()
