"""The other training processes' items of the same step: batch negatives across processes.

Under DDP each process draws its own batch, so with two processes of batch 4 an image meets the
3 other places of its own batch (``loss_batch_negatives``), while the step as a whole has 7.
With ``train.peer_negatives`` each process also gathers the view descriptors of the clouds the
other processes encoded in this step, with what their labels need (pieces, yaw roll, mirror
flag), and labels them for its images exactly as the cloud memory does (`memory.CloudMemory`:
far clouds all-negative, near same-sequence single frames by the store's ``visible_columns``,
anything else unlabelled). Every labelled view joins the view term, as the batch's own clouds
do. With ``train.peer_gradients`` (the default) the gathered descriptors keep their gradients,
so each process's clouds also learn from the other processes' images, as in one process with the
step's whole batch; without it they are detached, like the memory's, and move the image branch
only (which broke the model: docs/experiments.md, E25).

The single-view baseline (`model.method=liploc`) gathers its whole batch instead, image and
cloud descriptors with their camera centres and sequences (`PeerBatch`), so that its InfoNCE
spans the step's items as CLIP's does across devices.
"""

from __future__ import annotations

import torch
import torch.distributed as dist

from .losses import feature_distance
from .memory import CloudMemory


def _device(group) -> torch.device | None:
    return torch.device("cuda", torch.cuda.current_device()) if dist.get_backend(group) == "nccl" else None


def _gather(t: torch.Tensor, group=None) -> list[torch.Tensor]:
    """Every process's ``t`` (all the same shape), in rank order, on ``t``'s device."""
    dev = _device(group) or t.device
    out = [torch.empty_like(t, device=dev) for _ in range(dist.get_world_size(group))]
    dist.all_gather(out, t.contiguous().to(dev), group=group)
    return [o.to(t.device) for o in out]


class _GatherWithGrad(torch.autograd.Function):
    """All-gather whose backward hands each process the sum, over all processes' losses, of the
    gradients with respect to its own tensor."""

    @staticmethod
    def forward(ctx, t, group):
        ctx.group = group
        return tuple(_gather(t, group))

    @staticmethod
    def backward(ctx, *grads):
        g = torch.stack(grads)
        total = g.to(_device(ctx.group) or g.device)
        dist.all_reduce(total, group=ctx.group)
        return total[dist.get_rank(ctx.group)].to(g.device), None


def _padded(t: torch.Tensor, width: int, fill) -> torch.Tensor:
    """``t`` (n, P, ...) padded along dim 1 to ``width`` with ``fill``."""
    if t.shape[1] == width:
        return t
    pad = torch.full((t.shape[0], width - t.shape[1], *t.shape[2:]), fill, dtype=t.dtype, device=t.device)
    return torch.cat([t, pad], 1)


def local_clouds(out_pos: dict, batch: dict, grad: bool = False) -> dict[str, torch.Tensor]:
    """This process's clouds t2 of the step, as `gather_clouds` exchanges them (on the CPU; the
    views detached unless ``grad``)."""
    views = out_pos["views"].float()
    return {
        "views": (views if grad else views.detach()).cpu(),
        "seq": batch["piece_seq_id"].cpu().long(),
        "t": batch["piece_t"].cpu().long(),
        "xyz": batch["piece_xyz"].cpu().double(),
        "roll": torch.as_tensor(batch["roll_pos"]).cpu().long(),
        "mirrored": torch.as_tensor(batch["mirrored"]).cpu().bool(),
    }


def gather_clouds(
    mine: dict[str, torch.Tensor], gather=None, rank: int | None = None, group=None
) -> dict[str, torch.Tensor]:
    """The clouds of every other process (`local_clouds` of each), concatenated in rank order.

    Pieces are padded to the widest batch's piece count first, as ranks may splice differently.
    ``gather`` (tests: a stand-in) returns every rank's tensor, by default an all-gather over
    ``group`` (its own, so that it never interleaves with DDP's gradient all-reduces, which run
    on another thread); ``rank``: this process's.
    """
    gather = gather or (lambda t: _gather(t, group))
    rank = dist.get_rank(group) if rank is None else rank
    width = int(max(int(w) for w in gather(torch.tensor([mine["seq"].shape[1]]))))
    sent = dict(mine)
    sent["seq"] = _padded(mine["seq"], width, -1)
    sent["t"] = _padded(mine["t"], width, -1)
    sent["xyz"] = _padded(mine["xyz"], width, 0.0)
    out = {}
    for name, value in sent.items():
        if name == "views" and value.requires_grad:
            parts = list(_GatherWithGrad.apply(value, group))
            out[name] = torch.cat([q for k, q in enumerate(parts) if k != rank])
            continue
        parts = gather(value.to(torch.uint8) if value.dtype == torch.bool else value)
        parts = [p.bool() if value.dtype == torch.bool else p for k, p in enumerate(parts) if k != rank]
        out[name] = torch.cat(parts)
    return out


