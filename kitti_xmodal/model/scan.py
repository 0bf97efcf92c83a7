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
- ``"pscan"``: mambapy's Blelloch scan (work-efficient; pads L to a power of two).
- ``"cuda"``: mamba_ssm's fused kernel (CUDA tensors only).

``"auto"`` picks "cuda" for CUDA tensors when mamba_ssm imports, "assoc" otherwise.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

try:  # the fused kernel exists only where mamba_ssm was built against CUDA
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _cuda_selective_scan
except Exception:  # ImportError, or a CUDA/ABI error raised while loading the extension
    _cuda_selective_scan = None

BACKENDS = ("auto", "assoc", "pscan", "cuda")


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
        from mambapy.pscan import pscan  # (b, l, d, n) layout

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
        backend = "cuda" if (u.is_cuda and _cuda_selective_scan is not None) else "assoc"
    if backend == "cuda":
        if _cuda_selective_scan is None or not u.is_cuda:
            raise RuntimeError("the 'cuda' scan backend needs mamba_ssm and CUDA tensors")
        return _cuda_selective_scan(
            u.contiguous(), delta.contiguous(), A.contiguous(), B.contiguous(), C.contiguous(),
            D=None if D is None else D.float(), delta_bias=None if delta_bias is None else delta_bias.float(),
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
    y = _scan_torch(u, delta, A, B, C, backend)
    if D is not None:
        y = y + D.to(work)[:, None] * u
    return y.to(dtype)
