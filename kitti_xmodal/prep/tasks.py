"""The work units of a prep run, as workers run them: frame blocks and pair blocks.

A frame block (`run_frame_task`) reads its scans and images, runs ``compute_frame`` and writes
its chunks of ``range``, ``image``, ``frame_ok``, ``camera_points`` and the input record
(``input_digest``: CRC-32C of the bytes it decoded; ``input_stat``: size and mtime), keeps each
frame's geometry in the scratch beside the store (`kitti_xmodal.prep.scratch`), then writes its
done-mask element.

A pair block (`run_pair_task`) gathers the FrameData it needs from the scratch (an LRU cache per
process; pairs sorted by t1 touch few frames; a frame the scratch lacks is recomputed from its
scan, and a scan whose digest no longer matches ``input_digest`` stops the run), labels the
whole block at once (visible columns in one call, `kitti_xmodal.labels.block`; view similarity;
the correspondences of the chunks it owns: a chunk belongs to the pair block holding its first
row, so every chunk has one writer), then writes them.

Tasks and results are plain picklable values, so any executor (`kitti_xmodal.prep.executors`)
runs them; each process keeps its readers and frames between tasks.
"""

from __future__ import annotations

import json
import time
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import PrepConfig
from ..errors import InputError, XmodalError
from ..readers import KittiOdometrySequence
from ..store import schema, writer
from . import scratch
from .options import DEFAULT_FRAME_CACHE
from .plan import layout_crop, make_reader

# Per-process caches. A process-pool or Dask worker runs many tasks; rebuilding the reader (which
# stats every input file) or recomputing frames for each would dominate small blocks.
_READERS: dict[str, KittiOdometrySequence] = {}
_FRAMES: OrderedDict[tuple[str, int], Any] = OrderedDict()
_FRAME_STATS = {"computed": 0, "kept": 0, "hits": 0}


def _reader(args: dict[str, Any], validated: bool = False) -> tuple[str, KittiOdometrySequence]:
    """The reader of a sequence, built once per process. ``validated``: every scan already passed
    the full checks in the frame phase of this run, so the pair phase skips the coverage test."""
    key = json.dumps(args, sort_keys=True) + ("|validated" if validated else "")
    if key not in _READERS:
        if len(_READERS) > 8:
            _READERS.clear()
        _READERS[key] = make_reader(args, check_coverage=not validated)
    return key, _READERS[key]


def load_frame(reader, row: int, cfg: PrepConfig, raw_size: tuple[int, int]):
    """FrameData of one row, and the `FileRecord` of its (scan, image) as read."""
    from ..labels import compute_frame

    scan, scan_rec = reader.read_scan(row)
    image, image_rec = reader.read_image(row)
    if tuple(image.shape[:2]) != tuple(raw_size):
        raise InputError(
            reader.image_path(int(reader.frame_ids[row])),
            f"image is {image.shape[1]}x{image.shape[0]} px, the sequence's images are "
            f"{raw_size[1]}x{raw_size[0]} (the crop and intrinsics are per sequence)",
        )
    try:
        fd = compute_frame(scan, image, reader.calib, cfg, crop=layout_crop(reader, cfg))
    except XmodalError:
        raise
    except Exception as exc:
        exc.add_note(
            f"while computing frame {int(reader.frame_ids[row])} ({reader.scan_path(int(reader.frame_ids[row]))})"
        )
        raise
    _check_frame(fd, cfg)
    return fd, (scan_rec, image_rec)


def _check_frame(fd, cfg: PrepConfig) -> None:
    # Cheap guard against drift of the labels contract: a wrong shape would otherwise surface as
    # a confusing zarr broadcast error far from its cause.
    want = {"range": (cfg.range.height, cfg.range.width), "image": (cfg.image.height, cfg.image.width, 3)}
    for name, shape in want.items():
        got = tuple(np.shape(getattr(fd, name)))
        if got != shape:
            raise RuntimeError(f"compute_frame returned {name} of shape {got}, the store expects {shape}")


_BLANK: dict[tuple[int, int], np.ndarray] = {}


