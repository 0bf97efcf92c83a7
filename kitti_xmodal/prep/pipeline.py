"""The prep pipeline: plan -> blocks -> finalise.

1. **Plan** (driver): open every sequence through its reader (which validates calibration, poses
   and the file list), fingerprint the inputs, and open the store: new, resumed (same signature)
   or refused (another signature, unless ``overwrite``; a resumed or finished store also has its
   inputs checked against the recorded digests, `check_inputs_unchanged`).
2. **Frame blocks** (workers): each block of ``frames_per_block`` frames reads its scans and
   images, runs ``compute_frame`` and writes its chunks of ``range``, ``image``, ``frame_ok``,
   ``camera_points`` and the input record (``input_digest``: CRC-32C of the bytes it decoded;
   ``input_stat``: size and mtime), keeps each frame's geometry in the scratch beside the store
   (`kitti_xmodal.prep.scratch`), then writes its done-mask element.
3. **Pairs** (driver): mine every (t1, t2) within ``max_distance`` among the frames that loaded
   (so pairs never point at a skipped frame), sorted by (t1, t2), and write the pair index arrays.
4. **Pair blocks** (workers): each block of ``pairs_per_block`` pairs reads the FrameData it
   needs from the scratch (an LRU cache per process; pairs sorted by t1 touch few frames; a
   frame the scratch lacks is recomputed from its scan, and a scan whose digest no longer
   matches ``input_digest`` stops the run), computes the visible columns of the whole block in
   one call (`kitti_xmodal.labels.block`), writes ``visible_columns`` and ``view_similarity``,
   and the correspondence chunks it owns (a chunk belongs to the pair block holding its first
   row, so every chunk has one writer).
5. **Finalise** (driver): check every done-mask, record counts and skipped frames, remove the
   scratch, then write the completion flag, then consolidated metadata. A store left complete without consolidated
   metadata is finalised again by the rerun.

``PrepRun.run`` is these steps, one method each. ``repair`` withdraws the completion flag first,
rewrites the driver's arrays, and before steps 2 and 4 marks the blocks owning a bad or missing
chunk as not done (data_spec.md §7), so the steps recompute exactly those.

No step holds more than a few blocks in memory, so peak memory does not grow with the length of
a sequence; only the per-pair index (a few bytes per pair) lives in the driver.
"""

from __future__ import annotations

import json
import time
import zlib
from collections import OrderedDict
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__ as TOOLKIT_VERSION
from ..config import PrepConfig
from ..errors import ConfigError, InputError, StoreError, XmodalError
from ..progress import Bars
from ..readers import KittiOdometrySequence, canonical_sequence
from ..readers import make_reader as _make_layout_reader
from ..readers.kitti import DIGEST
from ..store import schema, writer
from ..store.schema import corr_chunk_owners  # noqa: F401 - part of this module's API
from . import scratch

#: FrameData kept per process between pair blocks (about 1.2 MB each at default sizes). A block
#: first drops the frames it does not need down to this many, then loads what it needs, so a
#: block's own working set (at most ~320 frames on KITTI-00 with 4096 pairs a block, set by how
#: often the route revisits a place, not by its length) never thrashes the cache.
DEFAULT_FRAME_CACHE = 160


# --------------------------------------------------------------------------------------- plan
@dataclass
class SequencePlan:
    name: str  # the name in the store (`schema.store_name`): "00", "kitti360/0000"
    reader_args: dict[str, Any]  # how a worker rebuilds the reader (paths as strings)
    frame_ids: np.ndarray
    poses: np.ndarray  # (N, 4, 4) T_W_C2
    fingerprint: str
    raw_image_size: tuple[int, int]  # (height, width)
    attrs: dict[str, Any] = field(default_factory=dict)
    reader: Any = field(default=None, repr=False)  # the driver's reader (input paths and stats)

    @property
    def n_frames(self) -> int:
        return len(self.frame_ids)


@dataclass
class Plan:
    out: Path
    config: PrepConfig
    sequences: list[SequencePlan]
    skip_bad: bool

    @property
    def signature(self) -> dict[str, Any]:
        """What made the store: settings, inputs, toolkit, format and library versions.

        A resumed run must match it exactly, except for the libraries in `FREE_LIBRARIES`
        (`SIGNATURE_FREE` lists what the comparison leaves out).
        """
        sig = {
            "format_version": schema.FORMAT_VERSION,
            "toolkit_version": TOOLKIT_VERSION,
            "config": self.config.to_dict(),
            "sequences": [s.name for s in self.sequences],
            "fingerprints": {s.name: s.fingerprint for s in self.sequences},
            "skip_bad": bool(self.skip_bad),
            "libraries": library_versions(),
            "input_digest": DIGEST,
        }
        # A layout's own crop rule (KITTI-360's `image_crop` attribute), so that a store cut by
        # another rule is not resumed; absent where every sequence has KITTI's full-width band.
        crops = {s.name: s.attrs["image_crop"] for s in self.sequences if "image_crop" in s.attrs}
        if crops:
            sig["image_crops"] = crops
        return sig


#: Libraries whose version can change the numbers in the arrays: a resume under another version
#: of one of them would mix blocks computed two ways, so it is refused (without --overwrite).
#: numpy: ufunc loops (SIMD paths of sin, arctan2, sqrt reductions) and Generator streams are not
#: promised bit-identical across releases; numba: its LLVM and fastmath lowering of the label
#: kernels; opencv: PNG decoding and the INTER_AREA resize of the network image.
ARRAY_LIBRARIES = ("numpy", "numba", "opencv")
#: Libraries recorded for the record only: python does no arithmetic on array values (numpy and
#: numba do; the seeds use zlib.crc32 and numpy's SeedSequence); zarr (and its codecs) only store
#: and decode bytes whose decoded values the format fixes; open3d serves xmodal-synth alone and is
#: never imported by prep.
FREE_LIBRARIES = ("python", "zarr", "open3d")
SIGNATURE_FREE = tuple(("libraries", name) for name in FREE_LIBRARIES)
#: What a finished store may differ in: nothing is added to it. Its inputs are still checked,
#: with the digest it recorded (``input_digest``; absent in stores made with zlib's CRC-32).
SIGNATURE_ARRAY = (*(("libraries", name) for name in ARRAY_LIBRARIES), ("input_digest",))


