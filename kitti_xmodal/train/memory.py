"""A memory of cloud view descriptors from earlier steps: negatives from the whole map.

With batch 4 an image meets three other places per step, so the view term (Eq. 12) mostly
teaches heading (the back-facing views of its own cloud), not place. The memory keeps the
view descriptors of the last ``size`` clouds the training step encoded (a FIFO, as in
cross-batch memory), with what their exact labels need: sequence id, frame, pieces, yaw roll
and mirror flag. For each image of a batch every stored cloud is labelled exactly as the
paper labels a cloud:

- every piece farther than τd- from every piece of the image (or, with ``distinct``, in
  another sequence): a far scene, all of its views negative (the scene term's t3);
- one frame of the image's own sequence within τd-, both unspliced and mirrored alike: the
  store's ``visible_columns`` of the pair (t1, t2) give its view similarities S, rolled as the
  cloud was; views with S >= τs+ are positives, S <= τs- negatives;
- anything else (a spliced cloud with a near piece, a pair the store lacks): no label.

Of the labelled views, the ``k`` hardest negatives (nearest) and the ``k`` hardest positives
(farthest) of each image join the circle loss's candidates. The stored descriptors are
detached: they move the image branch only, and are as old as ``size / batch`` steps. The paper's
scene term (one far cloud t3 per image) is the special case of a memory of one far cloud.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from . import places
from .losses import feature_distance


class CloudMemory:
    """FIFO of the last ``size`` encoded clouds' view descriptors, labelled exactly for each new image.

    Args:
        size: clouds kept; k: hardest negatives (and positives) per image taken into the loss.
        dataset: the training dataset (`pair_view_sim` gives S of near same-sequence pairs).
        far_distance: τd- (m); view_thresholds: (τs+, τs-); distinct: sequences are different places.
    """

    def __init__(
        self,
        size: int,
        k: int,
        dataset,
        far_distance: float,
        view_thresholds: tuple[float, float],
        distinct: bool,
    ):
        self.size, self.k = int(size), int(k)
        self.dataset = dataset
        self.far_distance, self.distinct = float(far_distance), bool(distinct)
        self.tau_pos, self.tau_neg = (float(t) for t in view_thresholds)
        self.views: torch.Tensor | None = None  # (size, n_v, d_g)
        self.meta: dict[str, np.ndarray] = {}
        self.count = 0  # clouds pushed so far; slot of cloud i is i % size

    def __len__(self) -> int:
        return min(self.count, self.size)

    # ------------------------------------------------------------------ filling
    def push(self, views: torch.Tensor, seq: torch.Tensor, t: torch.Tensor, xyz: torch.Tensor, roll, mirrored) -> None:
        """Store clouds: views (n, n_v, d_g); pieces seq (n, P) / t (n, P) / xyz (n, P, 3); roll (n,) views; mirrored (n,)."""
        n = views.shape[0]
        if self.views is None:
            self.views = views.new_zeros((self.size, *views.shape[1:]))
            p = seq.shape[1]
            self.meta = {
                "seq": np.full((self.size, p), -1, np.int64),
                "t": np.full((self.size, p), -1, np.int64),
                "xyz": np.zeros((self.size, p, 3), np.float64),
                "roll": np.zeros(self.size, np.int64),
                "mirrored": np.zeros(self.size, bool),
            }
        if views.shape[1:] != self.views.shape[1:]:
            raise ValueError(f"views {tuple(views.shape)} do not match the memory's {tuple(self.views.shape)}")
        slots = (self.count + np.arange(n)) % self.size
        self.views[torch.as_tensor(slots, device=self.views.device)] = views.detach().to(self.views.dtype)
        width = self.meta["seq"].shape[1]
        for name, value in (("seq", seq), ("t", t), ("xyz", xyz)):
            v = np.asarray(torch.as_tensor(value).cpu())
            pad = np.full((n, width) + v.shape[2:], -1 if name != "xyz" else 0, self.meta[name].dtype)
            pad[:, : v.shape[1]] = v
            self.meta[name][slots] = pad
        self.meta["roll"][slots] = np.asarray(torch.as_tensor(roll).cpu())
        self.meta["mirrored"][slots] = np.asarray(torch.as_tensor(mirrored).cpu())
        self.count += n

    def push_batch(self, out_pos: dict, out_neg: dict | None, batch: dict) -> None:
        """Store the batch's positive clouds t2 (with the items' pieces) and, when encoded, its far clouds t3."""
        self.push(
            out_pos["views"],
            batch["piece_seq_id"],
            batch["piece_t"],
            batch["piece_xyz"],
            batch["roll_pos"],
            batch["mirrored"],
        )
        if out_neg is not None:
            seq3, xyz3 = places.far_cloud_pieces(batch)
            self.push(out_neg["views"], seq3, batch["t3"][:, None], xyz3, batch["roll_neg"], batch["mirrored"])

    # ------------------------------------------------------------------ labels
    def labels(self, batch: dict) -> tuple[np.ndarray, np.ndarray]:
        """(pos, neg), each (B, len(self), n_v) bool: the exact view labels of every stored cloud for each image."""
        n = len(self)
        n_v = self.views.shape[1]
        q_seq = batch["piece_seq_id"].cpu()
        q_xyz = batch["piece_xyz"].cpu()
        m_seq = torch.from_numpy(self.meta["seq"][:n])
        m_xyz = torch.from_numpy(self.meta["xyz"][:n])
        far = places.far_matrix(q_seq, q_xyz, m_seq, m_xyz, self.far_distance, self.distinct).numpy()
        b = q_seq.shape[0]
        pos = np.zeros((b, n, n_v), bool)
        neg = np.zeros((b, n, n_v), bool)
        neg[far] = True
        # Near clouds of the image's own sequence, both single frames and mirrored alike: S from the store.
        single_q = (q_seq >= 0).sum(1).numpy() == 1
        single_m = (self.meta["seq"][:n] >= 0).sum(1) == 1
        mirrored = np.asarray(batch["mirrored"].cpu())
        t1 = np.asarray(batch["piece_t"][:, 0].cpu())
        for i in np.flatnonzero(single_q):
            same = (
                single_m
                & ~far[i]
                & (self.meta["seq"][:n, 0] == int(q_seq[i, 0]))
                & (self.meta["mirrored"][:n] == mirrored[i])
            )
            for m in np.flatnonzero(same):
                d = np.linalg.norm(self.meta["xyz"][m, 0] - np.asarray(q_xyz[i, 0], np.float64))
                if d > self.far_distance:
                    continue
                sim = self.dataset.pair_view_sim(
                    int(q_seq[i, 0]),
                    int(t1[i]),
                    int(self.meta["t"][m, 0]),
                    int(self.meta["roll"][m]),
                    bool(mirrored[i]),
                )
                if sim is None:
                    continue
                pos[i, m] = sim >= self.tau_pos
                neg[i, m] = sim <= self.tau_neg
        return pos, neg

    def candidates(self, image_global: torch.Tensor, batch: dict):
        """(dist, pos, neg), each (B, 2k): each image's k hardest stored negatives and positives, for `view_loss`.

        None while the memory is empty. Slots an image has fewer of are padded as neither.
        """
        n = len(self)
        if n == 0 or self.k == 0:
            return None
        pos, neg = (torch.from_numpy(a).to(image_global.device).flatten(1) for a in self.labels(batch))
        views = self.views[:n].flatten(0, 1).to(image_global.dtype)
        dist = feature_distance(image_global, views)  # (B, n·n_v); gradients reach the image only
        k = min(self.k, dist.shape[1])
        inf = torch.finfo(dist.dtype).max
        d_neg, i_neg = dist.detach().masked_fill(~neg, inf).topk(k, 1, largest=False)
        d_pos, i_pos = dist.detach().masked_fill(~pos, -inf).topk(k, 1, largest=True)
        out_dist = torch.cat([dist.gather(1, i_neg), dist.gather(1, i_pos)], 1)
        out_neg = torch.cat([d_neg < inf, torch.zeros_like(d_pos, dtype=torch.bool)], 1)
        out_pos = torch.cat([torch.zeros_like(d_neg, dtype=torch.bool), d_pos > -inf], 1)
        return out_dist, out_pos, out_neg

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        # tensors only: checkpoints are read with torch.load(weights_only=True), which refuses numpy arrays
        return {
            "views": self.views,
            "meta": {k: torch.from_numpy(v.copy()) for k, v in self.meta.items()},
            "count": self.count,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.views, self.count = state["views"], int(state["count"])
        self.meta = {k: np.asarray(v.numpy() if torch.is_tensor(v) else v) for k, v in state["meta"].items()}
