"""Exports of a finished store into the formats other tools read (data_spec.md §8).

- ``export_h5``: a netCDF-4 / HDF5 copy (same groups, names, dimensions, dtypes, shapes and
  chunking; gzip and Fletcher-32), for xarray, netCDF and HDF5 tools; copied block by block, so
  memory stays at one block.
- ``export_overlapnet``: the files OverlapNet's training reads for one sequence (range images as
  ``depth/%06d.npy`` and the ground-truth overlap / yaw mapping in its npz layout): the store's
  labels, or with ``root`` OverlapNet's own (`kitti_xmodal.export.overlapnet`).

Both write into a temporary name first and move the result into place last, so an export cut
short never leaves a file (or folder) that looks complete.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import replacing
from ..errors import InputError, StoreError
from ..progress import Bars, track
from . import schema
from .reader import open_store

#: Name of the HDF5 attribute (on the file, every group and every dataset) listing the attributes
#: stored as JSON strings (those that are neither a number, a string nor a numeric array).
JSON_KEYS_ATTR = "_json_attributes"
#: Name of the attribute (a JSON object) giving the shape of each attribute that was a numeric
#: list: netCDF-4 attributes are one-dimensional, so a 3x3 ``K_net`` is stored as its 9 values,
#: row by row (and a one-element list would read back as a scalar).
SHAPES_ATTR = "_array_shapes"
#: Attributes netCDF-4 and HDF5 dimension scales add, which h5py shows and h5netcdf hides.
_NETCDF_INTERNAL = {"_NCProperties", "_Netcdf4Dimid", "_Netcdf4Coordinates", "_nc3_strict", "CLASS", "NAME"}
_NETCDF_INTERNAL |= {"DIMENSION_LIST", "REFERENCE_LIST"}
GZIP_LEVEL = 4


class ExportWriteError(StoreError):
    """Writing an export failed (disk full, permissions): a failure while running, not bad input."""


def _is_scalar(v: Any) -> bool:
    return (
        isinstance(v, (int, float, str))
        and not isinstance(v, bool)
        and not (isinstance(v, float) and not math.isfinite(v))
    )


def _numeric_array(v: Any) -> np.ndarray | None:
    """``v`` as an int64 or float64 array when it is a non-empty rectangular list of numbers
    (no booleans, no None), else None."""
    if not isinstance(v, (list, tuple)) or not v:
        return None
    leaves: list = []
    stack = [v]
    while stack:
        x = stack.pop()
        if isinstance(x, (list, tuple)):
            stack.extend(x)
        elif isinstance(x, bool) or not isinstance(x, (int, float)):
            return None
        else:
            leaves.append(x)
    try:
        a = np.asarray(v)
    except ValueError:  # ragged
        return None
    if a.dtype.kind not in "if" or a.size != len(leaves):
        return None
    return a.astype(np.int64 if a.dtype.kind == "i" else np.float64)


def _write_attrs(obj, attrs: dict[str, Any]) -> None:
    json_keys, shapes = [], {}
    for k, v in attrs.items():
        arr = None if _is_scalar(v) else _numeric_array(v)
        if _is_scalar(v):
            obj.attrs[k] = v
        elif arr is not None:
            obj.attrs[k] = arr.ravel()
            shapes[k] = list(arr.shape)  # netCDF stores a scalar as a 1-D attribute of one value too
        else:
            obj.attrs[k] = json.dumps(v)
            json_keys.append(k)
    if json_keys:
        obj.attrs[JSON_KEYS_ATTR] = json.dumps(json_keys)
    if shapes:
        obj.attrs[SHAPES_ATTR] = json.dumps(shapes)


def read_h5_attrs(obj) -> dict[str, Any]:
    """The attributes of an HDF5 object written by ``export_h5``, as the store holds them: JSON
    strings decoded, numeric arrays as (nested) lists in their shapes. Works on h5py and
    h5netcdf objects."""
    attrs = dict(obj.attrs)
    json_keys = set(json.loads(attrs.pop(JSON_KEYS_ATTR, "[]")))
    shapes = json.loads(attrs.pop(SHAPES_ATTR, "{}"))
    out = {}
    for k, v in attrs.items():
        if k in _NETCDF_INTERNAL:
            continue
        if isinstance(v, bytes):
            v = v.decode()
        if k in json_keys:
            v = json.loads(v)
        elif k in shapes:
            v = np.asarray(v).reshape(shapes[k]).tolist()
        elif isinstance(v, np.ndarray) and v.size == 1:
            v = v.item()
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


def _array_attrs(spec_name: str, a) -> dict[str, Any]:
    from .cf import cf_attrs

    attrs = dict(a.attrs)
    attrs["fill_value"] = (
        a.metadata.fill_value.item() if hasattr(a.metadata.fill_value, "item") else a.metadata.fill_value
    )
    attrs.update(cf_attrs(spec_name))
    return attrs


def _block_rows(a) -> int:
    """Rows copied at a time: a whole block (shard)."""
    return max(1, (a.shards or a.chunks)[0])


def _dimensions(g, names) -> dict[str, int]:
    """The netCDF dimensions of a sequence group: each dimension name with its one length (§2)."""
    dims: dict[str, int] = {}
    for name in names:
        a = g[name]
        for dim, n in zip(a.metadata.dimension_names, a.shape):
            if dims.setdefault(dim, int(n)) != int(n):
                raise StoreError(f"{g.name}: dimension {dim!r} has lengths {dims[dim]} and {n} (data_spec.md §2)")
    return dims


def export_h5(store_path: str | Path, h5_path: str | Path, progress: bool = False) -> Path:
    """Write every array and attribute of a finished store into ``h5_path``, a netCDF-4 file.

    Written through h5netcdf, so each sequence group holds the store's dimensions (§2) as
    netCDF dimension scales and every array is a variable over them: ``xarray.open_dataset(...,
    engine="h5netcdf", group="kitti/00")`` and netCDF-4 tools see the store's dimension names.
    Attributes: numbers and strings as they are, numeric lists as numeric arrays (matrices
    flattened row by row, their shapes in ``_array_shapes``), anything else (dicts, booleans,
    lists holding null) as a JSON string named in ``_json_attributes``. Datasets: the zarr
    (inner) chunking, the HDF5 shuffle filter for multi-byte dtypes, gzip level 4 and a
    Fletcher-32 checksum of every chunk (all built into every HDF5 library, no plugin), and the
    attributes ``units`` (CF, where the array has units), ``long_name`` and ``fill_value``. Bool
    arrays (netCDF has no bool) are int8 0/1 with the attribute ``dtype = "bool"``, which xarray
    decodes back to bool. ``progress``: a bar on stderr, one step per block copied.
    """
    import h5netcdf

    store = open_store(store_path)
    h5_path = Path(h5_path)
    if h5_path.is_dir():
        raise InputError(h5_path, "is a directory; give the HDF5 file to write")
    if not h5_path.parent.is_dir():
        raise InputError(h5_path.parent, "output folder does not exist")
    partial = h5_path.with_name(h5_path.name + ".partial")
    names = (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS)
    blocks = sum(-(-seq.group[n].shape[0] // _block_rows(seq.group[n])) for seq in store for n in names)
    try:
        with replacing(h5_path, partial) as tmp, h5netcdf.File(tmp, "w") as f, Bars(progress) as bars:
            task = bars.add(f"HDF5 {h5_path.name}", blocks)
            _write_attrs(f, dict(store.attrs))
            for seq in store:
                grp = f.create_group(schema.group_path(seq.name))
                _write_attrs(grp, dict(seq.attrs))
                grp.dimensions = _dimensions(seq.group, names)
                for name in names:
                    a = seq.group[name]
                    is_bool = np.dtype(a.dtype) == np.bool_
                    dtype = np.dtype(np.int8) if is_bool else np.dtype(a.dtype)
                    v = grp.create_variable(
                        name,
                        tuple(a.metadata.dimension_names),
                        dtype=dtype,
                        chunks=tuple(max(1, min(c, s)) for c, s in zip(a.chunks, a.shape)),
                        compression="gzip",
                        compression_opts=GZIP_LEVEL,
                        shuffle=dtype.itemsize > 1,
                        fletcher32=True,
                    )
                    attrs = _array_attrs(name, a)
                    if is_bool:
                        attrs["dtype"] = "bool"
                        attrs["fill_value"] = int(attrs["fill_value"])
                    _write_attrs(v, attrs)
                    step = _block_rows(a)
                    for s in range(0, a.shape[0], step):
                        v[s : s + step] = np.asarray(a[s : s + step]).astype(dtype, copy=False)
                        bars.advance(task)
    except OSError as exc:
        raise ExportWriteError(f"{h5_path}: writing the HDF5 export failed ({exc.strerror or exc})") from None
    return h5_path


# ------------------------------------------------------------------------------ OverlapNet
#: OverlapNet's defaults: range images of 64 x 900 pixels over +3° .. -25°, returns beyond 50 m
#: dropped; 360 yaw bins (the orientation head's output width).
OVERLAPNET_HEIGHT = 64
OVERLAPNET_WIDTH = 900
OVERLAPNET_MAX_RANGE = 50.0
OVERLAPNET_YAW_BINS = 360
#: OverlapNet's "no return" value in its depth images.
OVERLAPNET_EMPTY = -1.0


def overlapnet_yaw_index(yaw: np.ndarray, bins: int = OVERLAPNET_YAW_BINS) -> np.ndarray:
    """OverlapNet's discretised yaw: floor(-yaw/π · bins/2) + bins/2, so yaw 0 is the middle bin
    and positive (counter-clockwise) yaw lower bins; wrapped into 0..bins-1 (their formula gives
    ``bins`` for yaw = -π, the same direction as bin 0)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.mod(np.floor(-(yaw / np.pi) * bins / 2) + bins // 2, bins).astype(np.int64)


def overlapnet_mapping(seq_store) -> np.ndarray:
    """(P, 4) float64 rows [frame id t1, frame id t2, lidar_overlap, yaw bin] of every stored pair:
    t1 is OverlapNet's current frame, t2 its reference frame."""
    ov = np.asarray(seq_store["lidar_overlap"][:], dtype=np.float64)
    if np.isnan(ov).any():
        raise StoreError(
            f"{seq_store.path}: sequence {seq_store.name} has no LiDAR overlap labels (made with "
            f"pair.lidar_overlap off); prepare it again with --set pair.lidar_overlap=true"
        )
    pairs = np.asarray(seq_store["pairs"][:], dtype=np.int64)
    fid = np.asarray(seq_store["frame_id"][:], dtype=np.int64)
    yaw = np.asarray(seq_store["lidar_yaw"][:], dtype=np.float64)
    out = np.zeros((len(pairs), 4), np.float64)
    out[:, 0] = fid[pairs[:, 0]]
    out[:, 1] = fid[pairs[:, 1]]
    out[:, 2] = ov
    out[:, 3] = overlapnet_yaw_index(yaw)
    return out


def export_overlapnet(
    store_path: str | Path,
    seq: str,
    out_dir: str | Path,
    root: str | Path | None = None,
    val_fraction: float = 0.1,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = False,
    **exact: Any,
) -> dict[str, Any]:
    """Write ``out_dir/<seq>/depth/%06d.npy`` and ``out_dir/<seq>/ground_truth/{train_set,
    validation_set,ground_truth_overlap_yaw}.npz`` (OverlapNet's ``data_root_folder`` layout).

    With ``root`` (the KITTI odometry root the store was made from) everything is OverlapNet's
    own, recomputed from the raw scans: `kitti_xmodal.export.overlapnet.export_overlapnet_exact`
    (``exact`` passes its options on). Without, the store's labels: its own range images (H x W
    of the store, e.g. 48 x 900: set OverlapNet's ``inputShape`` to match; -1 where no return,
    frames with ``frame_ok`` only) and its pairs with ``lidar_overlap`` and the yaw bin of
    ``lidar_yaw``.

    npz files: ``overlaps`` (n, 4) float64 rows [frame t1, frame t2, overlap, yaw bin] and
    ``seq`` (n, 2) object array of the sequence folder name; the validation set is a seeded
    random ``val_fraction`` of the pairs, the train set the rest, the full mapping all pairs.
    Returns a summary dict (sizes, counts, paths). ``progress``: a bar on stderr, one step per
    depth image.
    """
    from ..export.overlapnet import export_overlapnet_exact, write_ground_truth

    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction={val_fraction} must lie in [0, 1)")
    if root is not None:
        return export_overlapnet_exact(
            store_path,
            seq,
            out_dir,
            root,
            val_fraction=val_fraction,
            seed=seed,
            overwrite=overwrite,
            progress=progress,
            **exact,
        )
    if exact:
        raise ValueError(f"{', '.join(sorted(exact))} apply only when recomputing from the raw scans (root=...)")
    from ..export._folder import staged_folder

    store = open_store(store_path)
    q = store[seq]
    mapping = overlapnet_mapping(q)
    folder = seq.replace("/", "_")  # a KITTI-360 sequence is named kitti360/0000
    fid = np.asarray(q["frame_id"][:], dtype=np.int64)
    ok = np.asarray(q["frame_ok"][:], dtype=bool)
    shape = None
    with staged_folder(out_dir, folder, overwrite, "OverlapNet") as tmp:
        (tmp / "depth").mkdir()
        for row in track(np.flatnonzero(ok).tolist(), f"OverlapNet depth images {folder}", progress):
            r = np.asarray(q["range"][row])
            depth = np.where(r > 0, r, np.float32(OVERLAPNET_EMPTY)).astype(np.float32)
            shape = depth.shape
            np.save(tmp / "depth" / f"{int(fid[row]):06d}.npy", depth)
        n_train, n_val = write_ground_truth(tmp / "ground_truth", mapping, mapping, folder, val_fraction, seed)
    return {
        "dir": Path(out_dir) / folder,
        "frames": int(ok.sum()),
        "pairs": len(mapping),
        "train": n_train,
        "validation": n_val,
        "depth_shape": shape,
        "recomputed": False,
    }
