"""Selective scan (Mamba's S6) behind one interface, with interchangeable parallel backends.

The recurrence, per channel d and state n, over tokens t (Mamba Eq. 2a with ZOH for A, Euler for B):

    h_t = exp(Δ_t A) h_{t-1} + Δ_t B_t u_t,     y_t = C_t · h_t + D u_t

The signature follows `mamba_ssm.ops.selective_scan_interface.selective_scan_fn`, so the CUDA
kernel drops in where it imports. The pure-PyTorch backends never loop over tokens in Python:

- ``"assoc"``: an associative scan of the pairs (a, x) -> (a1 a2, a2 x1 + x2): Hillis-Steele
  doubling inside chunks of 64 tokens and recursively across chunks, inside an autograd
  Function whose backward is the same scan run in reverse (dL/dx_t = g_t + a_{t+1} dL/dx_{t+1}),
  so training stores only a and h, not every doubling level.
  Only products of decays in (0, 1] are formed, so it cannot overflow the way a log-space
  cumulative sum with exp(-S) can over long sequences.
- ``"numba"``: the whole S6 (decays, inputs, recurrence and the C readout) fused into one
  compiled loop over the tokens of each (batch, channel, state) row, and its backward into one
  reverse loop, on CPU tensors: none of the (b, d, n, l) intermediates of the PyTorch backends
  but the states, and one pass over memory instead of the doubling's log2(64) + 2.
- ``"pscan"``: mambapy's Blelloch scan (work-efficient; pads L to a power of two).
- ``"triton"``: the numba backend's fused loop as Triton kernels, chunked along the sequence
  (`scan_triton`): CUDA tensors, or CPU tensors under ``TRITON_INTERPRET=1`` (the tests).
- ``"cuda"``: mamba_ssm's fused kernel (CUDA tensors only).

``"auto"`` picks, for CUDA tensors, "cuda" when mamba_ssm imports, else "triton" when triton
is installed, else "assoc"; "numba" for CPU tensors, and "assoc" on other devices.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit

try:  # the fused kernel exists only where mamba_ssm was built against CUDA
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _cuda_selective_scan
except Exception:  # ImportError, or a CUDA/ABI error raised while loading the extension
    _cuda_selective_scan = None

BACKENDS = ("auto", "assoc", "numba", "pscan", "triton", "cuda")


def cuda_scan_available() -> bool:
    return _cuda_selective_scan is not None and torch.cuda.is_available()


def _doubling_scan(a: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Hillis-Steele doubling along dim -1: (h, prod) with h_t = a_t h_{t-1} + x_t and prod_t = a_0 ⋯ a_t."""
    a, h = a.clone(), x.clone()
    step, length = 1, h.shape[-1]
    while step < length:
        # Right-hand sides are evaluated into temporaries first, so reading the old values of
        # the overlapping slices is safe.
        h[..., step:] += a[..., step:] * h[..., :-step]
        a[..., step:] = a[..., step:] * a[..., :-step]
        step *= 2
    return h, a


