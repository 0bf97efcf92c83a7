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
"""

from __future__ import annotations

import hashlib
import json
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import InputError, StoreError, XmodalError
from . import figures, report
from .config import EvalConfig
from .recall import chance_recall, one_percent_n, recall_from_ranking
from .report import file_part
from .retrieve import (
    RotatedScans,
    _import_faiss,
    encode_clouds,
    encode_images,
    random_yaw_angles,
    random_yaw_shifts,
    search,
    search_faiss,
    view_roll_change,
)

if TYPE_CHECKING:
    from ..model.config import ModelConfig

__all__ = [
    "evaluate",
    "EvalConfig",
    "CheckpointMismatchError",
    "UNTRAINED_PREFIX",
    "load_model",
    "LoadedModel",
    "check_compatible",
]

UNTRAINED_PREFIX = "untrained:"
CURVE_N = 50
CACHE_VERSION = 1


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


def _cfg_dict(cfg: ModelConfig | None) -> dict:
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
            json.dumps({"untrained": preset, "seed": seed, "cfg": _cfg_dict(cfg)}, sort_keys=True, default=str).encode()
        ).hexdigest()
        return LoadedModel(f"untrained-{preset}", spec_s, key, model.to(device).eval(), cfg, {}, None)

    path = Path(spec_s)
    if not path.exists():
        raise InputError(path, "checkpoint not found")
    if not path.is_file():
        raise InputError(path, "checkpoint is not a file (give the .pt file inside the run directory)")
    from ..train.loop import load_checkpoint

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


def _input_sizes(cfg: ModelConfig | None) -> tuple[tuple[int, int] | None, tuple[int, int] | None]:
    """The model's (image, range) input sizes; None: feed the stored sizes."""
    if cfg is None:
        return None, None
    return (int(cfg.image_size[0]), int(cfg.image_size[1])), (int(cfg.range_size[0]), int(cfg.range_size[1]))


def _views_for(lm: LoadedModel, seq_store, view_stride: int) -> tuple[int, int]:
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


def _cached(cache_dir: Path, key: dict, compute):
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


def _summary(r: dict) -> dict:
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


def _device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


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
    st, seqs = _open_sequences(store, seq)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = _EvalRun(cfg, _device(cfg.device), find, out, root, progress, _say(progress))
    loaded = _load_models(checkpoints, cfg.seed, run.dev)
    results = _new_results(cfg, run.dev, st)
    for s in seqs:
        for length in cfg.lengths:
            key = length_key(s, length)
            data = _read_sequence(st, s, loaded, cfg.view_stride, length)
            by_model: dict[str, Any] = {}
            for lm in loaded:
                by_model[lm.label] = _evaluate_model(lm, data, run)
                run.say(_line(lm.label, by_model[lm.label]))
            results["sequences"][key] = by_model
            results["chance"][key] = chance_recall(data.q_pos, data.db_pos, data.fid, data.fid, CURVE_N, cfg.threshold)
            results["lengths"][key] = {
                "sequence": s,
                "length": length,
                "frames": int(len(data.rows)),
                "frame_ids": [int(data.fid[0]), int(data.fid[-1])],
            }
            report.plot_recall_curves(results, out / report.recall_png(key), seq=key)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=_json_default))
    (out / "results.md").write_text(report.markdown_table(results) + "\nFigures:\n\n" + report.figure_links(results))
    return results


def _search_function(index: str):
    if index == "faiss":
        _import_faiss()  # fail before the encoding, not after it
        return search_faiss
    return search


def _open_sequences(store, seq: str | Sequence[str]):
    from ..store import open_store

    st = open_store(store) if isinstance(store, (str, Path)) else store
    seqs = [seq] if isinstance(seq, str) else list(seq)
    for s in seqs:
        st[s]  # raises StoreError naming the sequences the store holds
    return st, seqs


def _load_models(checkpoints: Sequence, seed: int, dev: str) -> list[LoadedModel]:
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


@dataclass
class _EvalRun:
    """What every model's evaluation shares: the settings, the device, the search, where results go."""

    cfg: EvalConfig
    dev: str
    find: Any  # search or search_faiss
    out: Path
    root: Path | str | None  # KITTI-layout folder for re-projected random yaws, or None
    progress: bool
    say: Any

    @property
    def cache(self) -> Path:
        return self.out / "cache"


