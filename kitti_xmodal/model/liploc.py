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
sequence and negatives when they lie beyond τd- (`TrainConfig.far_distance`, 20 m) or, with
``loss_distinct_sequences``, in another sequence (`pair_labels`). Clouds in between show part of
the image's street and are left out of the loss, where CLIP's loss would push them away. A step
costs little (one image, one cloud crop per item), so the baseline trains at a batch several
times the main model's: its negatives are the batch's other items.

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


def pair_labels(
    xyz0: torch.Tensor,
    seqs0: Sequence[str],
    xyz1: torch.Tensor,
    seqs1: Sequence[str],
    positive_distance: float,
    far_distance: float,
    distinct_sequences: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(positive, negative), each (B, C) bool: what cloud j is to image i in the InfoNCE.

    xyz0 (B, 3), xyz1 (C, 3): camera centres of the images' and the clouds' frames, in the world
    frame of their sequence (``seqs0``, ``seqs1``). In the same sequence, a cloud within
    ``positive_distance`` (τd+) of the image is a positive, one beyond ``far_distance`` (τd-) a
    negative, and one in between neither: it shows part of the same street, so it is left out of
    the loss. Two sequences' poses live in different world frames, so their distance says
    nothing: a pair of sequences is left out too, unless ``distinct_sequences`` says every
    sequence is a different place (synthetic towns of different seeds), when it is a negative.
    """
    d = torch.cdist(xyz0.double(), xyz1.double())
    codes = {s: k for k, s in enumerate(dict.fromkeys([*seqs0, *seqs1]))}
    c0 = torch.tensor([codes[s] for s in seqs0], device=xyz0.device)
    c1 = torch.tensor([codes[s] for s in seqs1], device=xyz0.device)
    same = c0[:, None] == c1[None, :]
    positive = same & (d <= positive_distance)
    negative = (same & (d > far_distance)) | (~same if distinct_sequences else torch.zeros_like(same))
    return positive, negative


def info_nce(
    desc0: torch.Tensor,
    desc1: torch.Tensor,
    positive: torch.Tensor,
    temperature: float,
    negative: torch.Tensor | None = None,
    rows: slice | None = None,
) -> dict[str, torch.Tensor]:
    """Symmetric InfoNCE with several positives per row (CLIP's loss, LIP-Loc's training objective).

    With s_ij = desc0_i · desc1_j / T: image i's term is −log(Σ_{j pos} e^{s_ij} / Σ_{j pos or neg} e^{s_ij}),
    cloud j's the same over the column. desc0 (B, d) images, desc1 (B, d) clouds, positive (B, B)
    bool with a true diagonal; ``negative`` (B, B) bool, disjoint from ``positive``, or None for
    "every other entry". Entries neither positive nor negative are left out of the denominator.
    Each direction averages over the rows that have a negative (a row without one says nothing:
    its term is 0); ``total`` is the mean of both directions, 0 when no row has a negative.
    ``rows``: only these images' and these clouds' terms (one process's share of a batch gathered
    from several; the others' terms are theirs), each still over every column.
    """
    logits = desc0 @ desc1.T / temperature
    neg_inf = torch.finfo(logits.dtype).min
    if negative is None:
        negative = ~positive
    elif bool((negative & positive).any()):
        raise ValueError("info_nce: an entry is both a positive and a negative")

    def one_way(lg, pos, neg):
        rows = neg.any(1) & pos.any(1)
        term = torch.logsumexp(lg.masked_fill(~(pos | neg), neg_inf), 1) - torch.logsumexp(
            lg.masked_fill(~pos, neg_inf), 1
        )
        return (term * rows).sum() / rows.sum().clamp(min=1)

    rows = slice(None) if rows is None else rows
    i2c = one_way(logits[rows], positive[rows], negative[rows])
    c2i = one_way(logits.T[rows], positive.T[rows], negative.T[rows])
    return {"image_to_cloud": i2c, "cloud_to_image": c2i, "total": 0.5 * (i2c + c2i)}


class LipLocStep(nn.Module):
    """Both encoders in one `forward` (DDP synchronises every parameter): (image, 360° cloud) -> descriptors."""

    def __init__(self, model: LipLocNet):
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor, range_image: torch.Tensor):
        return self.model.encode_image(image)["global"], self.model.encode_range(range_image)["global"]


def liploc_loss(
    out,
    batch: dict,
    cfg: ModelConfig,
    positive_distance: float,
    far_distance: float,
    everyone: dict | None = None,
) -> dict[str, torch.Tensor]:
    """`info_nce` of a training batch (XModalDataset's: image t1, positive cloud t2, camera centres)
    with `pair_labels`' positives and negatives (``cfg.loss_distinct_sequences``: other sequences
    are negatives); each item's own pair is a positive. Also returns ``negatives``, the mean count
    per image (a batch too small or too local to teach anything shows there).

    ``everyone``: the step's batch over all training processes (`train.peers.PeerBatch`), so that
    this batch's images and clouds meet every process's items, labelled by the same rules."""
    if everyone is None:
        d0, d1 = (o.float() for o in out)
        seqs = list(batch["seq"])
        xyz0, xyz1, rows = batch["xyz_t1"], batch["xyz_t2"], None
    else:
        d0, d1 = everyone["image"], everyone["cloud"]
        seqs = everyone["seq"].tolist()
        xyz0, xyz1, rows = everyone["xyz_t1"], everyone["xyz_t2"], everyone["rows"]
    pos, neg = pair_labels(xyz0, seqs, xyz1, seqs, positive_distance, far_distance, cfg.loss_distinct_sequences)
    eye = torch.eye(len(d0), dtype=torch.bool, device=pos.device)
    pos, neg = pos | eye, neg & ~eye  # an item's own pair is its positive
    out = info_nce(d0, d1, pos, cfg.infonce_temperature, neg, rows)
    mine = neg if rows is None else neg[rows]
    out["negatives"] = mine.sum(1).double().mean().to(out["total"].dtype)
    return out
