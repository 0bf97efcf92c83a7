"""Pixel-view-scene joint circle loss (paper Eq. 10-15).

One function, `circle_loss`, works on a masked distance matrix (anchors x candidates); the
pixel and view terms only build their matrices and masks. Feature distances are Euclidean
between L2-normalised vectors (0 … 2). Settings come from `ModelConfig` (``loss_*``,
``pixel_*``, ``view_*``), so one resolved config describes a run.

Choices the paper leaves open:
- λ (``loss_scale``) = 24; Eq. 10 is used literally, not divided by λ.
- A term averages over anchors with at least one positive and one negative; others have no
  circle loss (their Eq. 10 sum is empty) and are left out, not counted as zero.
- Pixel positives: candidates whose image pixel lies within ``pixel_radii[0]`` store pixels of
  the anchor's pixel (the anchor's own correspondence always); negatives: beyond
  ``pixel_radii[1]``. Between is ignored, since the features of neighbouring pixels come from
  the same stride-4 cell and cannot be pushed apart.
- Scene extension of the pixel term: the far cloud t3's features at the same range pixels as
  t2's correspondences, where t3 has a return, are extra negatives of every anchor; of the view
  term: all n_v views of t3.
- Optional extension (``loss_batch_negatives``, off in both presets): the other batch items'
  clouds farther than τd- from an image are extra negatives of its view term (`view_loss`);
  with ``loss_distinct_sequences`` also those of other sequences (distinct synthetic towns).

Reading the loss values. Satisfied pairs contribute exp(0) = 1 to their sum (θ = 0), so the
floor of Eq. 10 is log(1 + n+ · n-), not 0. When every distance is the same d (features that
do not discriminate), the loss is minimal at d = (Δ+ + Δ-)/2 with value
log(n+ n-) + 2λ((Δ- - Δ+)/2)²: for the pixel term (λ = 24) 20.3 + log(n+ n-) ≈ 26, for the
view term 7.7 + log(n+ n-) ≈ 15. A run sitting at these values has collapsed to equidistant
features, whatever the absolute numbers look like.
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F

from kitti_xmodal.model.config import ModelConfig
from kitti_xmodal.model.vmamba import upsample_at

from . import places

_MASKED = -1e9  # finite: an empty row gives softplus(-1e9) = 0 with zero, not NaN, gradients


def circle_loss(dist, pos, neg, margin_pos, margin_neg, scale):
    """Circle loss of Eq. 10 for each anchor.

    Args:
        dist: (A, M) feature distances between anchors and candidates.
        pos, neg: (A, M) bool masks of positives and negatives (disjoint).
        margin_pos, margin_neg: Δ+ and Δ-; scale: λ.
    Returns:
        loss (A,) (0 where an anchor lacks positives or negatives), valid (A,) bool.
    """
    dist = dist.to(torch.promote_types(dist.dtype, torch.float32))  # half would overflow exp and -1e9
    # Adaptive weights θ = λ·[·]_+, treated as constants as in circle loss.
    theta_pos = scale * (dist - margin_pos).clamp(min=0).detach()
    theta_neg = scale * (margin_neg - dist).clamp(min=0).detach()
    lse_pos = torch.where(pos, theta_pos * (dist - margin_pos), _MASKED).logsumexp(-1)
    lse_neg = torch.where(neg, theta_neg * (margin_neg - dist), _MASKED).logsumexp(-1)
    valid = pos.any(-1) & neg.any(-1)
    # log(1 + Σ+ · Σ-) = softplus(log Σ+ + log Σ-)
    return torch.where(valid, F.softplus(lse_pos + lse_neg), 0.0), valid


def feature_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(..., n, C), (..., m, C) -> (..., n, m) Euclidean distances, as one matrix product.

    The full |a|² + |b|² - 2ab (not 2 - 2ab) keeps the gradient of |a - b| for any input.
    """
    sq = a.square().sum(-1)[..., :, None] + b.square().sum(-1)[..., None, :] - 2 * a @ b.transpose(-1, -2)
    return sq.clamp(min=1e-12).sqrt()