def _geometry_frame(reader, row: int, cfg: PrepConfig, raw_size: tuple[int, int], digest: int | None = None):
    """FrameData for pair labels: computed from the scan and a blank image of the raw size.

    Pair labels use only geometry (cam_points, cam_depth, K_net, range, range_xyz), which depends
    on the image's size, never its pixels; decoding the PNG would be 40 % of a frame's cost, paid
    again for every frame a pair block recomputes. The network image is dropped from the cache.
    (tests/test_prep.py::test_labels_equal_the_kernels checks the labels against real images.)

    ``digest``: what the frame block recorded for this scan (``input_digest``). A scan whose bytes
    now hash otherwise was edited after its range image was written; its pair labels would
    come from other content than the store's frame arrays, so the run stops (data_spec.md §5).
    """
    from ..labels import compute_frame

    blank = _BLANK.get(tuple(raw_size))
    if blank is None:
        blank = _BLANK[tuple(raw_size)] = np.zeros((raw_size[0], raw_size[1], 3), np.uint8)
    fid = int(reader.frame_ids[row])
    scan, rec = reader.read_scan(row)
    if digest is not None and int(rec.digest) != int(digest):
        raise InputError(reader.scan_path(fid), _CHANGED_SINCE_FRAMES)
    try:
        fd = compute_frame(scan, blank, reader.calib, cfg, network_image=False, crop=layout_crop(reader, cfg))
    except XmodalError:
        raise
    except Exception as exc:
        exc.add_note(f"while computing frame {fid} ({reader.scan_path(fid)})")
        raise
    return fd


_CHANGED_SINCE_FRAMES = (
    "content changed since this store's frame blocks read it (its digest differs from "
    "input_digest); the store would mix old and new input: restore the file, or rerun "
    "with --overwrite to prepare the store again from the inputs as they are now"
)


def _frame(key: str, reader, row: int, cfg: PrepConfig, raw_size, digest: int | None = None, kept=None):
    """FrameData of ``row`` for pair labels: from this process's cache, else from the geometry its
    frame block kept (``kept``: the scratch directory and settings tag), else recomputed from the scan.

    ``key`` names the reader and the settings; with the scan's digest in the cache key too, a
    second run in one process (a notebook) never meets frames of other settings or content.
    """
    k = (key, int(row), digest)
    fd = _FRAMES.get(k)
    if fd is not None:
        _FRAMES.move_to_end(k)
        _FRAME_STATS["hits"] += 1
        return fd
    if kept is not None and digest is not None:
        fd = scratch.load(kept[0], row, digest, kept[1], cfg.frames_per_block)
    if fd is not None:
        _FRAME_STATS["kept"] += 1
    else:
        fd = _geometry_frame(reader, row, cfg, raw_size, digest)
        _FRAME_STATS["computed"] += 1
    _FRAMES[k] = fd
    return fd


def _prune_frames(key: str, keep: set[int], capacity: int) -> None:
    """Drop least recently used frames that the next block does not need, down to ``capacity``."""
    if len(_FRAMES) <= capacity:
        return
    for k in list(_FRAMES):
        if len(_FRAMES) <= capacity:
            break
        if k[0] != key or k[1] not in keep:
            del _FRAMES[k]


def _open_group(out: str, seq: str):
    import zarr

    return zarr.open_group(out, mode="r+", use_consolidated=False)[schema.group_path(seq)]


