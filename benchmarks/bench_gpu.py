"""Everything GPU-side in one run (about 8 minutes at most on one GPU), into one JSON file.

- ``forward``: the `paper` preset, one image (1x3x120x600) to its global descriptor plus one
  range image (1x1x48x900) to all 30 test views (L 200, Δ 30), as benchmarks/bench_forward.py
  measures it on CPU; per scan backend, in float32 and under bfloat16 autocast; median ms and
  peak GPU memory. The paper: 25.31 ms on an RTX 3090.
- ``train_step``: the `paper` preset at batch 8 (n_s 512, Δ 10): forward of both encoders,
  joint loss, backward and fused AdamW; float32 and bfloat16 autocast; median ms, peak memory.
- ``scan``: each scan backend (assoc, triton, cuda where mamba_ssm imports) forward and
  forward+backward on the same inputs: those of the largest selective_scan call of the training
  step above (recorded, not guessed), with the largest difference from "assoc".
- ``compile``: the training step under torch.compile (first-call seconds, then median ms), if
  the time budget still allows it.

    python benchmarks/bench_gpu.py [--out bench_gpu.json] [--repeats 10] [--budget-s 420]

Every section records its error instead of stopping the run. Without a CUDA GPU it prints that
it found none and exits 0, measuring nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import sys
import time
import traceback
from pathlib import Path

import torch

NO_GPU = "bench_gpu: no CUDA GPU found; nothing measured"
PRESET = "paper"  # --preset tiny --device cpu checks the script itself on a machine without a GPU
_PEAK = [0]  # bytes: the most GPU memory allocated at once during the run


def _sync(device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _versions() -> dict:
    out = {"python": platform.python_version(), "torch": torch.__version__, "cuda": torch.version.cuda}
    for name in ("triton", "mamba_ssm"):
        try:
            out[name] = __import__(name).__version__
        except Exception as exc:  # absent, or an extension built against another toolkit
            out[name] = f"not importable ({type(exc).__name__})"
    return out


def _timed(fn, repeats: int, device) -> dict:
    """Median and spread of fn's wall time in ms, synchronised, after one warm-up call; the GPU
    memory one call adds at its peak."""
    fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t) * 1e3)
    out = {"ms_median": statistics.median(times), "ms_min": min(times), "ms_max": max(times), "repeats": repeats}
    if device.type == "cuda":
        _PEAK[0] = max(_PEAK[0], torch.cuda.max_memory_allocated())
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        fn()
        torch.cuda.synchronize()
        _PEAK[0] = max(_PEAK[0], torch.cuda.max_memory_allocated())
        out["peak_mib"] = (torch.cuda.max_memory_allocated() - base) / 2**20
    return out


def _autocast(amp: str, device):
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp == "bf16")


def _backends(device) -> list[str]:
    from kitti_xmodal.model.scan import cuda_scan_available
    from kitti_xmodal.model.scan_triton import triton_available

    if device.type != "cuda":
        return ["assoc", "numba"]
    return ["assoc"] + (["triton"] if triton_available() else []) + (["cuda"] if cuda_scan_available() else [])


def _paper(device, backend="auto"):
    from kitti_xmodal.model import ModelConfig, build_model

    torch.manual_seed(0)
    return build_model(ModelConfig.preset(PRESET).with_overrides([f"scan_backend={backend}"])).to(device)


def bench_forward(device, repeats) -> dict:
    from bench_forward import _inputs

    out = {}
    for backend in ["auto"] + _backends(device):
        model = _paper(device, backend).eval()
        image, rng = _inputs(model.cfg, device)
        for amp in ("off", "bf16"):

            def fwd(model=model, amp=amp, image=image, rng=rng):
                with torch.no_grad(), _autocast(amp, device):
                    model.encode_image(image)["global"]
                    model.encode_range(rng, 200, 30)["views"]

            out[f"{backend}/{amp}"] = _guard(lambda fwd=fwd: _timed(fwd, repeats, device))
    return out


def _train_step(device, batch=8, backend="auto", amp="off", compile=False):
    from bench_train_step import _batch

    from kitti_xmodal.train.losses import joint_loss

    model = _paper(device, backend).train()
    b = {k: v.to(device) if torch.is_tensor(v) else v for k, v in _batch(model.cfg, batch=batch, n_s=512).items()}
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=True)  # what the training loop uses

    def forward_loss():
        with _autocast(amp, device):
            img = model.encode_image(b["image"])
            r = model.encode_range(torch.cat([b["range_pos"], b["range_neg"]]), 200, 10)
        f = lambda d: {k: v.float() for k, v in d.items()}
        return joint_loss(
            f(img), f({k: v[:batch] for k, v in r.items()}), f({k: v[batch:] for k, v in r.items()}), b, model.cfg
        )["total"]

    if compile:
        forward_loss = torch.compile(forward_loss)

    def step():
        loss = forward_loss()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def bench_train(device, repeats) -> dict:
    return {
        amp: _guard(lambda amp=amp: _timed(_train_step(device, amp=amp), repeats, device)) for amp in ("off", "bf16")
    }


def _record_scan_inputs(device) -> dict:
    """The arguments of the largest selective_scan call in one paper training step at batch 8."""
    from kitti_xmodal.model import vmamba

    real, calls = vmamba.selective_scan, []

    def spy(*args, **kw):
        calls.append((args, kw))
        return real(*args, **kw)

    vmamba.selective_scan = spy
    try:
        _train_step(device)()
    finally:
        vmamba.selective_scan = real
    args, kw = max(calls, key=lambda c: c[0][0].numel())
    names = ("u", "delta", "A", "B", "C", "D")
    x = {n: a.detach().clone() for n, a in zip(names, args)}
    x.update({k: (v.detach().clone() if torch.is_tensor(v) else v) for k, v in kw.items() if k != "backend"})
    return x


def bench_scan(device, repeats) -> dict:
    from kitti_xmodal.model.scan import selective_scan

    x = _record_scan_inputs(device)
    b, d, l = x["u"].shape
    out = {"shape": {"b": b, "d": d, "n": x["A"].shape[1], "l": l, "B": list(x["B"].shape)}}
    grads = [k for k in ("u", "delta", "A", "B", "C") if torch.is_tensor(x[k])]
    ref = selective_scan(**x, backend="assoc")
    for backend in _backends(device):

        def fwd(backend=backend):
            with torch.no_grad():
                selective_scan(**x, backend=backend)

        def fwd_bwd(backend=backend):
            xs = {
                k: (v.requires_grad_() if k in grads else v)
                for k, v in ((k, v.detach() if torch.is_tensor(v) else v) for k, v in x.items())
            }
            y = selective_scan(**xs, backend=backend)
            torch.autograd.grad(y.sum(), [xs[k] for k in grads])

        def one(backend=backend, fwd=fwd, fwd_bwd=fwd_bwd):
            with torch.no_grad():
                diff = (selective_scan(**x, backend=backend) - ref).abs().max().item()
            return {
                "forward": _timed(fwd, repeats, device),
                "forward_backward": _timed(fwd_bwd, repeats, device),
                "max_abs_diff_vs_assoc": diff,
            }

        out[backend] = _guard(one)
    return out


def bench_compile(device, repeats) -> dict:
    step = _train_step(device, compile=True)
    t = time.perf_counter()
    step()
    _sync(device)
    return {"first_call_s": time.perf_counter() - t, **_timed(step, repeats, device)}


def _guard(fn):
    try:
        return fn()
    except Exception as exc:  # one failing part must not lose the others' figures
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        return {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(limit=4)}


def main(argv=None) -> int:
    global PRESET
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("bench_gpu.json"))
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--budget-s", type=float, default=420.0, help="sections that would start after this are skipped")
    ap.add_argument("--device", default="cuda", help="cuda; cpu only checks the script (with --preset tiny)")
    ap.add_argument("--preset", default="paper", choices=("paper", "tiny"))
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile section")
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print(NO_GPU)
        return 0
    PRESET = args.preset
    start = time.perf_counter()
    result = {
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "card": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"CPU ({platform.processor() or platform.machine()})",
        "preset": PRESET,
        "versions": _versions(),
        "paper_reference": {"forward_ms": 25.31, "card": "RTX 3090"},
    }
    sections = [("forward", bench_forward, 0), ("train_step", bench_train, 0), ("scan", bench_scan, 0)]
    if not args.no_compile:
        sections.append(("compile", bench_compile, 180))  # only with 3 minutes to spare
    for name, fn, reserve in sections:
        left = args.budget_s - (time.perf_counter() - start)
        if left < 30 + reserve:
            result[name] = {"skipped": f"time budget: {left:.0f} s left"}
        else:
            t = time.perf_counter()
            result[name] = _guard(lambda fn=fn: fn(device, args.repeats))
            print(f"{name}: {time.perf_counter() - t:.0f} s", flush=True)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    if device.type == "cuda":
        result["peak_gpu_mib"] = max(_PEAK[0], torch.cuda.max_memory_allocated()) / 2**20
    result["wall_s"] = time.perf_counter() - start
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("card", "versions", "wall_s")}, indent=2))
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
