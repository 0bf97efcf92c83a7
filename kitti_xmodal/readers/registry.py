"""Which reader reads which layout: the pipeline picks one by name, workers rebuild it from plain args.

A layout name is also the store group its sequences are written to (``kitti/00``,
``kitti360/0000``; data_spec.md §1).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ..errors import ConfigError
from .kitti import KittiOdometrySequence
from .kitti360 import Kitti360Sequence

#: layout name -> reader class; every class takes (root, seq, poses=, start=, stop=,
#: check_coverage=, require_files=).
READERS: dict[str, Callable[..., Any]] = {
    "kitti": KittiOdometrySequence,
    "kitti360": Kitti360Sequence,
}
LAYOUTS = tuple(READERS)


def reader_class(layout: str):
    try:
        return READERS[layout]
    except KeyError:
        raise ConfigError(f"unknown dataset layout {layout!r} (known: {', '.join(LAYOUTS)})") from None


def make_reader(
    layout: str,
    root,
    seq: str,
    poses=None,
    start=None,
    stop=None,
    check_coverage: bool = True,
    require_files: bool = True,
):
    """The reader of one sequence of ``layout`` (plain arguments, so a worker can rebuild it)."""
    return reader_class(layout)(
        root, seq, poses=poses, start=start, stop=stop, check_coverage=check_coverage, require_files=require_files
    )


def canonical_sequence(layout: str, seq: str) -> str:
    """The name a sequence argument has in the store: KITTI's as given, KITTI-360's four digits."""
    if layout == "kitti360":
        from .kitti360 import sequence_number

        return sequence_number(seq)
    reader_class(layout)
    return str(seq)
