"""A LIP-Loc-style single-view baseline: one descriptor per image, one per cloud, contrastive training.

    image (B, 3, h, w)          -> image encoder -> global (B, d_g), unit length
    range (B, 1, H, W), 360°    -> the camera's columns -> range encoder -> global (B, d_g), unit

Both encoders are small residual CNNs (``cfg.dims`` / ``cfg.depths`` wide and deep, stride 2
per stage, average pooling, a linear projection). The cloud is cropped to the range columns
that camera 2's horizontal field of view covers (``cfg.camera_columns``, store columns,
recorded from the store's K_net and T_L_C2 when training starts:
`kitti_xmodal.data.camera_columns`), always at the same, forward-looking columns: a cloud
rotated by a yaw shows the encoder another part of the scene, which is what the paper's Table II
tests. Training: symmetric InfoNCE over the batch (`info_nce`), an image and a cloud being
positives when their frames lie within τd+ (`TrainConfig.positive_distance`, 3 m) in the same
sequence (`positive_matrix`).

For evaluation the model answers like `XModalNet` with a single view: ``encode_range`` returns
``views`` of shape (B, 1, d_g).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from .cnn import ConvBlock
from .config import ModelConfig
from .vmamba import LayerNorm2d, strided_conv

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class _Encoder(nn.Module):
    """(B, cin, H, W) -> (B, d_out) unit vectors: strided stages of residual conv blocks, mean pool, projection."""

    def __init__(self, cin: int, dims: Sequence[int], depths: Sequence[int], d_out: int):
        super().__init__()
        layers: list[nn.Module] = [strided_conv(cin, dims[0], (2, 2), False), LayerNorm2d(dims[0]), nn.GELU()]
        for i, (dim, depth) in enumerate(zip(dims, depths)):
            if i:
                layers += [strided_conv(dims[i - 1], dim, (2, 2), False), LayerNorm2d(dim)]
            layers += [ConvBlock(dim) for _ in range(depth)]
        self.body = nn.Sequential(*layers)
        self.proj = nn.Linear(dims[-1], d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.proj(self.body(x).mean((2, 3))), dim=1)


def model_columns(cfg: ModelConfig) -> torch.Tensor:
    """(n,) the model's range columns of the camera crop: ``cfg.camera_columns`` scaled from the
    store's width to the model's (outward: the scaled span covers the stored one), modulo W."""
    if len(cfg.camera_columns) != 2:
        raise ValueError("model.method=liploc needs camera_columns (c0, c1), which training records from the store")
    w, ws = cfg.range_size[1], cfg.store_range_size[1]
    c0, c1 = math.floor(cfg.camera_columns[0] * w / ws), math.ceil(cfg.camera_columns[1] * w / ws)
    return torch.arange(c0, c1) % w


class LipLocNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.image_encoder = _Encoder(3, cfg.dims, cfg.depths, cfg.d_g)
        # Range input as for XModalNet: scaled range and a return mask ("no return" is not "0 m").
        self.range_encoder = _Encoder(2, cfg.dims, cfg.depths, cfg.d_g)
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.register_buffer(
            "columns", model_columns(cfg) if cfg.camera_columns else torch.zeros(0, dtype=torch.long), persistent=False
        )

    def encode_image(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """image: (B, 3, h, w) RGB in [0, 1] -> global (B, d_g)."""
        return {"global": self.image_encoder((image - self.mean) / self.std)}

    def encode_range(
        self, range_image: torch.Tensor, view_width: int | None = None, view_stride: int | None = None
    ) -> dict[str, torch.Tensor]:
        """range_image: (B, 1, H, W) metres, the whole 360° -> global (B, d_g), views (B, 1, d_g).

        The view arguments are accepted for the evaluation interface and ignored: the one view
        is the camera crop.
        """
        if range_image.shape[-1] != self.cfg.range_size[1]:
            raise ValueError(
                f"range images must be {self.cfg.range_size[1]} columns wide for this model, got {range_image.shape[-1]}"
            )
        if not len(self.columns):
            model_columns(self.cfg)  # raises: no span recorded
        crop = range_image.index_select(-1, self.columns)
        g = self.range_encoder(torch.cat([crop / self.cfg.range_scale, (crop > 0).to(crop.dtype)], 1))
        return {"global": g, "views": g[:, None]}


def positive_matrix(xyz0: torch.Tensor, xyz1: torch.Tensor, seqs: Sequence[str], distance: float) -> torch.Tensor:
    """(B, B) bool: image i and cloud j are positives (same sequence, camera centres within ``distance`` m).

    xyz0, xyz1: (B, 3) camera centres of the images' and the clouds' frames (world frame of
    their sequence; two sequences' poses are not comparable, so they are never positives).
    """
    near = torch.cdist(xyz0.double(), xyz1.double()) <= distance
    idx = {s: k for k, s in enumerate(dict.fromkeys(seqs))}
    code = torch.tensor([idx[s] for s in seqs], device=xyz0.device)
    return near & (code[:, None] == code[None, :])


def info_nce(
    desc0: torch.Tensor, desc1: torch.Tensor, positive: torch.Tensor, temperature: float
) -> dict[str, torch.Tensor]:
    """Symmetric InfoNCE with several positives per row (CLIP's loss, LIP-Loc's training objective).

    With s_ij = desc0_i · desc1_j / T: image i's term is −log(Σ_{j pos} e^{s_ij} / Σ_j e^{s_ij}),
    cloud j's the same over the column; ``total`` is the mean of both directions' means.
    desc0 (B, d) images, desc1 (B, d) clouds, positive (B, B) bool with a true diagonal.
    """
    logits = desc0 @ desc1.T / temperature
    neg_inf = torch.finfo(logits.dtype).min

    def one_way(lg, pos):
        return (torch.logsumexp(lg, 1) - torch.logsumexp(lg.masked_fill(~pos, neg_inf), 1)).mean()

    i2c, c2i = one_way(logits, positive), one_way(logits.T, positive.T)
    return {"image_to_cloud": i2c, "cloud_to_image": c2i, "total": 0.5 * (i2c + c2i)}


class LipLocStep(nn.Module):
    """Both encoders in one `forward` (DDP synchronises every parameter): (image, 360° cloud) -> descriptors."""

    def __init__(self, model: LipLocNet):
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor, range_image: torch.Tensor):
        return self.model.encode_image(image)["global"], self.model.encode_range(range_image)["global"]


def liploc_loss(out, batch: dict, cfg: ModelConfig, positive_distance: float) -> dict[str, torch.Tensor]:
    """`info_nce` of a training batch (XModalDataset's: image t1, positive cloud t2, camera centres)."""
    d0, d1 = (o.float() for o in out)
    pos = positive_matrix(batch["xyz_t1"], batch["xyz_t2"], batch["seq"], positive_distance)
    pos |= torch.eye(len(d0), dtype=torch.bool, device=pos.device)  # an item's own pair is its positive
    return info_nce(d0, d1, pos, cfg.infonce_temperature)