def pair_seed(seed: int, seq: str, frame_id1: int, frame_id2: int) -> int:
    """Seed of one pair's correspondence subsampling: the same whatever block or worker runs it."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(seq.encode()), int(frame_id1), int(frame_id2)])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


@dataclass
class _BlockTask:
    """What every worker call needs: the store, the sequence, how to rebuild its reader, the
    settings (as a dict, so the task pickles plainly) and the blocks to write."""

    out: str
    seq: str
    reader_args: dict[str, Any]
    config: dict[str, Any]
    raw_image_size: tuple[int, int]
    blocks: list[int]


@dataclass
class FrameTask(_BlockTask):
    """Frame blocks of one sequence for one worker call (`run_frame_task`)."""

    skip_bad: bool
    keep_geometry: bool = True  # write each frame's geometry to the scratch (`scratch`)


def run_frame_task(task: FrameTask) -> dict[str, Any]:
    """Compute and write the frame blocks of ``task``, each with its geometry kept in the scratch."""
    cfg = PrepConfig.from_dict(task.config)
    key, reader = _reader(task.reader_args)
    g = _open_group(task.out, task.seq)
    keep = scratch.sequence_dir(task.out, task.seq) if task.keep_geometry else None
    tag = scratch.settings_tag(task.config)
    t0 = time.perf_counter()
    n = len(reader)
    frames = bad = 0
    for b in task.blocks:
        s, e = b * cfg.frames_per_block, min((b + 1) * cfg.frames_per_block, n)
        data = {
            "range": np.zeros((e - s, cfg.range.height, cfg.range.width), np.float32),
            "image": np.zeros((e - s, cfg.image.height, cfg.image.width, 3), np.uint8),
            "frame_ok": np.zeros(e - s, bool),
            "camera_points": np.zeros(e - s, np.int32),
            "input_digest": np.zeros((e - s, 2), np.uint32),
            "input_stat": np.full((e - s, 2, 2), -1, np.int64),
        }
        geometry: list[tuple[int, bytes]] = []  # this block's records for the scratch
        for j, row in enumerate(range(s, e)):
            try:
                fd, recs = load_frame(reader, row, cfg, task.raw_image_size)
            except InputError:
                if not task.skip_bad:
                    raise
                bad += 1
                continue
            if keep is not None:
                geometry.append((row, scratch.encode(fd, recs[0].digest, tag)))
            data["range"][j] = fd.range
            data["image"][j] = fd.image
            data["frame_ok"][j] = True
            data["camera_points"][j] = fd.camera_points
            for k, rec in enumerate(recs):
                data["input_digest"][j, k] = rec.digest
                data["input_stat"][j, k] = (rec.size, rec.mtime_ns)
        if keep is not None:
            scratch.save_block(keep, b, geometry)
        writer.write_frame_block(g, cfg, b, data)
        frames += e - s
    return {
        "kind": "frames",
        "seq": task.seq,
        "blocks": list(task.blocks),
        "frames": frames,
        "bad": bad,
        "seconds": time.perf_counter() - t0,
    }


@dataclass
class PairTask(_BlockTask):
    """Consecutive pair blocks of one sequence for one worker call (`run_pair_task`)."""

    owned_corr_chunks: dict[int, list[int]]  # pair block -> correspondence chunk indices it writes
    frame_cache: int = DEFAULT_FRAME_CACHE
    use_geometry: bool = True  # read frames from the scratch the frame blocks wrote (`scratch`)


class _PairSequence:
    """What every pair block of a task reads of its sequence: reader, poses, the store group and
    its sizes, the recorded scan digests, and where the frame blocks kept the geometry."""

    def __init__(self, task: PairTask):
        self.task, self.cfg = task, PrepConfig.from_dict(task.config)
        key, self.reader = _reader(task.reader_args, validated=True)
        tag = scratch.settings_tag(task.config)
        self.key = f"{key}|{tag}"
        self.poses = self.reader.poses
        self.fids = np.asarray(self.reader.frame_ids, np.int64)
        self.g = _open_group(task.out, task.seq)
        self.P, self.Q = self.g["pairs"].shape[0], self.g["corr_pair"].shape[0]
        self.scan_digest = np.asarray(self.g["input_digest"][:, 0])  # 4 bytes a frame: read whole, once a task
        self.T_L_C2 = np.ascontiguousarray(self.reader.calib.T_L_C2, dtype=np.float64)
        self.kept = (scratch.sequence_dir(task.out, task.seq), tag) if task.use_geometry else None

    def frame(self, row):
        row = int(row)
        return _frame(
            self.key, self.reader, row, self.cfg, self.task.raw_image_size, int(self.scan_digest[row]), self.kept
        )

    def note(self, exc: Exception, what: str) -> None:
        exc.add_note(f"while labelling {what} of sequence {self.task.seq}")


@dataclass
class _PairBlock:
    """One pair block's rows and the frames they need (`_gather_pair_block`)."""

    b: int
    s: int  # first pair row
    e: int  # end of its pair rows
    pairs: np.ndarray  # (e - s, 2) frame rows
    chunks: list[int]  # the correspondence chunks the block writes
    need: np.ndarray  # the pair rows of those chunks, some in later pair blocks
    spill_pairs: np.ndarray  # pairs[lo:...] beyond the block that ``need`` names
    lo: int
    frames: list  # FrameData of np.unique(pairs), in that order
    local: np.ndarray  # pairs as indices into ``frames``


