"""Writes that appear whole or not at all: a file or folder is written under a temporary name
beside its destination and moved into place (``os.replace``) only once it is complete, so a run
cut short (an error, Ctrl-C, a full disk) never leaves a destination that looks finished."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


def temporary_beside(path: str | Path) -> Path:
    """``path``'s temporary name: the same folder (so ``os.replace`` is a rename), the process id
    in the name (so concurrent writers do not share one)."""
    path = Path(path)
    return path.with_name(f"{path.name}.{os.getpid()}.tmp")


def remove(path: Path) -> None:
    """Remove a file, a link or a folder tree; nothing there is fine."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


@contextmanager
def replacing(path: str | Path, tmp: str | Path | None = None) -> Iterator[Path]:
    """Yield a temporary path (``tmp``, by default `temporary_beside`) to write a file or a folder
    to; when the block ends normally it replaces ``path`` (a folder there is removed first, as
    ``os.replace`` cannot replace a non-empty one). On any exception the temporary is removed and
    the exception goes on, so the old ``path``, if any, stays as it was."""
    path = Path(path)
    tmp = temporary_beside(path) if tmp is None else Path(tmp)
    try:
        yield tmp
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        remove(tmp)
        raise


def atomic_write(path: str | Path, write: Callable[[Path], object], tmp: str | Path | None = None) -> Path:
    """Call ``write(tmp)`` to write the file, then move it to ``path`` (see `replacing`); returns
    ``path``. A checkpoint, for one: ``atomic_write(p, lambda t: t.write_bytes(buf.getbuffer()))``."""
    with replacing(path, tmp) as t:
        write(t)
    return Path(path)


def replace_together(moves: list[tuple[Path, Path]], aside: Path) -> None:
    """Move each finished ``src`` to its ``dst`` (pairs of ``moves``), the old ``dst`` first moved
    into the folder ``aside`` (created here; the caller removes it), so that the old copies are
    replaced only once every new one is complete."""
    aside.mkdir()
    for k, (_, dst) in enumerate(moves):
        if dst.exists() or dst.is_symlink():
            os.replace(dst, aside / str(k))
    for src, dst in moves:
        os.replace(src, dst)
