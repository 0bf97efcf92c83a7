"""Write an export folder under a temporary name and move it into place when it is complete."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..atomic import replacing
from ..errors import InputError


@contextmanager
def staged_folder(out_dir: str | Path, name: str, overwrite: bool, what: str) -> Iterator[Path]:
    """Yield ``out_dir/.<name>.partial`` to write into; on success it replaces ``out_dir/<name>``.

    An existing ``out_dir/<name>`` is bad input unless ``overwrite``; an export cut short (an
    error, Ctrl-C) removes the partial folder, so no folder that looks complete is ever left.
    An OSError while writing becomes `ExportWriteError` (exit 1), naming ``what``.
    """
    from ..store.export import ExportWriteError

    out_dir = Path(out_dir)
    final = out_dir / name
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(out_dir, "exists and is not a directory")
    if final.exists() and not overwrite:
        raise InputError(final, "exists; pass --overwrite to replace it")
    partial = out_dir / f".{name}.partial"
    shutil.rmtree(partial, ignore_errors=True)  # left by a run that was killed
    try:
        with replacing(final, partial) as tmp:
            tmp.mkdir(parents=True)
            yield tmp
    except OSError as exc:
        raise ExportWriteError(f"{out_dir}: writing the {what} export failed ({exc.strerror or exc})") from None
