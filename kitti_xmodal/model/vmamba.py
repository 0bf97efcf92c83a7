"""VMamba-style pyramid: SS2D (four-way cross scan, selective scan, cross merge), VSS blocks,
a convolutional stem, strided downsampling, and a multi-scale fusion neck to per-pixel features.

Every layer works channels-first (B, C, H, W) at its boundary. With ``circular=True`` (range
images) every convolution and upsampling wraps around the width, so that the pyramid commutes
with a roll of the columns by a multiple of the strides up to the SSM scans (docs/paper-notes.md §10).
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .scan import selective_scan


class WrapConv2d(nn.Conv2d):
    """Conv2d with odd kernels, 'same' zero padding along the height, and zero or circular padding along the width."""

    def __init__(self, cin, cout, kernel, stride=1, groups=1, circular=False, bias=True):
        kh, kw = (kernel, kernel) if isinstance(kernel, int) else kernel
        assert kh % 2 and kw % 2, "odd kernels only"
        super().__init__(cin, cout, (kh, kw), stride, padding=0, groups=groups, bias=bias)
        self.circular = circular

    def forward(self, x):
        ph, pw = self.kernel_size[0] // 2, self.kernel_size[1] // 2
        x = F.pad(x, (pw, pw, 0, 0), mode="circular" if self.circular and pw else "constant")
        return super().forward(F.pad(x, (0, 0, ph, ph)))


def strided_conv(cin, cout, stride, circular):
    """A conv with stride (sh, sw) whose kernel 2s-1 overlaps neighbours evenly (3 where s = 1).

    Output column i sees input columns s·i-(s-1) … s·i+(s-1): a roll by a multiple of s rolls the output.
    """
    kernel = tuple(2 * s - 1 if s > 1 else 3 for s in stride)
    return WrapConv2d(cin, cout, kernel, stride, circular=circular)


class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over channels of a (B, C, H, W) map."""

    def forward(self, x):
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def interpolate_bilinear(x, size, circular):
    """Bilinear resize of (B, C, h, w) to size; circular along the width by integer factors.

    A padded coarse column on each side lets the wrapped neighbour, not the edge, be interpolated.
    """
    if not circular:
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    fw = size[1] // x.shape[-1]
    assert fw * x.shape[-1] == size[1], "circular upsampling needs an integer width factor"
    x = F.pad(x, (1, 1, 0, 0), mode="circular")
    x = F.interpolate(x, size=(size[0], x.shape[-1] * fw), mode="bilinear", align_corners=False)
    return x[..., fw:-fw]


@functools.lru_cache(maxsize=32)
def _resize_matrices(h, w, size, circular, dtype, device):
    """(h, H) and (w, W) matrices of `interpolate_bilinear` along each axis, which it applies separably."""
    with torch.no_grad():
        rows = interpolate_bilinear(torch.eye(h, dtype=dtype, device=device).view(1, h, h, 1), (size[0], 1), False)[
            0, :, :, 0
        ]
        cols = interpolate_bilinear(torch.eye(w, dtype=dtype, device=device).view(1, w, 1, w), (1, size[1]), circular)[
            0, :, 0, :
        ]
    return rows, cols


def upsample(x, size, circular):
    """`interpolate_bilinear` as two matrix products, rows^T · x · cols.

    Same values (the interpolation is separable), but its backward is two more matrix products,
    where F.interpolate's backward scatters: 2.3x faster forward and backward on CPU for the
    full-resolution feature maps, one of the largest costs of a `tiny` training step.
    """
    rows, cols = _resize_matrices(x.shape[-2], x.shape[-1], tuple(size), bool(circular), x.dtype, x.device)
    return torch.matmul(rows.T, torch.matmul(x, cols))


@functools.lru_cache(maxsize=32)
def _resize_taps(h, w, size, circular, dtype, device):
    """`_resize_matrices` as (index, weight) pairs: each output row and column mixes at most two inputs.

    Returns, per axis, (index (n_out, 2) int64, weight (n_out, 2)); a second tap of weight 0 where
    an output copies one input (edges, equal sizes).
    """
    taps = []
    for m in _resize_matrices(h, w, size, circular, dtype, device):
        assert int((m != 0).sum(0).max()) <= 2, "bilinear resizing mixes at most two inputs per output"
        weight, index = m.T.topk(2, dim=1)
        taps.append((index, weight))
    return tuple(taps)