def sample_features(
    feat: torch.Tensor, xy: torch.Tensor, size: tuple[int, int], mode: str = "bilinear"
) -> torch.Tensor:
    """Features at pixel positions given in another resolution.

    feat: (B, C, h, w); xy: (B, n, 2) (x=column, y=row) pixels of an image of `size` (H, W), pixel
    centres at integers. With centres at integers the normalised coordinate 2(x+0.5)/W - 1 names
    the same point at any resolution, so store pixels need no explicit rescaling.
    Returns (B, n, C).
    """
    xy = xy.to(torch.promote_types(feat.dtype, torch.float32))  # float64 features: float64 positions too
    scale = xy.new_tensor([size[1], size[0]])
    grid = (2 * (xy + 0.5) / scale - 1).unsqueeze(1)  # (B, 1, n, 2)
    out = F.grid_sample(feat, grid.to(feat.dtype), mode=mode, padding_mode="border", align_corners=False)
    return out[:, :, 0].transpose(1, 2)


def pixel_features(out, xy: torch.Tensor, size: tuple[int, int], net_size: tuple[int, int], circular: bool):
    """The pixel term's features of one encoder output at pixel positions xy (B, n, 2) of `size`.

    ``out["feat"]`` (head_grid "pixel"): `sample_features` of the per-pixel unit features.
    ``out["stem_feat"]`` (head_grid "stem"): the same values without the full-resolution map. The
    4 network pixels (at `net_size`) that `sample_features` would mix are computed from the stem
    grid by `upsample_at` (the upsampling's weights, wrapping around the width where `circular`),
    made unit vectors as the encoder does, and mixed with grid_sample's bilinear weights and
    border clamping. Returns (B, n, C).
    """
    if "feat" in out:
        return sample_features(out["feat"], xy, size)
    stem = out["stem_feat"]
    (h, w), (hs, ws) = net_size, size
    # grid_sample with align_corners=False: pixel centres at integers at both sizes, clamped to the border.
    x = ((xy[..., 0].double() + 0.5) * w / ws - 0.5).clamp(0, w - 1)
    y = ((xy[..., 1].double() + 0.5) * h / hs - 0.5).clamp(0, h - 1)
    x0, y0 = x.floor().long(), y.floor().long()
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    fx, fy = (x - x0).to(stem.dtype)[..., None], (y - y0).to(stem.dtype)[..., None]
    rows = torch.stack([y0, y0, y1, y1], -1).flatten(1)  # (B, 4n): the 4 neighbours of each point
    cols = torch.stack([x0, x1, x0, x1], -1).flatten(1)
    weight = torch.cat([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], -1)  # (B, n, 4)
    feat = F.normalize(upsample_at(stem, net_size, circular, rows, cols), dim=-1)  # (B, 4n, C)
    return (feat.view(*weight.shape, -1) * weight[..., None]).sum(-2)


