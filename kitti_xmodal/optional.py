"""Optional features and the extras that install them (pyproject.toml ``[project.optional-dependencies]``).

Each optional package is imported only where its feature runs, through ``require``, so that the
toolkit works without it and a user who asks for the feature learns which extra to install.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import XmodalError

#: extra name -> (module imported, pip package)
EXTRAS = {
    "train": ("torch", "torch"),
    "synth": ("open3d", "open3d"),
    "plot": ("matplotlib", "matplotlib"),
    "faiss": ("faiss", "faiss-cpu"),
    "dask": ("distributed", "dask[distributed]"),
    "mamba": ("mambapy.pscan", "mambapy"),
    "xarray": ("xarray", "xarray"),  # with Dask: kitti_xmodal.open_dataset
}


class MissingExtraError(XmodalError, ImportError):
    """An optional feature was asked for but its package is not installed."""


def _message(extra: str, feature: str) -> str:
    package = EXTRAS[extra][1]
    return (
        f"{feature} needs the optional package {package}: pip install 'kitti-xmodal[{extra}]' "
        f"(or pip install '{package}')"
    )


def require(extra: str, feature: str, module: str | None = None) -> ModuleType:
    """Import the module of ``extra`` (or ``module``); a missing one names the extra to install."""
    name = EXTRAS[extra][0]
    try:
        return importlib.import_module(module or name)
    except ImportError as exc:
        raise MissingExtraError(_message(extra, feature)) from exc


def extra_of(exc: BaseException) -> str | None:
    """The extra whose package an import failed to find (``import torch`` without [train]), or None."""
    if not isinstance(exc, ModuleNotFoundError) or not exc.name:
        return None
    top = exc.name.split(".")[0]
    return next((extra for extra, (module, _) in EXTRAS.items() if module.split(".")[0] == top), None)


def as_missing_extra(exc: BaseException, feature: str) -> BaseException:
    """A failed import of an optional package as the MissingExtraError that names its extra;
    any other exception unchanged. The commands import such packages where they run, not
    through ``require``: this turns what would be a traceback into the one-line answer."""
    extra = extra_of(exc)
    return exc if extra is None else MissingExtraError(_message(extra, feature))
