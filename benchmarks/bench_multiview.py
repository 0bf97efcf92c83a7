"""Efficient multi-view xNetVLAD (windowed column sums, Eq. 6) against cropping every view (Eq. 5).

Paper sizes: per-pixel range features (1, 64, 48, 900), K = 48, d_g = 256, L = 200, n_v = 30 and 90
(Δ = 30 and 10). Prints time and peak memory of each path and their ratios, for inference
(no_grad) and for a training step (forward + backward). On CPU the peak is the growth of the
resident set's high-water mark (VmHWM, reset through /proc/self/clear_refs) during one call, each
case in a fresh spawned process (ru_maxrss cannot be used: it survives fork and exec); on CUDA it
is torch.cuda.max_memory_allocated above the inputs.

    python benchmarks/bench_multiview.py [--threads 2] [--repeats 5] [--device auto|cpu|cuda]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time

import torch
import torch.nn.functional as F

from kitti_xmodal.model import ModelConfig
from kitti_xmodal.model.net import _head


def _setup(device, train):
    torch.manual_seed(0)
    cfg = ModelConfig.preset("paper")
    head = _head(cfg).to(device)
    f = F.normalize(torch.randn(1, cfg.d_f, *cfg.range_size, device=device), dim=1).requires_grad_(train)
    return head, f


def _call(head, f, path, stride, train):
    fn = head.views if path == "efficient" else head.views_naive
    if train:
        fn(f, 200, stride).square().sum().backward()
    else:
        with torch.no_grad():
            fn(f, 200, stride)
    if f.is_cuda:
        torch.cuda.synchronize()


def hwm_mib(reset=False) -> float:
    """This process's peak resident set (Linux VmHWM) in MiB; reset=True first lowers it to the current RSS."""
    if reset:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    with open("/proc/self/status") as fh:
        kib = next(int(line.split()[1]) for line in fh if line.startswith("VmHWM"))
    return kib / 1024


def _peak_cpu_child(path, stride, train, threads, queue):
    torch.set_num_threads(threads)
    head, f = _setup("cpu", train)
    before = hwm_mib(reset=True)
    _call(head, f, path, stride, train)
    queue.put(hwm_mib() - before)


def peak_mib(path, stride, train, device, threads):
    if device.type == "cuda":
        head, f = _setup(device, train)
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        _call(head, f, path, stride, train)
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_peak_cpu_child, args=(path, stride, train, threads, queue))
    proc.start()
    value = queue.get()
    proc.join()
    return value


def time_ms(path, stride, train, device, repeats):
    head, f = _setup(device, train)
    _call(head, f, path, stride, train)  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        _call(head, f, path, stride, train)
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def time_ms_fn(fn, device, repeats):
    with torch.no_grad():
        fn()
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)  # 2 threads on a shared 2-core box oversubscribe badly
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="auto")
    args = ap.parse_args()
    device = torch.device(
        "cuda"
        if args.device == "auto" and torch.cuda.is_available()
        else ("cpu" if args.device == "auto" else args.device)
    )
    torch.set_num_threads(args.threads)
    print(
        f"device {device}, torch {torch.__version__}, {torch.get_num_threads()} threads; "
        "features 1x64x48x900, K 48, d_g 256, L 200"
    )
    print(
        f"{'mode':<9}{'n_v':>5}{'eff ms':>10}{'naive ms':>10}{'time x':>8}{'eff MiB':>10}{'naive MiB':>11}{'mem x':>8}"
    )
    head, f = _setup(device, False)
    t_full = time_ms_fn(lambda: head(f), device, args.repeats)
    t_one = time_ms_fn(lambda: head(f[..., :200]), device, args.repeats)
    print(
        f"reference, no_grad: one xNetVLAD pass over all 900 columns {t_full:.1f} ms, over one 200-column view {t_one:.1f} ms"
    )
    for train in (False, True):
        for n_v in (30, 90):
            stride = 900 // n_v
            t = {p: time_ms(p, stride, train, device, args.repeats) for p in ("efficient", "naive")}
            m = {p: peak_mib(p, stride, train, device, args.threads) for p in ("efficient", "naive")}
            print(
                f"{'train' if train else 'infer':<9}{n_v:>5}{t['efficient']:>10.1f}{t['naive']:>10.1f}"
                f"{t['naive'] / t['efficient']:>8.1f}{m['efficient']:>10.1f}{m['naive']:>11.1f}"
                f"{m['naive'] / max(m['efficient'], 1e-9):>8.1f}"
            )


if __name__ == "__main__":
    main()
