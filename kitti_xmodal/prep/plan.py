"""The plan of a prep run: which sequences, read how, and what the store they make looks like.

`make_plan` opens every sequence through its reader (which validates calibration, poses and the
file list), reads the first frame that loads (it fixes the raw image size, the crop and K_net of
the sequence), fingerprints the inputs and records the attributes each sequence group will hold.
`Plan.signature` is what a resumed run must match; `mine` lists the pairs of a sequence and
`estimate` sizes a plan without writing anything (``--dry-run``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__ as TOOLKIT_VERSION
from ..config import PrepConfig
from ..errors import ConfigError, InputError
from ..readers import KittiOdometrySequence, canonical_sequence
from ..readers import make_reader as _make_layout_reader
from ..readers.kitti import DIGEST
from ..store import schema
from .options import PrepOptions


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


def make_plan(root, seqs: Sequence[str], out, config: PrepConfig, options: PrepOptions = PrepOptions()) -> Plan:
    """The plan of one run. ``options.layout`` names the reader of ``root``
    (`kitti_xmodal.readers.registry`); ``options.sources``, instead of ``root``/``seqs``/``layout``,
    lists ``(layout, root, seqs)`` triples so that one store holds sequences of several layouts
    (``kitti/00`` beside ``kitti360/0000``)."""
    check_config(config)
    sources = options.sources
    if sources is None:
        sources = [(options.layout, root, list(seqs))]
    todo = [(lay, r, canonical_sequence(lay, str(s))) for lay, r, ss in sources for s in ss]
    if not todo:
        raise ConfigError("no sequences given")
    names = [schema.store_name(lay, s) for lay, _, s in todo]
    if len(set(names)) != len(names):
        raise ConfigError(f"a sequence is named twice: {names}")
    skip_bad = bool(options.skip_bad)
    plans = []
    for (lay, r, seq), name in zip(todo, names):
        args = {
            "root": str(r),
            "seq": seq,
            "poses": _poses_for(options.poses, seq, len(todo)),
            "start": options.start,
            "stop": options.stop,
            "skip_bad": skip_bad,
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
    return Plan(out=Path(out), config=config, sequences=plans, skip_bad=skip_bad)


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


def plan_only(
    root, seqs, config: PrepConfig = PrepConfig(), options: PrepOptions = PrepOptions()
) -> tuple[Plan, list[dict[str, Any]]]:
    """The plan and its estimate without touching any store (``--dry-run``); of ``options``
    only those naming the inputs count (poses, start, stop, skip_bad, layout, sources)."""
    if isinstance(seqs, str):
        seqs = [seqs]
    plan = make_plan(root, [str(s) for s in seqs], Path("."), config, options)
    return plan, estimate(plan)
