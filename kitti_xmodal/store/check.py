"""Verification of a label store against its specification (``xmodal-info --check``).

Every check reads the arrays block by block, so checking a KITTI-00 store needs no more memory
than writing it did. Every chunk is read (and so its checksum verified) before any value is
checked: a bad or missing chunk is reported by array and chunk index, and the value checks,
which would only echo it as a wrong value, are left until the store is repaired.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from ..config import PrepConfig
from ..errors import StoreError
from . import schema
from .chunks import scan_sequence
from .metadata import metadata_problems
from .reader import open_store
from .writer import quiet_consolidated, read_root_attrs


def check_store(path: str | Path, deep: bool = True) -> list[str]:
    """Problems found in the store at ``path`` (an empty list means it is complete and consistent)."""
    path = Path(path)
    problems: list[str] = []
    try:
        attrs = read_root_attrs(path)
    except StoreError as exc:
        return [str(exc)]
    if attrs is not None and attrs.get("format") == schema.FORMAT:
        # From the files themselves: the consolidated copy would hide a lost group or array.
        problems.extend(metadata_problems(path, attrs))
        if problems:
            # zarr itself cannot open what lacks its metadata: the rest waits for the repair.
            unfinished = (
                []
                if attrs.get(schema.COMPLETE_ATTR) is True
                else ["store is not marked complete (an interrupted or failed run)"]
            )
            return [
                *unfinished,
                *problems,
                "metadata lost or garbled; other checks skipped; rerun the xmodal-prep command that made the store with --repair to rewrite it",
            ]
    try:
        store = open_store(path, require_complete=False)
    except StoreError as exc:
        return [*problems, str(exc)]
    attrs = attrs or {}
    if attrs.get(schema.COMPLETE_ATTR) is not True:
        problems.append("store is not marked complete (an interrupted or failed run)")
    try:
        with quiet_consolidated():
            cons = zarr.open_group(path, mode="r", use_consolidated=True)
        if cons.attrs.get(schema.COMPLETE_ATTR) is not True:
            problems.append("consolidated metadata is stale (does not carry the completion flag)")
    except ValueError:
        problems.append("no consolidated metadata (finalisation did not run)")
    sig = attrs.get("signature") or {}
    listed = sig.get("sequences", [])
    if sorted(listed) != sorted(store.sequences):
        problems.append(f"sequences {store.sequences} differ from the run record {listed}")
    for seq in store.sequences:
        try:
            found = _check_sequence(store, seq, deep)
        except Exception as exc:  # noqa: BLE001 - a check reports, it never ends in a traceback
            found = [f"could not be read ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"]
        problems.extend(f"sequence {seq}: {p}" for p in found)
    return problems


def _check_sequence(store, seq: str, deep: bool) -> list[str]:
    g = store.root[schema.group_path(seq)]
    attrs = dict(g.attrs)
    out: list[str] = []
    if attrs.get("format_version") != schema.FORMAT_VERSION:
        out.append(f"group format_version {attrs.get('format_version')!r}, expected {schema.FORMAT_VERSION}")
    try:
        cfg = PrepConfig.from_dict(attrs["config"])
    except (KeyError, ValueError, TypeError) as exc:
        return out + [f"parameters (attribute 'config') missing or unreadable: {exc}"]
    for key in ("crop_box_raw_px", "K_net", "K_raw", "T_L_C2", "raw_image_size", "fingerprint", "toolkit_version"):
        if key not in attrs:
            out.append(f"attribute {key!r} missing")
    missing = [n for n in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS) if n not in g]
    if missing:
        return out + [f"arrays missing: {', '.join(missing)}"]
    out += _check_layout(g, cfg)
    if out:
        return out
    inventory = attrs.get(schema.INVENTORY_ATTR)
    if not isinstance(inventory, dict):
        inventory = None
        if store.attrs.get(schema.COMPLETE_ATTR) is True:
            out.append(
                f"the chunk inventory (attribute {schema.INVENTORY_ATTR!r}) is missing: chunk positions unverified"
            )
    group_dir = Path(store.path) / schema.group_path(seq)
    bad = scan_sequence(g, group_dir, cfg, decode=deep, inventory=inventory)
    if bad:
        return (
            out
            + [str(p) for p in bad]
            + [
                f"{len(bad)} bad or missing chunk(s); value checks skipped; rerun the xmodal-prep command that made "
                f"the store with --repair to recompute them"
            ]
        )
    ok = np.asarray(g["frame_ok"][:], dtype=bool)
    out += _check_counts(g, attrs, cfg, ok)
    if out or not deep:
        return out
    return _check_values(g, cfg, ok)


def _check_layout(g, cfg: PrepConfig) -> list[str]:
    """Shapes, dtypes, chunking, dimension names and checksummed codec chains against the schema."""
    out: list[str] = []
    N, P, Q = g["frame_id"].shape[0], g["pairs"].shape[0], g["corr_pair"].shape[0]
    for spec in schema.ARRAYS:
        a = g[spec.name]
        want = schema.expected_shape(spec, cfg, N, P, Q)
        if tuple(a.shape) != want:
            out.append(f"{spec.name}: shape {tuple(a.shape)}, expected {want}")
        if np.dtype(a.dtype) != np.dtype(spec.dtype):
            out.append(f"{spec.name}: dtype {a.dtype}, expected {spec.dtype}")
        if tuple(a.chunks) != schema.expected_chunks(spec, cfg):
            out.append(f"{spec.name}: chunks {tuple(a.chunks)}, expected {schema.expected_chunks(spec, cfg)}")
        shards = None if a.shards is None else tuple(a.shards)
        if shards != schema.expected_shards(spec, cfg):
            out.append(
                f"{spec.name}: shards {shards}, expected {schema.expected_shards(spec, cfg)} (one block per shard)"
            )
        dims = tuple(a.metadata.dimension_names or ())
        if dims != spec.dims:
            out.append(f"{spec.name}: dimension_names {dims}, expected {spec.dims}")
    for name, want_dims in schema.DONE_DIMS.items():
        dims = tuple(g[name].metadata.dimension_names or ())
        if dims != want_dims:
            out.append(f"{name}: dimension_names {dims}, expected {want_dims}")
    for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS):
        for chain, codecs in schema.codec_chains(g[name]).items():
            if not codecs or codecs[-1] != "crc32c":
                out.append(
                    f"{name}: {chain} codecs {codecs} do not end with crc32c (a format version 3 store checksums every chunk)"
                )
    return out


def _check_counts(g, attrs: dict, cfg: PrepConfig, ok: np.ndarray) -> list[str]:
    """Done-masks complete, and the recorded counts and skipped frames those of the arrays."""
    out: list[str] = []
    N, P, Q = g["frame_id"].shape[0], g["pairs"].shape[0], g["corr_pair"].shape[0]
    for name, length, size in (
        (schema.DONE_FRAMES, N, cfg.frames_per_block),
        (schema.DONE_PAIRS, P, cfg.pairs_per_block),
    ):
        d = np.asarray(g[name][:], dtype=bool)
        if len(d) != schema.n_blocks(length, size):
            out.append(f"{name}: {len(d)} elements for {schema.n_blocks(length, size)} blocks")
        if not d.all():
            out.append(f"{name}: {int((~d).sum())} of {len(d)} blocks not done")
    counts = attrs.get("counts") or {}
    expect = {"frames": N, "pairs": P, "corr_pairs": Q, "frames_ok": int(ok.sum()), "frames_skipped": int((~ok).sum())}
    for k, v in expect.items():
        if counts.get(k) != v:
            out.append(f"count {k}: attribute says {counts.get(k)!r}, arrays hold {v}")
    skipped = attrs.get("skipped_frames", [])
    if sorted(int(s["row"]) for s in skipped) != np.flatnonzero(~ok).tolist():
        out.append("skipped_frames does not list exactly the frames with frame_ok False")
    return out


def _check_values(g, cfg: PrepConfig, ok: np.ndarray) -> list[str]:
    out: list[str] = []
    N = len(ok)
    pose = np.asarray(g["pose"][:])
    pos = pose[:, :3, 3]
    if not np.isfinite(pose).all():
        out.append("pose holds NaN or infinite numbers")
    fid = np.asarray(g["frame_id"][:])
    if (np.diff(fid) <= 0).any():
        out.append("frame_id is not strictly increasing")
    cam = np.asarray(g["camera_points"][:])
    if (cam < 0).any() or (cam[~ok] != 0).any():
        out.append("camera_points negative, or non-zero for a skipped frame")
    pairs = np.asarray(g["pairs"][:])
    P = len(pairs)
    dist = np.asarray(g["pair_distance"][:])
    if P:
        if pairs.min() < 0 or pairs.max() >= N:
            return out + ["pairs point outside the frames"]
        key = pairs[:, 0].astype(np.int64) * N + pairs[:, 1]
        if (np.diff(key) <= 0).any():
            out.append("pairs are not sorted by (t1, t2) without repeats")
        if not ok[pairs].all():
            out.append("a pair uses a skipped frame")
        d_ref = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
        if not np.allclose(dist, d_ref, atol=1e-3):
            out.append("pair_distance differs from the distance of the stored poses")
        if (dist > cfg.pair.max_distance + 1e-4).any():
            out.append("a pair is farther apart than pair.max_distance")
    corr_pair = np.asarray(g["corr_pair"][:])
    pair_corr = np.asarray(g["pair_corr"][:])
    if not np.array_equal(corr_pair, np.flatnonzero(dist <= cfg.pair.corr_distance)):
        out.append("corr_pair is not exactly the pairs within pair.corr_distance")
    inv = np.full(P, -1, np.int64)
    inv[corr_pair] = np.arange(len(corr_pair))
    if not np.array_equal(inv, pair_corr):
        out.append("pair_corr is not the inverse of corr_pair")
    out.extend(msg for _, _, msg in block_value_problems(g, cfg))
    return out


def block_value_problems(g, cfg: PrepConfig, families=("frame", "pair")) -> list[tuple[str, int, str]]:
    """(done-mask, block, problem) of each block whose stored values are impossible or do not follow
    from one another (view_similarity from visible_columns and camera_points, say): what a chunk
    scan cannot see, since each chunk decodes. ``--repair`` recomputes these blocks.

    ``families``: ``frame`` checks the frame blocks, ``pair`` the pair blocks and the
    correspondence chunks they own. Every chunk read must decode (scan first).
    """
    from ..labels import view_similarity

    out: list[tuple[str, int, str]] = []
    ok = np.asarray(g["frame_ok"][:], dtype=bool)
    FB, PB = cfg.frames_per_block, cfg.pairs_per_block
    if "frame" in families:
        for b, s in enumerate(range(0, len(ok), FB)):
            r = np.asarray(g["range"][s : s + FB])
            if not np.isfinite(r).all() or (r < 0).any() or (r > cfg.range.max_range * 1.001).any():
                out.append(
                    (
                        schema.DONE_FRAMES,
                        b,
                        f"range rows {s}..{s + len(r) - 1}: values outside [0, max_range] or not finite",
                    )
                )
            if (r[~ok[s : s + FB]] != 0).any():
                out.append((schema.DONE_FRAMES, b, f"range rows {s}..{s + len(r) - 1}: a skipped frame holds returns"))
    if "pair" not in families:
        return out
    cam = np.asarray(g["camera_points"][:])
    pairs = np.asarray(g["pairs"][:])
    pose = np.asarray(g["pose"][:])
    for b, s in enumerate(range(0, len(pairs), PB)):
        vc = np.asarray(g["visible_columns"][s : s + PB]).astype(np.int64)
        vs = np.asarray(g["view_similarity"][s : s + PB])
        t1 = pairs[s : s + PB, 0]
        if (vc.sum(1) > cam[t1]).any():
            out.append((schema.DONE_PAIRS, b, f"pairs {s}..: more visible points than camera points of t1"))
        if not (np.isfinite(vs).all() and (vs >= 0).all() and (vs <= 1 + 1e-6).all()):
            out.append((schema.DONE_PAIRS, b, f"pairs {s}..: view_similarity outside [0, 1]"))
        ref = view_similarity(vc, cam[t1], cfg.view.width, cfg.view.stride)
        if not np.allclose(ref, vs, atol=1e-5):
            out.append((schema.DONE_PAIRS, b, f"pairs {s}..: view_similarity does not follow from visible_columns"))
    out.extend((schema.DONE_PAIRS, s // PB, msg) for s, msg in _check_overlap(g, cfg, pairs, pose))
    corr_pair = np.asarray(g["corr_pair"][:])
    owners = schema.corr_chunk_owners(corr_pair, cfg)
    CB, cap = cfg.corr_pairs_per_block, cfg.pair.corr_cap
    for c, s in enumerate(range(0, len(corr_pair), CB)):
        out.extend((schema.DONE_PAIRS, int(owners[c]), msg) for msg in _corr_chunk_problems(g, cfg, s, CB, cap))
    return out


def _corr_chunk_problems(g, cfg: PrepConfig, s: int, CB: int, cap: int) -> list[str]:
    cnt = np.asarray(g["corr_count"][s : s + CB])
    uv = np.asarray(g["corr_image_uv"][s : s + CB])
    rc = np.asarray(g["corr_range_rc"][s : s + CB])
    if (cnt < 0).any() or (cnt > cap).any():
        return [f"corr rows {s}..: corr_count outside [0, corr_cap]"]
    out = []
    valid = np.arange(cap)[None, :] < cnt[:, None]
    if (uv[~valid] != schema.CORR_PAD_UV).any() or (rc[~valid] != schema.CORR_PAD_RC).any():
        out.append(f"corr rows {s}..: padding beyond corr_count is not {schema.CORR_PAD_UV} / {schema.CORR_PAD_RC}")
    u, r = uv[valid], rc[valid]
    h, w = cfg.image.height, cfg.image.width
    if len(u) and ((u[:, 0] < -0.5) | (u[:, 0] >= w - 0.5) | (u[:, 1] < -0.5) | (u[:, 1] >= h - 0.5)).any():
        out.append(f"corr rows {s}..: an image pixel lies outside the network image")
    if len(r) and ((r[:, 0] < 0) | (r[:, 0] >= cfg.range.height) | (r[:, 1] < 0) | (r[:, 1] >= cfg.range.width)).any():
        out.append(f"corr rows {s}..: a range pixel lies outside the range image")
    return out


def _check_overlap(g, cfg: PrepConfig, pairs: np.ndarray, pose: np.ndarray) -> list[tuple[int, str]]:
    """(first pair row of the block, problem): lidar_overlap in [0, 1] and lidar_yaw equal to the
    yaw of the stored poses (NaN for both when the store was made with pair.lidar_overlap off)."""
    from ..geometry.overlap import relative_yaw
    from ..labels.overlap import lidar_T_L1_L2

    out: list[tuple[int, str]] = []
    PB = cfg.pairs_per_block
    T_L_C2 = np.asarray(g.attrs.get("T_L_C2", np.eye(4)), dtype=np.float64)
    for s in range(0, len(pairs), PB):
        ov = np.asarray(g["lidar_overlap"][s : s + PB])
        yaw = np.asarray(g["lidar_yaw"][s : s + PB])
        if not cfg.pair.lidar_overlap:
            if not (np.isnan(ov).all() and np.isnan(yaw).all()):
                out.append((s, f"pairs {s}..: lidar_overlap / lidar_yaw hold values though pair.lidar_overlap is off"))
            continue
        if not (np.isfinite(ov).all() and (ov >= 0).all() and (ov <= 1).all()):
            out.append((s, f"pairs {s}..: lidar_overlap outside [0, 1] or not finite"))
        ref = np.array([relative_yaw(lidar_T_L1_L2(pose[a], pose[b], T_L_C2)) for a, b in pairs[s : s + PB]])
        d = np.abs(np.angle(np.exp(1j * (yaw.astype(np.float64) - ref)))) if len(ref) else np.zeros(0)
        if not (np.isfinite(yaw).all() and (d < 1e-5).all()):
            out.append((s, f"pairs {s}..: lidar_yaw differs from the yaw of the stored poses"))
    return out
