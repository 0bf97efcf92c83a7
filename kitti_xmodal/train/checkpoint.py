"""A training run's checkpoint: its format, writing it, reading it back, and the resume checks.

Checkpoint format (a dict saved with `torch.save`, loadable with ``weights_only=True``):
``format`` = "kitti-xmodal-checkpoint", ``version`` = 1, ``model_config`` (ModelConfig as a
plain dict), ``model`` (state dict), ``optimizer``, ``scheduler``, ``scaler`` (or None),
``step`` (steps done), ``epoch`` (epoch of the next step), ``train_config``, ``store`` (path,
sequences, fingerprints), ``rng`` (torch, CUDA, numpy, python states), ``toolkit_version``,
``model_ema`` (state dict of the weights' exponential moving average, or None when
``ema_decay`` is 0) and ``memory`` (the cloud memory, or None). `load_checkpoint` rebuilds the
model from it for evaluation, from the averaged weights where there are any.
"""

from __future__ import annotations

import io
import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..atomic import replacing
from ..errors import CheckpointError
from ..model.config import tuplify

CKPT_FORMAT = "kitti-xmodal-checkpoint"
CKPT_VERSION = 1

#: Training settings that may change between a run and its resumption without changing what it computes.
RESUME_FREE = frozenset(
    {"epochs", "steps", "num_workers", "cache_chunks", "preload", "log_every", "ckpt_every", "device", "compile"}
)


def _model_api():
    from ..model import ModelConfig, build_model

    return ModelConfig, build_model


def rng_state() -> dict[str, Any]:
    """Every random state a run draws from (torch, CUDA, NumPy, Python), as checkpoint-safe values."""
    st = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": [st[0], torch.from_numpy(st[1].astype(np.int64)), int(st[2]), int(st[3]), float(st[4])],
        "python": random.getstate(),
    }


def set_rng_state(s: dict[str, Any]) -> None:
    """Restore what `rng_state` recorded."""
    torch.set_rng_state(s["torch"])
    if s.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])
    n = s["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]))
    random.setstate(tuplify(s["python"]))


def write_checkpoint(obj: Any, path: Path) -> None:
    """``torch.save`` ``obj`` to ``path`` atomically: a crash mid-write leaves the previous file intact."""
    tmp = path.with_name(path.name + ".tmp")
    # Serialised in memory first: torch's own file writer turns a full disk into a RuntimeError
    # without the reason, while a plain write raises the OSError that names the problem.
    buf = io.BytesIO()
    torch.save(obj, buf)
    with replacing(path, tmp):
        try:
            with open(tmp, "wb") as f:
                f.write(buf.getbuffer())
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror, str(tmp)) from exc


def read_checkpoint(path: Path, map_location="cpu") -> dict[str, Any]:
    """The checkpoint dict at ``path``, checked for its format, version and essential keys.

    Raises CheckpointError for a missing, truncated or foreign file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint there")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception:  # torch raises many types for truncated or foreign files
        # Never pass torch's text on: for a pickle it cannot load safely it advises
        # weights_only=False, which would run whatever code the file holds.
        raise CheckpointError(
            f"{path}: not a readable checkpoint (truncated, damaged, or another kind of file)"
        ) from None
    if not isinstance(ck, dict) or ck.get("format") != CKPT_FORMAT:
        raise CheckpointError(f"{path}: not a kitti-xmodal checkpoint")
    if ck.get("version") != CKPT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format version {ck.get('version')}, this toolkit reads {CKPT_VERSION}"
        )
    for key in ("model_config", "model", "step"):
        if key not in ck:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    return ck


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu", weights: str = "auto"):
    """Rebuild a trained model from a checkpoint.

    Args:
        weights: "auto" (the moving average where the run kept one, else the last weights),
            "last" or "ema" (an error if the run kept no average).
    Returns:
        (model in eval mode, ModelConfig, meta) where meta holds ``step``, ``epoch``,
        ``train_config`` (dict), ``store`` (path, sequences, fingerprints),
        ``toolkit_version`` and ``weights`` ("ema" or "last": which were loaded).
    Raises:
        CheckpointError for a missing, truncated or foreign file, or weights that do not fit
        the recorded model config.
    """
    if weights not in ("auto", "last", "ema"):
        raise ValueError(f"weights must be 'auto', 'last' or 'ema', got {weights!r}")
    ck = read_checkpoint(Path(path), map_location)
    ema = ck.get("model_ema")
    if weights == "ema" and ema is None:
        raise CheckpointError(f"{path}: holds no moving average of the weights (trained with ema_decay=0)")
    use_ema = ema is not None and weights != "last"
    ModelConfig, build_model = _model_api()
    try:
        cfg = ModelConfig.from_dict(ck["model_config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: its model config is not valid here: {exc}") from None
    model = build_model(cfg)
    state = ema if use_ema else ck["model"]
    problem = weights_mismatch(model, state, cfg)
    if problem:
        raise CheckpointError(f"{path}: {problem}")
    model.load_state_dict(state)
    model.to(map_location).eval()
    meta = {k: ck.get(k) for k in ("step", "epoch", "train_config", "store", "toolkit_version")}
    meta["weights"] = "ema" if use_ema else "last"
    return model, cfg, meta


def weights_mismatch(model: nn.Module, state: Any, cfg) -> str | None:
    """One line saying why ``state`` cannot load into ``model`` (built from ``cfg``), or None.

    torch's own message lists every missing and unexpected key (kilobytes for a swapped preset);
    this names the preset the weights belong to where one fits, else counts the differences.
    """
    if not isinstance(state, dict):
        return "holds no state dict of weights"
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    have = {k: tuple(getattr(v, "shape", ())) for k, v in state.items()}
    if want == have:
        return None
    ModelConfig, build_model = _model_api()
    for name in ("tiny", "paper"):
        if name == getattr(cfg, "name", None):
            continue
        try:
            other = build_model(ModelConfig.preset(name)).state_dict()
        except Exception:
            continue
        if {k: tuple(v.shape) for k, v in other.items()} == have:
            return f"holds weights of preset {name!r}, not of the {cfg.name!r} model its config describes"
    missing = sorted(set(want) - set(have))
    extra = sorted(set(have) - set(want))
    shape = sorted(k for k in set(want) & set(have) if want[k] != have[k])
    first = (missing or extra or shape)[0]
    return (
        f"weights do not fit the {getattr(cfg, 'name', '?')!r} model: {len(missing)} missing, {len(extra)} "
        f"unexpected, {len(shape)} of another shape (first: {first!r})"
    )


def comparable(cfg: dict[str, Any]) -> dict[str, Any]:
    """What of a run's config.json must be equal for a resume: model, training settings other than
    `RESUME_FREE`, the store's fingerprint (not its path) and the world size."""
    train = {k: v for k, v in cfg["train"].items() if k not in RESUME_FREE}
    store = {k: v for k, v in cfg["store"].items() if k != "path"}  # a moved store is the same data
    try:  # a run started before a model setting existed recorded no value for it: compare with its default
        model = json.loads(json.dumps(_model_api()[0].from_dict(cfg["model"]).to_dict()))
    except (TypeError, ValueError):
        model = cfg["model"]
    return {"model": model, "train": train, "store": store, "world_size": cfg.get("world_size")}
