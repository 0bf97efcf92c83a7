"""Training settings (paper "Experimental settings"), dumped into every run directory, and how a
run's (model, training) settings resolve from a preset, a config file and ``KEY=VALUE`` overrides.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..config import Bound, at_least, check_bounds, non_negative, positive, raise_problems
from ..data.config import DATA_BOUNDS, DataConfig, data_relations

if TYPE_CHECKING:
    from ..model.config import ModelConfig


@dataclass(frozen=True)
class TrainConfig(DataConfig):
    """Training settings: the data settings of `DataConfig` (``train_cfg.data``) and those of the run."""

    # length: `steps` > 0 wins over `epochs`; an epoch is one pass over the items (per rank)
    epochs: int = 10
    steps: int = 0
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-2  # AdamW's default; the paper gives none
    # "step": lr x lr_gamma every lr_step_epochs epochs (StepLR, the default); "cosine": linear
    # warmup over warmup_steps, then a cosine from lr down to lr x lr_min_ratio at the last step,
    # stepped every step (kitti_xmodal/train/schedule.py)
    lr_schedule: str = "step"
    lr_step_epochs: int = 5  # lr x lr_gamma every this many epochs (StepLR)
    lr_gamma: float = 0.8
    warmup_steps: int = 0  # cosine only
    lr_min_ratio: float = 0.0  # cosine only
    grad_clip: float = 0.0  # 0 = off; max global gradient norm otherwise
    # 0 = off; otherwise the view term also takes, for each image, the memory_k hardest labelled
    # views among the last memory_size clouds of earlier steps (kitti_xmodal/train/memory.py)
    memory_size: int = 0
    memory_k: int = 64
    # under DDP: the view term also takes the clouds the other processes encoded in the same
    # step, labelled as the memory labels its clouds (kitti_xmodal/train/peers.py); the single-view
    # baseline's InfoNCE spans every process's batch instead; one process: refused
    peer_negatives: bool = False
    # with peer_negatives: the gathered descriptors keep their gradients (each process's clouds
    # then also learn from the other processes' images); off: detached, so that only this
    # process's own items learn from them, which broke the multi-view model (docs/experiments.md, E25)
    peer_gradients: bool = True
    # 0 = off; otherwise the checkpoint also holds an exponential moving average of the weights
    # (this decay per step), which evaluation uses: short runs on little data end wherever the
    # last few noisy batches left them, the average smooths that out.
    ema_decay: float = 0.0
    # 0 = off (the paper's joint run); otherwise staged training: from this step on the range
    # branch (its pyramid and xNetVLAD) is frozen and runs without gradients, so the remaining
    # steps train the image branch alone against fixed cloud descriptors, for about 0.7 of a
    # joint step's cost (docs/training.md, "Staged training")
    freeze_range_at: int = 0
    # data: the fields of DataConfig (n_s, view_width, ..., preload, seed) come first; then the loader's
    shuffle: bool = True
    num_workers: int = 0
    # run (and `seed`, a DataConfig field)
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    # "off" | "bf16": autocast to bfloat16 (docs/gpu.md). Applied on CPU too, where it was measured
    # no faster; bfloat16 keeps float32's exponent range, so no loss scaling is needed.
    amp: str = "off"
    compile: bool = False  # torch.compile the step's forward (on CPU it needs a C compiler)
    log_every: int = 1  # CSV row every this many steps
    ckpt_every: int = 100  # steps between checkpoints (one is always written at the end)
    deterministic: bool = False  # torch.use_deterministic_algorithms (slower on GPU)

    def __post_init__(self):
        problems = check_bounds(self, TRAIN_BOUNDS, "train.")
        if not problems:
            if self.epochs == 0 and self.steps == 0:
                problems.append("train.epochs and train.steps are both 0: one must be positive (steps > 0 wins)")
            if self.lr_schedule not in ("step", "cosine"):
                problems.append(f"train.lr_schedule={self.lr_schedule!r} must be 'step' or 'cosine'")
            if self.amp not in ("off", "bf16"):
                problems.append(f"train.amp={self.amp!r} must be 'off' or 'bf16'")
            if not isinstance(self.compile, bool):
                problems.append(f"train.compile={self.compile!r} must be true or false")
            problems += data_relations(self, "train.")
        raise_problems(problems)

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


def resolve_configs(
    preset: str = "tiny",
    config_file: str | Path | None = None,
    assignments: Iterable[str] = (),
    epochs: int | None = None,
    steps: int | None = None,
) -> tuple[ModelConfig, TrainConfig]:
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
    for flag, value in (("--epochs", epochs), ("--steps", steps)):
        if value is not None and value < 1:
            from ..errors import ConfigError

            # steps=0 inside TrainConfig means "train by epochs": a flag of 0 must not turn into that
            raise ConfigError(f"{flag} {value}: must be an integer >= 1")
    if epochs is not None:
        train_cfg = train_cfg.with_overrides([f"epochs={epochs}", "steps=0"])
    if steps is not None:
        train_cfg = train_cfg.with_overrides([f"steps={steps}"])
    return model_cfg, train_cfg


#: The valid range of every numeric TrainConfig setting, checked when a config is made.
TRAIN_BOUNDS: dict[str, Bound] = {
    "epochs": non_negative("0 = train by steps", integer=True),
    "steps": non_negative("0 = train by epochs", integer=True),
    "batch_size": at_least(1),
    "lr": positive(),
    "weight_decay": non_negative(),
    "lr_step_epochs": at_least(1),
    "lr_gamma": Bound(0, 1, lo_open=True),
    "grad_clip": non_negative("0 = off"),
    "warmup_steps": non_negative("steps", integer=True),
    "lr_min_ratio": Bound(0, 1, note="of lr"),
    "memory_size": non_negative("clouds; 0 = off", integer=True),
    "memory_k": non_negative("views per image", integer=True),
    "ema_decay": Bound(0, 1, hi_open=True, note="0 = off"),
    "freeze_range_at": non_negative("step; 0 = never", integer=True),
    **DATA_BOUNDS,
    "num_workers": non_negative(integer=True),
    "log_every": at_least(1),
    "ckpt_every": at_least(1),
}
