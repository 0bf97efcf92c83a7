"""One model's results entry on one sequence: descriptors (cached), search, recall, the
diagnostics (descriptor spread, hubness), the per-model figures and the random-yaw test."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import figures
from .config import EvalConfig
from .models import LoadedModel, config_dict, input_sizes, views_for
from .recall import recall_from_ranking
from .report import file_part
from .retrieve import RotatedScans, encode_clouds, encode_images, random_yaw_angles, random_yaw_shifts, view_roll_change
from .sequences import CURVE_N, SequenceData, _split_name

#: Part of every descriptor cache key: a change of what is cached makes old entries misses.
CACHE_VERSION = 1


@dataclass
class EvalRun:
    """What every model's evaluation shares: the settings, the device, the search, where results go."""

    cfg: EvalConfig
    dev: str
    find: Any  # retrieve.search with the configured index
    out: Path
    root: Path | str | None  # KITTI-layout folder for re-projected random yaws, or None
    progress: bool
    say: Any

    @property
    def cache(self) -> Path:
        return self.out / "cache"


def model_entry(lm: LoadedModel, data: SequenceData, run: EvalRun) -> dict:
    """One model on one sequence: encode (cached), search, recall, diagnostics, examples, random yaw."""
    cfg, dev, progress, cache = run.cfg, run.dev, run.progress, run.cache
    s, n = data.name, len(data.rows)
    vw, vs = views_for(lm, data.store, cfg.view_stride)
    img_size, rng_size = input_sizes(lm.model_cfg)
    run.say(f"[bold]{s}[/] · {lm.label}: {n} images, {n} clouds x {data.width // vs} views (L={vw}, Δ={vs})")
    base_key = {"model": lm.key, **data.store_key, "cache": CACHE_VERSION, "batch": cfg.batch}
    q_desc, q_sec, q_hit = cached(
        cache,
        {**base_key, "what": "query"},
        lambda: encode_images(
            lm.model, data.images, cfg.batch, dev, progress, f"{s} {lm.label}: query images", size=img_size
        ),
    )
    d_desc, d_sec, d_hit = cached(
        cache,
        {**base_key, "what": "db", "vw": vw, "vs": vs},
        lambda: encode_clouds(
            lm.model,
            data.ranges,
            vw,
            vs,
            cfg.batch,
            dev,
            progress=progress,
            description=f"{s} {lm.label}: database clouds",
            size=rng_size,
        ),
    )
    t0 = time.perf_counter()
    idx, sc = run.find(q_desc, d_desc, data.k, data.fid, data.fid)
    search_s = time.perf_counter() - t0
    ns = [m for m in (1, 5, 10) if m <= idx.shape[1]]
    r = recall(idx, data, ns, cfg.threshold)
    entry = {
        "checkpoint": lm.source,
        "model_hash": lm.key[:16],
        "weights": lm.meta.get("weights"),
        "step": lm.meta.get("step"),
        "view_width": vw,
        "view_stride": vs,
        "n_views": data.width // vs,
        "database": n,
        "standard": summary(r),
        "speed": {
            "ms_per_image": 1000 * q_sec,
            "ms_per_cloud": 1000 * d_sec,
            "ms_search_per_query": 1000 * search_s / n,
            "batch": cfg.batch,
            "from_cache": bool(q_hit and d_hit),
        },
        "model_config": config_dict(lm.model_cfg),
    }
    entry["descriptor_spread"] = descriptor_spread(q_desc, d_desc, cfg.seed)
    entry["hubness"] = hubness(idx, n)
    np.savez(
        run.out / f"ranking-{file_part(s)}-{lm.label}.npz", index=idx, score=sc, rows=data.rows, hit_rank=r["hit_rank"]
    )
    if cfg.examples:  # 0: no figures per model (tests, sweeps), only the tables and the recall plot
        entry["examples_png"] = _plot_examples(data, lm.label, idx, sc, q_desc, d_desc, (vw, vs), cfg, run.out)
        entry.update(_plot_distances(data, lm.label, idx, r["hit_rank"], cfg.threshold, run.out))
    if cfg.random_yaw:
        entry.update(random_yaw_entry(lm, data, run, base_key, q_desc, d_desc, (vw, vs), ns, rng_size))
    return entry


def cached(cache_dir: Path, key: dict, compute):
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:24]
    path = cache_dir / f"{key['what']}-{digest}.npz"
    if path.exists():
        with np.load(path) as z:
            return z["desc"], float(z["seconds_per_item"]), True
    desc, seconds = compute()
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, desc=desc, seconds_per_item=np.float64(seconds))
    tmp.replace(path)  # atomic: an interrupted run never leaves a truncated cache entry
    return desc, seconds, False


def summary(r: dict) -> dict:
    # A database smaller than N has no R@N (None), rather than a misleading 100%.
    return {
        "R@1": r["recall"].get(1),
        "R@5": r["recall"].get(5),
        "R@10": r["recall"].get(10),
        "R@1%": r["R@1%"],
        "n_1pct": r["n_1pct"],
        "curve": r["curve"][:CURVE_N],
        "queries": r["queries"],
        "queries_without_positive": r["queries_without_positive"],
    }


def recall(idx: np.ndarray, data: SequenceData, ns: list[int], threshold: float) -> dict:
    return recall_from_ranking(
        idx,
        data.q_pos,
        data.db_pos,
        ns=ns,
        threshold=threshold,
        query_frame_id=data.fid,
        db_frame_id=data.fid,
        db_size=len(data.rows),
    )


