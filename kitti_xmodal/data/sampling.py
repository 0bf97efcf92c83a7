"""Per-epoch shuffled sampling that splits across DDP ranks and resumes mid-epoch.

The order of epoch e is a permutation seeded by (seed, e) alone, so every rank computes the same
permutation and takes its own stride of it (the DistributedSampler contract), and a resumed run
re-creates exactly the order it stopped in.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
from torch.utils.data import Sampler


class EpochSampler(Sampler[int]):
    """Shuffled (or sequential) indices of one epoch, for one of `num_replicas` ranks.

    Args:
        length: dataset size.
        seed: base seed of the permutations.
        shuffle: permute per epoch; False keeps 0..length-1.
        num_replicas, rank: DDP world size and this process's rank.
        drop_last: drop the tail that does not split evenly; otherwise pad by wrapping around
            (as torch's DistributedSampler does) so every rank runs the same number of steps.

    `set_epoch(e, skip=k)` selects the epoch and skips this rank's first k indices (resume).
    """

    def __init__(
        self,
        length: int,
        seed: int = 0,
        shuffle: bool = True,
        num_replicas: int = 1,
        rank: int = 0,
        drop_last: bool = False,
    ):
        if length <= 0:
            raise ValueError("cannot sample from an empty dataset")
        if num_replicas < 1 or not 0 <= rank < num_replicas:
            raise ValueError(f"bad rank {rank} for {num_replicas} replicas")
        if drop_last and length < num_replicas:
            raise ValueError(f"{length} items cannot be split over {num_replicas} ranks with drop_last")
        self.length, self.seed, self.shuffle = int(length), int(seed), bool(shuffle)
        self.num_replicas, self.rank, self.drop_last = int(num_replicas), int(rank), bool(drop_last)
        self.epoch, self.skip = 0, 0
        if drop_last:
            self.per_rank = self.length // self.num_replicas
        else:
            self.per_rank = math.ceil(self.length / self.num_replicas)

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        if not 0 <= skip <= self.per_rank:
            raise ValueError(f"cannot skip {skip} of {self.per_rank} indices")
        self.epoch, self.skip = int(epoch), int(skip)

    def epoch_indices(self, epoch: int) -> np.ndarray:
        """This rank's full index list of `epoch` (without the skip)."""
        if self.shuffle:
            order = np.random.default_rng([self.seed, int(epoch)]).permutation(self.length)
        else:
            order = np.arange(self.length)
        total = self.per_rank * self.num_replicas
        if total > self.length:
            order = np.resize(order, total)  # wraps around, repeating the epoch's first items
        else:
            order = order[:total]
        return order[self.rank :: self.num_replicas]

    def __iter__(self) -> Iterator[int]:
        return iter(int(i) for i in self.epoch_indices(self.epoch)[self.skip :])

    def __len__(self) -> int:
        return self.per_rank - self.skip


class PositiveNegativeSampler(Sampler[int]):
    """Dataset indices drawn from a pool of positives and a pool of negatives, a set share of each.

    Args:
        positives, negatives: dataset indices of each pool (e.g. `PairDataset.positive_negative`).
        num_samples: indices per epoch; default both pools' sizes together.
        positive_fraction: share of positives, in [0, 1]; round(num_samples · fraction) of the
            indices are positives, the rest negatives.
        seed: the draw of epoch e depends on (seed, e) alone (`set_epoch`), as for `EpochSampler`.

    Each pool is drawn without replacement while it lasts (a pool smaller than its share is
    repeated, whole, as often as it fits, and the rest drawn without replacement), then the
    positives and negatives are shuffled together.
    """

    def __init__(
        self,
        positives,
        negatives,
        num_samples: int | None = None,
        positive_fraction: float = 0.5,
        seed: int = 0,
    ):
        self.positives = np.asarray(positives, np.int64).ravel()
        self.negatives = np.asarray(negatives, np.int64).ravel()
        if not 0.0 <= positive_fraction <= 1.0:
            raise ValueError(f"positive_fraction must lie in [0, 1], got {positive_fraction}")
        n = len(self.positives) + len(self.negatives) if num_samples is None else int(num_samples)
        if n < 1:
            raise ValueError("cannot sample: no positives and no negatives (or num_samples < 1)")
        self.num_samples = n
        self.n_pos = int(round(n * positive_fraction))
        for name, pool, k in (("positives", self.positives, self.n_pos), ("negatives", self.negatives, n - self.n_pos)):
            if k and not len(pool):
                raise ValueError(f"no {name} to draw {k} of (change the thresholds or positive_fraction)")
        self.seed, self.epoch = int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    @staticmethod
    def _draw(pool: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
        whole, rest = divmod(k, len(pool)) if len(pool) else (0, 0)
        return np.concatenate([np.tile(pool, whole), rng.choice(pool, rest, replace=False) if rest else pool[:0]])

    def epoch_indices(self, epoch: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, int(epoch)])
        pos = self._draw(self.positives, self.n_pos, rng)
        neg = self._draw(self.negatives, self.num_samples - self.n_pos, rng)
        return rng.permutation(np.concatenate([pos, neg]))

    def __iter__(self) -> Iterator[int]:
        return iter(int(i) for i in self.epoch_indices(self.epoch))

    def __len__(self) -> int:
        return self.num_samples
