"""Label statistics of a finished store: what `xmodal-info` reports beyond the layout.

Every figure is over the pairs (t1, t2) with t1 != t2 whose two frames are both usable
(``frame_ok``): a frame's own cloud is a trivial match, and a skipped frame has no labels.
"Best view" is the view with the largest S at the store's view setting (L = ``view.width``,
Δ = ``view.stride``). The rules are documented in docs/cli.md.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: τs+ of the view loss (the paper's setting, ModelConfig.view_thresholds): a view with S >= this is a positive.
TAU_S_POS = 0.6
#: Pairs whose KITTI frame numbers differ by more than this are revisits (10 s at 10 Hz): the car
#: came back to a place rather than still driving through it.
REVISIT_FRAMES = 100
#: Distance bands of the best-view S table, metres between the camera centres; [lo, hi).
DISTANCE_BANDS = ((0.0, 3.0), (3.0, 10.0), (10.0, 20.0))


def summary(values: np.ndarray) -> dict[str, Any]:
    """count, mean, median, min, max of a 1-D array (None for an empty one)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        return {"count": 0, "mean": None, "median": None, "min": None, "max": None}
    return {
        "count": int(v.size),
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "min": float(v.min()),
        "max": float(v.max()),
    }


def best_view_similarity(seq, view_width: int, stride: int, rows_per_read: int) -> np.ndarray:
    """max over the views (L, Δ) of S, per pair, from ``visible_columns`` (Eq. 9).

    Derived rather than read from ``view_similarity`` so that any view setting can be asked for;
    at the stored setting the two agree. One chunk of rows at a time bounds the memory.
    """
    n = seq.n_pairs
    out = np.zeros(n, dtype=np.float32)
    step = max(1, int(rows_per_read))
    for a in range(0, n, step):
        s = seq.views(slice(a, min(n, a + step)), view_width, stride)
        out[a : a + step] = s.max(axis=1) if s.shape[1] else 0.0
    return out


def sequence_stats(
    seq,
    tau_pos: float = TAU_S_POS,
    revisit_frames: int = REVISIT_FRAMES,
    bands: tuple[tuple[float, float], ...] = DISTANCE_BANDS,
) -> dict[str, Any]:
    """The statistics of one prepared sequence (a ``SequenceStore``) as plain JSON-ready values."""
    g = seq.group
    cfg = seq.config
    frame_ok = np.asarray(g["frame_ok"][:], dtype=bool)
    frame_id = np.asarray(g["frame_id"][:], dtype=np.int64)
    pairs = np.asarray(g["pairs"][:], dtype=np.int64).reshape(-1, 2)
    dist = np.asarray(g["pair_distance"][:], dtype=np.float64)
    best = best_view_similarity(seq, cfg.view.width, cfg.view.stride, cfg.pairs_per_block).astype(np.float64)
    t1, t2 = pairs[:, 0], pairs[:, 1]
    used = (t1 != t2) & frame_ok[t1] & frame_ok[t2]
    positive = used & (best >= tau_pos)

    per_image = np.bincount(t1[positive], minlength=len(frame_ok))[frame_ok]
    gap = np.abs(frame_id[t1] - frame_id[t2])
    revisit = used & (gap > revisit_frames)

    corr_pair = np.asarray(g["corr_pair"][:], dtype=np.int64)
    corr_count = np.asarray(g["corr_count"][:], dtype=np.int64)
    corr_used = used[corr_pair] if len(corr_pair) else np.zeros(0, dtype=bool)
    counts = corr_count[corr_used]

    band_rows = []
    for k, (lo, hi) in enumerate(bands):
        last = k == len(bands) - 1
        in_band = used & (dist >= lo) & ((dist <= hi) if last else (dist < hi))
        s = best[in_band]
        band_rows.append(
            {"band_m": [lo, hi], **summary(s), "positive_fraction": float((s >= tau_pos).mean()) if s.size else None}
        )
    return {
        "frames": int(len(frame_ok)),
        "frames_ok": int(frame_ok.sum()),
        "pairs": int(used.sum()),
        "positives": int(positive.sum()),
        "positives_per_image": {**summary(per_image), "images_without_positive": int((per_image == 0).sum())},
        "revisit_pairs": {
            "pairs": int(revisit.sum()),
            "positives": int((revisit & positive).sum()),
            "images": int(len(np.unique(t1[revisit]))),
        },
        "correspondences_per_pair": {
            **summary(counts),
            "at_cap": int((counts >= cfg.pair.corr_cap).sum()),
            "cap": int(cfg.pair.corr_cap),
        },
        "best_view_similarity_by_distance": band_rows,
        "views": {"width": int(cfg.view.width), "stride": int(cfg.view.stride)},
    }


def store_stats(store, **kw) -> dict[str, Any]:
    """``sequence_stats`` of every sequence of an opened ``Store``, with the rules they used."""
    rules = {
        "tau_s_pos": kw.get("tau_pos", TAU_S_POS),
        "revisit_frames": kw.get("revisit_frames", REVISIT_FRAMES),
        "distance_bands_m": [list(b) for b in kw.get("bands", DISTANCE_BANDS)],
    }
    return {"rules": rules, "sequences": {seq.name: sequence_stats(seq, **kw) for seq in store}}