def library_versions() -> dict[str, str | None]:
    """Versions of the libraries that made a store (None where one is not installed)."""
    import platform
    from importlib import metadata

    def dist(*names: str) -> str | None:
        for name in names:
            try:
                return metadata.version(name)
            except metadata.PackageNotFoundError:
                continue
        return None

    import cv2

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": dist("numba"),
        "zarr": dist("zarr"),
        "opencv": cv2.__version__,
        "open3d": dist("open3d"),  # metadata only: importing open3d costs seconds
    }


def check_config(cfg: PrepConfig) -> None:
    """Refuse a setting outside its range or one the store layout cannot represent, before any
    work starts (ConfigError naming the setting and its range; the table is config.PREP_BOUNDS)."""
    cfg.validate()


def _poses_for(poses: Any, seq: str, n_seqs: int) -> str | None:
    if poses is None:
        return None
    if isinstance(poses, dict):
        p = poses.get(seq)
        return None if p is None else str(p)
    if n_seqs > 1:
        raise ConfigError("one poses file given for several sequences: pass a dict {seq: file} or one sequence")
    return str(poses)


def make_reader(args: dict[str, Any], check_coverage: bool = True) -> KittiOdometrySequence:
    """The reader a plan's ``reader_args`` describe (``layout`` absent: KITTI, as older plans had)."""
    return _make_layout_reader(
        args.get("layout", "kitti"),
        args["root"],
        args["seq"],
        poses=args["poses"],
        start=args["start"],
        stop=args["stop"],
        check_coverage=check_coverage,
        require_files=not args.get("skip_bad"),
    )


def make_plan(
    root,
    seqs: Sequence[str],
    out,
    config: PrepConfig,
    poses=None,
    start=None,
    stop=None,
    skip_bad: bool = False,
    layout: str = "kitti",
    sources: Sequence[tuple] | None = None,
) -> Plan:
    """The plan of one run. ``layout`` names the reader of ``root`` (`kitti_xmodal.readers.registry`);
    ``sources``, instead of ``root``/``seqs``/``layout``, lists ``(layout, root, seqs)`` triples so
    that one store holds sequences of several layouts (``kitti/00`` beside ``kitti360/0000``)."""
    check_config(config)
    if sources is None:
        sources = [(layout, root, list(seqs))]
    todo = [(lay, r, canonical_sequence(lay, str(s))) for lay, r, ss in sources for s in ss]
    if not todo:
        raise ConfigError("no sequences given")
    names = [schema.store_name(lay, s) for lay, _, s in todo]
    if len(set(names)) != len(names):
        raise ConfigError(f"a sequence is named twice: {names}")
    plans = []
    for (lay, r, seq), name in zip(todo, names):
        args = {
            "root": str(r),
            "seq": seq,
            "poses": _poses_for(poses, seq, len(todo)),
            "start": start,
            "stop": stop,
            "skip_bad": bool(skip_bad),
        }
        if lay != "kitti":
            args["layout"] = lay  # KITTI's reader args stay as they were
        reader = make_reader(args)
        raw_size, fd = _first_frame(reader, config, skip_bad)
        sp = SequencePlan(
            name=name,
            reader_args=args,
            frame_ids=np.asarray(reader.frame_ids),
            poses=reader.poses,
            fingerprint=reader.fingerprint(),
            raw_image_size=raw_size,
            reader=reader,
        )
        sp.attrs = _sequence_attrs(sp, reader, config, fd)
        plans.append(sp)
    return Plan(out=Path(out), config=config, sequences=plans, skip_bad=bool(skip_bad))


def _first_frame(reader, cfg: PrepConfig, skip_bad: bool):
    """The first frame that loads: it fixes the raw image size, the crop and K_net of the sequence.

    Every later image must have the same size (checked per frame), since the crop and the
    intrinsics are recorded once per sequence.
    """
    from ..labels import compute_frame

    last: Exception | None = None
    for i in range(len(reader)):
        try:
            scan, img = reader.load_scan(i), reader.load_image(i)
        except InputError as exc:
            if not skip_bad:
                raise
            last = exc
            continue
        # A layout that declares its image size (KITTI-360's S_rect_00) checks every image against
        # it; KITTI's first image fixes the size.
        declared = getattr(reader, "declared_image_size", None)
        size = declared or (int(img.shape[0]), int(img.shape[1]))
        odd = None if declared else _odd_first_image(reader, i, tuple(size))
        if odd is not None:
            if not skip_bad:
                raise odd
            last = odd
            continue
        return tuple(size), compute_frame(scan, img, reader.calib, cfg, crop=layout_crop(reader, cfg))
    raise InputError(reader.seq_dir, f"no frame of the sequence can be read (last problem: {last})")


def layout_crop(reader, cfg: PrepConfig) -> tuple[int, int, int, int] | None:
    """The network-image crop a layout's reader prescribes (KITTI-360: KITTI camera 2's field,
    `Kitti360Sequence.network_crop`), or None: the full-width band of `crop_box`, KITTI's."""
    crop = getattr(reader, "network_crop", None)
    return None if crop is None else crop(cfg.image)


def _odd_first_image(reader, i: int, size: tuple[int, int]) -> InputError | None:
    """The error naming image ``i`` where it alone differs in size from the two after it.

    The first image that loads fixes the sequence's size; were it the odd one, every later image
    would be refused in its place. The sizes of the next two come from their PNG headers.
    """
    from ..readers.png import read_header

    ids = reader.frame_ids
    nxt = [read_header(reader.image_path(int(ids[j]))) for j in (i + 1, i + 2) if j < len(ids)]
    sizes = {(h.height, h.width) for h in nxt if h is not None}
    if len(nxt) < 2 or None in nxt or len(sizes) != 1 or size in sizes:
        return None
    (h, w) = sizes.pop()
    return InputError(
        reader.image_path(int(ids[i])),
        f"image is {size[1]}x{size[0]} px, the sequence's next images are {w}x{h} "
        f"(the crop and intrinsics are per sequence)",
    )


