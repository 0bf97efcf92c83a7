"""Evaluation: Recall@N with multi-view matching (recall), descriptors and the multi-view search
(retrieve), the models (models) and sequences (sequences) evaluated, each model's results entry
(entries), tables, plots and examples (report, figures), and the protocol over checkpoints
(run.evaluate)."""

from .config import EvalConfig
from .models import UNTRAINED_PREFIX, CheckpointMismatchError, LoadedModel, load_model
from .recall import one_percent_n, rank_clouds, recall_at_n, recall_from_ranking
from .retrieve import random_yaw_shifts, roll_columns, search
from .run import evaluate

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
