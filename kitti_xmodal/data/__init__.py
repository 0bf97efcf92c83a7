"""The torch side of the store: training items, sampling, and label functions other methods reuse."""
from .dataset import XModalDataset
from .labels_from_store import (
    camera_positions,
    far_mask,
    num_views,
    positive_pairs,
    roll_yaw,
    sample_correspondences,
    view_similarity_from_columns,
)
from .sampling import EpochSampler

__all__ = [
    "XModalDataset",
    "EpochSampler",
    "camera_positions",
    "far_mask",
    "num_views",
    "positive_pairs",
    "roll_yaw",
    "sample_correspondences",
    "view_similarity_from_columns",
]