class PeerClouds:
    """Per step: the other processes' clouds, labelled for this process's images (`memory.CloudMemory`'s rules)."""

    def __init__(self, dataset, far_distance: float, view_thresholds: tuple[float, float], distinct: bool, group=None):
        self._args = (dataset, far_distance, view_thresholds, distinct)
        self._memory: CloudMemory | None = None
        self._views: torch.Tensor | None = None
        self.group = group  # the process group the clouds are gathered over (`gather_clouds`)

    def refill(self, peers: dict[str, torch.Tensor]) -> None:
        """Hold exactly ``peers`` (`gather_clouds`' output): this step's clouds of the other processes."""
        n, n_v = peers["views"].shape[:2]
        self._memory = CloudMemory(n, n * n_v, *self._args)  # its labels; the views are kept as given
        self._memory.push(peers["views"], peers["seq"], peers["t"], peers["xyz"], peers["roll"], peers["mirrored"])
        self._views = peers["views"]

    def candidates(self, image_global: torch.Tensor, batch: dict):
        """(dist, pos, neg), each (B, n·n_v): every peer view, labelled for each image, for `view_loss`;
        None before the first refill. Gradients reach the peers' clouds where their views carry them."""
        if self._memory is None or self._views is None:
            return None
        pos, neg = (torch.from_numpy(a).to(image_global.device).flatten(1) for a in self._memory.labels(batch))
        views = self._views.flatten(0, 1).to(image_global.device, image_global.dtype)
        return feature_distance(image_global, views), pos, neg

    def step(self, out, batch: dict, memory, grad: bool):
        """Refill with this step's clouds of every other process (``out``: the training step's
        outputs); returns the view term's candidates: the memory's and these."""
        self.refill(gather_clouds(local_clouds(out[1], batch, grad=grad), group=self.group))
        return Candidates(memory, self)


def gather_rows(t: torch.Tensor, group=None, grad: bool = True) -> torch.Tensor:
    """Every process's ``t`` (all the same shape), concatenated along dim 0 in rank order. This
    process's part is ``t`` itself, with its graph; the others' carry their gradients back to
    their processes when ``grad`` (an all-gather whose backward sums every process's gradients)."""
    if grad and t.requires_grad:
        return torch.cat(_GatherWithGrad.apply(t, group))
    parts = _gather(t.detach(), group)
    parts[dist.get_rank(group)] = t
    return torch.cat(parts)


class PeerBatch:
    """Per step: every process's batch of the single-view baseline, for an InfoNCE over the step."""

    def __init__(self, group=None):
        self.group = group

    def step(self, out, batch: dict, memory, grad: bool) -> dict[str, torch.Tensor]:
        """The step's image and cloud descriptors, camera centres and sequence ids of every
        process, in rank order, and ``rows``: the slice that is this process's batch."""
        image, cloud = (o.float() for o in out)
        n = image.shape[0]
        sizes = _gather(torch.tensor([n]), self.group)
        if any(int(k) != n for k in sizes):
            raise RuntimeError(
                f"train.peer_negatives: the processes' batches differ in size ({[int(k) for k in sizes]})"
            )
        rank = dist.get_rank(self.group)
        seq = batch["piece_seq_id"][:, 0].long()
        return {
            "image": gather_rows(image, self.group, grad),
            "cloud": gather_rows(cloud, self.group, grad),
            "xyz_t1": torch.cat(_gather(batch["xyz_t1"].double(), self.group)),
            "xyz_t2": torch.cat(_gather(batch["xyz_t2"].double(), self.group)),
            "seq": torch.cat(_gather(seq, self.group)),
            "rows": slice(rank * n, (rank + 1) * n),
        }


class Candidates:
    """Several candidate sources (the cloud memory, the peers) as one, their candidates side by side."""

    def __init__(self, *sources):
        self.sources = [s for s in sources if s is not None]

    def candidates(self, image_global: torch.Tensor, batch: dict):
        parts = [c for c in (s.candidates(image_global, batch) for s in self.sources) if c is not None]
        if not parts:
            return None
        return tuple(torch.cat([p[k] for p in parts], 1) for k in range(3))