@dataclass
class _PairLabels:
    vc: np.ndarray  # visible_columns
    vs: np.ndarray  # view_similarity
    overlap: np.ndarray
    yaw: np.ndarray
    corr_of: dict[int, Any]  # pair row -> (uv, rc) for the correspondence rows this block owns


def run_pair_task(task: PairTask) -> dict[str, Any]:
    """Label and write the pair blocks of ``task``: gather, label and write each in turn."""
    seq = _PairSequence(task)
    t0 = time.perf_counter()
    computed0, kept0 = _FRAME_STATS["computed"], _FRAME_STATS["kept"]
    n_pairs = n_corr = 0
    for b in task.blocks:
        block = _gather_pair_block(seq, b)
        labels = _label_pair_block(seq, block)
        n_corr += _write_pair_block(seq, block, labels)
        n_pairs += block.e - block.s
    return {
        "kind": "pairs",
        "seq": task.seq,
        "blocks": list(task.blocks),
        "pairs": n_pairs,
        "corr_pairs": n_corr,
        "frames_computed": _FRAME_STATS["computed"] - computed0,
        "frames_kept": _FRAME_STATS["kept"] - kept0,
        "seconds": time.perf_counter() - t0,
    }


def _gather_pair_block(seq: _PairSequence, b: int) -> _PairBlock:
    """The rows of pair block ``b``, the correspondence rows it owns, and the frames they need."""
    g, CB, Q = seq.g, seq.cfg.corr_pairs_per_block, seq.Q
    s, e = b * seq.cfg.pairs_per_block, min((b + 1) * seq.cfg.pairs_per_block, seq.P)
    pairs = np.asarray(g["pairs"][s:e], np.int64)
    chunks = seq.task.owned_corr_chunks.get(b, [])
    need = np.zeros(0, np.int64)
    if chunks:
        need = np.concatenate([np.asarray(g["corr_pair"][c * CB : min((c + 1) * CB, Q)]) for c in chunks]).astype(
            np.int64
        )
    spill = need[(need < s) | (need >= e)]
    spill_pairs = np.zeros((0, 2), np.int64)
    lo = 0
    if len(spill):
        lo, hi = int(spill.min()), int(spill.max()) + 1
        spill_pairs = np.asarray(g["pairs"][lo:hi], np.int64)
    uniq = np.unique(pairs)
    _prune_frames(seq.key, set(uniq.tolist()) | set(np.unique(spill_pairs).tolist()), seq.task.frame_cache)
    frames = [seq.frame(r) for r in uniq.tolist()]
    local = np.searchsorted(uniq, pairs)
    return _PairBlock(b, s, e, pairs, chunks, need, spill_pairs, lo, frames, local)


