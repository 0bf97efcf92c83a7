"""Training settings (paper "Experimental settings"), dumped into every run directory, and how a
run's (model, training) settings resolve from a preset, a config file and ``KEY=VALUE`` overrides.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

from ..config import Settings

if TYPE_CHECKING:
    from ..model.config import ModelConfig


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
            # s = 1 could scale brightness, contrast or saturation to zero: a black or grey image.
            (0 <= self.colour_jitter < 1, "colour_jitter must lie in [0, 1)"),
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


def read_config_file(path: str | Path) -> dict[str, Any]:
    """A JSON or TOML file with a ``model`` and/or a ``train`` section (a run's config.json is one)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such config file")
    text = path.read_text()
    toml = path.suffix.lower() == ".toml"
    try:
        if toml:
            import tomllib

            doc = tomllib.loads(text)
        else:
            doc = json.loads(text)
    except Exception as exc:
        raise ValueError(f"{path}: not valid {'TOML' if toml else 'JSON'} ({exc})") from None
    if not isinstance(doc, dict) or not set(doc) & {"model", "train"}:
        raise ValueError(f"{path}: expected a 'model' and/or 'train' section")
    return doc


def split_assignments(assignments: Iterable[str]) -> tuple[list[str], list[str]]:
    """``KEY=VALUE`` strings -> (model ones, training ones), prefixes removed.

    ``model.KEY`` and ``train.KEY`` say where they go; a bare KEY goes to the training settings
    when it names one of their fields, else to the model.
    """
    train_keys = TrainConfig.field_names()
    m_set, t_set = [], []
    for item in assignments:
        key = item.split("=", 1)[0].strip()
        if key.startswith("model."):
            m_set.append(item.split(".", 1)[1])
        elif key.startswith("train."):
            t_set.append(item.split(".", 1)[1])
        elif key.split(".")[0] in train_keys:
            t_set.append(item)
        else:
            m_set.append(item)
    return m_set, t_set


def resolve_configs(preset: str = "tiny", config_file: str | Path | None = None, assignments: Iterable[str] = (),
                    epochs: int | None = None, steps: int | None = None) -> tuple["ModelConfig", TrainConfig]:
    """(ModelConfig, TrainConfig) of a run, the one resolution `xmodal-train` and the demo share.

    Later wins: the model preset and ``TrainConfig()``'s defaults, the sections of ``config_file``
    (`read_config_file`), the ``assignments`` (`split_assignments`), then ``epochs`` (which sets
    steps to 0) or ``steps``. Raises ValueError naming the bad file, key or value.
    """
    from ..model.config import ModelConfig

    model_cfg = ModelConfig.preset(preset)
    train_cfg = TrainConfig()
    if config_file is not None:
        doc = read_config_file(config_file)
        if "model" in doc:
            model_cfg = ModelConfig.from_dict({**model_cfg.to_dict(), **doc["model"]})
        if "train" in doc:
            train_cfg = TrainConfig.from_dict({**train_cfg.to_dict(), **doc["train"]})
    m_set, t_set = split_assignments(assignments)
    model_cfg = model_cfg.with_overrides(m_set)
    train_cfg = train_cfg.with_overrides(t_set)
    if epochs is not None and steps is not None:
        raise ValueError("give --epochs or --steps, not both")
    if epochs is not None:
        train_cfg = train_cfg.with_overrides([f"epochs={epochs}", "steps=0"])
    if steps is not None:
        train_cfg = train_cfg.with_overrides([f"steps={steps}"])
    return model_cfg, train_cfg
