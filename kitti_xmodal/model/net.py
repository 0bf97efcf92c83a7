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
from .vmamba import Pyramid, VSSBlock, upsample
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

    # The steps of the two encoders, public so that a profile can time each one
    # (benchmarks/bench_train_step.py): input -> pyramid (`Pyramid.fused`) -> `head_input` -> head.
    def image_input(self, image: torch.Tensor) -> torch.Tensor:
        return (image - self.mean) / self.std

    def range_input(self, range_image: torch.Tensor) -> torch.Tensor:
        """Scaled range and a return mask, so that "no return" is not "0 m away"."""
        if range_image.shape[-1] != self.cfg.range_size[1]:
            # The view scaling assumes the preset's width; another width would silently shift every view.
            raise ValueError(
                f"range images must be {self.cfg.range_size[1]} columns wide for this model, got {range_image.shape[-1]}"
            )
        return torch.cat([range_image / self.cfg.range_scale, (range_image > 0).to(range_image.dtype)], 1)

    def head_input(self, fused: torch.Tensor, size, circular: bool) -> dict[str, torch.Tensor]:
        """The head's input ``grid`` (B, d_f, h, w) unit vectors, and what the pixel term samples.

        fused: a pyramid's `Pyramid.fused` features; size: the input's (H, W). head_grid "pixel":
        the fused features upsampled to the input's pixels, ``feat`` (B, d_f, H, W) unit vectors,
        which are also the head's input. "stem": ``stem_feat``, the fused features themselves (not
        normalised), and their unit vectors for the head; the pixel term samples ``stem_feat`` as
        if upsampled (`kitti_xmodal.train.losses.pixel_features`).
        """
        if self.cfg.head_grid == "stem":
            return {"stem_feat": fused, "grid": unit_channels(fused)}
        feat = unit_channels(upsample(fused, size, circular))
        return {"feat": feat, "grid": feat}

    def range_views(self, grid: torch.Tensor, width: int, stride: int) -> torch.Tensor:
        """View descriptors (B, n_v, d_g) of the head's input; width, stride in its columns."""
        head = self.range_vlad.views if self.cfg.efficient_views else self.range_vlad.views_naive
        return head(grid, width, stride)

    def encode_image(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """image: (B, 3, h, w) RGB in [0, 1] -> global (B, d_g) unit, and the pixel term's features
        (``feat`` (B, d_f, h, w) per-pixel unit vectors, or ``stem_feat``: `head_input`)."""
        out = self.head_input(self.image_backbone.fused(self.image_input(image)), image.shape[-2:], False)
        out["global"] = self.image_vlad(out.pop("grid"))
        return out

    def encode_range(
        self, range_image: torch.Tensor, view_width: int = 200, view_stride: int = 30
    ) -> dict[str, torch.Tensor]:
        """range_image: (B, 1, H, W) metres (0 = no return) -> views (B, n_v, d_g), and the pixel
        term's features (``feat`` (B, d_f, H, W), or ``stem_feat``: `head_input`).

        view_width/view_stride are in the store's columns (`cfg.store_range_size`, 900 wide) and are
        scaled to the grid the head runs on (`cfg.head_width`); view j covers the store's columns
        stride·j … stride·j+width-1 mod W, n_v = W // stride.
        """
        x = self.range_input(range_image)
        width, stride = self.cfg.view_geometry(view_width, view_stride, grid="head")
        out = self.head_input(self.range_backbone.fused(x), x.shape[-2:], self.cfg.circular_range)
        out["views"] = self.range_views(out.pop("grid"), width, stride)
        return out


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
