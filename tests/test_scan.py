"""Selective-scan backends against a sequential reference, forward and backward."""

import pytest
import torch
import torch.nn.functional as F

from kitti_xmodal.model.scan import _prefix_scan, cuda_scan_available, selective_scan

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def sequential_scan(u, delta, A, B, C, D=None, delta_bias=None, delta_softplus=False):
    """The S6 recurrence token by token, straight from its definition."""
    b, d, l = u.shape
    if delta_bias is not None:
        delta = delta + delta_bias[:, None]
    if delta_softplus:
        delta = F.softplus(delta)
    per_channel = lambda m: (
        m[:, None].expand(b, d, *m.shape[1:]) if m.dim() == 3 else m.repeat_interleave(d // m.shape[1], 1)
    )
    B, C = per_channel(B), per_channel(C)  # (b, d, n, l)
    h = u.new_zeros(b, d, A.shape[1])
    ys = []
    for t in range(l):
        h = torch.exp(delta[:, :, t, None] * A) * h + delta[:, :, t, None] * B[..., t] * u[:, :, t, None]
        ys.append((h * C[..., t]).sum(-1))
    y = torch.stack(ys, -1)
    return y if D is None else y + D[:, None] * u


def _inputs(b, d, n, l, groups, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=dtype)
    bc_shape = (b, n, l) if groups is None else (b, groups, n, l)
    return dict(
        u=r(b, d, l),
        delta=r(b, d, l),
        A=-(torch.rand(d, n, generator=g, dtype=dtype) * 2 + 0.1),
        B=r(*bc_shape),
        C=r(*bc_shape),
        D=r(d),
        delta_bias=r(d) * 0.5,
    )


@pytest.mark.parametrize("backend", ["assoc", "numba", "pscan"])
@pytest.mark.parametrize("b,d,n,l,groups", [(2, 8, 4, 37, 4), (1, 6, 1, 64, 2), (2, 4, 3, 1, None), (1, 4, 2, 129, 1)])
def test_backend_matches_sequential_forward_and_backward(backend, b, d, n, l, groups):
    x = {k: v.requires_grad_() for k, v in _inputs(b, d, n, l, groups, seed=l).items()}
    y_ref = sequential_scan(**x, delta_softplus=True)
    y = selective_scan(**x, delta_softplus=True, backend=backend)
    assert y.shape == (b, d, l) and y.dtype == torch.float64
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)
    w = torch.randn(
        y.shape, generator=torch.Generator().manual_seed(1), dtype=y.dtype
    )  # a non-uniform upstream gradient
    g_ref = torch.autograd.grad((y_ref * w).sum(), list(x.values()))
    g = torch.autograd.grad((y * w).sum(), list(x.values()))
    for name, a, e in zip(x, g, g_ref):
        torch.testing.assert_close(a, e, rtol=1e-9, atol=1e-9, msg=f"d/d{name}")


def test_prefix_scan_matches_loop_and_stays_finite_on_long_sequences():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(3, 5000, generator=g) ** 4  # strong decays: a log-space cumsum would underflow to exp(-S) = inf
    x = torch.randn(3, 5000, generator=g)
    h = _prefix_scan(a, x)
    ref = torch.empty_like(x)
    acc = torch.zeros(3)
    for t in range(x.shape[1]):
        acc = a[:, t] * acc + x[:, t]
        ref[:, t] = acc
    assert torch.isfinite(h).all()
    torch.testing.assert_close(h, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("backend", ["assoc", "numba"])
def test_float32_inputs_stay_close_to_float64_reference(backend):
    x64 = _inputs(1, 8, 2, 300, 2, seed=3)
    x32 = {k: v.float().requires_grad_() for k, v in x64.items()}
    y = selective_scan(**x32, delta_softplus=True, backend=backend)
    assert y.dtype == torch.float32
    torch.testing.assert_close(y.double(), sequential_scan(**x64, delta_softplus=True), rtol=1e-4, atol=1e-4)
    g = torch.autograd.grad(y.sum(), x32["delta"])[0]
    x64 = {k: v.requires_grad_() for k, v in x64.items()}
    g_ref = torch.autograd.grad(sequential_scan(**x64, delta_softplus=True).sum(), x64["delta"])[0]
    torch.testing.assert_close(g.double(), g_ref, rtol=1e-3, atol=1e-3)


def test_auto_picks_the_compiled_loop_on_cpu_and_unknown_backend_fails(monkeypatch):
    import kitti_xmodal.model.scan as S

    calls = []
    for name in ("_s6_forward", "_s6_backward"):
        real = getattr(S, name)
        monkeypatch.setattr(S, name, lambda *a, _real=real, _name=name: calls.append(_name) or _real(*a))
    x = {k: v.requires_grad_() for k, v in _inputs(1, 4, 2, 10, None, seed=0).items()}
    y = selective_scan(**x, backend="auto")
    y.sum().backward()
    assert calls == ["_s6_forward", "_s6_backward"]
    torch.testing.assert_close(y, selective_scan(**x, backend="assoc"))
    with pytest.raises(ValueError, match="unknown scan backend"):
        selective_scan(**x, backend="loop")
    if not cuda_scan_available():
        with pytest.raises(RuntimeError, match="mamba_ssm"):
            selective_scan(**x, backend="cuda")


@pytest.mark.skipif(not cuda_scan_available(), reason="mamba_ssm's CUDA kernel is not importable here")
def test_cuda_backend_matches_assoc():
    x = {k: v.float().cuda() for k, v in _inputs(2, 16, 4, 200, 4, seed=5).items()}
    torch.testing.assert_close(
        selective_scan(**x, delta_softplus=True, backend="cuda"),
        selective_scan(**x, delta_softplus=True, backend="assoc"),
        rtol=1e-3,
        atol=1e-3,
    )


def test_numba_backend_splits_the_batch_over_threads_without_changing_results():
    """Several threads share each kernel call, batch items split among them: the result (and the per-item A
    gradient summed afterwards) must match the sequential reference as in one thread."""
    x = {k: v.requires_grad_() for k, v in _inputs(3, 8, 2, 50, 4, seed=9).items()}
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        y = selective_scan(**x, delta_softplus=True, backend="numba")
        g = torch.autograd.grad(y.square().sum(), list(x.values()))
    finally:
        torch.set_num_threads(before)
    y_ref = sequential_scan(**x, delta_softplus=True)
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)
    for name, a, e in zip(x, g, torch.autograd.grad(y_ref.square().sum(), list(x.values()))):
        torch.testing.assert_close(a, e, rtol=1e-9, atol=1e-9, msg=f"d/d{name}")
