"""Names, dtypes, shapes and chunking of the label store, format version 3.

This module is the single source of truth for the layout; ``data_spec.md`` documents the same
table for people, and ``xmodal-info --check`` verifies stores against it.

Arrays come in three families, each chunked by the block size of its work unit so that two
workers never write into one chunk (the measured zarr trap: concurrent writers of one chunk or
shard silently lose data):

- frame arrays, first axis N (frames), chunk ``frames_per_block``;
- pair arrays, first axis P (pairs), chunk ``pairs_per_block``;
- correspondence arrays, first axis Q (pairs within ``corr_distance``), chunk ``corr_pairs_per_block``.

The done-masks hold one element per block, each element its own chunk, for the same reason.

Every chunk (the inner chunks and the index of every shard included) ends with a CRC-32C, and
every chunk is stored even when it holds only the fill value, so that a chunk that rots fails
on read and a chunk that goes missing is told apart from one that was never written. The
finalisation records every chunk file's size and digests per position (`INVENTORY_ATTR`,
`kitti_xmodal.store.inventory`), so that a chunk that is whole but in the wrong place is told
apart from the right one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import zarr.codecs

from ..config import PrepConfig

FORMAT = "kitti-xmodal"
FORMAT_VERSION = 3
#: What changed at each version, for the message that refuses an older store.
OLDER_VERSIONS = {
    1: "made with the old clipped-row rule, which counted points outside the LiDAR's vertical field of "
    "view as visible (data_spec.md §3.3)",
    2: "made without the chunk inventory that lets readers refuse a lost or misplaced chunk (data_spec.md §7), "
    "and whose visible_columns hold one pair block per chunk (version 3 shards them, data_spec.md §1)",
}
SEQUENCES_GROUP = "kitti"  # KITTI odometry sequences live at STORE/kitti/<seq>
#: One root group per dataset layout (`kitti_xmodal.readers.registry`): STORE/<group>/<seq>.
DATASET_GROUPS = ("kitti", "kitti360")


def store_name(group: str, seq: str) -> str:
    """A sequence's name in a store: ``00`` for the KITTI group (as every store before KITTI-360
    named it), ``<group>/<seq>`` for the others (``kitti360/0000``); data_spec.md §1."""
    return str(seq) if group == SEQUENCES_GROUP else f"{group}/{seq}"


def group_path(name: str) -> str:
    """The zarr path of the group of a sequence named ``name`` (`store_name`): ``kitti/00``, ``kitti360/0000``."""
    name = str(name)
    return name if "/" in name else f"{SEQUENCES_GROUP}/{name}"


def array_of(g: zarr.Group, name: str) -> zarr.Array:
    """Array ``name`` of group ``g``, typed as an array: the format fixes which names are arrays."""
    return cast(zarr.Array, g[name])


def group_of(root: zarr.Group, path: str) -> zarr.Group:
    """Group ``path`` of ``root``, typed as a group: the format fixes which names are groups."""
    return cast(zarr.Group, root[path])


def split_name(name: str) -> tuple[str, str]:
    """(group, sequence) of a store name: ``"00"`` -> ("kitti", "00"), ``"kitti360/0000"`` -> ("kitti360", "0000")."""
    group, _, seq = group_path(name).partition("/")
    return group, seq


#: Root attribute written last, by the driver only, once every block of every sequence is done.
COMPLETE_ATTR = "complete"
#: Root attribute present only while ``xmodal-prep --repair`` works on a store (removed by the
#: finalisation): a rerun of a repair cut short goes on repairing.
REPAIR_ATTR = "repair_pending"
#: Sequence-group attribute written by the finalisation: per array, per chunk position, the
#: chunk file's [size in bytes, last 4 bytes as uint32, CRC-32C of the whole file].
INVENTORY_ATTR = "chunk_inventory"

#: ``visible_columns`` is stored as uint16; a count never comes near this on KITTI (a range column
#: spans 0.4° of azimuth), but the writer saturates rather than wrapping around if it ever does.
VISIBLE_COLUMNS_MAX = np.iinfo(np.uint16).max

#: Padding of the fixed-capacity correspondence rows beyond ``corr_count``.
CORR_PAD_UV = -1.0
CORR_PAD_RC = -1


@dataclass(frozen=True)
class ArraySpec:
    name: str
    family: str  # "frame" | "pair" | "corr" | "done"
    dtype: str
    tail: Callable[[PrepConfig], tuple[int, ...]]  # shape after the first axis
    fill: object
    writer: str  # "driver" (written once before workers start) | "worker" (one block per unit)
    units: str
    #: zarr v3 ``dimension_names``, first axis included: what xarray labels the axes with. A name
    #: means one length everywhere in a sequence group (xarray requires it), hence ``row``/``col``
    #: for the range image and ``image_row``/``image_col`` for the network image.
    dims: tuple[str, ...] = ()
    #: Sharded arrays keep one block per shard (still one writer per shard) but one row per inner
    #: chunk, so that a training read of one frame or pair decodes that row alone instead of the
    #: whole block (measured: 51 ms -> 2.9 ms per image, 23 ms -> 2.4 ms per range image).
    sharded: bool = False
    #: Rows per inner chunk of a sharded array (at most, `expected_chunks`): one for the frame
    #: and correspondence rows, which are read one at a time and are large enough alone; more
    #: for ``visible_columns``, whose 1.8 KB rows would otherwise make a shard of thousands of
    #: inner chunks, each costing zarr about a millisecond when a whole block is read.
    inner_rows: int = 1


def _none(cfg: PrepConfig) -> tuple[int, ...]:
    return ()


ARRAYS: tuple[ArraySpec, ...] = (
    ArraySpec("frame_id", "frame", "int32", _none, -1, "driver", "KITTI frame number (file stem)", ("frame",)),
    ArraySpec(
        "pose", "frame", "float64", lambda c: (4, 4), 0.0, "driver", "T_W_C2, metres", ("frame", "pose_row", "pose_col")
    ),
    ArraySpec(
        "range",
        "frame",
        "float32",
        lambda c: (c.range.height, c.range.width),
        0.0,
        "worker",
        "metres, 0 = no return",
        ("frame", "row", "col"),
        sharded=True,
    ),
    ArraySpec(
        "image",
        "frame",
        "uint8",
        lambda c: (c.image.height, c.image.width, 3),
        0,
        "worker",
        "RGB",
        ("frame", "image_row", "image_col", "channel"),
        sharded=True,
    ),
    ArraySpec("frame_ok", "frame", "bool", _none, False, "worker", "False = skipped (bad input)", ("frame",)),
    ArraySpec("camera_points", "frame", "int32", _none, 0, "worker", "|P'_t|, points", ("frame",)),
    ArraySpec(
        "input_digest",
        "frame",
        "uint32",
        lambda c: (2,),
        0,
        "worker",
        "CRC-32 of the scan and image file bytes, 0 = skipped",
        ("frame", "input_file"),
    ),
    ArraySpec(
        "input_stat",
        "frame",
        "int64",
        lambda c: (2, 2),
        -1,
        "worker",
        "[size, mtime_ns] of the scan and image as read",
        ("frame", "input_file", "stat"),
    ),
    ArraySpec(
        "pairs", "pair", "int32", lambda c: (2,), -1, "driver", "row of image t1, row of cloud t2", ("pair", "member")
    ),
    ArraySpec("pair_distance", "pair", "float32", _none, 0.0, "driver", "metres between camera centres", ("pair",)),
    ArraySpec("pair_corr", "pair", "int32", _none, -1, "driver", "row in the corr_* arrays, -1 = none", ("pair",)),
    ArraySpec(
        "visible_columns",
        "pair",
        "uint16",
        lambda c: (c.range.width,),
        0,
        "worker",
        "points",
        ("pair", "col"),
        # Format version 3: a shard per pair block of 64-row inner chunks, so that reading one
        # pair decodes 64 rows (about 15 KB stored) instead of the whole 4096-row block.
        sharded=True,
        inner_rows=64,
    ),
    ArraySpec(
        "view_similarity",
        "pair",
        "float32",
        lambda c: (c.range.width // c.view.stride,),
        0.0,
        "worker",
        "ratio in [0, 1]",
        ("pair", "view"),
    ),
    ArraySpec(
        "lidar_overlap",
        "pair",
        "float32",
        _none,
        float("nan"),
        "worker",
        "ratio in [0, 1], OverlapNet-style overlap of scan t1 with scan t2; NaN = not computed",
        ("pair",),
    ),
    ArraySpec(
        "lidar_yaw",
        "pair",
        "float32",
        _none,
        float("nan"),
        "worker",
        "radians in [-pi, pi], yaw of LiDAR t2 relative to LiDAR t1, counter-clockwise from above",
        ("pair",),
    ),
    ArraySpec("corr_pair", "corr", "int32", _none, -1, "driver", "row in the pair arrays", ("corr",)),
    ArraySpec(
        "corr_count", "corr", "int32", _none, 0, "worker", "valid rows of corr_image_uv / corr_range_rc", ("corr",)
    ),
    ArraySpec(
        "corr_image_uv",
        "corr",
        "float32",
        lambda c: (c.pair.corr_cap, 2),
        CORR_PAD_UV,
        "worker",
        "network-image pixels (u, v)",
        ("corr", "corr_point", "uv"),
        sharded=True,
    ),
    ArraySpec(
        "corr_range_rc",
        "corr",
        "int16",
        lambda c: (c.pair.corr_cap, 2),
        CORR_PAD_RC,
        "worker",
        "range-image pixel (row, col)",
        ("corr", "corr_point", "rc"),
        sharded=True,
    ),
)
DONE_FRAMES = "done_frame_blocks"
DONE_PAIRS = "done_pair_blocks"
DONE_ARRAYS = (DONE_FRAMES, DONE_PAIRS)
#: Dimension names of the done-masks (one element per block).
DONE_DIMS = {DONE_FRAMES: ("frame_block",), DONE_PAIRS: ("pair_block",)}

BY_NAME = {a.name: a for a in ARRAYS}
FRAME_ARRAYS = tuple(a for a in ARRAYS if a.family == "frame")
PAIR_ARRAYS = tuple(a for a in ARRAYS if a.family == "pair")
CORR_ARRAYS = tuple(a for a in ARRAYS if a.family == "corr")
#: The names of CONTRACTS.md, in a fixed order (for readers and checks).
ARRAY_NAMES = tuple(a.name for a in ARRAYS)


def block_size(cfg: PrepConfig, family: str) -> int:
    return {"frame": cfg.frames_per_block, "pair": cfg.pairs_per_block, "corr": cfg.corr_pairs_per_block}[family]


def n_blocks(length: int, size: int) -> int:
    return -(-int(length) // int(size))


#: Blosc codec of each array that does not take the default, (cname, clevel, shuffle), chosen
#: by measured write cost against size on KITTI blocks (docs/performance.md, "Codecs"): the four
#: large arrays are written once per block by the prep and read row by row by training, where
#: LZ4 both encodes 3-4x and decodes 2x faster than zstd. Bit shuffle suits the images (8-bit
#: RGB: 7 % smaller than zstd alone, at a third of the write cost) and the int16 range pixels of
#: the correspondences (a third smaller).
# (cname, clevel, shuffle) in BloscCodec's spelling.
CODECS: dict[str, tuple[Any, int, Any]] = {
    "range": ("lz4", 5, "shuffle"),
    "image": ("lz4", 5, "bitshuffle"),
    "corr_image_uv": ("lz4", 5, "shuffle"),
    "corr_range_rc": ("zstd", 1, "bitshuffle"),
}


def compressors_for(dtype: str, checksum: bool = True, name: str | None = None) -> tuple:
    """The Blosc codec of array ``name`` (`CODECS`; by default zstd at level 1, byte shuffle for
    multi-byte dtypes), then a CRC-32C of the compressed bytes.

    The small arrays keep zstd level 1: their blocks cost milliseconds either way, and it stores
    visible_columns a third smaller than LZ4. The checksum comes last so that it covers exactly
    the bytes on disk: any zarr v3 reader verifies it on every decode, and a flipped byte raises
    instead of reading back as other metres (benchmarks/bench_checksum.py). Which compressor
    wrote a chunk is the writer's choice; every reader decodes any of them (data_spec.md §1).
    """
    default: tuple[Any, int, Any] = ("zstd", 1, "shuffle" if np.dtype(dtype).itemsize > 1 else "noshuffle")
    cname, clevel, shuffle = CODECS.get(name, default) if name else default
    blosc = zarr.codecs.BloscCodec(cname=cname, clevel=clevel, shuffle=shuffle)
    return (blosc, zarr.codecs.Crc32cCodec()) if checksum else (blosc,)


def done_mask_compressors(checksum: bool = True) -> tuple:
    """The done-masks stay uncompressed (one byte a chunk) but carry the checksum too: a torn or
    rotten element must read as an error (counted as not done), never as a stray True."""
    return (zarr.codecs.Crc32cCodec(),) if checksum else ()


def storage_codecs(spec: ArraySpec, cfg: PrepConfig, checksum: bool = True) -> dict:
    """``create_array`` arguments for the chunking and codec chain of ``spec``.

    Sharded arrays get their sharding codec built here rather than by ``shards=``, so that both
    checksums are explicit in the format (not inherited from a zarr default): one at the end of
    each inner chunk's chain and one on the shard index.
    """
    compressors = compressors_for(spec.dtype, checksum, spec.name)
    if not spec.sharded:
        return {"chunks": expected_chunks(spec, cfg), "compressors": compressors}
    index: list[Any] = [zarr.codecs.BytesCodec(), zarr.codecs.Crc32cCodec()] if checksum else [zarr.codecs.BytesCodec()]
    sharding = zarr.codecs.ShardingCodec(
        chunk_shape=expected_chunks(spec, cfg), codecs=[zarr.codecs.BytesCodec(), *compressors], index_codecs=index
    )
    return {"chunks": expected_shards(spec, cfg), "serializer": sharding, "compressors": None}


def codec_chains(array) -> dict[str, list[str]]:
    """Names of the codecs of a stored array, per chain: ``chunk`` (a plain array's chunks, or a
    shard's inner chunks) and, for sharded arrays, ``index``."""
    codecs = list(array.metadata.codecs)
    if len(codecs) == 1 and isinstance(codecs[0], zarr.codecs.ShardingCodec):
        sh = codecs[0]
        return {
            "chunk": [str(c.to_dict()["name"]) for c in sh.codecs],
            "index": [str(c.to_dict()["name"]) for c in sh.index_codecs],
        }
    return {"chunk": [str(c.to_dict()["name"]) for c in codecs]}


def corr_chunk_owners(corr_pair: np.ndarray, cfg: PrepConfig) -> np.ndarray:
    """Pair block that writes each correspondence chunk: the one holding the chunk's first row."""
    first_rows = np.asarray(corr_pair[:: cfg.corr_pairs_per_block], dtype=np.int64)
    return first_rows // cfg.pairs_per_block


def chunk_owners(spec: ArraySpec, cfg: PrepConfig, n_chunks: int, corr_pair: np.ndarray | None = None) -> np.ndarray:
    """The block (of ``done_frame_blocks`` or ``done_pair_blocks``) that writes each chunk of a
    worker-written array: frame and pair arrays hold one block per chunk or shard, correspondence
    chunks belong to the pair block of their first row (``corr_chunk_owners``)."""
    if spec.family == "corr":
        if corr_pair is None:
            raise ValueError(f"the owners of {spec.name}'s chunks follow corr_pair, which was not given")
        return corr_chunk_owners(corr_pair, cfg)
    return np.arange(n_chunks, dtype=np.int64)


DONE_MASK_OF = {"frame": DONE_FRAMES, "pair": DONE_PAIRS, "corr": DONE_PAIRS}


def expected_shape(spec: ArraySpec, cfg: PrepConfig, n: int, p: int, q: int) -> tuple[int, ...]:
    first = {"frame": n, "pair": p, "corr": q}[spec.family]
    return (first, *spec.tail(cfg))


def expected_chunks(spec: ArraySpec, cfg: PrepConfig) -> tuple[int, ...]:
    """The (inner) chunk shape: ``inner_rows`` rows for sharded arrays (fewer where the block
    size is not a multiple of it: their greatest common divisor, so that inner chunks tile the
    shard), one block otherwise."""
    block = block_size(cfg, spec.family)
    rows = math.gcd(spec.inner_rows, block) if spec.sharded else block
    return (rows, *spec.tail(cfg))


def expected_shards(spec: ArraySpec, cfg: PrepConfig) -> tuple[int, ...] | None:
    """The shard shape (one block) of sharded arrays, None for plain chunked ones."""
    return (block_size(cfg, spec.family), *spec.tail(cfg)) if spec.sharded else None