def _plot_examples(data: SequenceData, label: str, idx, sc, q_desc, d_desc, views, cfg: EvalConfig, out: Path) -> str:
    n = len(data.rows)
    pick = np.sort(np.random.default_rng(cfg.seed).choice(n, size=min(cfg.examples, n), replace=False))
    name = f"examples-{file_part(data.name)}-{label}.png"
    figures.plot_examples(
        data.images,
        data.ranges,
        pick,
        idx,
        sc,
        data.q_pos,
        data.db_pos,
        cfg.threshold,
        out / name,
        top=3,
        frame_ids=data.fid,
        views=figures.best_views(q_desc, d_desc, pick, idx, 3),
        view_width=views[0],
        view_stride=views[1],
    )
    return name


def _plot_distances(data: SequenceData, label: str, idx, hit_rank, threshold: float, out: Path) -> dict:
    """The map and the histogram of the top-1 distances (``map_png``, ``top1_histogram_png``)."""
    dist = figures.top1_distances(idx, data.q_pos, data.db_pos)
    counted = np.asarray(hit_rank) >= 0  # queries with a cloud in range: those recall counts
    part = f"{file_part(data.name)}-{label}"
    title = f"sequence {data.name}, {label}"
    figures.plot_trajectory_map(data.q_pos, data.db_pos, dist, counted, threshold, out / f"map-{part}.png", title)
    figures.plot_top1_histogram(dist, counted, threshold, out / f"top1-distance-{part}.png", title)
    return {"map_png": f"map-{part}.png", "top1_histogram_png": f"top1-distance-{part}.png"}


def random_yaw_entry(
    lm: LoadedModel,
    data: SequenceData,
    run: EvalRun,
    base_key: dict,
    q_desc,
    d_desc,
    views: tuple[int, int],
    ns: list[int],
    rng_size,
) -> dict:
    """``random_yaw`` (recall with every database cloud rotated) and ``roll_change`` of one model."""
    cfg, dev, root = run.cfg, run.dev, run.root
    (vw, vs), s, n, width = views, data.name, len(data.rows), data.width
    if root is None:
        shifts, yaw_src, method = random_yaw_shifts(n, width, cfg.seed), data.ranges, "column roll"
    else:
        shifts, method = None, "re-projection"
        group, leaf = _split_name(data.store_key["seq"])  # the sequence, not its length key
        yaw_src = RotatedScans(
            root,
            leaf,
            data.fid,
            random_yaw_angles(n, cfg.seed),
            data.store.config.range,
            data.store.config.pair.fov_rule,
            layout=group,
        )
    y_desc, _, _ = cached(
        run.cache,
        {
            **base_key,
            "what": "db-yaw",
            "vw": vw,
            "vs": vs,
            "seed": cfg.seed,
            "method": method,
            "root": None if root is None else str(root),
        },
        lambda: encode_clouds(
            lm.model,
            yaw_src,
            vw,
            vs,
            cfg.batch,
            dev,
            shifts=shifts,
            progress=run.progress,
            size=rng_size,
            description=f"{s} {lm.label}: rotated clouds",
        ),
    )
    yi, _ = run.find(q_desc, y_desc, data.k, data.fid, data.fid)
    ry = recall(yi, data, ns, cfg.threshold)
    sample = np.sort(np.random.default_rng(cfg.seed + 1).choice(n, min(cfg.roll_clouds, n), replace=False))
    if width // vs > 1:
        roll = view_roll_change(
            lm.model,
            np.asarray([data.ranges[i] for i in sample]),
            vw,
            vs,
            ks=cfg.roll_ks,
            batch=cfg.batch,
            device=dev,
            views=d_desc[sample],
            size=rng_size,
        )
    else:
        roll = None
    return {"random_yaw": {**summary(ry), "method": method}, "roll_change": roll}


def descriptor_spread(q_desc: np.ndarray, d_desc: np.ndarray, seed: int, pairs: int = 2000) -> dict:
    """Mean cosine distance between descriptors of random different images / clouds' views.

    A collapsed model (every descriptor nearly the same) ranks by noise; near-zero spread tells
    that apart from a model that is merely wrong, which recall alone cannot.
    """
    rng = np.random.default_rng(seed + 2)
    n = len(q_desc)
    a, b = rng.integers(0, n, pairs), rng.integers(0, n, pairs)
    keep = a != b
    a, b = a[keep], b[keep]
    v = d_desc.reshape(n, -1, d_desc.shape[-1])
    j = rng.integers(0, v.shape[1], len(a))
    return {
        "images": float(np.mean(1.0 - (q_desc[a] * q_desc[b]).sum(-1))) if len(a) else None,
        "views": float(np.mean(1.0 - (v[a, j] * v[b, j]).sum(-1))) if len(a) else None,
    }


def hubness(idx: np.ndarray, n_db: int, n: int = 10, top: int = 5) -> dict:
    """How much a few clouds dominate the top-n lists (idx: (Q, >=n) ranked clouds, -1 = none).

    A model whose scores depend mostly on the cloud rather than on the query puts the same
    "hub" clouds at the top of every list: R@5 and R@10 then fall below the chance level even
    when R@1 rises. ``top_share`` is the share of all top-n slots held by the `top` most frequent
    clouds (about top/n_db for a ranking that does not favour any cloud, 1 when every list is
    the same), ``max_query_share`` the largest share of queries with one cloud in their top n.
    """
    idx = np.asarray(idx)[:, :n]
    hits = idx[idx >= 0]
    if not len(hits):
        return {"n": n, "top": top, "top_share": None, "max_query_share": None, "uniform_share": None}
    counts = np.bincount(hits, minlength=n_db)
    return {
        "n": n,
        "top": top,
        "top_share": float(np.sort(counts)[::-1][:top].sum() / len(hits)),
        "max_query_share": float(counts.max() / len(idx)),
        "uniform_share": min(1.0, top / n_db),
    }
