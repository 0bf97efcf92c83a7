"""xNetVLAD (paper Eq. 3-6): NetVLAD residuals plus a geometric-compensation conv branch, fused by an MLP.

One module serves a whole map (the image) and the n_v circular views of a 360° map (the range
image). For views there are two paths that give the same descriptors:

- naive (`views_naive`): crop each view's L columns and run `forward` on every crop;
- efficient (`views`, Eq. 6): residual sums pre-aggregated once per column (per block of
  gcd(Δ, L, W) columns), each view a windowed difference of their wrapped prefix sums.

Exact equality decides the shape of the conv branch. It mean-pools each column over the height
first, then runs 1-D convolutions along the width *without padding*: on a crop of L columns they
give L - R + 1 outputs (R the receptive field), each from columns inside the crop. On the full
360° map the same convs run once with R - 1 wrapped columns appended, so output p comes from
columns p … p+R-1 (mod W), and view j's crop outputs are exactly positions jΔ … jΔ+L-R. Zero
padding would instead make each crop's border outputs depend on where the crop ends, which a
single pass cannot reproduce. The L - R + 1 outputs are averaged in `geo_bins` horizontal bins
(PyTorch's adaptive pooling bins), so the branch keeps the left-to-right layout of objects that
the residual sums lose (paper Fig. 3); in the efficient path each bin is a windowed sum too.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def _bins(n: int, bins: int) -> list[tuple[int, int]]:
    """adaptive_avg_pool1d's bins over n positions: [floor(b·n/P), ceil((b+1)·n/P))."""
    return [((b * n) // bins, -((-(b + 1) * n) // bins)) for b in range(bins)]


def _wrapped_prefix(x: torch.Tensor, extra: int) -> torch.Tensor:
    """Prefix sums along the last dim of x with its first `extra` entries appended (wrap-around).

    x: (..., W) -> (..., W + extra + 1) float64, so that a window sum over [s, e) is P[e] - P[s]
    without the cancellation error of float32 prefix sums over 900+ columns. Columns last: a
    cumsum along a strided dim is several times slower on CPU.
    """
    x = torch.cat([x, x[..., :extra]], -1).double()
    return F.pad(x.cumsum(-1), (1, 0))


class XNetVLAD(nn.Module):
    def __init__(self, d_f, clusters, d_g, hidden, geo=True, geo_channels=64, geo_kernel=5, geo_layers=2, geo_bins=8):
        super().__init__()
        self.assign = nn.Linear(d_f, clusters)  # γ_k: a linear layer and softmax over k, as in NetVLAD
        self.centroids = nn.Parameter(torch.randn(clusters, d_f) / d_f**0.5)
        self.geo_bins, self.field = geo_bins, 1 + geo_layers * (geo_kernel - 1)
        self.geo = None
        if geo:
            layers = []
            for i in range(geo_layers):
                layers += [nn.Conv1d(d_f if i == 0 else geo_channels, geo_channels, geo_kernel), nn.GELU()]
            self.geo = nn.Sequential(*layers)
        d_in = clusters * d_f + (geo_bins * geo_channels if geo else 0)
        self.mlp = nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, d_g))
        self._init_descriptor()

    @torch.no_grad()
    def _init_descriptor(self, alpha: float = 20.0) -> None:
        """Initialise so that the descriptor depends on its input from the first step.

        With PyTorch's default init the untrained descriptor is almost a constant (mean pairwise
        distance about 0.014 between images of different places, tiny preset), for two reasons:
        - a 1/sqrt(d_f)-scaled assignment layer on unit features gives logits of about ±0.3, so the
          soft-assignment is uniform (max probability 0.077 with K = 16) and every cluster's residual
          is the map's mean feature minus its centroid;
        - the MLP's input is a unit vector spread over K·d_f + P·c dims (components ~0.04), so the
          default biases (±1/sqrt(fan_in)) outweigh the input-dependent part about five-fold.
        A near-constant descriptor lets the loss reduce all cross-modal distances at once by moving
        the constant (feature collapse), and the discriminative part has to grow from nothing.
        Remedies, both standard: NetVLAD's own initialisation (Arandjelović et al., Sec. 3.1:
        w_k = 2α c_k, b_k = -α |c_k|², a softmax over -α |x - c_k|²) with unit centroids, as the
        features are unit vectors (no k-means data here: random ones); and zero MLP biases (with
        the input scaling in `_head`). The untrained descriptors then spread about 13x more (0.18
        mean distance, same test). This removes the collapse at initialisation only; whether
        training collapses later depends on the loss settings (see train/losses.py).
        """
        c = F.normalize(torch.randn_like(self.centroids), dim=-1)
        self.centroids.copy_(c)
        self.assign.weight.copy_(2 * alpha * c)
        self.assign.bias.fill_(-alpha)  # -α|c_k|² with |c_k| = 1
        for layer in self.mlp:
            if isinstance(layer, nn.Linear):
                nn.init.zeros_(layer.bias)

    def _head(self, vlad: torch.Tensor, geo: torch.Tensor | None) -> torch.Tensor:
        """vlad (..., K, d_f) residual sums, geo (..., P·c) bin means -> (..., d_g) L2-normalised."""
        vlad = F.normalize(F.normalize(vlad, dim=-1).flatten(-2), dim=-1)  # intra- then global normalisation
        x = vlad if geo is None else torch.cat([vlad, F.normalize(geo, dim=-1)], -1)
        # Unit-norm parts spread over ~600 dims have components of ~0.04, far below the unit scale
        # that the MLP's initialisation (and AdamW's ~lr-sized steps on its biases) assume: its
        # output was then driven by the biases, i.e. the same for every input (descriptor
        # collapse). Scaling to unit mean-square components (x·sqrt(dim/parts)) keeps the
        # descriptor's dependence on the input; the final L2 normalisation removes the scale again.
        x = x * (x.shape[-1] / (1 if geo is None else 2)) ** 0.5
        return F.normalize(self.mlp(x), dim=-1)

    def _soft_assign(self, f):
        """(B, d_f, H, W) -> (B, K, H, W); an einsum, several times faster than a 1x1 conv on CPU."""
        logits = torch.einsum("kd,bdhw->bkhw", self.assign.weight, f) + self.assign.bias[:, None, None]
        return logits.softmax(1)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        """f: (B, d_f, H, W) per-pixel features -> (B, d_g) one descriptor for the whole map (Eq. 3-4)."""
        g = self._soft_assign(f)
        vlad = torch.einsum("bkhw,bdhw->bkd", g, f) - g.sum((2, 3))[..., None] * self.centroids
        geo = None
        if self.geo is not None:
            if f.shape[-1] - self.field + 1 < self.geo_bins:
                raise ValueError(f"maps need at least {self.field + self.geo_bins - 1} columns for the conv branch")
            geo = F.adaptive_avg_pool1d(self.geo(f.mean(2)), self.geo_bins).flatten(1)
        return self._head(vlad, geo)

    def views_naive(self, f: torch.Tensor, width: int, stride: int) -> torch.Tensor:
        """Crop-per-view reference (Eq. 5). f: (B, d_f, H, W) 360° map -> (B, n_v, d_g), n_v = W // stride."""
        b, _, _, w = f.shape
        cols = (torch.arange(w // stride, device=f.device)[:, None] * stride + torch.arange(width, device=f.device)) % w
        crops = f[..., cols].permute(0, 3, 1, 2, 4).flatten(0, 1)  # (B·n_v, d_f, H, L)
        return self(crops).view(b, -1, self.mlp[-1].out_features)

    def views(self, f: torch.Tensor, width: int, stride: int) -> torch.Tensor:
        """Efficient multi-view descriptors (Eq. 6), equal to `views_naive`. f: (B, d_f, H, W) -> (B, n_v, d_g)."""
        b, _, _, w = f.shape
        if width > w:
            raise ValueError(f"view width {width} exceeds the map width {w}")
        starts = torch.arange(w // stride, device=f.device) * stride  # (n_v,)
        # Eq. 6, pre-aggregated per block of `blk` columns rather than per column: every view
        # starts and ends on a block edge, and per-block sums are larger matrix products than
        # per-column ones (about 2-3x faster on CPU), with the same result.
        blk = math.gcd(math.gcd(stride, width), w)
        n_blk, k, h = w // blk, self.centroids.shape[0], f.shape[2]
        # One copy into (block, pixel, channel) order serves the assignment and the sums.
        f_blk = f.view(b, -1, h, n_blk, blk).permute(0, 3, 2, 4, 1).reshape(b * n_blk, h * blk, -1)
        g_blk = self.assign(f_blk).softmax(-1)  # (B·W/blk, H·blk, K)
        mass = g_blk.sum(1).view(b, n_blk, k, 1)
        col = (
            torch.bmm(g_blk.transpose(1, 2), f_blk).view(b, n_blk, k, -1) - mass * self.centroids
        )  # (B, W/blk, K, d_f)
        prefix = _wrapped_prefix(col.permute(0, 2, 3, 1), width // blk)  # (B, K, d_f, W/blk + L/blk + 1)
        first = starts // blk
        vlad = (
            (prefix[..., first + width // blk] - prefix[..., first]).to(f.dtype).permute(0, 3, 1, 2)
        )  # (B, n_v, K, d_f)
        geo = None
        if self.geo is not None:
            n = width - self.field + 1
            if n < self.geo_bins:
                raise ValueError(f"views need at least {self.field + self.geo_bins - 1} columns for the conv branch")
            pooled = f.mean(2)  # (B, d_f, W)
            # Output p of the valid convs over wrapped columns covers columns p … p+R-1 (mod W).
            out = self.geo(torch.cat([pooled, pooled[..., : self.field - 1]], -1))  # (B, c, W)
            prefix = _wrapped_prefix(out, width)  # (B, c, W + L + 1)
            lo, hi = (torch.tensor(e, device=f.device) for e in zip(*_bins(n, self.geo_bins)))  # (P,)
            bins = (prefix[..., starts[:, None] + hi] - prefix[..., starts[:, None] + lo]) / (hi - lo)  # (B, c, n_v, P)
            geo = bins.to(f.dtype).transpose(1, 2).flatten(2)  # (B, n_v, c·P), adaptive pooling's order
        return self._head(vlad, geo)
