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
    "faiss": ("faiss", "faiss-cpu"),
    "dask": ("distributed", "dask[distributed]"),
    "mamba": ("mambapy.pscan", "mambapy"),
    "xarray": ("xarray", "xarray"),  # with Dask: kitti_xmodal.open_dataset
}


class MissingExtraError(XmodalError, ImportError):
    """An optional feature was asked for but its package is not installed."""


def require(extra: str, feature: str, module: str | None = None) -> ModuleType:
    """Import the module of ``extra`` (or ``module``); a missing one names the extra to install."""
    name, package = EXTRAS[extra]
    try:
        return importlib.import_module(module or name)
    except ImportError as exc:
        raise MissingExtraError(
            f"{feature} needs the optional package {package}: pip install 'kitti-xmodal[{extra}]' "
            f"(or pip install '{package}')"
        ) from exc