@dataclass
class _Sequence:
    """One sequence's usable frames (``frame_ok``), their positions, and lazy row views of its arrays."""

    name: str
    store: Any  # the sequence group
    rows: np.ndarray  # store rows of the usable frames
    fid: np.ndarray  # their frame ids
    q_pos: np.ndarray  # (n, 3) camera centres: where queries are
    db_pos: np.ndarray  # (n, 3) LiDAR origins: where clouds are
    width: int  # stored range columns
    images: _Rows
    ranges: _Rows
    store_key: dict  # what the descriptor cache is keyed by, besides the model
    k: int  # results kept per query


def schema_split(name: str) -> tuple[str, str]:
    from ..store.schema import split_name

    return split_name(name)


def length_key(seq: str, length: str) -> str:
    """The results key of a sequence at a length: ``00`` (full), ``kitti360/0000@third``."""
    return seq if length == "full" else f"{seq}@{length}"


def length_rows(n_frames: int, length: str) -> np.ndarray:
    """Store rows a length keeps: every row (``full``), or the first third in recording order
    (``third``: rows 0 .. ceil(N/3) - 1, the frames with the smallest frame numbers; database and
    queries alike). A prefix, not a seeded sample: the shorter drive is a drive, with its own
    revisits and its own stretch of road, and anyone can rebuild it from the frame ids."""
    if length == "full":
        return np.arange(n_frames)
    if length == "third":
        return np.arange((n_frames + 2) // 3)
    raise ValueError(f"unknown length {length!r}")


def _read_sequence(st, s: str, loaded: list[LoadedModel], view_stride: int, length: str = "full") -> _Sequence:
    ss = st[s]
    for lm in loaded:
        check_compatible(lm, ss, *_views_for(lm, ss, view_stride))
    ok = np.asarray(ss["frame_ok"][:], dtype=bool)
    keep = np.zeros(len(ok), bool)
    keep[length_rows(len(ok), length)] = True
    rows = np.flatnonzero(ok & keep)
    if len(rows) < 2:
        raise StoreError(f"{st.path}: sequence {s} has {len(rows)} usable frames ({length} length); need at least 2")
    fid = np.asarray(ss["frame_id"][:])[rows]
    pose = np.asarray(ss["pose"][:])[rows]
    T_C2_L = np.linalg.inv(ss.T_L_C2)
    store_key = {
        "store": str(Path(st.path).resolve()),
        "seq": s,
        "fingerprint": ss.attrs.get("fingerprint"),
        "config": ss.attrs.get("config"),
        "rows": hashlib.sha256(rows.tobytes()).hexdigest(),
    }
    return _Sequence(
        length_key(s, length),
        ss,
        rows,
        fid,
        pose[:, :3, 3],
        (pose @ T_C2_L)[:, :3, 3],
        int(ss["range"].shape[2]),
        _Rows(ss["image"], rows),
        _Rows(ss["range"], rows),
        store_key,
        max(CURVE_N, one_percent_n(len(rows))),
    )


def _evaluate_model(lm: LoadedModel, data: _Sequence, run: _EvalRun) -> dict:
    """One model on one sequence: encode (cached), search, recall, diagnostics, examples, random yaw."""
    cfg, dev, progress, cache = run.cfg, run.dev, run.progress, run.cache
    s, n = data.name, len(data.rows)
    vw, vs = _views_for(lm, data.store, cfg.view_stride)
    img_size, rng_size = _input_sizes(lm.model_cfg)
    run.say(f"[bold]{s}[/] · {lm.label}: {n} images, {n} clouds x {data.width // vs} views (L={vw}, Δ={vs})")
    base_key = {"model": lm.key, **data.store_key, "cache": CACHE_VERSION, "batch": cfg.batch}
    q_desc, q_sec, q_hit = _cached(
        cache,
        {**base_key, "what": "query"},
        lambda: encode_images(
            lm.model, data.images, cfg.batch, dev, progress, f"{s} {lm.label}: query images", size=img_size
        ),
    )
    d_desc, d_sec, d_hit = _cached(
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
    r = _recall(idx, data, ns, cfg.threshold)
    entry = {
        "checkpoint": lm.source,
        "model_hash": lm.key[:16],
        "weights": lm.meta.get("weights"),
        "step": lm.meta.get("step"),
        "view_width": vw,
        "view_stride": vs,
        "n_views": data.width // vs,
        "database": n,
        "standard": _summary(r),
        "speed": {
            "ms_per_image": 1000 * q_sec,
            "ms_per_cloud": 1000 * d_sec,
            "ms_search_per_query": 1000 * search_s / n,
            "batch": cfg.batch,
            "from_cache": bool(q_hit and d_hit),
        },
        "model_config": _cfg_dict(lm.model_cfg),
    }
    entry["descriptor_spread"] = _spread(q_desc, d_desc, cfg.seed)
    entry["hubness"] = hubness(idx, n)
    np.savez(
        run.out / f"ranking-{file_part(s)}-{lm.label}.npz", index=idx, score=sc, rows=data.rows, hit_rank=r["hit_rank"]
    )
    if cfg.examples:  # 0: no figures per model (tests, sweeps), only the tables and the recall plot
        entry["examples_png"] = _plot_examples(data, lm.label, idx, sc, q_desc, d_desc, (vw, vs), cfg, run.out)
        entry.update(_plot_distances(data, lm.label, idx, r["hit_rank"], cfg.threshold, run.out))
    if cfg.random_yaw:
        entry.update(_random_yaw_entry(lm, data, run, base_key, q_desc, d_desc, (vw, vs), ns, rng_size))
    return entry


def _recall(idx: np.ndarray, data: _Sequence, ns: list[int], threshold: float) -> dict:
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


def _plot_examples(data: _Sequence, label: str, idx, sc, q_desc, d_desc, views, cfg: EvalConfig, out: Path) -> str:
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


def _plot_distances(data: _Sequence, label: str, idx, hit_rank, threshold: float, out: Path) -> dict:
    """The map and the histogram of the top-1 distances (``map_png``, ``top1_histogram_png``)."""
    dist = figures.top1_distances(idx, data.q_pos, data.db_pos)
    counted = np.asarray(hit_rank) >= 0  # queries with a cloud in range: those recall counts
    part = f"{file_part(data.name)}-{label}"
    title = f"sequence {data.name}, {label}"
    figures.plot_trajectory_map(data.q_pos, data.db_pos, dist, counted, threshold, out / f"map-{part}.png", title)
    figures.plot_top1_histogram(dist, counted, threshold, out / f"top1-distance-{part}.png", title)
    return {"map_png": f"map-{part}.png", "top1_histogram_png": f"top1-distance-{part}.png"}


def _random_yaw_entry(
    lm: LoadedModel,
    data: _Sequence,
    run: _EvalRun,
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
        group, leaf = schema_split(data.store_key["seq"])  # the sequence, not its length key
        yaw_src = RotatedScans(
            root,
            leaf,
            data.fid,
            random_yaw_angles(n, cfg.seed),
            data.store.config.range,
            data.store.config.pair.fov_rule,
            layout=group,
        )
    y_desc, _, _ = _cached(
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
    ry = _recall(yi, data, ns, cfg.threshold)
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
    return {"random_yaw": {**_summary(ry), "method": method}, "roll_change": roll}


def _spread(q_desc: np.ndarray, d_desc: np.ndarray, seed: int, pairs: int = 2000) -> dict:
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


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _pc(v) -> str:
    return "–" if v is None or v != v else f"{100 * v:.1f}"


def _line(label: str, e: dict) -> str:
    st = e["standard"]
    txt = f"  {label}: R@1 {_pc(st['R@1'])}  R@5 {_pc(st['R@5'])}  R@10 {_pc(st['R@10'])}  R@1% {_pc(st['R@1%'])}"
    if "random_yaw" in e:
        y = e["random_yaw"]
        txt += f"  | random yaw R@1 {_pc(y['R@1'])}  R@1% {_pc(y['R@1%'])}"
    sp = e["speed"]
    return txt + f"  | {sp['ms_per_image']:.1f} ms/image, {sp['ms_per_cloud']:.1f} ms/cloud"


def _say(progress: bool):
    if not progress:
        return lambda *_: None
    from rich.console import Console

    c = Console(stderr=True)
    return c.print


class _Rows:
    """Rows ``rows`` of a zarr array, read in contiguous runs (slices) when they are contiguous."""

    def __init__(self, arr, rows: np.ndarray):
        self.arr, self.rows = arr, rows
        self.contiguous = bool(len(rows)) and bool(np.all(np.diff(rows) == 1))
        self.shape = (len(rows),) + tuple(arr.shape[1:])

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, i):
        if isinstance(i, slice):
            sel = self.rows[i]
            if self.contiguous and len(sel):
                return np.asarray(self.arr[int(sel[0]) : int(sel[-1]) + 1])
            return np.asarray(self.arr.get_orthogonal_selection((sel,)))
        return np.asarray(self.arr[int(self.rows[int(i)])])
