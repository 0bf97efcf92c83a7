"""Evaluation settings (paper "Evaluation"), recorded in every results file under ``config``."""

from __future__ import annotations

from dataclasses import dataclass

from ..config import Settings
from ..errors import ConfigError
from .retrieve import SEARCH_INDEXES

#: Sequence lengths a run can evaluate (`kitti_xmodal.eval.run.length_rows`): the whole sequence, and
#: its first third in recording order (the paper's Table III "1/3 length", docs/training.md).
LENGTHS = ("full", "third")


@dataclass(frozen=True)
class EvalConfig(Settings):
    view_stride: int = 30  # Δ at test time, in stored range columns (n_v = W / Δ views per cloud)
    random_yaw: bool = False  # also rotate every database cloud by a seeded random yaw
    seed: int = 0  # the random yaws, the example picks, and untrained weights
    batch: int = 16  # images / clouds per forward pass (speed and memory only)
    threshold: float = 10.0  # success radius, metres
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    index: str = "chunked"  # top-K search: chunked (NumPy) | faiss (exact flat index, needs faiss-cpu)
    examples: int = 4  # queries drawn for the retrieval-examples figure; 0 = none of the per-model figures
    roll_ks: tuple = (1, 5)  # with random_yaw: view rolls k·Δ whose descriptor change is measured
    roll_clouds: int = 16  # with random_yaw: clouds that measurement uses
    lengths: tuple = ("full",)  # sequence lengths evaluated, each its own row: "full", "third" (Table III)

    def __post_init__(self):
        # A results file holds the rolls as a JSON list; a tuple keeps the config hashable and equal.
        object.__setattr__(self, "roll_ks", tuple(int(k) for k in self.roll_ks))
        object.__setattr__(self, "lengths", tuple(str(v) for v in self.lengths))
        checks = [
            (self.view_stride >= 1, "view_stride must be at least 1"),
            (self.batch >= 1, "batch must be at least 1"),
            (self.threshold > 0, "threshold must be positive"),
            (self.seed >= 0, "seed must be >= 0"),
            (
                self.index in SEARCH_INDEXES,
                f"unknown search index {self.index!r}; choose one of {', '.join(SEARCH_INDEXES)}",
            ),
            (
                self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
                f"device must be auto, cpu, cuda or cuda:N, got {self.device!r}",
            ),
            (self.examples >= 0, "examples must be >= 0"),
            (all(k >= 1 for k in self.roll_ks), "roll_ks must be positive"),
            (self.roll_clouds >= 1, "roll_clouds must be at least 1"),
            (
                len(self.lengths) >= 1
                and all(v in LENGTHS for v in self.lengths)
                and len(set(self.lengths)) == len(self.lengths),
                f"lengths must be distinct values of {', '.join(LENGTHS)}, got {list(self.lengths)}",
            ),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(f"EvalConfig: {msg}")
