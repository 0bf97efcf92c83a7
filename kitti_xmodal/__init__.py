"""kitti-xmodal: camera-to-LiDAR place recognition on KITTI-format data.

A camera finds where it is in a LiDAR map by retrieving the map's scans that match its image.
The toolkit has four parts, each usable alone:

- labels: ``prepare(root, seqs, out)`` computes range images, network images, pairs, visible
  points per view and pixel correspondences of KITTI / KITTI-360 sequences into a checksummed
  Zarr store (data_spec.md); ``open_store(path)`` reads it, ``check_store(path)`` verifies it;
- exports: ``export_h5`` and ``export_overlapnet`` write the store in other tools' formats;
- the model: ``XModalDataset`` (or ``FrameDataset`` / ``PairDataset`` for other models),
  ``kitti_xmodal.train.loop.train``, ``evaluate`` (Recall@N), ``ModelConfig`` / ``build_model``
  and ``load_checkpoint``, with the [train] extra (torch);
- ``generate``: synthetic towns in the exact KITTI layout, with the [synth] extra (open3d).

The command-line tools do the same: xmodal-prep, xmodal-info, xmodal-export, xmodal-train,
xmodal-eval, xmodal-synth and xmodal-demo (docs/cli.md). Every name below is imported on first
use, so that ``import kitti_xmodal`` stays light and works without the extras.

>>> import kitti_xmodal as kx
>>> store = kx.open_store("kitti.zarr")          # doctest: +SKIP
>>> store["00"]["range"].shape                   # doctest: +SKIP
(4541, 48, 900)
"""

from importlib import import_module

# The one place the version is written: pyproject.toml reads it from here, and the store
# signature, checkpoints and every `--version` report it.
__version__ = "0.1.0"

# name -> the module that defines it (relative to this package)
_LAZY = {
    "prepare": ".prep",
    "PrepOptions": ".prep",
    "PrepResult": ".prep",
    "PrepConfig": ".config",
    "open_store": ".store",
    "check_store": ".store.check",
    "export_h5": ".store.export",
    "export_overlapnet": ".store.export",
    "XModalDataset": ".data",
    "FrameDataset": ".data",
    "PairDataset": ".data",
    "load_checkpoint": ".train.checkpoint",
    "open_dataset": ".store.labelled",
    "evaluate": ".eval",
    "EvalConfig": ".eval",
    "ModelConfig": ".model",
    "build_model": ".model",
    "generate": ".synth",
    "XmodalError": ".errors",
    "InputError": ".errors",
    "StoreError": ".errors",
    "StoreInputError": ".errors",
    "ConfigError": ".errors",
    "CheckpointError": ".errors",
    "MissingExtraError": ".optional",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        from .optional import as_missing_extra

        try:
            module = import_module(_LAZY[name], __name__)
        except ModuleNotFoundError as exc:  # kx.evaluate without torch: name the extra to install
            raise as_missing_extra(exc, f"kitti_xmodal.{name}") from exc
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