def _label_pair_block(seq: _PairSequence, blk: _PairBlock) -> _PairLabels:
    """Visible columns of the whole block in one call (`kitti_xmodal.labels.block`), the LiDAR
    overlap if asked for, the correspondences of the rows it owns, then the view similarity."""
    from ..labels import view_similarity, visible_columns_block
    from ..labels.overlap import lidar_overlap_yaw

    cfg, pairs, local, frames = seq.cfg, blk.pairs, blk.local, blk.frames
    try:
        vc = visible_columns_block(frames, local, pairs, seq.poses, seq.T_L_C2, cfg)
    except XmodalError:
        raise
    except Exception as exc:
        seq.note(exc, f"pair block {blk.b} (pair rows {blk.s}..{blk.e - 1})")
        raise
    cam = np.array([f.camera_points for f in frames], np.int64)[local[:, 0]] if len(pairs) else np.zeros(0, np.int64)
    overlap = np.full(blk.e - blk.s, np.nan, np.float32)
    yaw = np.full(blk.e - blk.s, np.nan, np.float32)
    if cfg.pair.lidar_overlap:
        for j, (a, c) in enumerate(local.tolist()):
            t1, t2 = pairs[j]
            overlap[j], yaw[j] = lidar_overlap_yaw(
                frames[a], frames[c], seq.poses[t1], seq.poses[t2], seq.reader.calib, cfg, seq.T_L_C2
            )
    corr_of = _correspondences(seq, blk)
    vs = (
        view_similarity(vc, cam, cfg.view.width, cfg.view.stride)
        if len(vc)
        else np.zeros((0, cfg.range.width // cfg.view.stride), np.float32)
    )
    return _PairLabels(vc, vs, overlap, yaw, corr_of)


def _correspondences(seq: _PairSequence, blk: _PairBlock) -> dict[int, Any]:
    """Correspondences of the rows of the chunks the block owns, some in later pair blocks."""
    from ..labels import pair_correspondences, pair_seeds

    need, s, e = blk.need, blk.s, blk.e
    corr_of: dict[int, Any] = {}
    if not len(need):
        return corr_of
    inside = (need >= s) & (need < e)
    cp = np.empty((len(need), 2), np.int64)
    cp[inside] = blk.pairs[need[inside] - s]
    cp[~inside] = blk.spill_pairs[need[~inside] - blk.lo]
    # The sequence's own name (not its store name): the same drive gives the same labels
    # whichever group holds it.
    fids, poses = seq.fids, seq.poses
    seeds = pair_seeds(seq.cfg.seed, seq.task.reader_args["seq"], fids[cp[:, 0]], fids[cp[:, 1]])
    for row, (t1, t2), sd in zip(need.tolist(), cp.tolist(), seeds.tolist()):
        try:
            corr_of[row] = pair_correspondences(
                seq.frame(t1), seq.frame(t2), poses[t1], poses[t2], seq.reader.calib, seq.cfg, sd
            )
        except XmodalError:
            raise
        except Exception as exc:
            seq.note(exc, f"pair (t1 frame {int(fids[t1])}, t2 frame {int(fids[t2])})")
            raise
    return corr_of


def _write_pair_block(seq: _PairSequence, blk: _PairBlock, labels: _PairLabels) -> int:
    """Pad the owned correspondences into their chunks and write the block; returns the number
    of correspondence rows written."""
    g, CB, cap = seq.g, seq.cfg.corr_pairs_per_block, seq.cfg.pair.corr_cap
    corr_rows = {}
    n_corr = 0
    for c in blk.chunks:
        cs, ce = c * CB, min((c + 1) * CB, seq.Q)
        rows = np.asarray(g["corr_pair"][cs:ce])
        count = np.zeros(ce - cs, np.int32)
        uv = np.full((ce - cs, cap, 2), schema.CORR_PAD_UV, np.float32)
        rc = np.full((ce - cs, cap, 2), schema.CORR_PAD_RC, np.int16)
        for k, prow in enumerate(rows.tolist()):
            u, r = labels.corr_of[prow]
            m = min(len(u), cap)
            count[k] = m
            uv[k, :m] = u[:m]
            rc[k, :m] = r[:m]
        corr_rows[cs] = (count, uv, rc)
        n_corr += ce - cs
    writer.write_pair_block(g, seq.cfg, blk.b, labels.vc, labels.vs, corr_rows, labels.overlap, labels.yaw)
    return n_corr


def warm_pair_kernels(part: str) -> str:
    """Compile or load one group of the pair phase's kernels (`kitti_xmodal.labels.warmup`)."""
    from ..labels import warmup

    warmup(part)
    return part
