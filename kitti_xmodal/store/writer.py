"""Writing the label store: init (driver), one block per work unit (workers), finalise (driver).

Who writes what is the whole safety story of the store:

- the driver creates every array and writes the arrays it alone knows (frame ids, poses, pairs,
  the pair <-> correspondence index) *before* any worker starts on them;
- a worker writes only the chunks of its own block and then that block's done-mask element
  (each element is its own chunk), never attributes;
- the driver writes attributes, then the completion flag, then consolidated metadata, last.

A run killed at any point therefore leaves either a store whose done-masks say exactly which
blocks to redo, or a finished one; never a store that says it is complete but is not.
"""

from __future__ import annotations

import json
import shutil
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from .. import __version__ as TOOLKIT_VERSION
from ..config import PrepConfig
from ..errors import StoreError, StoreInputError
from . import inventory, schema, shards


@contextmanager
def quiet_consolidated():
    """zarr warns on every consolidated open that v3 has no formal spec for it yet; we rely on it
    only as the "finished" marker and a fast open, and say so in data_spec.md."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")
        yield


def _is_zarr_dir(path: Path) -> bool:
    return (path / "zarr.json").is_file() or (path / ".zgroup").is_file()


def read_root_attrs(path: Path) -> dict[str, Any] | None:
    """Root attributes straight from ``zarr.json`` (no consolidated copy), or None if no store."""
    meta = path / "zarr.json"
    if not meta.is_file():
        return None
    try:
        return json.loads(meta.read_text()).get("attributes", {}) or {}
    except (OSError, json.JSONDecodeError, AttributeError) as exc:
        raise StoreInputError(
            f"{meta}: unreadable store metadata ({exc}); the root records the run (settings, inputs) and cannot "
            f"be rebuilt: delete {path} and prepare it again with xmodal-prep"
        ) from None


def lost_root_message(path: Path) -> str | None:
    """What to do with a folder whose root ``zarr.json`` is gone but which holds sequence groups."""
    if not any((Path(path) / g).is_dir() for g in schema.DATASET_GROUPS):
        return None
    return (
        f"{path}: the store's root zarr.json is lost (its sequence groups are still there); the root records "
        f"the run (settings, inputs) and cannot be rebuilt: delete {path} and prepare it again with xmodal-prep"
    )


def check_format(path: Path, attrs: dict[str, Any]) -> None:
    if attrs.get("format") != schema.FORMAT:
        raise StoreInputError(
            f"{path}: not a {schema.FORMAT} label store (root attribute 'format' is {attrs.get('format')!r})"
        )
    version = attrs.get("format_version")
    if version in schema.OLDER_VERSIONS:
        raise StoreInputError(
            f"{path}: store has format version {version}, {schema.OLDER_VERSIONS[version]}; this toolkit "
            f"({TOOLKIT_VERSION}) reads and writes version {schema.FORMAT_VERSION}: rebuild it by rerunning the "
            f"xmodal-prep command that made it with --overwrite"
        )
    if version != schema.FORMAT_VERSION:
        raise StoreInputError(
            f"{path}: store has format version {version!r}, this toolkit ({TOOLKIT_VERSION}) reads and writes "
            f"version {schema.FORMAT_VERSION}; prepare it again (with --overwrite) or use a matching toolkit"
        )


def comparable_signature(sig: Any, ignore: tuple[tuple[str, ...], ...] = ()) -> Any:
    """The signature as JSON would give it back, without the ``ignore`` paths (key tuples)."""
    sig = json.loads(json.dumps(sig))
    for path in ignore:
        d = sig
        for k in path[:-1]:
            d = d.get(k) if isinstance(d, dict) else None
        if isinstance(d, dict):
            d.pop(path[-1], None)
    return sig


def open_for_writing(
    out: Path,
    signature: dict[str, Any],
    overwrite: bool,
    ignore: tuple[tuple[str, ...], ...] = (),
    ignore_if_complete: tuple[tuple[str, ...], ...] = (),
) -> tuple[zarr.Group, str]:
    """Open (or create) the store for a run with this signature.

    Returns the root group and one of ``"new"``, ``"resume"``, ``"finalise"`` (marked complete
    but its consolidated metadata missing: only the finalisation has to run again), ``"complete"``. A store made with
    another signature (settings, inputs, toolkit or format version) is refused unless
    ``overwrite``; a directory that is not a zarr store is never deleted. ``ignore``: paths into
    the signature that may differ (recorded, not compared), e.g. ``("libraries", "python")``;
    ``ignore_if_complete``: more such paths for a finished store, which nothing will add to.
    """
    out = Path(out)
    # Through a symlink the store it names is written (and replaced), and the link is kept.
    target = out.resolve() if out.is_symlink() else out
    if out.exists():
        if not out.is_dir():
            raise StoreError(f"{out}: exists and is not a directory")
        if any(out.iterdir()) and not _is_zarr_dir(out):
            raise StoreError(
                lost_root_message(out)
                or f"{out}: exists, is not empty and is not a zarr store; refusing to write into it"
            )
        attrs = read_root_attrs(out)
        if attrs is not None and not overwrite:
            check_format(out, attrs)
            old_raw = attrs.get("signature")
            if attrs.get(schema.COMPLETE_ATTR) is not True:
                state = "resume"
            elif has_consolidated(out):
                state = "complete"
            else:
                state = "finalise"  # every block was written, the consolidation was cut short
            skip = tuple(ignore) + (tuple(ignore_if_complete) if state == "complete" else ())
            old = comparable_signature(old_raw, skip)
            new = comparable_signature(signature, skip)
            if old != new:
                raise StoreError(
                    f"{out}: store was made with other settings, inputs or library versions "
                    f"({describe_difference(old, new)}); pass --overwrite to replace it"
                )
            return zarr.open_group(out, mode="r+", use_consolidated=False), state
        if overwrite and _is_zarr_dir(out):
            shutil.rmtree(target)
    root = zarr.open_group(
        target,
        mode="w",
        attributes={
            "format": schema.FORMAT,
            "format_version": schema.FORMAT_VERSION,
            "toolkit_version": TOOLKIT_VERSION,
            schema.COMPLETE_ATTR: False,
            "signature": signature,
        },
    )
    return root, "new"


def describe_difference(old: Any, new: dict[str, Any]) -> str:
    if not isinstance(old, dict):
        return "no run record found"
    diffs = []
    for key in sorted(set(old) | set(new)):
        if old.get(key) != json.loads(json.dumps(new.get(key))):
            if key in ("config", "libraries"):
                diffs.extend(_flat_diff(old.get(key) or {}, new.get(key) or {}, key))
            elif key == "fingerprints":
                diffs.append("input files changed (fingerprint)")
            else:
                diffs.append(f"{key}: {old.get(key)!r} -> {new.get(key)!r}")
    return "; ".join(diffs[:6]) or "unknown difference"


def _flat_diff(a: dict, b: dict, prefix: str) -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out.extend(_flat_diff(va, vb, f"{prefix}.{k}"))
        elif va != vb:
            out.append(f"{prefix}.{k}: {va!r} -> {vb!r}")
    return out


def _create(group: zarr.Group, spec: schema.ArraySpec, length: int, cfg: PrepConfig) -> zarr.Array:
    return group.create_array(
        spec.name,
        shape=(length, *spec.tail(cfg)),
        **schema.storage_codecs(spec, cfg),
        dimension_names=spec.dims,
        dtype=spec.dtype,
        fill_value=spec.fill,
        overwrite=True,
    )


def _done_mask(group: zarr.Group, name: str, n: int) -> zarr.Array:
    # One element per chunk: each worker flips only its own element.
    return group.create_array(
        name,
        shape=(n,),
        chunks=(1,),
        dtype="bool",
        fill_value=False,
        compressors=schema.done_mask_compressors(),
        dimension_names=schema.DONE_DIMS[name],
        overwrite=True,
    )


def _out(g: zarr.Group, name: str) -> zarr.Array:
    """Array ``name`` of ``g`` for writing: chunks holding only the fill value are stored too.

    zarr skips such chunks by default, and a skipped chunk is indistinguishable from a lost one;
    storing every chunk lets ``--check`` and ``--repair`` treat any absent chunk as lost.
    """
    return schema.array_of(g, name).with_config({"write_empty_chunks": True})


def _write_rows(g: zarr.Group, name: str, start: int, rows: np.ndarray) -> None:
    """``g[name][start:start + len(rows)] = rows`` where rows are one block of the array.

    A block of a sharded array is one whole shard, of a plain array one whole chunk: it is
    encoded in one piece (`shards`), to the bytes zarr itself would store, without zarr's
    per-codec and per-inner-chunk overhead.
    """
    arr = _out(g, name)
    unit = arr.shards[0] if arr.shards else arr.chunks[0]
    try:
        if start % unit == 0 and len(rows) == min(unit, arr.shape[0] - start):
            write = shards.write_shard if arr.shards else shards.write_chunk
            if write(arr, start // unit, rows):
                return
        arr[start : start + len(rows)] = rows
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise write_failed(_array_dir(arr), exc) from None


def _array_dir(arr: zarr.Array) -> Path | str:
    root = getattr(arr.store, "root", None)
    return Path(str(root)) / arr.path if root is not None else arr.path


def write_failed(path: Path | str, exc: OSError) -> StoreError:
    """The one-line error of a block write that failed (a full disk): an OSError raised during a
    write names no file, so the path is added here."""
    problem = (exc.strerror or str(exc) or type(exc).__name__).lower()
    return StoreError(
        f"{path}: writing failed ({problem}); the finished blocks are kept: free the space (or fix the "
        f"problem) and rerun the same xmodal-prep command to resume"
    )


def write_frame_index(g: zarr.Group, frame_id: np.ndarray, pose: np.ndarray) -> None:
    """The frame arrays the driver alone knows (from the plan)."""
    if len(frame_id):
        _out(g, "frame_id")[:] = frame_id.astype(np.int32)
        _out(g, "pose")[:] = pose.astype(np.float64)


def write_pair_index(g: zarr.Group, pairs: np.ndarray, distance: np.ndarray, corr_pair: np.ndarray) -> None:
    """The pair and correspondence index the driver alone knows (mined from the frames that loaded)."""
    P, Q = len(pairs), len(corr_pair)
    pair_corr = np.full(P, -1, dtype=np.int32)
    pair_corr[corr_pair] = np.arange(Q, dtype=np.int32)
    if P:
        _out(g, "pairs")[:] = pairs.astype(np.int32)
        _out(g, "pair_distance")[:] = distance.astype(np.float32)
        _out(g, "pair_corr")[:] = pair_corr
    if Q:
        _out(g, "corr_pair")[:] = corr_pair.astype(np.int32)


def set_done(g: zarr.Group, name: str, blocks, value: bool) -> None:
    mask = _out(g, name)
    for b in blocks:
        mask[int(b)] = value


def init_sequence(
    root: zarr.Group, seq: str, attrs: dict[str, Any], cfg: PrepConfig, frame_id: np.ndarray, pose: np.ndarray
) -> zarr.Group:
    """Create (or finish creating) a sequence group and its frame arrays.

    The done-mask is created last, so its presence proves the frame arrays are complete.
    """
    group, leaf = schema.split_name(seq)
    seqs = root.require_group(group)
    if leaf in seqs and schema.DONE_FRAMES in schema.group_of(seqs, leaf):
        return schema.group_of(seqs, leaf)
    g = seqs.create_group(leaf, attributes=attrs, overwrite=True)
    n = len(frame_id)
    for spec in schema.FRAME_ARRAYS:
        _create(g, spec, n, cfg)
    write_frame_index(g, frame_id, pose)
    _done_mask(g, schema.DONE_FRAMES, schema.n_blocks(n, cfg.frames_per_block))
    return g


def init_pairs(g: zarr.Group, cfg: PrepConfig, pairs: np.ndarray, distance: np.ndarray, corr_pair: np.ndarray) -> None:
    """Create the pair and correspondence arrays once the frames (and so the good frames) are known."""
    if schema.DONE_PAIRS in g:
        return
    P, Q = len(pairs), len(corr_pair)
    for spec in schema.PAIR_ARRAYS:
        _create(g, spec, P, cfg)
    for spec in schema.CORR_ARRAYS:
        _create(g, spec, Q, cfg)
    write_pair_index(g, pairs, distance, corr_pair)
    _done_mask(g, schema.DONE_PAIRS, schema.n_blocks(P, cfg.pairs_per_block))


def done_blocks(g: zarr.Group, name: str) -> np.ndarray:
    """The done-mask as a bool array; an unreadable element (a write cut short) counts as not done."""
    arr = schema.array_of(g, name)
    try:
        return np.asarray(arr[:], dtype=bool)
    except Exception:
        out = np.zeros(arr.shape[0], dtype=bool)
        for i in range(arr.shape[0]):
            try:
                out[i] = bool(arr[i])
            except Exception:
                out[i] = False
        return out


#: What a frame block writes (every frame array but the driver's frame_id and pose).
FRAME_BLOCK_ARRAYS = ("range", "image", "frame_ok", "camera_points", "input_digest", "input_stat")
INPUT_RECORD_ARRAYS = ("input_digest", "input_stat")


def write_frame_block(g: zarr.Group, cfg: PrepConfig, block: int, data: dict[str, np.ndarray]) -> None:
    s = block * cfg.frames_per_block
    for name in FRAME_BLOCK_ARRAYS:
        if name in INPUT_RECORD_ARRAYS and name not in data:
            continue  # a store written by other tools (tests' synthetic stores): fill value = not recorded
        _write_rows(g, name, s, data[name])
    _write_rows(g, schema.DONE_FRAMES, block, np.ones(1, bool))


def write_pair_block(
    g: zarr.Group,
    cfg: PrepConfig,
    block: int,
    visible_columns: np.ndarray,
    view_similarity: np.ndarray,
    corr_rows: dict[int, tuple[int, np.ndarray, np.ndarray]],
    lidar_overlap: np.ndarray | None = None,
    lidar_yaw: np.ndarray | None = None,
) -> None:
    """Write one pair block and the correspondence chunks it owns, then its done-mask element.

    ``corr_rows`` maps the first row of each owned correspondence chunk to ``(count, uv, rc)``:
    counts (rows,) and uv / rc (rows, cap, 2), already padded beyond each count.
    ``lidar_overlap`` / ``lidar_yaw``: (rows,) per pair, NaN where not computed (None: all NaN).
    """
    s = block * cfg.pairs_per_block
    nan = np.full(len(visible_columns), np.nan, np.float32)
    lidar_overlap = nan if lidar_overlap is None else lidar_overlap
    lidar_yaw = nan if lidar_yaw is None else lidar_yaw
    _write_rows(g, "visible_columns", s, np.minimum(visible_columns, schema.VISIBLE_COLUMNS_MAX).astype(np.uint16))
    _write_rows(g, "view_similarity", s, np.asarray(view_similarity, np.float32))
    _write_rows(g, "lidar_overlap", s, np.asarray(lidar_overlap, np.float32))
    _write_rows(g, "lidar_yaw", s, np.asarray(lidar_yaw, np.float32))
    for start, (count, uv, rc) in corr_rows.items():
        _write_rows(g, "corr_count", start, np.asarray(count, np.int32))
        _write_rows(g, "corr_image_uv", start, uv)
        _write_rows(g, "corr_range_rc", start, rc)
    _write_rows(g, schema.DONE_PAIRS, block, np.ones(1, bool))


def finalise(out: Path, seq_attrs: dict[str, dict[str, Any]]) -> None:
    """Write the final per-sequence attributes, then the completion flag, then consolidate.

    Called by the driver alone, after every block is done. The consolidated copy is made from a
    fresh read of the metadata on disk, after the last attribute write, so no earlier handle can
    make it stale.

    Safe to run again on a store it left half-finalised (say a disk that filled while the
    consolidated copy was written): every step rewrites what it writes, so the rerun of the same
    command (``open_for_writing`` returns ``"finalise"`` for such a store) finishes it.

    Each sequence's chunk inventory (`inventory.record`) is taken here, from the files on disk,
    once no block will be written again. A tool that changes chunks of a finished store by hand
    calls this again (``finalise(out, {seq: {}})``) to record what it wrote.
    """
    try:
        root = zarr.open_group(out, mode="r+", use_consolidated=False)
        for seq, extra in seq_attrs.items():
            g = schema.group_of(root, schema.group_path(seq))
            recorded = inventory.record(g, Path(out) / schema.group_path(seq))
            g.attrs.update({**extra, schema.INVENTORY_ATTR: recorded})
        root.attrs.pop(schema.REPAIR_ATTR, None)
        root.attrs[schema.COMPLETE_ATTR] = True
        del root
        with quiet_consolidated():
            zarr.consolidate_metadata(str(out))
    except OSError as exc:
        raise StoreError(
            f"{out}: finalising failed ({exc.strerror or exc}); every block is written: free the "
            f"space (or fix the problem) and rerun the same xmodal-prep command to finish it"
        ) from None


def has_consolidated(path: Path) -> bool:
    """Whether the root ``zarr.json`` carries consolidated metadata (written last by ``finalise``)."""
    try:
        meta = json.loads((Path(path) / "zarr.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return bool(meta.get("consolidated_metadata"))


def begin_repair(out: Path) -> None:
    """Withdraw the completion flag (and with it the consolidated copy) and record that a repair
    is under way, before a repair changes anything.

    A repair cut short then leaves a store every reader refuses, and the record makes any rerun
    of the command (with or without ``--repair``) go on repairing: a plain resume would find
    every block still marked done and finalise a store whose bad chunks were never recomputed.
    """
    root = zarr.open_group(out, mode="r+", use_consolidated=False)
    root.attrs.update({schema.COMPLETE_ATTR: False, schema.REPAIR_ATTR: True})
    meta_path = Path(out) / "zarr.json"
    meta = json.loads(meta_path.read_text())
    if meta.pop("consolidated_metadata", None) is not None:
        tmp = meta_path.with_name("zarr.json.tmp")
        tmp.write_text(json.dumps(meta, indent=2))
        tmp.replace(meta_path)