def _sequence_attrs(sp: SequencePlan, reader, cfg: PrepConfig, fd) -> dict[str, Any]:
    h, w = sp.raw_image_size
    extra = reader.extra_attrs(cfg) if hasattr(reader, "extra_attrs") else {}
    return {
        **extra,
        "format": schema.FORMAT,
        "format_version": schema.FORMAT_VERSION,
        "toolkit_version": TOOLKIT_VERSION,
        "sequence": sp.name,
        "config": cfg.to_dict(),
        "crop_box_raw_px": [int(v) for v in fd.crop_box],
        "raw_image_size": [h, w],
        "K_net": np.asarray(fd.K_net, dtype=float).tolist(),
        "K_raw": reader.calib.K.tolist(),
        "P2": reader.calib.P2.tolist(),
        "T_L_C2": reader.calib.T_L_C2.tolist(),
        "T_C0_C2": reader.calib.T_C0_C2.tolist(),
        "fingerprint": sp.fingerprint,
        "poses_file": str(reader.poses_path),
        "frame_range": [sp.reader_args["start"], sp.reader_args["stop"]],
        "n_frames": sp.n_frames,
        "skip_bad": bool(sp.reader_args["skip_bad"]),
    }


# ------------------------------------------------------------------------------ worker state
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


def _load_frame(reader, row: int, cfg: PrepConfig, raw_size: tuple[int, int]):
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


# ------------------------------------------------------------------------------ frame blocks
@dataclass
class FrameTask:
    out: str
    seq: str
    reader_args: dict[str, Any]
    config: dict[str, Any]
    raw_image_size: tuple[int, int]
    blocks: list[int]
    skip_bad: bool
    keep_geometry: bool = True  # write each frame's geometry to the scratch (`scratch`)


def run_frame_task(task: FrameTask) -> dict[str, Any]:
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
                fd, recs = _load_frame(reader, row, cfg, task.raw_image_size)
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


# ------------------------------------------------------------------------------- pair blocks
@dataclass
class PairTask:
    out: str
    seq: str
    reader_args: dict[str, Any]
    config: dict[str, Any]
    raw_image_size: tuple[int, int]
    blocks: list[int]
    owned_corr_chunks: dict[int, list[int]]  # pair block -> correspondence chunk indices it writes
    frame_cache: int = DEFAULT_FRAME_CACHE
    use_geometry: bool = True  # read frames from the scratch the frame blocks wrote (`scratch`)


