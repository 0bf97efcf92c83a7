"""What one run of `kitti_xmodal.prep.prepare` is asked to do, and what it reports back."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: FrameData kept per process between pair blocks (about 1.2 MB each at default sizes). A block
#: first drops the frames it does not need down to this many, then loads what it needs, so a
#: block's own working set (at most ~320 frames on KITTI-00 with 4096 pairs a block, set by how
#: often the route revisits a place, not by its length) never thrashes the cache.
DEFAULT_FRAME_CACHE = 160


@dataclass(frozen=True)
class PrepOptions:
    """How a run reads its inputs, where it runs, and what it may do to an existing store.

    Inputs: ``poses`` (a poses file for the one sequence, or ``{seq: file}``), ``start`` and
    ``stop`` (frame indices), ``skip_bad`` (a frame whose input is bad is recorded as skipped,
    ``frame_ok`` False and the reason in the attributes, instead of stopping the run),
    ``layout`` (the reader of ``root``: ``"kitti"``, ``"kitti360"``) or ``sources``
    (``[(layout, root, seqs), ...]``: several layouts in one store, see `make_plan`).

    Execution: ``workers`` local processes, or a Dask cluster by ``dask_address`` or an open
    ``dask_client``; ``progress`` bars on stderr; ``frame_cache`` frames kept per process
    between pair blocks; ``keep_geometry``: the frame blocks keep each frame's geometry on disk
    beside the store for the pair blocks (`kitti_xmodal.prep.scratch`, ~0.8 MB a KITTI frame
    during the run); False recomputes it from the scans instead (slower, no extra disk).

    The store: ``overwrite`` replaces one made otherwise; ``repair`` re-verifies every chunk of
    one of the same signature and recomputes exactly the blocks that own a bad or missing one
    (data_spec.md §7). The two exclude each other.
    """

    workers: int = 1
    overwrite: bool = False
    repair: bool = False
    poses: Any = None
    start: int | None = None
    stop: int | None = None
    skip_bad: bool = False
    layout: str = "kitti"
    sources: Sequence[tuple] | None = None
    dask_address: str | None = None
    dask_client: Any = None
    progress: bool = True
    frame_cache: int = DEFAULT_FRAME_CACHE
    keep_geometry: bool = True

    def __post_init__(self):
        if self.repair and self.overwrite:
            raise ValueError("--repair keeps the store and --overwrite replaces it: give one of them")


@dataclass(frozen=True)
class PrepResult:
    """What a run of `prepare` did: the store it wrote, and its ``stats``.

    ``stats`` holds ``state`` (how the store was found: ``new``, ``resume``, ``finalise``,
    ``complete``, or ``repair``), timings in seconds (``plan_s``, ``frames_s``, ``pairs_s``,
    ``finalise_s``, ``total_s``), the ``executor`` and its ``workers``, how the pair blocks got
    their frames (``frames_kept_for_pair_blocks``, ``frames_computed_in_pair_blocks``) and, for
    a repair, ``repair`` (``problems`` found, blocks ``recomputed``, problems ``remaining``) and,
    where the run took a repair up by itself, ``repair_cause``. A finished store rerun reports
    ``state`` and ``plan_s`` only.
    """

    store: Path
    stats: dict[str, Any]

    @property
    def state(self) -> str:
        """How the run found the store (see the class docstring)."""
        return self.stats["state"]
