"""Evaluation settings (paper "Evaluation"), recorded in every results file under ``config``."""

from __future__ import annotations

from dataclasses import dataclass

from ..config import Bound, Settings, at_least, check_bounds, non_negative, positive, raise_problems
from .retrieve import SEARCH_INDEXES

#: Sequence lengths a run can evaluate (`kitti_xmodal.eval.sequences.length_rows`): the whole sequence, and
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
        # No rolls at all is a choice (no roll measurement), not a roll out of range.
        rules = EVAL_BOUNDS if self.roll_ks else {k: b for k, b in EVAL_BOUNDS.items() if k != "roll_ks"}
        problems = check_bounds(self, rules)
        if not (self.device in ("auto", "cpu") or self.device.startswith("cuda")):
            problems.append(f"device={self.device!r} must be auto, cpu, cuda or cuda:N")
        lengths = self.lengths
        if not (lengths and all(v in LENGTHS for v in lengths) and len(set(lengths)) == len(lengths)):
            problems.append(f"lengths={list(lengths)} must be distinct values of {', '.join(LENGTHS)}")
        raise_problems(problems)


#: The valid range of every EvalConfig setting with one, checked when a config is made.
EVAL_BOUNDS: dict[str, Bound] = {
    "view_stride": at_least(1, "Δ, stored range columns"),
    "seed": non_negative(integer=True),
    "batch": at_least(1, "images / clouds per forward pass"),
    "threshold": positive("success radius, metres"),
    "index": Bound(choices=SEARCH_INDEXES, note="the top-K search"),
    "examples": non_negative("queries of the examples figure; 0 = none", integer=True),
    "roll_ks": at_least(1, "view rolls k·Δ"),
    "roll_clouds": at_least(1),
}
