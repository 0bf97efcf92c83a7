"""Which clouds are far from which images, when an item may be made of several places.

A spliced item (`XModalDataset`, ``train.splice``) shows strips of several frames, possibly of
several sequences. Its image and its cloud are "far" from another cloud only if *every* piece
is: one near piece can show the same street, and labelling it all-negative would punish the
strip-level matching splicing is meant to teach. Items carry their pieces as
``piece_seq_id`` (B, P), ``piece_t`` (B, P) and ``piece_xyz`` (B, P, 3), padded with
sequence id -1 (docs/CONTRACTS.md, "Training batch").

Distances between two sequences' poses mean nothing (each has its own world frame), so a
piece pair of two sequences is far only when the sequences are known to be different places
(``distinct``: the synthetic towns), and otherwise unknown, which is not far.
"""

from __future__ import annotations

import torch


def far_matrix(
    q_seq: torch.Tensor,
    q_xyz: torch.Tensor,
    c_seq: torch.Tensor,
    c_xyz: torch.Tensor,
    min_distance: float,
    distinct: bool,
) -> torch.Tensor:
    """(B, C) bool: every valid piece of item b lies farther than ``min_distance`` from every valid piece of cloud c.

    q_seq (B, P), c_seq (C, Q): sequence ids, -1 for padding; q_xyz (B, P, 3), c_xyz (C, Q, 3):
    camera centres. Pieces of two sequences count as far only with ``distinct``. A row or column
    without any valid piece is never far.
    """
    d = torch.cdist(q_xyz.double().flatten(0, 1), c_xyz.double().flatten(0, 1))
    d = d.view(*q_seq.shape, *c_seq.shape)  # (B, P, C, Q)
    same = q_seq[:, :, None, None] == c_seq[None, None]
    pair_far = torch.where(same, d > min_distance, torch.full_like(same, bool(distinct)))
    valid = (q_seq >= 0)[:, :, None, None] & (c_seq >= 0)[None, None]
    has = (q_seq >= 0).any(1)[:, None] & (c_seq >= 0).any(1)[None, :]
    return (pair_far | ~valid).all(3).all(1) & has


def item_pieces(batch: dict) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(seq ids (B, P), positions (B, P, 3)) of the items' images and positive clouds, or None when the batch has none."""
    if "piece_seq_id" not in batch or "piece_xyz" not in batch:
        return None
    return batch["piece_seq_id"], batch["piece_xyz"]


def far_cloud_pieces(batch: dict) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(seq ids (B, 1), positions (B, 1, 3)) of the items' far clouds t3: one frame of the first piece's sequence."""
    if "piece_seq_id" not in batch or "xyz_t3" not in batch:
        return None
    return batch["piece_seq_id"][:, :1], batch["xyz_t3"][:, None, :]
