"""`evaluate`: the paper's evaluation protocol over one or more checkpoints, with cached descriptors.

Per sequence and checkpoint:

1. query descriptors of every image and view descriptors of every cloud (frames whose
   ``frame_ok`` is False are left out of both), in batches, cached in ``out_dir/cache``;
2. a chunked top-K search (K = max(50, N of R@1%)), the query's own frame removed;
3. R@1, R@5, R@10, R@1% and the Recall@N curve for N = 1..50;
4. with ``random_yaw``: the same with every database cloud rotated by a seeded random yaw
   (a whole number of range columns, see :func:`kitti_xmodal.eval.retrieve.random_yaw_shifts`),
   and how much view descriptors change under a roll by k·Δ columns (paper-notes point 10);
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import InputError, StoreError, XmodalError
from . import report
from .recall import chance_recall, one_percent_n, recall_from_ranking
from .retrieve import (SEARCH_INDEXES, RotatedScans, _import_faiss, encode_clouds, encode_images, random_yaw_angles,
                       random_yaw_shifts, search, search_faiss, view_roll_change)

__all__ = ["evaluate", "CheckpointMismatchError", "UNTRAINED_PREFIX", "load_model", "LoadedModel", "check_compatible"]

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
    model_cfg: Any
    meta: dict
    view_width: int | None  # from the training config, None = not recorded


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _cfg_dict(cfg) -> dict:
    if cfg is None:
        return {}
    if hasattr(cfg, "to_dict"):
        return cfg.to_dict()
    import dataclasses

    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    return dict(cfg)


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

        preset = spec_s[len(UNTRAINED_PREFIX):]
        try:
            cfg = ModelConfig.preset(preset)
        except (KeyError, ValueError) as exc:
            raise InputError(None, f"--untrained {preset!r}: unknown model preset ({exc})") from None
        torch.manual_seed(seed)
        model = build_model(cfg)
        key = hashlib.sha256(json.dumps({"untrained": preset, "seed": seed, "cfg": _cfg_dict(cfg)},
                                        sort_keys=True, default=str).encode()).hexdigest()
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
    train_cfg = meta.get("train_config") or {}
    vw = train_cfg.get("view_width") if isinstance(train_cfg, dict) else getattr(train_cfg, "view_width", None)
    label = path.parent.name if path.stem in ("last", "final", "best", "checkpoint", "model") else path.stem
    return LoadedModel(label, str(path), _sha256(path), model.to(device).eval(), model_cfg, meta,
                       None if vw is None else int(vw))


def check_eval_settings(**values) -> None:
    """Refuse evaluation settings outside their range (ConfigError naming each), before any work."""
    from ..config import Bound, at_least, non_negative, positive, raise_problems

    bounds: dict[str, Bound] = {"batch": at_least(1, "images / clouds per forward pass"),
                                "view_stride": at_least(1, "stored range columns"),
                                "threshold": positive("metres"), "examples": non_negative(integer=True),
                                "roll_clouds": at_least(1), "roll_ks": at_least(1)}
    problems = []
    for key, v in values.items():
        b = bounds[key]
        vals = tuple(v) if isinstance(v, (list, tuple)) else (v,)
        if not vals or not all(b.ok(x) for x in vals):
            problems.append(f"{key}={v!r} must be {b.text()}" + (f" ({b.note})" if b.note else ""))
    raise_problems(problems)


def check_compatible(lm: LoadedModel, seq_store, view_width: int, view_stride: int) -> None:
    """Refuse a checkpoint whose model was built for other stored sizes than this store holds.

    The model config records the store sizes it was trained on (``store_image_size``,
    ``store_range_size``; the data pipeline resizes from those to the model's input): a model
    from another preset or another store layout would otherwise run on silently rescaled input,
    with its view geometry off.
    """
    cfg = lm.model_cfg
    img = tuple(int(v) for v in seq_store["image"].shape[1:3])
    width = int(seq_store["range"].shape[2])
    name = getattr(cfg, "name", "?")
    where = f"store {seq_store.path} sequence {seq_store.name}"
    want_img = tuple(int(v) for v in getattr(cfg, "store_image_size", img))
    if want_img != img:
        raise CheckpointMismatchError(
            f"{lm.source}: model (preset {name!r}) was built for stored images {want_img[0]}x{want_img[1]}, "
            f"but {where} holds {img[0]}x{img[1]}; evaluate on a store prepared with the same image settings "
            f"(or train a model for this store)")
    rng = tuple(int(v) for v in seq_store["range"].shape[1:3])
    want_rng = getattr(cfg, "store_range_size", None)
    want_rng = rng if want_rng is None else tuple(int(v) for v in want_rng)
    if want_rng != rng:
        raise CheckpointMismatchError(
            f"{lm.source}: model (preset {name!r}) was built for range images {want_rng[0]}x{want_rng[1]}, "
            f"but {where} holds {rng[0]}x{rng[1]}; evaluate on a store prepared with "
            f"range.height={want_rng[0]} range.width={want_rng[1]} (or train a model for this store)")
    if hasattr(cfg, "view_geometry"):
        try:
            cfg.view_geometry(view_width, view_stride)
        except ValueError as exc:
            raise CheckpointMismatchError(f"{lm.source}: {exc} (preset {name!r}); choose another --view-stride") from None


def _input_sizes(cfg) -> tuple[tuple[int, int] | None, tuple[int, int] | None]:
    def size(name):
        v = getattr(cfg, name, None)
        return None if v is None else (int(v[0]), int(v[1]))

    return size("image_size"), size("range_size")


def _views_for(lm: LoadedModel, seq_store, view_stride: int) -> tuple[int, int]:
    """(view_width, view_stride) for a checkpoint: its training view width, the test stride.

    A model trained with views as wide as the range image is the single-360°-descriptor baseline:
    it gets one view (stride = W) rather than W/Δ copies of the same panorama.
    """
    w = int(seq_store["range"].shape[2])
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
        "R@1": r["recall"].get(1), "R@5": r["recall"].get(5), "R@10": r["recall"].get(10), "R@1%": r["R@1%"],
        "n_1pct": r["n_1pct"], "curve": r["curve"][:CURVE_N], "queries": r["queries"],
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
    view_stride: int = 30,
    random_yaw: bool = False,
    seed: int = 0,
    batch: int = 16,
    threshold: float = 10.0,
    device: str = "auto",
    progress: bool = True,
    examples: int = 4,
    roll_ks: Sequence[int] = (1, 5),
    roll_clouds: int = 16,
    root: str | Path | None = None,
    index: str = "chunked",
) -> dict:
    """Evaluate checkpoints on sequences of a store; writes results.json, results.md and plots in ``out_dir``.

    Args:
        store: a path or an opened :class:`kitti_xmodal.store.Store`.
        seq: one sequence name or several.
        checkpoints: ``.pt`` paths and/or ``untrained:<preset>`` (seeded random weights), or
            :class:`LoadedModel` objects (an in-memory model; its ``key`` names it in the cache).
        view_stride: Δ at test time (30: n_v = W/Δ views per cloud).
        random_yaw / seed: also evaluate with database clouds rotated by seeded random yaws.
        batch: images / clouds per forward pass.
        threshold: success radius, metres.
        root: with ``random_yaw``, the KITTI-layout folder the store was prepared from: rotate
            the raw scans by continuous random yaws and project them again, instead of rolling the
            stored range images by whole columns (exact only for column-multiple yaws).
        index: the top-K search, ``chunked`` (NumPy, :func:`retrieve.search`) or ``faiss`` (an exact
            FAISS flat index, :func:`retrieve.search_faiss`, needs ``faiss-cpu``); same rankings.

    Returns: the dict written to ``results.json``.
    """
    from ..store import open_store

    if not checkpoints:
        raise ValueError("give at least one checkpoint (or untrained:<preset>)")
    check_eval_settings(batch=batch, view_stride=view_stride, threshold=threshold, examples=examples,
                        roll_clouds=roll_clouds, roll_ks=roll_ks)
    if index not in SEARCH_INDEXES:
        raise ValueError(f"unknown search index {index!r}; choose one of {', '.join(SEARCH_INDEXES)}")
    if index == "faiss":
        _import_faiss()  # fail before the encoding, not after it
    find = search_faiss if index == "faiss" else search
    st = open_store(store) if isinstance(store, (str, Path)) else store
    seqs = [seq] if isinstance(seq, str) else list(seq)
    for s in seqs:
        st[s]  # raises StoreError naming the sequences the store holds
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cache = out / "cache"
    dev = _device(device)
    say = _say(progress)

    import torch

    loaded = []
    labels = set()
    for spec in checkpoints:
        lm = spec if isinstance(spec, LoadedModel) else load_model(spec, seed=seed, device=dev)
        base, i = lm.label, 2
        while lm.label in labels:
            lm.label, i = f"{base}-{i}", i + 1
        labels.add(lm.label)
        loaded.append(lm)

    results: dict[str, Any] = {
        "settings": {"view_stride": view_stride, "random_yaw": random_yaw, "seed": seed, "batch": batch,
                     "threshold": threshold, "index": index, "device": dev, "torch_threads": torch.get_num_threads(),
                     "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
                     "store": str(st.path)},
        "sequences": {},
        "chance": {},
    }
    for s in seqs:
        ss = st[s]
        for lm in loaded:
            check_compatible(lm, ss, *_views_for(lm, ss, view_stride))
        ok = np.asarray(ss["frame_ok"][:], dtype=bool)
        rows = np.flatnonzero(ok)
        if len(rows) < 2:
            raise StoreError(f"{st.path}: sequence {s} has {len(rows)} usable frames; need at least 2")
        fid = np.asarray(ss["frame_id"][:])[rows]
        pose = np.asarray(ss["pose"][:])[rows]
        q_pos = pose[:, :3, 3]
        T_C2_L = np.linalg.inv(ss.T_L_C2)
        db_pos = (pose @ T_C2_L)[:, :3, 3]
        width = int(ss["range"].shape[2])
        images = _Rows(ss["image"], rows)
        ranges = _Rows(ss["range"], rows)
        store_key = {"store": str(Path(st.path).resolve()), "seq": s, "fingerprint": ss.attrs.get("fingerprint"),
                     "config": ss.attrs.get("config"), "rows": hashlib.sha256(rows.tobytes()).hexdigest()}
        k = max(CURVE_N, one_percent_n(len(rows)))
        by_model: dict[str, Any] = {}
        for lm in loaded:
            vw, vs = _views_for(lm, ss, view_stride)
            img_size, rng_size = _input_sizes(lm.model_cfg)
            say(f"[bold]{s}[/] · {lm.label}: {len(rows)} images, {len(rows)} clouds x {width // vs} views "
                f"(L={vw}, Δ={vs})")
            base_key = {"model": lm.key, **store_key, "cache": CACHE_VERSION, "batch": batch}
            q_desc, q_sec, q_hit = _cached(cache, {**base_key, "what": "query"}, lambda: encode_images(
                lm.model, images, batch, dev, progress, f"{s} {lm.label}: query images", size=img_size))
            d_desc, d_sec, d_hit = _cached(cache, {**base_key, "what": "db", "vw": vw, "vs": vs}, lambda: encode_clouds(
                lm.model, ranges, vw, vs, batch, dev, progress=progress, description=f"{s} {lm.label}: database clouds",
                size=rng_size))
            t0 = time.perf_counter()
            idx, sc = find(q_desc, d_desc, k, fid, fid)
            search_s = time.perf_counter() - t0
            ns = [n for n in (1, 5, 10) if n <= idx.shape[1]]
            r = recall_from_ranking(idx, q_pos, db_pos, ns=ns, threshold=threshold,
                                    query_frame_id=fid, db_frame_id=fid, db_size=len(rows))
            entry = {
                "checkpoint": lm.source, "model_hash": lm.key[:16], "weights": lm.meta.get("weights"),
                "step": lm.meta.get("step"), "view_width": vw, "view_stride": vs,
                "n_views": width // vs, "database": len(rows), "standard": _summary(r),
                "speed": {"ms_per_image": 1000 * q_sec, "ms_per_cloud": 1000 * d_sec,
                          "ms_search_per_query": 1000 * search_s / len(rows), "batch": batch,
                          "from_cache": bool(q_hit and d_hit)},
                "model_config": _cfg_dict(lm.model_cfg),
            }
            entry["descriptor_spread"] = _spread(q_desc, d_desc, seed)
            entry["hubness"] = hubness(idx, len(rows))
            np.savez(out / f"ranking-{s}-{lm.label}.npz", index=idx, score=sc, rows=rows, hit_rank=r["hit_rank"])
            if examples:
                pick = np.random.default_rng(seed).choice(len(rows), size=min(examples, len(rows)), replace=False)
                report.plot_examples(images, ranges, np.sort(pick), idx, sc, q_pos, db_pos, threshold,
                                     out / f"examples-{s}-{lm.label}.png", top=3, frame_ids=fid)
                entry["examples_png"] = f"examples-{s}-{lm.label}.png"
            if random_yaw:
                if root is None:
                    shifts, yaw_src, method = random_yaw_shifts(len(rows), width, seed), ranges, "column roll"
                else:
                    shifts, method = None, "re-projection"
                    yaw_src = RotatedScans(root, s, fid, random_yaw_angles(len(rows), seed), ss.config.range)
                y_desc, _, _ = _cached(cache, {**base_key, "what": "db-yaw", "vw": vw, "vs": vs, "seed": seed,
                                               "method": method, "root": None if root is None else str(root)},
                                       lambda: encode_clouds(lm.model, yaw_src, vw, vs, batch, dev, shifts=shifts,
                                                             progress=progress, size=rng_size,
                                                             description=f"{s} {lm.label}: rotated clouds"))
                yi, _ = find(q_desc, y_desc, k, fid, fid)
                ry = recall_from_ranking(yi, q_pos, db_pos, ns=ns, threshold=threshold,
                                         query_frame_id=fid, db_frame_id=fid, db_size=len(rows))
                entry["random_yaw"] = {**_summary(ry), "method": method}
                sample = np.sort(np.random.default_rng(seed + 1).choice(len(rows), min(roll_clouds, len(rows)), replace=False))
                if width // vs > 1:
                    entry["roll_change"] = view_roll_change(
                        lm.model, np.asarray([ranges[i] for i in sample]), vw, vs, ks=roll_ks, batch=batch,
                        device=dev, views=d_desc[sample], size=rng_size)
                else:
                    entry["roll_change"] = None
            by_model[lm.label] = entry
            say(_line(lm.label, entry))
        results["sequences"][s] = by_model
        results["chance"][s] = chance_recall(q_pos, db_pos, fid, fid, CURVE_N, threshold)
        report.plot_recall_curves(results, out / f"recall-{s}.png", seq=s)

    (out / "results.json").write_text(json.dumps(results, indent=1, default=_json_default))
    (out / "results.md").write_text(report.markdown_table(results))
    return results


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
    return {"images": float(np.mean(1.0 - (q_desc[a] * q_desc[b]).sum(-1))) if len(a) else None,
            "views": float(np.mean(1.0 - (v[a, j] * v[b, j]).sum(-1))) if len(a) else None}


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
    return {"n": n, "top": top, "top_share": float(np.sort(counts)[::-1][:top].sum() / len(hits)),
            "max_query_share": float(counts.max() / len(idx)), "uniform_share": min(1.0, top / n_db)}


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
                return np.asarray(self.arr[int(sel[0]):int(sel[-1]) + 1])
            return np.asarray(self.arr.get_orthogonal_selection((sel,)))
        return np.asarray(self.arr[int(self.rows[int(i)])])