def _prefix_scan(a: torch.Tensor, x: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    """h_t = a_t h_{t-1} + x_t (h_{-1} = 0) along dim -1. a, x: (..., L).

    Two levels: doubling inside chunks of `chunk` tokens (log2(chunk) steps over all chunks at
    once), the same recursively over the chunks' end states, then one fix-up h += prod · h_in.
    About half the passes over memory of doubling over the whole sequence.
    """
    length = x.shape[-1]
    if length <= chunk:
        return _doubling_scan(a, x)[0]
    pad = -length % chunk  # padding after the end cannot reach earlier tokens
    a_blk = F.pad(a, (0, pad), value=1.0).unflatten(-1, (-1, chunk))
    h_blk, prod = _doubling_scan(a_blk, F.pad(x, (0, pad)).unflatten(-1, (-1, chunk)))
    h_end = _prefix_scan(prod[..., -1], h_blk[..., -1], chunk)  # true state at each chunk's end
    h_in = F.pad(h_end[..., :-1], (1, 0))  # state entering each chunk
    return (h_blk + prod * h_in[..., None]).flatten(-2)[..., :length]


@njit(cache=True, nogil=True)
def _s6_forward(u, delta, A, B, C, group, h, y, b0, b1):
    """The S6 recurrence of every (batch, channel, state) row of batch items b0 … b1-1, in one pass over its tokens.

    u, delta: (b, d, l); A: (d, n); B, C: (b, g, n, l) with channel c in group c // group.
    Writes the states h (b, d, n, l) (kept for the backward) and adds C·h into y (b, d, l, zeroed).
    """
    for bi in range(b0, b1):
        for c in range(u.shape[1]):
            gi = c // group
            for s in range(A.shape[1]):
                a = A[c, s]
                state = h.dtype.type(0)
                for t in range(u.shape[2]):
                    dt = delta[bi, c, t]
                    state = np.exp(dt * a) * state + dt * B[bi, gi, s, t] * u[bi, c, t]
                    h[bi, c, s, t] = state
                    y[bi, c, t] += C[bi, gi, s, t] * state


@njit(cache=True, nogil=True)
def _s6_backward(u, delta, A, B, C, group, h, gy, gu, gdelta, gA, gB, gC, b0, b1):
    """Gradients of `_s6_forward`'s y for batch items b0 … b1-1, accumulated into the zeroed gu,
    gdelta, gA (b, d, n): one partial sum per item, gB, gC.

    Per row, backwards over the tokens, with dL/dh_t = C_t gy_t + exp(Δ_{t+1} a) dL/dh_{t+1} carried
    and h_t = exp(Δ_t a) h_{t-1} + Δ_t B_t u_t differentiated term by term.
    """
    for bi in range(b0, b1):
        for c in range(u.shape[1]):
            gi = c // group
            for s in range(A.shape[1]):
                a = A[c, s]
                carry = h.dtype.type(0)
                acc_a = 0.0  # float64: a sum over every token of the batch
                for t in range(u.shape[2] - 1, -1, -1):
                    dt, ut, bt, g = delta[bi, c, t], u[bi, c, t], B[bi, gi, s, t], gy[bi, c, t]
                    decay = np.exp(dt * a)
                    dh = g * C[bi, gi, s, t] + carry
                    gC[bi, gi, s, t] += g * h[bi, c, s, t]
                    h_prev = h[bi, c, s, t - 1] if t > 0 else h.dtype.type(0)
                    g_decay = dh * h_prev * decay  # dL/d(Δ_t a)
                    gdelta[bi, c, t] += g_decay * a + dh * bt * ut
                    acc_a += g_decay * dt
                    gB[bi, gi, s, t] += dh * dt * ut
                    gu[bi, c, t] += dh * dt * bt
                    carry = dh * decay
                gA[bi, c, s] += acc_a


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().numpy()


_POOL: tuple[ThreadPoolExecutor, int] | None = None  # (pool, its thread count)


def _over_batch(kernel, batch: int, *args) -> None:
    """Run kernel(*args, b0, b1) on torch's thread count of batch slices at once.

    The kernels release the GIL, and the items of a batch write disjoint outputs (gA is kept per
    item), so threads need no locks; one slice per thread, like the PyTorch ops around them.
    """
    global _POOL
    k = max(1, min(batch, torch.get_num_threads()))
    if k == 1:
        kernel(*args, 0, batch)
        return
    if _POOL is None or _POOL[1] < k:
        _POOL = (ThreadPoolExecutor(max_workers=k, thread_name_prefix="s6"), k)
    edges = np.linspace(0, batch, k + 1).astype(int)
    for f in [_POOL[0].submit(kernel, *args, int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]:
        f.result()


class _FusedS6(torch.autograd.Function):
    """y = Σ_n C h of the S6 recurrence, by the compiled loops (CPU tensors); B, C (b, g, n, l)."""

    @staticmethod
    def forward(ctx, u, delta, A, B, C):
        u, delta, A, B, C = (t.contiguous() for t in (u, delta, A, B, C))
        group = u.shape[1] // B.shape[1]
        h = torch.empty(u.shape[0], u.shape[1], A.shape[1], u.shape[2], dtype=u.dtype)
        y = torch.zeros_like(u)
        _over_batch(_s6_forward, u.shape[0], _np(u), _np(delta), _np(A), _np(B), _np(C), group, h.numpy(), y.numpy())
        ctx.save_for_backward(u, delta, A, B, C, h)
        ctx.group = group
        return y

    @staticmethod
    def backward(ctx, gy):
        u, delta, A, B, C, h = ctx.saved_tensors
        gu, gdelta, gB, gC = (torch.zeros_like(t) for t in (u, delta, B, C))
        gA = torch.zeros(u.shape[0], *A.shape, dtype=A.dtype)
        _over_batch(
            _s6_backward,
            u.shape[0],
            _np(u),
            _np(delta),
            _np(A),
            _np(B),
            _np(C),
            ctx.group,
            _np(h),
            _np(gy.contiguous()),
            gu.numpy(),
            gdelta.numpy(),
            gA.numpy(),
            gB.numpy(),
            gC.numpy(),
        )
        return gu, gdelta, gA.sum(0), gB, gC


class _LinearScan(torch.autograd.Function):
    """h = scan(a, x) with an O(L)-memory backward (a reverse scan instead of saved levels)."""

    @staticmethod
    def forward(ctx, a, x):
        h = _prefix_scan(a, x)
        ctx.save_for_backward(a, h)
        return h

    @staticmethod
    def backward(ctx, grad_h):
        a, h = ctx.saved_tensors
        # dL/dx_t = g_t + a_{t+1} dL/dx_{t+1}: the same recurrence on the reversed sequence.
        a_next = F.pad(a[..., 1:], (0, 1))
        grad_x = _prefix_scan(a_next.flip(-1), grad_h.flip(-1)).flip(-1)
        grad_a = grad_x * F.pad(h[..., :-1], (1, 0))
        return grad_a, grad_x


def _expand_groups(m: torch.Tensor, channels: int) -> torch.Tensor:
    """B or C, (b, n, l) or (b, g, n, l), to one row per channel: (b, channels, n, l)."""
    if m.dim() == 3:
        return m.unsqueeze(1).expand(-1, channels, -1, -1)
    b, g, n, l = m.shape
    return m.unsqueeze(2).expand(b, g, channels // g, n, l).reshape(b, channels, n, l)


def _scan_torch(u, delta, A, B, C, backend: str) -> torch.Tensor:
    """The state recurrence in PyTorch; returns y without the D skip. u, delta: (b, d, l)."""
    d = u.shape[1]
    dA = torch.exp(delta.unsqueeze(2) * A[None, :, :, None])  # (b, d, n, l)
    dBu = (delta * u).unsqueeze(2) * _expand_groups(B, d)  # (b, d, n, l)
    if backend == "assoc":
        h = _LinearScan.apply(dA, dBu)
    else:
        from ..optional import require

        pscan = require("mamba", "the 'pscan' scan backend").pscan  # (b, l, d, n) layout

        h = pscan(dA.permute(0, 3, 1, 2).contiguous(), dBu.permute(0, 3, 1, 2).contiguous())
        h = h.permute(0, 2, 3, 1)
    return (h * _expand_groups(C, d)).sum(2)


def selective_scan(
    u: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor | None = None,
    delta_bias: torch.Tensor | None = None,
    delta_softplus: bool = False,
    backend: str = "auto",
) -> torch.Tensor:
    """Selective scan, mamba_ssm's `selective_scan_fn` interface (without z gating).

    Args:
        u: (b, d, l) inputs; delta: (b, d, l) step sizes (before bias/softplus).
        A: (d, n) real, negative for a stable system.
        B, C: (b, n, l) shared by all channels, or (b, g, n, l) with channel c in group c // (d/g).
        D: (d,) skip; delta_bias: (d,); delta_softplus: apply softplus(delta + bias).
    Returns:
        y: (b, d, l) in u's dtype.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown scan backend {backend!r}; choose from {BACKENDS}")
    if backend == "auto":
        if u.is_cuda:
            from .scan_triton import triton_available

            backend = "cuda" if _cuda_selective_scan is not None else "triton" if triton_available() else "assoc"
        else:
            backend = "numba" if u.device.type == "cpu" else "assoc"
    if backend == "numba" and u.device.type != "cpu":
        raise RuntimeError(f"the 'numba' scan backend runs on CPU tensors only, got {u.device}")
    if backend == "cuda":
        if _cuda_selective_scan is None or not u.is_cuda:
            raise RuntimeError("the 'cuda' scan backend needs mamba_ssm and CUDA tensors")
        return _cuda_selective_scan(
            u.contiguous(),
            delta.contiguous(),
            A.contiguous(),
            B.contiguous(),
            C.contiguous(),
            D=None if D is None else D.float(),
            delta_bias=None if delta_bias is None else delta_bias.float(),
            delta_softplus=delta_softplus,
        )
    dtype = u.dtype
    # The recurrence runs in at least float32 even under autocast: products of many decays
    # lose all precision in half.
    work = torch.promote_types(dtype, torch.float32)
    u, delta, A, B, C = (t.to(work) for t in (u, delta, A, B, C))
    if delta_bias is not None:
        delta = delta + delta_bias.to(work)[:, None]
    if delta_softplus:
        delta = F.softplus(delta)
    if backend in ("numba", "triton"):
        B, C = (m if m.dim() == 4 else m[:, None] for m in (B, C))
        if backend == "numba":
            y = _FusedS6.apply(u, delta, A, B, C)
        else:
            from .scan_triton import fused_s6  # triton is imported only here, on first use

            y = fused_s6(u, delta, A, B, C)
    else:
        y = _scan_torch(u, delta, A, B, C, backend)
    if D is not None:
        y = y + D.to(work)[:, None] * u
    return y.to(dtype)
