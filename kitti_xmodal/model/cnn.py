"""The CNN backbone of the paper's Table VI: the same pyramid (stem, strides, fusion neck) with
residual 3x3 conv blocks in place of the VSS blocks, so that only the token mixer differs."""

from __future__ import annotations

import torch.nn as nn

from .vmamba import LayerNorm2d, WrapConv2d


class ConvBlock(nn.Module):
    """x + LN(conv3x3(GELU(LN(conv3x3(x))))): a ResNet basic block with LayerNorm, batch-size independent."""

    def __init__(self, dim, circular=False):
        super().__init__()
        self.body = nn.Sequential(
            WrapConv2d(dim, dim, 3, circular=circular, bias=False),
            LayerNorm2d(dim),
            nn.GELU(),
            WrapConv2d(dim, dim, 3, circular=circular, bias=False),
            LayerNorm2d(dim),
        )
        self.act = nn.GELU()

    def forward(self, x):
        return self.act(x + self.body(x))