def _mean_over(loss: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    return (loss * valid).sum() / valid.sum().clamp(min=1)


def pixel_loss(out_img, out_pos, out_neg, batch, cfg: ModelConfig) -> torch.Tensor:
    """L_p (Eq. 11), or L_p^ms with out_neg. Anchors: image features at corr_image_uv (B, n_s, 2)."""
    uv, rc, ok = batch["corr_image_uv"], batch["corr_range_rc"], batch["corr_valid"]
    image_at = lambda out, xy: pixel_features(out, xy, cfg.store_image_size, cfg.image_size, False)
    range_at = lambda out, xy: pixel_features(out, xy, cfg.store_range_size, cfg.range_size, cfg.circular_range)
    anchor = F.normalize(image_at(out_img, uv), dim=-1)  # (B, n, C)
    range_xy = rc.flip(-1)  # (row, col) -> (x, y)
    cand = F.normalize(range_at(out_pos, range_xy), dim=-1)
    pix = torch.cdist(uv.float(), uv.float())  # (B, n, n) store image px between correspondences
    both = ok[:, :, None] & ok[:, None, :]
    pos = both & (pix <= cfg.pixel_radii[0])
    neg = both & (pix > cfg.pixel_radii[1])
    dist = feature_distance(anchor, cand)
    if out_neg is not None:
        far = F.normalize(range_at(out_neg, range_xy), dim=-1)
        returns = sample_features((batch["range_neg"] > 0).to(far.dtype), range_xy, cfg.store_range_size, "nearest")
        far_ok = ok & (returns[..., 0] > 0)  # (B, n)
        dist = torch.cat([dist, feature_distance(anchor, far)], -1)
        pos = torch.cat([pos, torch.zeros_like(pos)], -1)
        neg = torch.cat([neg, ok[:, :, None] & far_ok[:, None, :]], -1)
    loss, valid = circle_loss(
        dist.flatten(0, 1), pos.flatten(0, 1), neg.flatten(0, 1), *cfg.pixel_margins, cfg.loss_scale
    )
    return _mean_over(loss, valid)


def _batch_far_clouds(
    batch, n_img: int, n_clouds: int, min_distance: float, device, distinct_sequences: bool = False
) -> torch.Tensor | None:
    """(B, C) bool: cloud c of the batch's pool (t2 of every item, then t3 of every item) lies
    farther than `min_distance` from image i's camera and in the same sequence, or, with
    `distinct_sequences`, in another sequence at any distance. None when the batch carries no
    camera positions (``xyz_t1``, ``xyz_t2``, ``xyz_t3``)."""
    pieces = _far_by_pieces(batch, n_img, n_clouds, min_distance, device, distinct_sequences)
    if pieces is not None:
        return pieces
    if "xyz_t1" not in batch or "xyz_t2" not in batch:
        return None
    q = batch["xyz_t1"].to(device, torch.float64)
    keys = ["xyz_t2", "xyz_t3"][: n_clouds // n_img]
    if any(k not in batch for k in keys):
        return None
    c = torch.cat([batch[k].to(device, torch.float64) for k in keys])
    far = torch.cdist(q, c) > min_distance
    seq = batch.get("seq")
    if seq is not None and len(set(seq)) > 1:
        # Poses of two sequences live in different world frames (and two synthetic sequences of
        # one seed are the same town): their distance says nothing, so such pairs are ignored
        # unless the caller knows the sequences are different places.
        same = torch.tensor([[a == b for b in list(seq) * (n_clouds // n_img)] for a in seq], device=device)
        far = (far | ~same) if distinct_sequences else (far & same)
    return far


def _far_by_pieces(batch, n_img: int, n_clouds: int, min_distance: float, device, distinct: bool):
    """`_batch_far_clouds` from the items' pieces (`kitti_xmodal.train.places`): far only if every piece is far."""
    q = places.item_pieces(batch)
    if q is None:
        return None
    seq, xyz = (t.to(device) for t in q)
    c_seq, c_xyz = [seq], [xyz]
    if n_clouds > n_img:
        f = places.far_cloud_pieces(batch)
        if f is None:
            return None
        width = seq.shape[1]  # t3 has one piece: pad it to the items' piece count
        f_seq = torch.full((n_img, width), -1, dtype=seq.dtype, device=device)
        f_xyz = torch.zeros((n_img, width, 3), dtype=xyz.dtype, device=device)
        f_seq[:, :1], f_xyz[:, :1] = f[0].to(device), f[1].to(device, xyz.dtype)
        c_seq.append(f_seq)
        c_xyz.append(f_xyz)
    return places.far_matrix(seq, xyz, torch.cat(c_seq), torch.cat(c_xyz), min_distance, distinct)


def view_loss(out_img, out_pos, out_neg, batch, cfg: ModelConfig, extra=None) -> torch.Tensor:
    """L_v (Eq. 12), or L_v^ms with out_neg: the image descriptor (B, d_g) against t2's views (B, n_v, d_g).

    Candidates of image i are the views of every cloud of the batch, (t2 of all items, then t3
    of all items with out_neg), masked per anchor:
    - its own t2: positive where S >= τs+, negative where S <= τs- (Eq. 12);
    - its own t3 (scene term): all views negative (L_v^ms);
    - with ``cfg.loss_batch_negatives``, the other items' t2 and t3 whose camera lies farther
      than ``cfg.batch_negative_distance`` (τd-) from image i's: all views negative, exactly
      the paper's definition of a far scene. For spliced items every piece of the cloud must
      be that far from every piece of the image (`kitti_xmodal.train.places`). The paper uses one far cloud per image; these are
      clouds the batch has already encoded, so they cost one (B, C·n_v) distance matrix.
      Clouds of the other items nearer than τd- carry no labels for image i and are ignored, and
      so are those of another sequence, unless ``cfg.loss_distinct_sequences`` says every
      sequence is a different place (then they are negatives).
    Without ``loss_batch_negatives`` (or without camera positions in the batch) only the own
    clouds take part, and the loss is the paper's. ``extra`` = (dist, pos, neg), each (B, M):
    further candidates of each image (the cloud memory's hardest views).
    """
    views, sim = out_pos["views"], batch["view_sim"]
    if views.shape[:2] != sim.shape:
        raise ValueError(
            f"view_sim {tuple(sim.shape)} does not match {views.shape[1]} views: encode t2 with the training stride"
        )
    b, n_v = sim.shape
    clouds = views if out_neg is None else torch.cat([views, out_neg["views"]], 0)  # (C, n_v, d_g), C = B or 2B
    n_c = clouds.shape[0]
    own = torch.zeros(b, n_c, dtype=torch.bool, device=views.device)
    own[torch.arange(b), torch.arange(b)] = True  # own t2 at column block i
    pos = torch.zeros(b, n_c, n_v, dtype=torch.bool, device=views.device)
    neg = torch.zeros_like(pos)
    pos[own] = sim >= cfg.view_thresholds[0]
    neg[own] = sim <= cfg.view_thresholds[1]
    if out_neg is not None:
        neg[torch.arange(b), b + torch.arange(b)] = True  # own t3: every view (scene extension)
    if cfg.loss_batch_negatives and b > 1:
        far = _batch_far_clouds(batch, b, n_c, cfg.batch_negative_distance, views.device, cfg.loss_distinct_sequences)
        if far is None:
            _warn_no_positions()
        else:
            neg |= (far & ~own)[..., None]  # own t3 is far by construction; own t2 keeps its labels
    dist = feature_distance(out_img["global"], clouds.flatten(0, 1))  # (B, C·n_v)
    pos, neg = pos.flatten(1), neg.flatten(1)
    if extra is not None:  # candidates from outside the batch (`kitti_xmodal.train.memory`)
        dist, pos, neg = torch.cat([dist, extra[0]], 1), torch.cat([pos, extra[1]], 1), torch.cat([neg, extra[2]], 1)
    loss, valid = circle_loss(dist, pos, neg, *cfg.view_margins, cfg.loss_scale)
    return _mean_over(loss, valid)


_warned = False


def _warn_no_positions() -> None:
    global _warned
    if not _warned:
        _warned = True
        warnings.warn(
            "loss_batch_negatives is on but the batch has no camera positions (xyz_t1, xyz_t2, xyz_t3): "
            "using only each item's own clouds",
            RuntimeWarning,
            stacklevel=3,
        )


def joint_loss(out_img, out_pos, out_neg, batch, cfg: ModelConfig, memory=None) -> dict[str, torch.Tensor]:
    """L_joint = L_p^ms + L_v^ms (Eq. 15), with each term switchable (Table IV).

    out_img: `encode_image` of t1; out_pos / out_neg: `encode_range` of t2 / t3 at the batch's
    training stride (out_neg may be None when cfg.loss_scene is off). Returns scalar tensors
    ``pixel``, ``view``, ``total``; a term switched off is a zero tensor. ``memory``
    (`kitti_xmodal.train.memory.CloudMemory`) adds the hardest clouds of earlier steps to the
    view term's candidates.
    """
    scene = out_neg if cfg.loss_scene else None
    if cfg.loss_scene and out_neg is None:
        raise ValueError("loss_scene needs the far cloud's outputs (out_neg)")
    zero = out_img["global"].new_zeros((), dtype=torch.promote_types(out_img["global"].dtype, torch.float32))
    pixel = pixel_loss(out_img, out_pos, scene, batch, cfg) if cfg.loss_pixel else zero
    extra = memory.candidates(out_img["global"], batch) if memory is not None and cfg.loss_view else None
    view = view_loss(out_img, out_pos, scene, batch, cfg, extra) if cfg.loss_view else zero
    return {"pixel": pixel, "view": view, "total": pixel + view}