def run_pair_task(task: PairTask) -> dict[str, Any]:
    from ..labels import pair_correspondences, pair_seeds, view_similarity, visible_columns_block
    from ..labels.overlap import lidar_overlap_yaw

    cfg = PrepConfig.from_dict(task.config)
    key, reader = _reader(task.reader_args, validated=True)
    tag = scratch.settings_tag(task.config)
    key = f"{key}|{tag}"
    poses = reader.poses
    fids = np.asarray(reader.frame_ids, np.int64)
    g = _open_group(task.out, task.seq)
    P, Q = g["pairs"].shape[0], g["corr_pair"].shape[0]
    scan_digest = np.asarray(g["input_digest"][:, 0])  # 4 bytes a frame: read whole, once a task
    PB, CB, cap, W = cfg.pairs_per_block, cfg.corr_pairs_per_block, cfg.pair.corr_cap, cfg.range.width
    t0 = time.perf_counter()
    computed0, kept0 = _FRAME_STATS["computed"], _FRAME_STATS["kept"]
    n_pairs = n_corr = 0
    T_L_C2 = np.ascontiguousarray(reader.calib.T_L_C2, dtype=np.float64)
    kept = (scratch.sequence_dir(task.out, task.seq), tag) if task.use_geometry else None

    def frame(row):
        return _frame(key, reader, int(row), cfg, task.raw_image_size, int(scan_digest[int(row)]), kept)

    def note(exc: Exception, what: str) -> None:
        exc.add_note(f"while labelling {what} of sequence {task.seq}")

    for b in task.blocks:
        s, e = b * PB, min((b + 1) * PB, P)
        pairs = np.asarray(g["pairs"][s:e], np.int64)
        chunks = task.owned_corr_chunks.get(b, [])
        corr_of: dict[int, Any] = {}  # pair row -> (uv, rc) for the correspondence rows this block owns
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
        _prune_frames(key, set(uniq.tolist()) | set(np.unique(spill_pairs).tolist()), task.frame_cache)
        # Visible columns of the whole block in one call (`kitti_xmodal.labels.block`).
        frames = [frame(r) for r in uniq.tolist()]
        local = np.searchsorted(uniq, pairs)
        try:
            vc = visible_columns_block(frames, local, pairs, poses, T_L_C2, cfg)
        except XmodalError:
            raise
        except Exception as exc:
            note(exc, f"pair block {b} (pair rows {s}..{e - 1})")
            raise
        cam = (
            np.array([f.camera_points for f in frames], np.int64)[local[:, 0]] if len(pairs) else np.zeros(0, np.int64)
        )
        overlap = np.full(e - s, np.nan, np.float32)
        yaw = np.full(e - s, np.nan, np.float32)
        if cfg.pair.lidar_overlap:
            for j, (a, c) in enumerate(local.tolist()):
                t1, t2 = pairs[j]
                overlap[j], yaw[j] = lidar_overlap_yaw(
                    frames[a], frames[c], poses[t1], poses[t2], reader.calib, cfg, T_L_C2
                )
        # Correspondences of the rows of the chunks this block owns, some in later pair blocks.
        if len(need):
            inside = (need >= s) & (need < e)
            cp = np.empty((len(need), 2), np.int64)
            cp[inside] = pairs[need[inside] - s]
            cp[~inside] = spill_pairs[need[~inside] - lo]
            # The sequence's own name (not its store name): the same drive gives the same labels
            # whichever group holds it.
            seeds = pair_seeds(cfg.seed, task.reader_args["seq"], fids[cp[:, 0]], fids[cp[:, 1]])
            for row, (t1, t2), sd in zip(need.tolist(), cp.tolist(), seeds.tolist()):
                try:
                    corr_of[row] = pair_correspondences(
                        frame(t1), frame(t2), poses[t1], poses[t2], reader.calib, cfg, sd
                    )
                except XmodalError:
                    raise
                except Exception as exc:
                    note(exc, f"pair (t1 frame {int(fids[t1])}, t2 frame {int(fids[t2])})")
                    raise
        vs = (
            view_similarity(vc, cam, cfg.view.width, cfg.view.stride)
            if len(vc)
            else np.zeros((0, W // cfg.view.stride), np.float32)
        )
        corr_rows = {}
        for c in chunks:
            cs, ce = c * CB, min((c + 1) * CB, Q)
            rows = np.asarray(g["corr_pair"][cs:ce])
            count = np.zeros(ce - cs, np.int32)
            uv = np.full((ce - cs, cap, 2), schema.CORR_PAD_UV, np.float32)
            rc = np.full((ce - cs, cap, 2), schema.CORR_PAD_RC, np.int16)
            for k, prow in enumerate(rows.tolist()):
                u, r = corr_of[prow]
                m = min(len(u), cap)
                count[k] = m
                uv[k, :m] = u[:m]
                rc[k, :m] = r[:m]
            corr_rows[cs] = (count, uv, rc)
            n_corr += ce - cs
        writer.write_pair_block(g, cfg, b, vc, vs, corr_rows, overlap, yaw)
        n_pairs += e - s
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


def warm_pair_kernels(part: str) -> str:
    """Compile or load one group of the pair phase's kernels (`kitti_xmodal.labels.warmup`)."""
    from ..labels import warmup

    warmup(part)
    return part


def mine(poses: np.ndarray, ok: np.ndarray, cfg: PrepConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs among the frames that loaded, as rows of the sequence; and which get correspondences."""
    from ..labels import mine_pairs

    rows = np.flatnonzero(ok)
    if len(rows) == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32), np.zeros(0, np.int32)
    sub, dist = mine_pairs(np.ascontiguousarray(poses[rows, :3, 3]), cfg.pair.max_distance)
    pairs = rows[np.asarray(sub, dtype=np.int64)].astype(np.int32).reshape(-1, 2)
    dist = np.asarray(dist, dtype=np.float32)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    if not np.array_equal(order, np.arange(len(order))):
        pairs, dist = pairs[order], dist[order]  # the block layout relies on (t1, t2) order
    corr_pair = np.flatnonzero(dist <= cfg.pair.corr_distance).astype(np.int32)
    return pairs, dist, corr_pair


def _runs(blocks: list[int], workers: int) -> list[list[int]]:
    """Group consecutive pair blocks into tasks, largest first ("guided" scheduling).

    A run of consecutive blocks meets one process's frame cache, so only its first block loads
    its whole working set; shrinking runs towards the end keep the last worker from finishing
    alone while the others idle. Inline, one block per task (the cache is shared anyway).
    """
    if workers <= 1:
        return [[b] for b in blocks]
    runs: list[list[int]] = []
    i = 0
    while i < len(blocks):
        size = max(1, (len(blocks) - i) // (2 * workers))
        run = [blocks[i]]
        i += 1
        while i < len(blocks) and len(run) < size and blocks[i] == run[-1] + 1:
            run.append(blocks[i])
            i += 1
        runs.append(run)
    return runs


# --------------------------------------------------------------------------------- summaries
def estimate(plan: Plan) -> list[dict[str, Any]]:
    """Per sequence: frames, pairs, correspondence pairs, blocks and uncompressed bytes (for --dry-run)."""
    cfg = plan.config
    out = []
    for sp in plan.sequences:
        pairs, dist, corr = mine(sp.poses, np.ones(sp.n_frames, bool), cfg)
        N, P, Q = sp.n_frames, len(pairs), len(corr)
        nbytes = 0
        for spec in schema.ARRAYS:
            first = {"frame": N, "pair": P, "corr": Q}[spec.family]
            nbytes += first * int(np.prod(spec.tail(cfg), dtype=np.int64)) * np.dtype(spec.dtype).itemsize
        out.append(
            {
                "sequence": sp.name,
                "frames": N,
                "pairs": P,
                "corr_pairs": Q,
                "frame_blocks": schema.n_blocks(N, cfg.frames_per_block),
                "pair_blocks": schema.n_blocks(P, cfg.pairs_per_block),
                "corr_chunks": schema.n_blocks(Q, cfg.corr_pairs_per_block),
                "bytes_uncompressed": int(nbytes),
                "raw_image_size": sp.raw_image_size,
            }
        )
    return out


# -------------------------------------------------------------------------------------- run
def prepare(
    root,
    seqs,
    out,
    config: PrepConfig = PrepConfig(),
    workers: int = 1,
    overwrite: bool = False,
    poses=None,
    start: int | None = None,
    stop: int | None = None,
    skip_bad: bool = False,
    dask_address: str | None = None,
    dask_client=None,
    progress: bool = True,
    frame_cache: int = DEFAULT_FRAME_CACHE,
    keep_geometry: bool = True,
    stats: dict | None = None,
    repair: bool = False,
    layout: str = "kitti",
    sources: Sequence[tuple] | None = None,
) -> Path:
    """Prepare the label store ``out`` for sequences ``seqs`` of the KITTI-layout folder ``root``.

    Resumes an interrupted run of the same signature (settings, inputs, toolkit version), returns
    at once for a finished one, and refuses a store made otherwise unless ``overwrite``. With
    ``skip_bad`` a frame whose input is bad is recorded as skipped (``frame_ok`` False, the reason
    in the attributes) instead of stopping the run. ``repair`` re-verifies every chunk of an
    existing store of the same signature and recomputes exactly the blocks that own a bad or
    missing one (data_spec.md §7). ``layout`` picks the reader of ``root`` (``"kitti"``,
    ``"kitti360"``); ``sources`` (``[(layout, root, seqs), ...]``) writes several layouts into one
    store (see `make_plan`). ``keep_geometry``: the frame blocks keep each frame's geometry on
    disk beside the store for the pair blocks (`kitti_xmodal.prep.scratch`, ~0.8 MB a KITTI frame
    during the run); False recomputes it from the scans instead (slower, no extra disk).
    ``stats``, if given, receives timings (and, with ``repair``, what was found and recomputed).
    """
    t_start = time.perf_counter()
    if isinstance(seqs, str):
        seqs = [seqs]
    seqs = [str(s) for s in seqs]
    if repair and overwrite:
        raise ValueError("--repair keeps the store and --overwrite replaces it: give one of them")
    plan = make_plan(
        root, seqs, out, config, poses=poses, start=start, stop=stop, skip_bad=skip_bad, layout=layout, sources=sources
    )
    if repair and writer.read_root_attrs(plan.out) is None:
        raise StoreError(f"{plan.out}: no label store here to repair")
    with _driver_lock(plan.out):
        run = PrepRun(
            plan,
            workers=workers,
            overwrite=overwrite,
            dask_address=dask_address,
            dask_client=dask_client,
            progress=progress,
            frame_cache=frame_cache,
            keep_geometry=keep_geometry,
            repair=repair,
            stats={} if stats is None else stats,
            t_start=t_start,
        )
        return run.run()


class PrepRun:
    """One driver run over a plan: open the store, frame blocks, pair index, pair blocks, finalise.

    Each step is one method, in the order the store is written (module docstring); ``repair``
    adds a verification of the chunks each step owns before the step runs.
    """

    def __init__(
        self,
        plan: Plan,
        workers: int,
        overwrite: bool,
        dask_address,
        dask_client,
        progress: bool,
        frame_cache: int,
        keep_geometry: bool,
        repair: bool,
        stats: dict,
        t_start: float,
    ):
        self.plan, self.cfg, self.out = plan, plan.config, plan.out
        self.workers, self.overwrite, self.repair = workers, overwrite, repair
        self.dask_address, self.dask_client = dask_address, dask_client
        self.progress, self.frame_cache = progress, frame_cache
        self.keep_geometry = bool(keep_geometry)
        self.stats, self.t_start = stats, t_start
        self.cfg_dict = self.cfg.to_dict()
        self.groups: dict[str, Any] = {}
        self.counts: dict[str, tuple[int, int, int]] = {}
        self.pair_results: list[dict[str, Any]] = []
        self.found: list[str] = []  # repair: the bad or missing chunks, one line each
        self.redone: dict[str, dict[str, list[int]]] = {}
        self.fresh_pairs: set[str] = set()  # repair: sequences whose pair arrays were made afresh

    def run(self) -> Path:
        from .executors import make_executor

        state = self._open_store()
        if state == "complete":
            return self.out
        self.executor = make_executor(self.workers, self.dask_address, self.dask_client)
        # A cluster's workers run in folders of their own: a relative path would name other files
        # there, so the driver resolves every path it sends (local workers share its folder).
        self.remote = self.executor.name == "dask"
        self.task_out = str(self.out.absolute() if self.remote else self.out)
        self.stats["frames_s"] = self.stats["pairs_s"] = 0.0
        try:
            with Bars(self.progress) as self.bars:
                # One sequence after another, so that the scratch holds one sequence at a time.
                for sp in self.plan.sequences:
                    self._frame_blocks([sp])
                    self._pairs([sp])
                    self._pair_blocks([sp])
                    scratch.remove(self.out, sp.name)
        finally:
            self.executor.close()
        self._finalise()
        return self.out

    # ------------------------------------------------------------------------------ init
    def _open_store(self) -> str:
        plan = self.plan
        # A finished store under other array libraries stays what it is (nothing is added to it); only
        # a resume would mix blocks computed two ways.
        root_group, state = writer.open_for_writing(
            self.out, plan.signature, self.overwrite, ignore=SIGNATURE_FREE, ignore_if_complete=SIGNATURE_ARRAY
        )
        if state != "new" and (self.repair or root_group.attrs.get(schema.REPAIR_ATTR)):
            self._restore_metadata()  # first: the input check below reads the sequence groups
        damaged: list[str] = []
        if state != "new":
            damaged = check_inputs_unchanged(plan, root_group, complete=state == "complete")
        else:
            scratch.remove(self.out)  # one left beside a store deleted by hand is not this run's
        self.stats.update({"state": state, "plan_s": time.perf_counter() - self.t_start})
        if state != "new" and root_group.attrs.get(schema.REPAIR_ATTR):
            self.repair = True  # a repair cut short: only a repair may finish it
        if damaged and not self.repair:
            self._repair_bookkeeping(root_group, state, damaged)
        if self.repair:
            writer.begin_repair(self.out)  # before any change: a crash part way leaves it to the rerun
            state = self.stats["state"] = "repair"
        if state == "complete":
            return state
        self.groups = {
            sp.name: writer.init_sequence(root_group, sp.name, sp.attrs, self.cfg, sp.frame_ids, sp.poses)
            for sp in plan.sequences
        }
        if self.repair:
            for sp in plan.sequences:
                g = self.groups[sp.name]
                missing = [n for n in (*[a.name for a in schema.FRAME_ARRAYS], schema.DONE_FRAMES) if n not in g]
                if missing:
                    raise StoreError(
                        f"{self.out}: sequence {sp.name}: arrays {', '.join(missing)} are gone (metadata "
                        f"lost); --repair recomputes chunks, not arrays: prepare again with --overwrite"
                    )
                writer.write_frame_index(g, sp.frame_ids, sp.poses)
        return state

    def _repair_bookkeeping(self, root_group, state: str, damaged: list[str]) -> None:
        """A store whose record of its own blocks (which frames loaded, what they read, which
        blocks are done) is damaged goes on as a repair, which recomputes the owning blocks: a
        plain resume would trust rows it cannot read, and a finished store would stay broken.

        A finished store made under other array libraries cannot be mended in place, since the
        recomputed blocks would differ from the others (`SIGNATURE_ARRAY`).
        """
        if state == "complete":
            old = writer.comparable_signature(root_group.attrs.get("signature"), SIGNATURE_FREE)
            if old != writer.comparable_signature(self.plan.signature, SIGNATURE_FREE):
                raise StoreError(
                    f"{self.out}: {damaged[0]}, and the store was made under other library versions "
                    f"({writer.describe_difference(old, writer.comparable_signature(self.plan.signature, SIGNATURE_FREE))}),"
                    f" so its blocks cannot be recomputed to match; prepare it again with --overwrite"
                )
        self.stats["repair_cause"] = list(damaged)
        self.repair = True

    def _worker_args(self, sp: SequencePlan) -> dict[str, Any]:
        """The reader arguments a task carries: absolute paths for a cluster (`run`)."""
        if not self.remote:
            return sp.reader_args
        args = dict(sp.reader_args)
        for key in ("root", "poses"):
            if args.get(key) is not None:
                args[key] = str(Path(args[key]).absolute())
        return args

    # ---------------------------------------------------------------------- frame blocks
    def _frame_blocks(self, sequences: list[SequencePlan], scan: bool = True) -> None:
        """The frame blocks of ``sequences``, in one go: they are independent.

        A repair first redoes the blocks owning a bad, missing or misplaced chunk (``scan``),
        then the blocks whose values still do not hold (`_unmark_values`), once.
        """
        t0 = time.perf_counter()
        tasks, bar = [], {}
        for sp in sequences:
            g = self.groups[sp.name]
            if self.repair and scan:
                self._unmark(sp.name, g, ("frame",))
            done = writer.done_blocks(g, schema.DONE_FRAMES)
            todo = [int(b) for b in np.flatnonzero(~done)]
            bar[sp.name] = self.bars.add(f"frames {sp.name}", total=len(done), completed=int(done.sum()))
            # One frame block per task: frame blocks share nothing, and small tasks end the
            # phase evenly across workers.
            tasks.extend(
                FrameTask(
                    self.task_out,
                    sp.name,
                    self._worker_args(sp),
                    self.cfg_dict,
                    sp.raw_image_size,
                    [b],
                    self.plan.skip_bad,
                    self.keep_geometry,
                )
                for b in todo
            )
        for res in self.executor.map_unordered(run_frame_task, tasks):
            self.bars.advance(bar[res["seq"]], len(res["blocks"]))
        self.stats["frames_s"] += time.perf_counter() - t0
        if self.repair and scan:
            again = [sp for sp in sequences if self._unmark_values(sp.name, ("frame",))]
            if again:
                self._frame_blocks(again, scan=False)

    # ------------------------------------------------------------------------------ pairs
    def _pairs(self, sequences: list[SequencePlan]) -> None:
        """Mine the pairs among the frames that loaded and write the pair index (driver only)."""
        for sp in sequences:
            g = self.groups[sp.name]
            ok = np.asarray(g["frame_ok"][:], dtype=bool)
            if schema.DONE_PAIRS not in g:
                writer.init_pairs(g, self.cfg, *mine(sp.poses, ok, self.cfg))
            elif self.repair:
                pairs, dist, corr_pair = mine(sp.poses, ok, self.cfg)
                if (g["pairs"].shape[0], g["corr_pair"].shape[0]) != (len(pairs), len(corr_pair)):
                    # The frames that loaded differ from those the pair arrays were made for:
                    # every pair block is stale, so the pair arrays start afresh.
                    del g[schema.DONE_PAIRS]
                    writer.init_pairs(g, self.cfg, pairs, dist, corr_pair)
                    self.fresh_pairs.add(sp.name)  # the inventory's pair chunks are of the old arrays
                else:
                    writer.write_pair_index(g, pairs, dist, corr_pair)
            self.counts[sp.name] = (int(ok.sum()), int(g["pairs"].shape[0]), int(g["corr_pair"].shape[0]))

    # ----------------------------------------------------------------------- pair blocks
    def _pair_blocks(self, sequences: list[SequencePlan], scan: bool = True) -> None:
        """The pair blocks of ``sequences``; a repair redoes blocks as `_frame_blocks` does."""
        t0 = time.perf_counter()
        if self.executor.workers > 1 and not getattr(self, "_warmed", False):
            # In a fresh checkout every worker would compile all the pair kernels itself (~25 s);
            # one group each, side by side, and each then loads the other's from Numba's cache.
            list(self.executor.map_unordered(warm_pair_kernels, ["correspondences", "visibility"]))
            self._warmed = True
        tasks, bar = [], {}
        for sp in sequences:
            g = self.groups[sp.name]
            owners = corr_chunk_owners(np.asarray(g["corr_pair"][:]), self.cfg)
            if self.repair and scan:
                self._unmark(sp.name, g, ("pair", "corr"))
            owned: dict[int, list[int]] = {}
            for c, b in enumerate(owners.tolist()):
                owned.setdefault(int(b), []).append(c)
            done = writer.done_blocks(g, schema.DONE_PAIRS)
            todo = [int(b) for b in np.flatnonzero(~done)]
            bar[sp.name] = self.bars.add(f"pairs  {sp.name}", total=len(done), completed=int(done.sum()))
            for run in _runs(todo, self.executor.workers):
                tasks.append(
                    PairTask(
                        self.task_out,
                        sp.name,
                        self._worker_args(sp),
                        self.cfg_dict,
                        sp.raw_image_size,
                        run,
                        {b: owned.get(b, []) for b in run},
                        self.frame_cache,
                        self.keep_geometry,
                    )
                )
        for res in self.executor.map_unordered(run_pair_task, tasks):
            self.pair_results.append(res)
            self.bars.advance(bar[res["seq"]], len(res["blocks"]))
        self.stats["pairs_s"] += time.perf_counter() - t0
        if self.repair and scan:
            again = [sp for sp in sequences if self._unmark_values(sp.name, ("pair", "corr"))]
            if again:
                self._pair_blocks(again, scan=False)

    # -------------------------------------------------------------------------- finalise
    def _finalise(self) -> None:
        """Check every done-mask, record counts and skipped frames, then complete and consolidate."""
        t0 = time.perf_counter()
        final = {}
        for sp in self.plan.sequences:
            g = self.groups[sp.name]
            for mask in schema.DONE_ARRAYS:
                d = writer.done_blocks(g, mask)
                if not d.all():
                    raise StoreError(
                        f"{self.out}: sequence {sp.name}: {int((~d).sum())} blocks of {mask} not done after the run"
                    )
            n_ok, P, Q = self.counts[sp.name]
            final[sp.name] = {
                "counts": {
                    "frames": sp.n_frames,
                    "frames_ok": n_ok,
                    "frames_skipped": sp.n_frames - n_ok,
                    "pairs": P,
                    "corr_pairs": Q,
                },
                "skipped_frames": _skip_reasons(sp, g, self.cfg),
            }
        # Before the completion flag: a complete store never holds the scratch.
        scratch.remove(self.out)
        writer.finalise(self.out, final)
        self.stats.update(
            {
                "finalise_s": time.perf_counter() - t0,
                "total_s": time.perf_counter() - self.t_start,
                "frames_computed_in_pair_blocks": sum(r["frames_computed"] for r in self.pair_results),
                "frames_kept_for_pair_blocks": sum(r.get("frames_kept", 0) for r in self.pair_results),
                "executor": self.executor.name,
                "workers": self.executor.workers,
            }
        )
        if self.repair:
            self.stats["repair"] = {"problems": list(self.found), "recomputed": self.redone}
            self._verify_repair()

    # ---------------------------------------------------------------------------- repair
    def _unmark(self, seq: str, g, families: tuple[str, ...]) -> list[int]:
        """Mark the blocks owning a bad or missing chunk of ``families`` as not done, and drop those
        blocks' chunks; returns the blocks.

        Every chunk of a redone block is removed, not only the bad one, so the block is written
        afresh (a partial last chunk would otherwise be merged into bytes that do not decode).
        """
        from ..store.chunks import scan_sequence

        group_dir = self.out / schema.group_path(seq)
        mask = schema.DONE_MASK_OF[families[0]]
        inventory = g.attrs.get(schema.INVENTORY_ATTR)
        if not isinstance(inventory, dict) or (mask == schema.DONE_PAIRS and seq in self.fresh_pairs):
            inventory = None
        problems = scan_sequence(g, group_dir, self.cfg, families, inventory=inventory)
        self.found.extend(f"sequence {seq}: {p}" for p in problems)
        # A bad done-mask element is its own block; worker chunks name theirs. (Driver arrays were
        # rewritten from the plan before this scan, so any problem there would be a new fault.)
        blocks = sorted(
            {p.owner[1] for p in problems if p.owner is not None} | {p.chunk for p in problems if p.array == mask}
        )
        self.redone.setdefault(seq, {})["frame_blocks" if mask == schema.DONE_FRAMES else "pair_blocks"] = blocks
        self._drop_blocks(seq, g, families, blocks)
        return blocks

    def _unmark_values(self, seq: str, families: tuple[str, ...]) -> list[int]:
        """After the chunk repair of ``families``: mark the blocks whose values do not hold (a
        view_similarity that does not follow from visible_columns, say) as not done, so that
        they are recomputed too; returns them."""
        from ..store.check import block_value_problems

        g = self.groups[seq]
        mask = schema.DONE_MASK_OF[families[0]]
        found = [(m, b, msg) for m, b, msg in block_value_problems(g, self.cfg, (families[0],)) if m == mask]
        self.found.extend(f"sequence {seq}: {msg}" for _, _, msg in found)
        blocks = sorted({b for _, b, _ in found})
        key = "frame_blocks" if mask == schema.DONE_FRAMES else "pair_blocks"
        redone = self.redone.setdefault(seq, {})
        redone[key] = sorted(set(redone.get(key, [])) | set(blocks))
        self._drop_blocks(seq, g, families, blocks)
        return blocks

    def _drop_blocks(self, seq: str, g, families: tuple[str, ...], blocks: list[int]) -> None:
        """Mark ``blocks`` not done, then remove every chunk they write."""
        from ..store.chunks import delete_chunk

        if not blocks:
            return
        group_dir = self.out / schema.group_path(seq)
        mask = schema.DONE_MASK_OF[families[0]]
        writer.set_done(g, mask, blocks, False)  # first: a crash from here on leaves them to redo
        corr_pair = np.asarray(g["corr_pair"][:]) if "corr" in families else None
        for spec in schema.ARRAYS:
            if spec.family not in families or spec.writer != "worker":
                continue
            arr = g[spec.name]
            n_chunks = schema.n_blocks(arr.shape[0], arr.shards[0] if arr.shards else arr.chunks[0])
            owners = schema.chunk_owners(spec, self.cfg, n_chunks, corr_pair)
            for c in np.flatnonzero(np.isin(owners, blocks)).tolist():
                delete_chunk(arr, group_dir / spec.name, c)

    def _restore_metadata(self) -> None:
        """Rewrite lost or garbled ``zarr.json`` files (`store.metadata.restore`). A pair or
        correspondence array nothing could restore takes the pair done-mask with it, so that the
        pair arrays are made afresh and every pair block recomputed."""
        import shutil

        from ..store import metadata

        plans = {sp.name: (sp.attrs, self.cfg, sp.n_frames) for sp in self.plan.sequences}
        self.found.extend(metadata.restore(self.out, plans))
        for sp in self.plan.sequences:
            seq_dir = self.out / schema.group_path(sp.name)
            lost = [
                a.name
                for a in (*schema.PAIR_ARRAYS, *schema.CORR_ARRAYS)
                if metadata.read_node(seq_dir / a.name)[0] is None
            ]
            if lost and (seq_dir / schema.DONE_PAIRS).is_dir():
                shutil.rmtree(seq_dir / schema.DONE_PAIRS)
                self.found.append(f"sequence {sp.name}: {', '.join(lost)} not restorable; the pair arrays start afresh")

    def _verify_repair(self) -> None:
        """A repair ends in a store that passes ``--check``, or says what it could not repair."""
        from ..store.check import check_store

        left = check_store(self.out)
        self.stats["repair"]["remaining"] = left
        if left:
            more = f" (and {len(left) - 1} more)" if len(left) > 1 else ""
            raise StoreError(
                f"{self.out}: --repair could not repair {len(left)} problem(s): {left[0]}{more}; "
                f"`xmodal-info --check {self.out}` lists them"
            )


@contextmanager
def _driver_lock(out: Path):
    """One driver per store: a second one would create arrays under the first one's workers.

    The lock is an OS lock (``flock``) on ``STORE.lock``, beside the store (not in it, so zarr
    never sees it), taken atomically and held on the open file for the whole run: the kernel
    drops it when the driver exits in any way, kill -9 included, so a lock file left behind is
    never stale, and no read-then-delete race can admit two drivers. The file holds the holder's
    host and pid for the message only. After taking the lock the driver checks that the path
    still names the file it locked (a finishing driver unlinks it), else it locks again.

    The lock belongs to the store, not to the name it was reached by: it lies beside the real
    path (symlinks resolved), so a second driver through a symlink meets the same lock.
    """
    import fcntl
    import os
    import socket

    real = Path(os.path.realpath(out))
    lock = real.with_name(real.name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.read(fd, 256).decode(errors="replace").strip() or "pid unknown"
            finally:
                os.close(fd)
            raise StoreError(
                f"{out}: another xmodal-prep ({holder}) is writing this store; wait for it to "
                f"finish (its lock is {lock})"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # locked a file that its holder unlinked on the way out: take the new one
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{socket.gethostname()} {os.getpid()}".encode())
        yield
    finally:
        try:
            lock.unlink(missing_ok=True)  # while still holding the lock, so no one holds the unlinked file alone
        finally:
            os.close(fd)


#: The frame arrays that record what each frame block read: which frames loaded, and the size,
#: mtime and digest of their inputs. Every rerun reads them first (`check_inputs_unchanged`), so a
#: damaged chunk of one must not stop it: its rows are unknown, and its block is recomputed.
BOOKKEEPING_ARRAYS = ("frame_ok", "input_stat", "input_digest")


def _read_bookkeeping(g, group_dir: Path, done: np.ndarray) -> tuple[dict[str, np.ndarray], list]:
    """The bookkeeping arrays of one sequence group, and the absent or bad chunks among those of
    done frame blocks (`kitti_xmodal.store.chunks.ChunkProblem`, owner set; a chunk is a block).

    The rows of a chunk that does not decode read as the fill value. Cheap when nothing is wrong:
    one stat per chunk file and one read per array.
    """
    from ..store.chunks import scan_array

    values: dict[str, np.ndarray] = {}
    problems = []
    for name in BOOKKEEPING_ARRAYS:
        if name not in g:
            continue
        arr = g[name]
        found = scan_array(arr, group_dir / name, decode=False)
        try:
            values[name] = np.asarray(arr[:])
        except Exception:  # noqa: BLE001 - a chunk that does not decode: find which, read the others
            found = scan_array(arr, group_dir / name)
            bad = {p.chunk for p in found}
            out = np.full(arr.shape, arr.fill_value, dtype=arr.dtype)
            rows = int(arr.chunks[0])
            for c in range(schema.n_blocks(arr.shape[0], rows)):
                if c not in bad:
                    out[c * rows : (c + 1) * rows] = arr[c * rows : (c + 1) * rows]
            values[name] = out
        problems.extend(
            p.with_owner(schema.DONE_FRAMES, p.chunk) for p in found if p.chunk < len(done) and done[p.chunk]
        )
    return values, problems


def check_inputs_unchanged(plan: Plan, root_group, complete: bool = False) -> list[str]:
    """Refuse a resumed or finished store whose inputs changed since its frame blocks read them;
    return what of the store's own record could not be read (empty: all of it).

    The fingerprint sees names and sizes; this sees content, cheaply: a file whose size and
    mtime equal what its frame block recorded (``input_stat``) is taken as unchanged; any other
    is hashed again and compared with ``input_digest``. A finished store rerun on untouched
    inputs therefore costs one stat per file, as before.

    A bookkeeping chunk (`BOOKKEEPING_ARRAYS`) of a done block that is lost or does not decode
    leaves its rows unverified (their block is to be recomputed from the inputs as they are
    now), and is returned, one line each. So is, in a ``complete`` store, a done-mask element
    that does not read as done.
    """
    from ..readers import file_digest

    algorithm = (root_group.attrs.get("signature") or {}).get("input_digest", "crc32")
    damaged: list[str] = []
    for sp in plan.sequences:
        try:
            g = root_group[schema.group_path(sp.name)]
        except KeyError:
            continue
        if complete:
            for mask in schema.DONE_ARRAYS:
                if mask in g:
                    d = writer.done_blocks(g, mask)
                    damaged.extend(f"sequence {sp.name}: {mask} element {b}: not done" for b in np.flatnonzero(~d))
        if schema.DONE_FRAMES not in g or "input_digest" not in g:
            continue
        done = writer.done_blocks(g, schema.DONE_FRAMES)
        if not done.any():
            continue
        values, problems = _read_bookkeeping(g, plan.out / schema.group_path(sp.name), done)
        damaged.extend(f"sequence {sp.name}: {p}" for p in problems)
        known = np.repeat(done, plan.config.frames_per_block)[: sp.n_frames]
        for p in problems:
            known[p.rows[0] : p.rows[1] + 1] = False
        rows = np.flatnonzero(known & np.asarray(values["frame_ok"], dtype=bool))
        if not len(rows):
            continue
        recorded = values["input_stat"][rows]
        now = sp.reader.input_stats()[rows]
        suspects = np.argwhere((recorded != now).any(axis=2))
        if not len(suspects):
            continue
        digests = values["input_digest"]
        for j, k in suspects.tolist():
            row = int(rows[j])
            path = sp.reader.input_paths(row)[k]
            try:
                same = file_digest(path, algorithm) == int(digests[row, k])
            except OSError:
                same = False
            if not same:
                raise InputError(
                    path,
                    "content changed since this store was made from it (its digest differs "
                    "from the store's input_digest, though name and size agree); restore the "
                    "file, or rerun with --overwrite to prepare the store again",
                )
    return damaged


def _skip_reasons(sp: SequencePlan, g, cfg: PrepConfig) -> list[dict[str, Any]]:
    """Why each skipped frame was skipped, found again by loading it (bad frames are few).

    Re-deriving the reason keeps workers from writing attributes, and survives a resumed run.
    """
    ok = np.asarray(g["frame_ok"][:], dtype=bool)
    bad_rows = np.flatnonzero(~ok)
    if len(bad_rows) == 0:
        return []
    reader = make_reader(sp.reader_args)
    out = []
    for row in bad_rows.tolist():
        try:
            _load_frame(reader, row, cfg, sp.raw_image_size)[0]
            reason = "input could not be read during the run but loads now (changed while running?)"
        except InputError as exc:
            reason = str(exc)
        out.append({"row": int(row), "frame_id": int(sp.frame_ids[row]), "reason": reason})
    return out


def plan_only(
    root,
    seqs,
    config: PrepConfig = PrepConfig(),
    poses=None,
    start=None,
    stop=None,
    skip_bad: bool = False,
    layout: str = "kitti",
) -> tuple[Plan, list[dict[str, Any]]]:
    """The plan and its estimate without touching any store (``--dry-run``)."""
    if isinstance(seqs, str):
        seqs = [seqs]
    plan = make_plan(
        root,
        [str(s) for s in seqs],
        Path("."),
        config,
        poses=poses,
        start=start,
        stop=stop,
        skip_bad=skip_bad,
        layout=layout,
    )
    return plan, estimate(plan)
