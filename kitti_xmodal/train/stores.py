"""The stores a run trains on, in one order: each opened once, the dataset built over the opened
stores, then their fingerprint (what config.json and the checkpoint record as ``store``)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..data.config import DataConfig


@dataclasses.dataclass
class TrainingData:
    """What a run reads: the store path(s) as given, the dataset over them, and their fingerprint."""

    paths: Path | list[Path]  # one store, or several (a list of more than one)
    dataset: Any  # XModalDataset, or MultiStoreDataset for several stores
    fingerprint: dict[str, Any]


def store_paths(store) -> Path | list[Path]:
    """One store as a Path; several (a list or tuple of more than one) as a list of Paths."""
    if isinstance(store, (list, tuple)):
        paths = [Path(p) for p in store]
        if not paths:
            raise ValueError("no store given")
        return paths if len(paths) > 1 else paths[0]
    return Path(store)


def training_data(store, model_cfg, data_cfg: DataConfig, seqs: Sequence[str] | None = None) -> TrainingData:
    """Open the store(s) at ``store`` (a path or several), build the training dataset over them
    for the model's input sizes, and fingerprint them; each store is opened once."""
    from ..store import open_store

    paths = store_paths(store)
    opened = [open_store(p) for p in paths] if isinstance(paths, list) else open_store(paths)
    dataset = build_dataset(opened, model_cfg, data_cfg, seqs)
    return TrainingData(paths, dataset, stores_fingerprint(opened, dataset))


def build_dataset(store, model_cfg, data_cfg: DataConfig, seqs: Sequence[str] | None = None):
    """The training dataset of one store (path or opened), or of several (a list of them)."""
    from ..data import XModalDataset

    kw = {
        "image_size": model_cfg.image_size,
        "range_size": model_cfg.range_size,
        "distinct_sequences": bool(getattr(model_cfg, "loss_distinct_sequences", False)),
    }
    if isinstance(store, list):  # several stores (kitti_xmodal.data.multi)
        from ..data.multi import MultiStoreDataset

        return MultiStoreDataset(store, data_cfg, seqs, **kw)
    return XModalDataset(store, data_cfg, seqs, **kw)


def stores_fingerprint(store, dataset) -> dict[str, Any]:
    """`store_fingerprint` of one opened store, or of each of several (``paths`` and ``parts``, in order)."""
    if not isinstance(store, list):
        return store_fingerprint(store, dataset.seqs)
    parts = [store_fingerprint(st, d.seqs) for st, d in zip(store, dataset.parts)]
    return {"path": [p.pop("path") for p in parts], "sequences": list(dataset.seqs), "parts": parts}


def store_fingerprint(store, seqs: Sequence[str]) -> dict[str, Any]:
    """What identifies the training data of an opened store: path, sequences, format version and a
    hash of the store's run signature (its settings and the fingerprints of its inputs)."""
    attrs = dict(store.attrs or {})
    sig = json.dumps(attrs.get("signature"), sort_keys=True, default=str)
    return {
        "path": str(Path(store.path).resolve()),
        "sequences": list(seqs),
        "format_version": attrs.get("format_version"),
        "toolkit_version": attrs.get("toolkit_version"),
        "signature_sha256": hashlib.sha256(sig.encode()).hexdigest()[:16],
    }


def fit_model_to_store(model_cfg, dataset):
    """Record the store's image and range sizes in the model config (its loss rescales by them)."""
    return dataclasses.replace(
        model_cfg, store_image_size=tuple(dataset.stored_image_size), store_range_size=tuple(dataset.stored_range_size)
    )
