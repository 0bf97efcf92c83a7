"""The torch side of the store: training items, sampling, and label functions other methods reuse."""

from .adapters import FrameDataset, PairDataset, camera_columns
from .dataset import XModalDataset
from .labels_from_store import (
    camera_positions,
    draw_correspondence_anchors,
    far_mask,
    mirror_pair,
    num_views,
    positive_pairs,
    range_column_of_image_column,
    roll_yaw,
    splice_frames,
    view_similarity_from_columns,
)
from .sampling import EpochSampler, PositiveNegativeSampler

__all__ = [
    "XModalDataset",
    "FrameDataset",
    "PairDataset",
    "camera_columns",
    "EpochSampler",
    "PositiveNegativeSampler",
    "camera_positions",
    "far_mask",
    "num_views",
    "mirror_pair",
    "positive_pairs",
    "range_column_of_image_column",
    "roll_yaw",
    "draw_correspondence_anchors",
    "splice_frames",
    "view_similarity_from_columns",
]
