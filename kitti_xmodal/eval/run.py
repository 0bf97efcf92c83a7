"""`evaluate`: the paper's evaluation protocol over one or more checkpoints, with cached descriptors.

Per sequence and checkpoint:

1. query descriptors of every image and view descriptors of every cloud (frames whose
   ``frame_ok`` is False are left out of both), in batches, cached in ``out_dir/cache``;
2. a chunked top-K search (K = max(50, N of R@1%)), the query's own frame removed;
3. R@1, R@5, R@10, R@1% and the Recall@N curve for N = 1..50;
4. with ``random_yaw``: the same with every database cloud rotated by a seeded random yaw
   (a whole number of range columns, see :func:`kitti_xmodal.eval.retrieve.random_yaw_shifts`),
   and how much view descriptors change under a roll by k·Δ columns (docs/paper-notes.md §10);
5. the speed figure: model milliseconds per query image and per database cloud (all its views).

Positions: a query is at its camera centre (the translation of ``pose`` = T_W_C2); a cloud is at
its LiDAR origin, T_W_C2 · T_C2_L, since it is the cloud, not the image of its frame, that is
retrieved (the two are 0.3 m apart on KITTI, far below the 10 m threshold).

The models are loaded by :mod:`kitti_xmodal.eval.models`, the sequences read by
:mod:`kitti_xmodal.eval.sequences`, each model's entry made by :mod:`kitti_xmodal.eval.entries`
and the tables and lines written by :mod:`kitti_xmodal.eval.report`.
"""

from __future__ import annotations

import functools
import json
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from . import report
from .config import EvalConfig
from .entries import EvalRun, model_entry
from .models import load_models
from .recall import chance_recall
from .report import console_say, json_default, model_line
from .retrieve import _import_faiss, search
from .sequences import CURVE_N, length_key, open_sequences, read_sequence

__all__ = ["evaluate"]


def evaluate(
    store,
    seq: str | Sequence[str],
    checkpoints: Sequence[str | Path],
    out_dir: str | Path,
    config: EvalConfig | None = None,
    *,
    root: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Evaluate checkpoints on sequences of a store; writes results.json, results.md and plots in ``out_dir``.

    Args:
        store: a path or an opened :class:`kitti_xmodal.store.Store`.
        seq: one sequence name or several.
        checkpoints: ``.pt`` paths and/or ``untrained:<preset>`` (seeded random weights), or
            :class:`LoadedModel` objects (an in-memory model; its ``key`` names it in the cache).
        out_dir: where results.json (with the config under ``config``), results.md, the plots,
            the rankings and the descriptor cache go.
        config: the settings (:class:`EvalConfig`; default ``EvalConfig()``).
        root: with ``config.random_yaw``, the KITTI-layout folder the store was prepared from:
            rotate the raw scans by continuous random yaws and project them again, instead of
            rolling the stored range images by whole columns (exact only for column-multiple yaws).
        progress: progress bars and a line per model on stderr.

    Returns: the dict written to ``results.json``.
    """
    cfg = EvalConfig() if config is None else config
    if not checkpoints:
        raise ValueError("give at least one checkpoint (or untrained:<preset>)")
    find = _search_function(cfg.index)
    st, seqs = open_sequences(store, seq)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = EvalRun(cfg, _device(cfg.device), find, out, root, progress, console_say(progress))
    loaded = load_models(checkpoints, cfg.seed, run.dev)
    results = _new_results(cfg, run.dev, st)
    for s in seqs:
        for length in cfg.lengths:
            key = length_key(s, length)
            data = read_sequence(st, s, loaded, cfg.view_stride, length)
            by_model: dict[str, Any] = {}
            for lm in loaded:
                by_model[lm.label] = model_entry(lm, data, run)
                run.say(model_line(lm.label, by_model[lm.label]))
            results["sequences"][key] = by_model
            results["chance"][key] = chance_recall(data.q_pos, data.db_pos, data.fid, data.fid, CURVE_N, cfg.threshold)
            results["lengths"][key] = {
                "sequence": s,
                "length": length,
                "frames": int(len(data.rows)),
                "frame_ids": [int(data.fid[0]), int(data.fid[-1])],
            }
            report.plot_recall_curves(results, out / report.recall_png(key), seq=key)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=json_default))
    (out / "results.md").write_text(report.markdown_table(results) + "\nFigures:\n\n" + report.figure_links(results))
    return results


def _device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def _search_function(index: str):
    if index == "faiss":
        _import_faiss()  # fail before the encoding, not after it
    return functools.partial(search, index=index)


def _new_results(cfg: EvalConfig, dev: str, st) -> dict[str, Any]:
    import torch

    return {
        "config": cfg.to_dict(),
        "settings": {
            "view_stride": cfg.view_stride,
            "random_yaw": cfg.random_yaw,
            "seed": cfg.seed,
            "batch": cfg.batch,
            "threshold": cfg.threshold,
            "index": cfg.index,
            "device": dev,
            "torch_threads": torch.get_num_threads(),
            "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            "store": str(st.path),
        },
        "sequences": {},
        "chance": {},
        "lengths": {},
    }
