"""Forward time, peak memory, parameters and FLOPs of the `paper` preset (paper Table VI).

One image (1x3x120x600) to its global descriptor plus one range image (1x1x48x900) to all its
views at Δ = 30 (n_v = 30), for the VMamba and the CNN backbone in the same process. Also: how
much the (untrained) view descriptors move under a yaw roll by k·Δ columns (docs/paper-notes.md
§10), and the time of one `tiny` training step (batch 4) for the demo.

    python benchmarks/bench_forward.py [--device auto|cpu|cuda] [--threads 1] [--repeats 5]

On CUDA it uses mamba_ssm's kernel when importable (else the pure-PyTorch "assoc" scan) and
reports torch.cuda.max_memory_allocated; on CPU the peak resident-set growth of a fresh process.
The paper: 25.31 ms, 1.79 GB, 50.79 M parameters, 112.58 GFLOPs (VMamba); 21.98 ms, 1.97 GB,
71.70 M, 123.27 G (CNN), on an RTX 3090.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time

import torch
from bench_multiview import hwm_mib
from torch.utils.flop_counter import FlopCounterMode

from kitti_xmodal.model import ModelConfig, build_model, cuda_scan_available, view_roll_change
from kitti_xmodal.train.losses import joint_loss


def _inputs(cfg, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(1, 3, *cfg.image_size, generator=g)
    # A range image with structure along the width (not white noise), and 10 % without returns.
    cols = torch.linspace(0, 6.283, cfg.range_size[1])
    rng = (
        (20 + 10 * torch.sin(3 * cols) + 5 * torch.rand(*cfg.range_size, generator=g))
        .expand(1, 1, *cfg.range_size)
        .clone()
    )
    rng[torch.rand(rng.shape, generator=g) < 0.1] = 0
    return image.to(device), rng.to(device)


def _model(backbone, device):
    torch.manual_seed(0)
    return build_model(ModelConfig.preset("paper").with_overrides([f"backbone={backbone}"])).to(device).eval()


def _forward(model, image, rng):
    with torch.no_grad():
        g = model.encode_image(image)["global"]
        v = model.encode_range(rng, 200, 30)["views"]
    if g.is_cuda:
        torch.cuda.synchronize()
    return g, v


def _peak_child(backbone, threads, queue):
    torch.set_num_threads(threads)
    model = _model(backbone, "cpu")
    image, rng = _inputs(model.cfg, "cpu")
    before = hwm_mib(reset=True)
    _forward(model, image, rng)
    queue.put(hwm_mib() - before)


def peak_mib(backbone, device, threads):
    if device.type == "cuda":
        model = _model(backbone, device)
        image, rng = _inputs(model.cfg, device)
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        _forward(model, image, rng)
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_peak_child, args=(backbone, threads, queue))
    proc.start()
    value = queue.get()
    proc.join()
    return value


def tiny_train_step_ms(device, repeats, batch=4, n_s=512):
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny")
    model = build_model(cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    b = {
        "image": torch.rand(batch, 3, *cfg.image_size, generator=g),
        "range_pos": torch.rand(batch, 1, *cfg.range_size, generator=g) * 50,
        "range_neg": torch.rand(batch, 1, *cfg.range_size, generator=g) * 50,
        "view_sim": torch.rand(batch, 90, generator=g),
        "corr_image_uv": torch.rand(batch, n_s, 2, generator=g) * torch.tensor([599.0, 119.0]),
        "corr_range_rc": (torch.rand(batch, n_s, 2, generator=g) * torch.tensor([48.0, 900.0])).long(),
        "corr_valid": torch.ones(batch, n_s, dtype=torch.bool),
    }
    b = {k: v.to(device) for k, v in b.items()}

    def step():
        out = joint_loss(
            model.encode_image(b["image"]),
            model.encode_range(b["range_pos"], 200, 10),
            model.encode_range(b["range_neg"], 200, 10),
            b,
            cfg,
        )
        opt.zero_grad()
        out["total"].backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()

    step()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        step()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=1)  # 2 threads on a shared 2-core box oversubscribe badly
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    device = torch.device(
        "cuda"
        if args.device == "auto" and torch.cuda.is_available()
        else ("cpu" if args.device == "auto" else args.device)
    )
    torch.set_num_threads(args.threads)
    scan = "cuda (mamba_ssm)" if device.type == "cuda" and cuda_scan_available() else "assoc (pure PyTorch)"
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"device {name}; torch {torch.__version__}; scan {scan}")
    print("paper preset: image 1x3x120x600 -> global, range 1x1x48x900 -> 30 views (L 200, Δ 30)")
    print(
        f"{'backbone':<9}{'ms':>10}{'peak MiB':>10}{'params M':>10}{'GMACs':>9}  roll k·Δ: mean / max / between views"
    )
    for backbone in ("vmamba", "cnn"):
        model = _model(backbone, device)
        image, rng = _inputs(model.cfg, device)
        params = sum(p.numel() for p in model.parameters()) / 1e6
        _forward(model, image, rng)  # warm-up
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            _forward(model, image, rng)
            times.append((time.perf_counter() - t) * 1e3)
        with FlopCounterMode(
            display=False
        ) as counter:  # matmuls and convs only (not the scan's elementwise work); MACs = FLOPs / 2
            _forward(model, image, rng)
        roll = view_roll_change(model, rng, 200, 30, shifts=(1, 5))
        print(
            f"{backbone:<9}{statistics.median(times):>10.1f}{peak_mib(backbone, device, args.threads):>10.1f}"
            f"{params:>10.2f}{counter.get_total_flops() / 2e9:>9.2f}  "
            f"{roll['mean']:.2e} / {roll['max']:.2e} / {roll['between_views']:.2e}"
        )
        del model
    print(
        f"tiny preset training step (batch 4, n_s 512, Δ 10, forward+backward+AdamW): "
        f"{tiny_train_step_ms(device, args.repeats):.0f} ms"
    )


if __name__ == "__main__":
    main()
