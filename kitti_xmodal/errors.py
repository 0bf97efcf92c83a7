"""Errors that name the file and the problem, so a user can fix their input."""

from __future__ import annotations

from pathlib import Path


class XmodalError(Exception):
    """Base class of every error the toolkit raises on purpose."""


class InputError(XmodalError, ValueError):
    """An input file is missing, truncated or malformed."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if path is not None else problem)

    def __reduce__(self):
        # Errors raised in process-pool or Dask workers travel back pickled; the default
        # reduction replays only the message and would fail on the two-argument constructor.
        return (type(self), (self.path, self.problem), self.__dict__)


class StoreError(XmodalError, RuntimeError):
    """A label store is missing, incomplete, of another format version, or does not match."""


class StoreInputError(StoreError):
    """The store a command was given is none it can read: nothing there, not a kitti-xmodal store,
    another format version, unfinished, or without the sequence asked for.

    Bad input, so exit 2 in every command (``xmodal-info``, ``-train``, ``-eval``, ``-export``).
    """

    exit_code = 2


class ConfigError(XmodalError, ValueError):
    """A setting is outside its valid range, unknown, or inconsistent with another setting."""


class CheckpointError(XmodalError, ValueError):
    """A file is not a readable kitti-xmodal checkpoint, or does not fit the model asked for."""


class DamagedStoreError(StoreError):
    """A finished label store whose chunks or metadata are lost, damaged or misplaced: our own
    commands refuse it rather than read it (``xmodal-info --check`` names every problem,
    ``xmodal-prep ... --repair`` mends it). Bad input, as a malformed input file is: exit 2."""

    exit_code = 2
