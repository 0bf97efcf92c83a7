"""The models an evaluation runs: checkpoints and seeded untrained presets, loaded once, and the
checks that a model fits the store it is evaluated on."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import InputError, XmodalError

if TYPE_CHECKING:
    from ..model.config import ModelConfig

UNTRAINED_PREFIX = "untrained:"


class CheckpointMismatchError(XmodalError, ValueError):
    """A checkpoint's model expects inputs of another shape than the store holds."""


@dataclass
class LoadedModel:
    label: str
    source: str  # checkpoint path or "untrained:<preset>"
    key: str  # content hash: what the descriptor cache is keyed by
    model: Any
    model_cfg: ModelConfig | None  # None: an in-memory model with no recorded sizes (nothing to check)
    meta: dict
    view_width: int | None  # from the training config, None = not recorded


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def config_dict(cfg: ModelConfig | None) -> dict:
    """A model config as the results record it ({} for none)."""
    return {} if cfg is None else cfg.to_dict()


def _split_label(spec_s: str) -> tuple[str | None, str]:
    """``LABEL=PATH`` names a checkpoint in the tables; a bare path is named after its run directory."""
    head, sep, tail = spec_s.partition("=")
    if sep and head and "/" not in head and not head.startswith(UNTRAINED_PREFIX.rstrip(":")):
        return head, tail
    return None, spec_s


def load_model(spec: str | Path, seed: int = 0, device: str = "cpu") -> LoadedModel:
    """A checkpoint path (optionally ``LABEL=PATH``), or ``untrained:<preset>`` for seeded random
    weights (the chance level of the architecture)."""
    label, spec_s = _split_label(str(spec))
    lm = _load_model(spec_s, seed, device)
    if label:
        lm.label = label
    return lm


def _load_model(spec_s: str, seed: int, device: str) -> LoadedModel:
    import torch

    if spec_s.startswith(UNTRAINED_PREFIX):
        from ..model import ModelConfig, build_model

        preset = spec_s[len(UNTRAINED_PREFIX) :]
        try:
            cfg = ModelConfig.preset(preset)
        except (KeyError, ValueError) as exc:
            raise InputError(None, f"--untrained {preset!r}: unknown model preset ({exc})") from None
        torch.manual_seed(seed)
        model = build_model(cfg)
        key = hashlib.sha256(
            json.dumps(
                {"untrained": preset, "seed": seed, "cfg": config_dict(cfg)}, sort_keys=True, default=str
            ).encode()
        ).hexdigest()
        return LoadedModel(f"untrained-{preset}", spec_s, key, model.to(device).eval(), cfg, {}, None)

    path = Path(spec_s)
    if not path.exists():
        raise InputError(path, "checkpoint not found")
    if not path.is_file():
        raise InputError(path, "checkpoint is not a file (give the .pt file inside the run directory)")
    from ..train.checkpoint import load_checkpoint

    try:
        model, model_cfg, meta = load_checkpoint(path)
    except XmodalError:
        raise
    except Exception:  # torch.load raises many types for a file that is not a checkpoint; its text may
        # advise weights_only=False (unsafe), so it is not passed on
        raise InputError(path, "not a readable kitti-xmodal checkpoint") from None
    meta = dict(meta or {})
    vw = (meta.get("train_config") or {}).get("view_width")  # the checkpoint holds TrainConfig.to_dict()
    label = path.parent.name if path.stem in ("last", "final", "best", "checkpoint", "model") else path.stem
    return LoadedModel(
        label, str(path), _sha256(path), model.to(device).eval(), model_cfg, meta, None if vw is None else int(vw)
    )


def load_models(checkpoints: Sequence, seed: int, dev: str) -> list[LoadedModel]:
    """Every checkpoint loaded once, in order, each with a label of its own in the tables."""
    loaded, labels = [], set()
    for spec in checkpoints:
        lm = spec if isinstance(spec, LoadedModel) else load_model(spec, seed=seed, device=dev)
        base, i = lm.label, 2
        while lm.label in labels:
            lm.label, i = f"{base}-{i}", i + 1
        labels.add(lm.label)
        loaded.append(lm)
    return loaded


def check_compatible(lm: LoadedModel, seq_store, view_width: int, view_stride: int) -> None:
    """Refuse a checkpoint whose model was built for other stored sizes than this store holds.

    The model config records the store sizes it was trained on (``store_image_size``,
    ``store_range_size``; the data pipeline resizes from those to the model's input): a model
    from another preset or another store layout would otherwise run on silently rescaled input,
    with its view geometry off.
    """
    cfg = lm.model_cfg
    if cfg is None:
        return
    img = tuple(int(v) for v in seq_store["image"].shape[1:3])
    name = cfg.name
    where = f"store {seq_store.path} sequence {seq_store.name}"
    want_img = tuple(int(v) for v in cfg.store_image_size)
    if want_img != img:
        raise CheckpointMismatchError(
            f"{lm.source}: model (preset {name!r}) was built for stored images {want_img[0]}x{want_img[1]}, "
            f"but {where} holds {img[0]}x{img[1]}; evaluate on a store prepared with the same image settings "
            f"(or train a model for this store)"
        )
    rng = tuple(int(v) for v in seq_store["range"].shape[1:3])
    want_rng = tuple(int(v) for v in cfg.store_range_size)
    if want_rng != rng:
        raise CheckpointMismatchError(
            f"{lm.source}: model (preset {name!r}) was built for range images {want_rng[0]}x{want_rng[1]}, "
            f"but {where} holds {rng[0]}x{rng[1]}; evaluate on a store prepared with "
            f"range.height={want_rng[0]} range.width={want_rng[1]} (or train a model for this store)"
        )
    try:
        cfg.view_geometry(view_width, view_stride)
    except ValueError as exc:
        raise CheckpointMismatchError(f"{lm.source}: {exc} (preset {name!r}); choose another --view-stride") from None


def input_sizes(cfg: ModelConfig | None) -> tuple[tuple[int, int] | None, tuple[int, int] | None]:
    """The model's (image, range) input sizes; None: feed the stored sizes."""
    if cfg is None:
        return None, None
    return (int(cfg.image_size[0]), int(cfg.image_size[1])), (int(cfg.range_size[0]), int(cfg.range_size[1]))


def views_for(lm: LoadedModel, seq_store, view_stride: int) -> tuple[int, int]:
    """(view_width, view_stride) for a checkpoint: its training view width, the test stride.

    A model trained with views as wide as the range image is the single-360°-descriptor baseline:
    it gets one view (stride = W) rather than W/Δ copies of the same panorama; so does the
    single-view LIP-Loc baseline (``method="liploc"``), whose one view is its camera crop.
    """
    w = int(seq_store["range"].shape[2])
    if lm.model_cfg is not None and lm.model_cfg.method == "liploc":
        return w, w  # a single-view method: one descriptor per cloud, of its camera crop
    vw = lm.view_width if lm.view_width is not None else int(seq_store.config.view.width)
    if vw >= w:
        return w, w
    if view_stride < 1 or w % view_stride:
        raise ValueError(f"view stride {view_stride} must divide the range width {w}")
    return vw, view_stride
