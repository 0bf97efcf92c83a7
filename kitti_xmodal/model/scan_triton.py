"""The S6 recurrence as Triton kernels: the `"triton"` backend of `scan.selective_scan`.

The same core as the `"numba"` backend, ``y = Σ_n C_t h_t`` with
``h_t = exp(Δ_t A) h_{t-1} + Δ_t B_t u_t`` (bias, softplus and the D skip stay in `selective_scan`),
for GPUs without mamba_ssm's compiled extension: Triton ships with the CUDA builds of torch.

One program per (batch item, channel) holds all N states and walks the sequence in chunks of
`CHUNK` tokens: inside a chunk an associative scan of the pairs (decay, input), then the state
carried in from the previous chunk is added through the chunk's running product of decays. Any
length runs with registers for one chunk only.

The forward keeps only the state entering each chunk, (b, d, n, chunks), not every state. The
backward walks the chunks in reverse: it recomputes the chunk's states from its entering state,
runs the adjoint recurrence dL/dh_t = C_t gy_t + exp(Δ_{t+1} A) dL/dh_{t+1} as a reverse scan
with dL/dh carried in from the chunk after, and forms every gradient term by term. B and C are
shared by the channels of a group; their gradients are written per channel and summed over the
group afterwards, which keeps the kernel free of atomics and the result deterministic.

Triton is imported on first use, so the package works without it. The kernels are built the
first time they are needed for each value of ``TRITON_INTERPRET``: with ``TRITON_INTERPRET=1``
they run in Triton's interpreter on CPU tensors (how the test suite checks them), otherwise
they compile for CUDA tensors.
"""

from __future__ import annotations

import importlib.util
import os
import sys

import torch

CHUNK = 64  # tokens per chunk; not tuned on a GPU yet


def triton_available() -> bool:
    """Whether `triton` can be imported, without importing it."""
    return importlib.util.find_spec("triton") is not None


def interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0").lower() in ("1", "true", "yes", "on")


_KERNELS: dict[bool, tuple] = {}


def _kernels():
    """(forward, backward) kernels for the current TRITON_INTERPRET setting, built once each."""
    mode = interpreting()
    if mode not in _KERNELS:
        _KERNELS[mode] = _build()
    return _KERNELS[mode]


def _build():
    # Triton resolves a kernel's names in its module's globals (a closure would not do), and
    # decides interpreter or compiler when a kernel is decorated: so the kernels' module is
    # loaded afresh, under its own name, for each setting.
    import importlib.util
    from pathlib import Path

    name = f"{__name__}_kernels_{'interpreted' if interpreting() else 'compiled'}"
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("_scan_triton_kernels.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod.forward, mod.backward


def _check(t: torch.Tensor) -> None:
    if not (t.is_cuda or interpreting()):
        raise RuntimeError(
            f"the 'triton' scan backend runs on CUDA tensors (or on CPU tensors under TRITON_INTERPRET=1), got {t.device}"
        )


def _block_n(n: int) -> int:
    return max(2, 1 << (n - 1).bit_length())


class _TritonS6(torch.autograd.Function):
    """y = Σ_n C h of the S6 recurrence by the Triton kernels; u, delta (b, d, l), A (d, n), B, C (b, g, n, l)."""

    @staticmethod
    def forward(ctx, u, delta, A, B, C, chunk):
        u, delta, A, B, C = (t.contiguous() for t in (u, delta, A, B, C))
        b, d, l = u.shape
        g, n = B.shape[1], A.shape[1]
        n_chunks = -(-l // chunk)
        y = torch.empty_like(u)
        h_in = torch.empty(b, d, n, n_chunks, dtype=u.dtype, device=u.device)
        fwd, _ = _kernels()
        fwd[(b, d)](u, delta, A, B, C, y, h_in, d, g, n, l, n_chunks, d // g, BLOCK_N=_block_n(n), CHUNK=chunk)
        ctx.save_for_backward(u, delta, A, B, C, h_in)
        ctx.chunk = chunk
        return y

    @staticmethod
    def backward(ctx, gy):
        u, delta, A, B, C, h_in = ctx.saved_tensors
        b, d, l = u.shape
        g, n = B.shape[1], A.shape[1]
        gu, gdelta = torch.empty_like(u), torch.empty_like(u)
        gA = torch.empty(b, d, n, dtype=u.dtype, device=u.device)
        gB, gC = (torch.empty(b, d, n, l, dtype=u.dtype, device=u.device) for _ in range(2))
        _, bwd = _kernels()
        bwd[(b, d)](
            u,
            delta,
            A,
            B,
            C,
            h_in,
            gy.contiguous(),
            gu,
            gdelta,
            gA,
            gB,
            gC,
            d,
            g,
            n,
            l,
            h_in.shape[-1],
            d // g,
            BLOCK_N=_block_n(n),
            CHUNK=ctx.chunk,
        )
        per_group = lambda m: m.view(b, g, d // g, n, l).sum(2)
        return gu, gdelta, gA.sum(0), per_group(gB), per_group(gC), None


def fused_s6(u, delta, A, B, C, chunk: int = CHUNK) -> torch.Tensor:
    """y (b, d, l) of the S6 recurrence, without the D skip; B, C (b, g, n, l). `chunk` a power of two."""
    if not triton_available():
        raise RuntimeError("the 'triton' scan backend needs the triton package (pip install triton)")
    if chunk < 1 or chunk & (chunk - 1):
        raise ValueError(f"chunk must be a power of two, got {chunk}")
    _check(u)
    return _TritonS6.apply(u, delta, A, B, C, chunk)
