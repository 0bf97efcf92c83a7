"""Training settings (paper "Experimental settings"), dumped into every run directory."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..config import Settings


@dataclass(frozen=True)
class TrainConfig(Settings):
    # length: `steps` > 0 wins over `epochs`; an epoch is one pass over the items (per rank)
    epochs: int = 10
    steps: int = 0
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-2  # AdamW's default; the paper gives none
    lr_step_epochs: int = 5  # lr x lr_gamma every this many epochs (StepLR)
    lr_gamma: float = 0.8
    grad_clip: float = 0.0  # 0 = off; max global gradient norm otherwise
    # 0 = off; otherwise the checkpoint also holds an exponential moving average of the weights
    # (this decay per step), which evaluation uses: short runs on little data end wherever the
    # last few noisy batches left them, the average smooths that out.
    ema_decay: float = 0.0
    # data
    n_s: int = 512  # sampled pixel correspondences per item
    view_width: int = 200  # L, in columns of the stored range image
    view_stride: int = 10  # Δ at training time, in stored columns (testing uses 30)
    positive_distance: float = 3.0  # τd+, metres
    far_distance: float = 20.0  # τd-, metres
    include_self: bool = True  # whether (t1, t1) is a positive
    yaw_roll: bool = False  # rotate clouds t2/t3 by random multiples of the view stride (XModalDataset)
    mirror: bool = False  # mirror half the items left-right, image and clouds together (XModalDataset)
    colour_jitter: float = 0.0  # strength of random brightness/contrast/saturation/white balance (XModalDataset); 0 = off
    splice: float = 0.0  # probability of an item spliced from column strips of several frames (XModalDataset); 0 = off
    splice_pieces: int = 2  # frames per spliced item
    min_correspondences: int = 16  # positives need this many stored correspondences
    limit: int = 0  # 0 = all items; otherwise the first `limit` (a fixed small subset)
    shuffle: bool = True
    num_workers: int = 0
    cache_chunks: int = 4  # decoded store chunks kept per array and worker (speed/memory only)
    preload: bool = False  # hold the arrays items read whole in memory, per loader process (speed/memory only; XModalDataset)
    # run
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    # "off" | "bf16": autocast to bfloat16 (docs/gpu.md). Applied on CPU too, where it was measured
    # no faster; bfloat16 keeps float32's exponent range, so no loss scaling is needed.
    amp: str = "off"
    compile: bool = False  # torch.compile the step's forward (on CPU it needs a C compiler)
    log_every: int = 1  # CSV row every this many steps
    ckpt_every: int = 100  # steps between checkpoints (one is always written at the end)
    deterministic: bool = False  # torch.use_deterministic_algorithms (slower on GPU)

    def __post_init__(self):
        checks = [
            (self.epochs >= 0 and self.steps >= 0 and (self.epochs > 0 or self.steps > 0), "epochs or steps must be positive"),
            (self.batch_size > 0, "batch_size must be positive"),
            (self.lr > 0, "lr must be positive"),
            (self.lr_step_epochs > 0, "lr_step_epochs must be positive"),
            (0 < self.lr_gamma <= 1, "lr_gamma must lie in (0, 1]"),
            (0 <= self.ema_decay < 1, "ema_decay must lie in [0, 1)"),
            (self.n_s > 0, "n_s must be positive"),
            (0 <= self.splice <= 1, "splice must lie in [0, 1]"),
            (self.splice_pieces >= 2, "splice_pieces must be at least 2"),
            (self.view_width > 0 and self.view_stride > 0, "view_width and view_stride must be positive"),
            (self.far_distance > self.positive_distance > 0, "need 0 < positive_distance < far_distance"),
            (self.num_workers >= 0, "num_workers must be >= 0"),
            (self.cache_chunks >= 0, "cache_chunks must be >= 0"),
            (self.limit >= 0, "limit must be >= 0"),
            (self.amp in ("off", "bf16"), f"amp must be 'off' or 'bf16', got {self.amp!r}"),
            (isinstance(self.compile, bool), f"compile must be true or false, got {self.compile!r}"),
            (self.log_every > 0 and self.ckpt_every > 0, "log_every and ckpt_every must be positive"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"TrainConfig: {msg}")

    @classmethod
    def field_names(cls) -> set[str]:
        return {f.name for f in dataclasses.fields(cls)}
