"""`XModalNet`: the dual pyramid (one per modality) with an xNetVLAD head each (paper Fig. 2b).

Image and range pyramids have the same widths and depths but their own weights, strides and
xNetVLAD; the two heads map into one d_g-dimensional descriptor space.
"""

from __future__ import annotations

from functools import partial

import torch
import torch.nn as nn

from .cnn import ConvBlock
from .config import ModelConfig
from .vmamba import Pyramid, VSSBlock
from .xnetvlad import XNetVLAD

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def _pyramid(cfg: ModelConfig, cin: int, strides, circular: bool) -> Pyramid:
    if cfg.backbone == "vmamba":
        block = partial(
            VSSBlock,
            circular=circular,
            d_state=cfg.d_state,
            ssm_ratio=cfg.ssm_ratio,
            mlp_ratio=cfg.mlp_ratio,
            backend=cfg.scan_backend,
        )
    else:
        block = partial(ConvBlock, circular=circular)
    return Pyramid(cin, cfg.dims, cfg.depths, strides, block, cfg.d_fuse, cfg.d_f, circular)


def _head(cfg: ModelConfig) -> XNetVLAD:
    return XNetVLAD(
        cfg.d_f,
        cfg.clusters,
        cfg.d_g,
        cfg.mlp_hidden,
        cfg.geo_compensation,
        cfg.geo_channels,
        cfg.geo_kernel,
        cfg.geo_layers,
        cfg.geo_bins,
    )


def unit_channels(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """x / max(|x|, eps) over dim 1, as F.normalize(x, dim=1).

    F.normalize's channel-dim norm takes a strided reduction on CPU; the sum of squares and one
    rsqrt is about 3x faster for forward and backward on the full-resolution feature maps,
    where it was a tenth of a training step.
    """
    return x * torch.rsqrt((x * x).sum(1, keepdim=True).clamp_min(eps * eps))


class XModalNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.image_backbone = _pyramid(cfg, 3, cfg.image_strides, circular=False)
        # Range input: scaled range and a return mask, so that "no return" is not "0 m away".
        self.range_backbone = _pyramid(cfg, 2, cfg.range_strides, circular=cfg.circular_range)
        self.image_vlad, self.range_vlad = _head(cfg), _head(cfg)
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def encode_image(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """image: (B, 3, h, w) RGB in [0, 1] -> feat (B, d_f, h, w) per-pixel unit vectors, global (B, d_g) unit."""
        feat = unit_channels(self.image_backbone((image - self.mean) / self.std))
        return {"feat": feat, "global": self.image_vlad(feat)}

    def encode_range(
        self, range_image: torch.Tensor, view_width: int = 200, view_stride: int = 30
    ) -> dict[str, torch.Tensor]:
        """range_image: (B, 1, H, W) metres (0 = no return) -> feat (B, d_f, H, W), views (B, n_v, d_g).

        view_width/view_stride are in the store's columns (`cfg.store_range_size`, 900 wide) and are
        scaled to this preset's width; view j covers columns stride·j … stride·j+width-1 mod W,
        n_v = W // stride (scaled).
        """
        if range_image.shape[-1] != self.cfg.range_size[1]:
            # The view scaling assumes the preset's width; another width would silently shift every view.
            raise ValueError(
                f"range images must be {self.cfg.range_size[1]} columns wide for this model, got {range_image.shape[-1]}"
            )
        width, stride = self.cfg.view_geometry(view_width, view_stride)
        x = torch.cat([range_image / self.cfg.range_scale, (range_image > 0).to(range_image.dtype)], 1)
        feat = unit_channels(self.range_backbone(x))
        views = (self.range_vlad.views if self.cfg.efficient_views else self.range_vlad.views_naive)(
            feat, width, stride
        )
        return {"feat": feat, "views": views}


def build_model(cfg: ModelConfig | str) -> nn.Module:
    """A model from a config or a preset name: `XModalNet`, or `LipLocNet` for ``method="liploc"``."""
    cfg = ModelConfig.preset(cfg) if isinstance(cfg, str) else cfg
    if cfg.method == "liploc":
        from .liploc import LipLocNet

        return LipLocNet(cfg)
    return XModalNet(cfg)


@torch.no_grad()
def view_roll_change(
    model: XModalNet, range_image: torch.Tensor, view_width: int = 200, view_stride: int = 30, shifts=(1, 2, 5)
) -> dict[str, float]:
    """How far the view descriptors move when the cloud is yawed by k view strides (docs/paper-notes.md §10).

    Rolling the range image by k·Δ columns should only reorder the views (paper Fig. 6): view j
    of the rolled cloud ought to equal view j-k of the original. Returns the mean and max
    Euclidean distance between such views over all k in `shifts`, and, for scale, the mean
    distance between different views of the unrolled cloud. range_image: (B, 1, H, W).
    """
    _, stride = model.cfg.view_geometry(view_width, view_stride)
    views = model.encode_range(range_image, view_width, view_stride)["views"]  # (B, n_v, d_g)
    moved = []
    for k in shifts:
        rolled = model.encode_range(torch.roll(range_image, k * stride, dims=-1), view_width, view_stride)["views"]
        moved.append((torch.roll(rolled, -k, dims=1) - views).norm(dim=-1))
    moved = torch.stack(moved)
    n_v = views.shape[1]
    between = torch.cdist(views, views)[:, ~torch.eye(n_v, dtype=torch.bool, device=views.device)]
    return {"mean": moved.mean().item(), "max": moved.max().item(), "between_views": between.mean().item()}
