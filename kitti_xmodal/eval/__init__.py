"""Evaluation: Recall@N with multi-view matching (recall), descriptors and chunked search (retrieve),
tables, plots and examples (report), and the protocol over checkpoints (run.evaluate)."""

from .config import EvalConfig
from .recall import one_percent_n, rank_clouds, recall_at_n, recall_from_ranking
from .retrieve import random_yaw_shifts, roll_columns, search
from .run import UNTRAINED_PREFIX, CheckpointMismatchError, LoadedModel, evaluate, load_model

__all__ = [
    "evaluate",
    "EvalConfig",
    "load_model",
    "LoadedModel",
    "CheckpointMismatchError",
    "UNTRAINED_PREFIX",
    "recall_at_n",
    "recall_from_ranking",
    "rank_clouds",
    "one_percent_n",
    "search",
    "random_yaw_shifts",
    "roll_columns",
]
