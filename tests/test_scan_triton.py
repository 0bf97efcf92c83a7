"""The Triton selective scan under Triton's interpreter (CPU tensors) against the `numba` backend.

The interpreter is chosen when a kernel is decorated, which `scan_triton` does on first use per
value of TRITON_INTERPRET: each test sets the variable through `monkeypatch`, so it never leaks
into other tests. The interpreter is slow: shapes stay small, chunks short.
"""

import subprocess
import sys

import pytest
import torch

from kitti_xmodal.model import scan_triton
from kitti_xmodal.model.scan import _FusedS6, selective_scan

pytestmark = [
    pytest.mark.skipif(
        not scan_triton.triton_available(),
        reason="triton is not installed (pip install triton); the Triton scan is untested here",
    ),
    pytest.mark.usefixtures("one_torch_thread"),
]


@pytest.fixture(autouse=True)
def interpreter(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "1")


def _core_inputs(b, d, n, l, g, seed, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=gen, dtype=dtype)
    return dict(
        u=r(b, d, l),
        delta=torch.rand(b, d, l, generator=gen, dtype=dtype) * 0.5,
        A=-(torch.rand(d, n, generator=gen, dtype=dtype) * 2 + 0.1),
        B=r(b, g, n, l),
        C=r(b, g, n, l),
    )


def _values_and_grads(fn, x, seed=1):
    x = {k: v.detach().clone().requires_grad_() for k, v in x.items()}
    y = fn(**x)
    # A non-uniform upstream gradient, drawn in float64 so float32 and float64 runs get the same one.
    w = torch.randn(y.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(y.dtype)
    return y, torch.autograd.grad((y * w).sum(), list(x.values()))


# chunk 8: one token, exactly one chunk, one chunk and one token, several chunks with a partial last one.
@pytest.mark.parametrize(
    "b,d,n,l,g", [(2, 4, 3, 1, 2), (1, 4, 2, 8, 1), (2, 4, 2, 9, 4), (1, 2, 1, 29, 1), (1, 6, 3, 24, 3)]
)
def test_triton_kernel_matches_numba_across_chunk_boundaries(b, d, n, l, g):
    x = _core_inputs(b, d, n, l, g, seed=l)
    y, grads = _values_and_grads(lambda **k: scan_triton.fused_s6(**k, chunk=8), x)
    y_ref, grads_ref = _values_and_grads(lambda **k: _FusedS6.apply(*k.values()), x)
    assert y.shape == (b, d, l) and y.dtype == torch.float64
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)
    for name, a, e in zip(x, grads, grads_ref):
        torch.testing.assert_close(a, e, rtol=1e-9, atol=1e-9, msg=f"d/d{name}")


@pytest.mark.parametrize("l", [64, 65])  # the default chunk exactly, and one token past it
@pytest.mark.parametrize("shared_bc", [False, True])
def test_triton_backend_matches_numba_through_selective_scan(l, shared_bc):
    gen = torch.Generator().manual_seed(l)
    b, d, n = 1, 4, 2
    r = lambda *s: torch.randn(*s, generator=gen, dtype=torch.float64)
    bc = (b, n, l) if shared_bc else (b, 2, n, l)
    x = dict(
        u=r(b, d, l),
        delta=r(b, d, l),
        A=-(torch.rand(d, n, generator=gen, dtype=torch.float64) + 0.1),
        B=r(*bc),
        C=r(*bc),
        D=r(d),
        delta_bias=r(d) * 0.5,
    )
    run = lambda backend: _values_and_grads(lambda **k: selective_scan(**k, delta_softplus=True, backend=backend), x)
    (y, grads), (y_ref, grads_ref) = run("triton"), run("numba")
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)
    for name, a, e in zip(x, grads, grads_ref):
        torch.testing.assert_close(a, e, rtol=1e-9, atol=1e-9, msg=f"d/d{name}")


def test_triton_float32_stays_close_to_float64_numba():
    x64 = _core_inputs(1, 4, 2, 40, 2, seed=3)
    x32 = {k: v.float() for k, v in x64.items()}
    y, grads = _values_and_grads(lambda **k: scan_triton.fused_s6(**k, chunk=16), x32)
    y_ref, grads_ref = _values_and_grads(lambda **k: _FusedS6.apply(*k.values()), x64)
    assert y.dtype == torch.float32
    torch.testing.assert_close(y.double(), y_ref, rtol=1e-4, atol=1e-4)
    for name, a, e in zip(x64, grads, grads_ref):
        torch.testing.assert_close(a.double(), e, rtol=1e-3, atol=1e-3, msg=f"d/d{name}")


def test_triton_refuses_cpu_tensors_without_the_interpreter_and_odd_chunks(monkeypatch):
    x = _core_inputs(1, 2, 1, 4, 1, seed=0)
    with pytest.raises(ValueError, match="power of two"):
        scan_triton.fused_s6(**x, chunk=12)
    monkeypatch.delenv("TRITON_INTERPRET")
    with pytest.raises(RuntimeError, match="CUDA tensors.*TRITON_INTERPRET=1"):
        scan_triton.fused_s6(**x)


def test_the_package_does_not_import_triton_until_the_backend_runs():
    code = (
        "import sys, torch, kitti_xmodal.model, kitti_xmodal.model.scan as S; "
        "S.selective_scan(torch.ones(1, 2, 3), torch.ones(1, 2, 3), -torch.ones(2, 1), torch.ones(1, 1, 3), torch.ones(1, 1, 3)); "
        "print('triton' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU: the compiled Triton kernel is not checked here")
def test_compiled_triton_kernel_matches_assoc_on_the_gpu(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET")
    x = {k: v.float().cuda() for k, v in _core_inputs(2, 16, 4, 300, 4, seed=5).items()}
    y = selective_scan(**x, backend="triton")
    torch.testing.assert_close(y, selective_scan(**x, backend="assoc"), rtol=1e-3, atol=1e-3)
    if not __import__("kitti_xmodal.model.scan", fromlist=["x"]).cuda_scan_available():
        torch.testing.assert_close(selective_scan(**x, backend="auto"), y)
