"""The Triton kernels of `scan_triton` (see there); loaded by `scan_triton._build`, never imported directly."""

import triton
import triton.language as tl


@triton.jit
def combine(a1, x1, a2, x2):
    # (a1, x1) then (a2, x2): h -> a2 (a1 h + x1) + x2
    return a1 * a2, a2 * x1 + x2


@triton.jit
def forward(u, delta, A, Bm, Cm, y, h_in, D, G, N, L, n_chunks, group, BLOCK_N: tl.constexpr, CHUNK: tl.constexpr):
    bi = tl.program_id(0)
    c = tl.program_id(1)
    gi = c // group
    ns = tl.arange(0, BLOCK_N)
    ts = tl.arange(0, CHUNK)
    nmask = ns < N
    a = tl.load(A + c * N + ns, mask=nmask, other=0.0)
    row = (bi * D + c) * L
    bc_row = ((bi * G + gi) * N + ns[:, None]) * L
    h_row = ((bi * D + c) * N + ns) * n_chunks
    state = tl.zeros([BLOCK_N], dtype=a.dtype)
    for k in range(n_chunks):
        t = k * CHUNK + ts
        tmask = t < L
        m2 = nmask[:, None] & tmask[None, :]
        tl.store(h_in + h_row + k, state, mask=nmask)
        # Past the end Δ = 0: decay 1 and input 0 leave the state unchanged.
        dt = tl.load(delta + row + t, mask=tmask, other=0.0)
        ut = tl.load(u + row + t, mask=tmask, other=0.0)
        bt = tl.load(Bm + bc_row + t[None, :], mask=m2, other=0.0)
        ct = tl.load(Cm + bc_row + t[None, :], mask=m2, other=0.0)
        decay = tl.exp(dt[None, :] * a[:, None])
        prod, h = tl.associative_scan((decay, (dt * ut)[None, :] * bt), 1, combine)
        h = h + prod * state[:, None]
        tl.store(y + row + t, tl.sum(ct * h, 0), mask=tmask)
        state = tl.sum(tl.where(ts[None, :] == CHUNK - 1, h, 0.0), 1)


@triton.jit
def backward(
    u,
    delta,
    A,
    Bm,
    Cm,
    h_in,
    gy,
    gu,
    gdelta,
    gA,
    gB,
    gC,
    D,
    G,
    N,
    L,
    n_chunks,
    group,
    BLOCK_N: tl.constexpr,
    CHUNK: tl.constexpr,
):
    bi = tl.program_id(0)
    c = tl.program_id(1)
    gi = c // group
    ns = tl.arange(0, BLOCK_N)
    ts = tl.arange(0, CHUNK)
    nmask = ns < N
    a = tl.load(A + c * N + ns, mask=nmask, other=0.0)
    row = (bi * D + c) * L
    bc_row = ((bi * G + gi) * N + ns[:, None]) * L
    full_row = ((bi * D + c) * N + ns[:, None]) * L  # per-channel gB, gC: (b, d, n, l)
    h_row = ((bi * D + c) * N + ns) * n_chunks
    carry = tl.zeros([BLOCK_N], dtype=a.dtype)  # dL/dh at the first token of the chunk after
    acc_a = tl.zeros([BLOCK_N], dtype=a.dtype)
    for i in range(n_chunks):
        k = n_chunks - 1 - i
        t = k * CHUNK + ts
        tmask = t < L
        nxt = (t + 1) < L
        m2 = nmask[:, None] & tmask[None, :]
        state = tl.load(h_in + h_row + k, mask=nmask, other=0.0)
        dt = tl.load(delta + row + t, mask=tmask, other=0.0)
        ut = tl.load(u + row + t, mask=tmask, other=0.0)
        g = tl.load(gy + row + t, mask=tmask, other=0.0)
        bt = tl.load(Bm + bc_row + t[None, :], mask=m2, other=0.0)
        ct = tl.load(Cm + bc_row + t[None, :], mask=m2, other=0.0)
        x = (dt * ut)[None, :] * bt
        prod, h = tl.associative_scan((tl.exp(dt[None, :] * a[:, None]), x), 1, combine)
        h = h + prod * state[:, None]
        # The adjoint's coefficient at t is the decay of token t+1 (0 after the last token).
        dt_next = tl.load(delta + row + t + 1, mask=nxt, other=0.0)
        a_next = tl.where(nxt[None, :], tl.exp(dt_next[None, :] * a[:, None]), 0.0)
        prod_r, dh = tl.associative_scan((a_next, g[None, :] * ct), 1, combine, reverse=True)
        dh = dh + prod_r * carry[:, None]
        carry = tl.sum(tl.where(ts[None, :] == 0, dh, 0.0), 1)
        # h_t - Δ_t B_t u_t = exp(Δ_t a) h_{t-1}: the decay's gradient without h_{t-1} or a division.
        g_decay = dh * (h - x)
        tl.store(gdelta + row + t, tl.sum(g_decay * a[:, None] + dh * bt * ut[None, :], 0), mask=tmask)
        tl.store(gu + row + t, tl.sum(dh * bt, 0) * dt, mask=tmask)
        acc_a += tl.sum(g_decay * dt[None, :], 1)
        tl.store(gB + full_row + t[None, :], dh * (dt * ut)[None, :], mask=m2)
        tl.store(gC + full_row + t[None, :], g[None, :] * h, mask=m2)
    tl.store(gA + (bi * D + c) * N + ns, acc_a, mask=nmask)