def upsample_at(x, size, circular, rows, cols):
    """`upsample(x, size, circular)[b, :, rows[b, i], cols[b, i]]` without computing the whole map.

    x: (B, C, h, w); rows, cols: (B, n) int64 pixel indices at `size`. Returns (B, n, C): the same
    two-tap weights per axis as `upsample` (its matrices, so its edge and wrap-around convention),
    applied to the 2x2 inputs each pixel mixes.
    """
    b, c, h, w = x.shape
    (ri, rw), (ci, cw) = _resize_taps(h, w, tuple(size), bool(circular), x.dtype, x.device)
    index = (ri[rows][..., :, None] * w + ci[cols][..., None, :]).flatten(2)  # (B, n, 4)
    weight = (rw[rows][..., :, None] * cw[cols][..., None, :]).flatten(2)
    taps = x.flatten(2).transpose(1, 2)[torch.arange(b, device=x.device)[:, None], index.flatten(1)]  # (B, 4n, C)
    return (taps.view(b, -1, 4, c) * weight[..., None]).sum(2)


def cross_scan(x: torch.Tensor) -> torch.Tensor:
    """(B, d, H, W) -> (B, 4, d, H·W): row-major, column-major, and both reversed."""
    xs = torch.stack([x.flatten(2), x.transpose(2, 3).flatten(2)], 1)
    return torch.cat([xs, xs.flip(-1)], 1)


