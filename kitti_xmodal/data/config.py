"""What a training item is made of: the settings `XModalDataset` reads (`DataConfig`).

`kitti_xmodal.train.config.TrainConfig` extends it, so these settings keep their flat names in a
run's ``config.json`` and on the command line (``--set train.yaw_roll=true``); a run hands its
datasets ``train_cfg.data``, these fields alone.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from ..config import Bound, Settings, at_least, check_bounds, non_negative, positive, raise_problems


@dataclass(frozen=True)
class DataConfig(Settings):
    n_s: int = 512  # sampled pixel correspondences per item
    view_width: int = 200  # L, in columns of the stored range image
    view_stride: int = 10  # Δ at training time, in stored columns (testing uses 30)
    positive_distance: float = 3.0  # τd+, metres
    far_distance: float = 20.0  # τd-, metres
    include_self: bool = True  # whether (t1, t1) is a positive
    require_far: bool = True  # keep only images with a cloud of their own sequence beyond τd- (the scene term's t3)
    yaw_roll: bool = False  # rotate clouds t2/t3 by random multiples of the view stride (XModalDataset)
    mirror: bool = False  # mirror half the items left-right, image and clouds together (XModalDataset)
    colour_jitter: float = (
        0.0  # strength of random brightness/contrast/saturation/white balance (XModalDataset); 0 = off
    )
    splice: float = 0.0  # probability of an item spliced from column strips of several frames (XModalDataset); 0 = off
    splice_pieces: int = 2  # frames per spliced item
    min_correspondences: int = 16  # positives need this many stored correspondences
    limit: int = 0  # 0 = all items; otherwise the first `limit` (a fixed small subset)
    cache_chunks: int = 4  # decoded store chunks kept per array and worker (speed/memory only)
    preload: bool = (
        False  # hold the arrays items read whole in memory, per loader process (speed/memory only; XModalDataset)
    )
    seed: int = 0  # items depend on (seed, epoch, index) only; training seeds its weights and sampler with it too

    def __post_init__(self):
        problems = check_bounds(self, DATA_BOUNDS, "data.")
        raise_problems(problems or data_relations(self, "data."))

    @property
    def data(self) -> DataConfig:
        """These settings alone, as a `DataConfig` (of a `TrainConfig`: without its training fields)."""
        if type(self) is DataConfig:
            return self
        return DataConfig(**{f.name: getattr(self, f.name) for f in fields(DataConfig)})


def data_relations(cfg: DataConfig, prefix: str) -> list[str]:
    """Problems between settings that are each in range (`DATA_BOUNDS`), one line each."""
    if cfg.far_distance > cfg.positive_distance:
        return []
    return [f"{prefix}positive_distance={cfg.positive_distance} must be below {prefix}far_distance={cfg.far_distance}"]


#: The valid range of every numeric DataConfig setting, checked when a config is made.
DATA_BOUNDS: dict[str, Bound] = {
    "n_s": at_least(1, "correspondences per item"),
    "view_width": at_least(1, "stored columns"),
    "view_stride": at_least(1, "stored columns"),
    "positive_distance": positive("τd+, metres"),
    "far_distance": positive("τd-, metres"),
    "colour_jitter": Bound(0, 1, hi_open=True, note="0 = off"),
    "splice": Bound(0, 1, note="a probability"),
    "splice_pieces": at_least(2),
    "min_correspondences": non_negative(integer=True),
    "limit": non_negative("0 = all items", integer=True),
    "cache_chunks": non_negative(integer=True),
    "seed": non_negative(integer=True),
}