def cross_merge(ys: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(B, 4, d, H·W) -> (B, d, H, W): undo each scan order and sum the four paths."""
    ys = ys[:, :2] + ys[:, 2:].flip(-1)
    b, _, d, _ = ys.shape
    col = ys[:, 1].reshape(b, d, w, h).transpose(2, 3).reshape(b, d, h * w)
    return (ys[:, 0] + col).reshape(b, d, h, w)


class SS2D(nn.Module):
    """2-D selective scan: in-projection, depthwise conv, 4 directional S6 scans, merge, out-projection."""

    K = 4  # scan directions

    def __init__(self, dim, d_state=1, ssm_ratio=1.0, circular=False, backend="auto"):
        super().__init__()
        d, n, r = int(dim * ssm_ratio), d_state, math.ceil(dim / 16)
        self.d_state, self.dt_rank, self.backend = n, r, backend
        self.in_proj = nn.Linear(dim, d)
        self.conv = WrapConv2d(d, d, 3, groups=d, circular=circular)
        # Per-direction projections of each token to (Δ, B, C), as in VMamba.
        self.x_proj = nn.Parameter(torch.empty(self.K, r + 2 * n, d).uniform_(-(d**-0.5), d**-0.5))
        self.dt_proj = nn.Parameter(torch.empty(self.K, d, r).uniform_(-(r**-0.5), r**-0.5))
        # Mamba's initialisation: step sizes log-uniform in [1e-3, 0.1] after the softplus.
        dt = torch.exp(torch.rand(self.K, d) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3)).clamp(min=1e-4)
        self.dt_bias = nn.Parameter(dt + torch.log(-torch.expm1(-dt)))
        self.A_log = nn.Parameter(torch.log(torch.arange(1, n + 1, dtype=torch.float32)).repeat(self.K * d, 1))
        self.D = nn.Parameter(torch.ones(self.K * d))
        self.out_norm = nn.LayerNorm(d)
        self.out_proj = nn.Linear(d, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, C, H, W) -> (B, C, H, W)."""
        b, _, h, w = x.shape
        x = self.in_proj(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        x = F.silu(self.conv(x))
        xs = cross_scan(x)  # (B, 4, d, L)
        dt, B, C = torch.einsum("bkdl,kcd->bkcl", xs, self.x_proj).split([self.dt_rank, self.d_state, self.d_state], 2)
        dt = torch.einsum("bkrl,kdr->bkdl", dt, self.dt_proj)
        y = selective_scan(
            xs.flatten(1, 2),
            dt.flatten(1, 2),
            -torch.exp(self.A_log),
            B.contiguous(),
            C.contiguous(),
            self.D,
            delta_bias=self.dt_bias.flatten(),
            delta_softplus=True,
            backend=self.backend,
        )
        y = cross_merge(y.view(b, self.K, -1, h * w), h, w)
        return self.out_proj(self.out_norm(y.permute(0, 2, 3, 1))).permute(0, 3, 1, 2)


class Mlp(nn.Sequential):
    """Pointwise MLP on (B, C, H, W), as Linear layers on channels-last (PyTorch's CPU 1x1 conv takes a slow path)."""

    def __init__(self, dim, ratio):
        super().__init__(nn.Linear(dim, int(dim * ratio)), nn.GELU(), nn.Linear(int(dim * ratio), dim))

    def forward(self, x):
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class VSSBlock(nn.Module):
    """Pre-norm residual SS2D followed by a pre-norm residual MLP (VMamba v2 block)."""

    def __init__(self, dim, circular=False, d_state=1, ssm_ratio=1.0, mlp_ratio=4.0, backend="auto"):
        super().__init__()
        self.norm1, self.norm2 = LayerNorm2d(dim), LayerNorm2d(dim)
        self.ssm = SS2D(dim, d_state, ssm_ratio, circular, backend)
        self.mlp = Mlp(dim, mlp_ratio)

    def forward(self, x):
        x = x + self.ssm(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class Pyramid(nn.Module):
    """Stem, len(dims) stages of blocks with strided downsampling between them, and a fusion neck.

    ``block(dim)`` makes one block (VSSBlock or a conv block); everything else is shared, so the
    VMamba and CNN backbones of Table VI differ only in their blocks.
    """

    def __init__(self, cin, dims, depths, strides, block, d_fuse, d_out, circular):
        super().__init__()
        self.circular = circular
        (sh, sw), d0 = strides[0], dims[0]
        first = (2 if sh % 2 == 0 else 1, 2 if sw % 2 == 0 else 1)  # stem in two convs: 2, then the rest
        self.stem = nn.Sequential(
            strided_conv(cin, d0 // 2, first, circular),
            LayerNorm2d(d0 // 2),
            nn.GELU(),
            strided_conv(d0 // 2, d0, (sh // first[0], sw // first[1]), circular),
            LayerNorm2d(d0),
        )
        self.downs = nn.ModuleList(
            nn.Sequential(strided_conv(dims[i - 1], dims[i], strides[i], circular), LayerNorm2d(dims[i]))
            for i in range(1, len(dims))
        )
        self.stages = nn.ModuleList(nn.Sequential(*(block(dim) for _ in range(n))) for dim, n in zip(dims, depths))
        self.lateral = nn.ModuleList(nn.Sequential(LayerNorm2d(dim), nn.Conv2d(dim, d_fuse, 1)) for dim in dims)
        self.fuse = nn.Sequential(
            nn.Conv2d(d_fuse * len(dims), 2 * d_fuse, 1), nn.GELU(), nn.Conv2d(2 * d_fuse, d_out, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, cin, H, W) -> (B, d_out, H, W) per-pixel features (not normalised)."""
        return upsample(self.fused(x), x.shape[-2:], self.circular)

    def fused(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, cin, H, W) -> (B, d_out, h, w) fused features at the stem grid (stage 0's resolution).

        `forward` is these, upsampled to pixels; `upsample_at` gives that upsampled map at chosen pixels.
        """
        x = self.stem(x)
        feats = []
        for i, stage in enumerate(self.stages):
            if i:
                x = self.downs[i - 1](x)
            x = stage(x)
            feats.append(x)
        base = feats[0].shape[-2:]
        # Fuse at the first stage's resolution, upsample once to pixels: the concatenation at
        # full resolution would cost len(dims)·d_fuse channels per input pixel.
        lat = [upsample(l(f), base, self.circular) if j else l(f) for j, (l, f) in enumerate(zip(self.lateral, feats))]
        return self.fuse(torch.cat(lat, 1))
