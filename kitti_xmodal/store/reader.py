"""Reading a finished label store (for training, evaluation and ``xmodal-info``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from ..config import PrepConfig
from ..errors import DamagedStoreError, StoreError, StoreInputError
from . import schema
from .inventory import REPAIR_HINT, chunk_rows, verify_open
from .writer import check_format, lost_root_message, quiet_consolidated, read_root_attrs


class NamedArray(zarr.Array):
    """A zarr array of a store whose failed chunk reads name the store, array and chunk.

    zarr's own error ("Stored and computed checksum do not match") names none of them; the read
    that failed is narrowed down to its chunk (`chunks.narrow`) and raised again as one line that
    says what to run. Everything else is the zarr array's own (it is one).
    """

    def __init__(self, arr: zarr.Array, store: Path, seq: str):
        super().__init__(arr._async_array)
        self._where = (Path(store), str(seq))

    def __getitem__(self, selection):
        return self._read(super().__getitem__, selection)

    def get_orthogonal_selection(self, selection, **kwargs):
        return self._read(lambda sel: super(NamedArray, self).get_orthogonal_selection(sel, **kwargs), selection)

    def _read(self, fn, selection):
        try:
            return fn(selection)
        except (ValueError, RuntimeError) as exc:
            if isinstance(exc, StoreError):
                raise
            plain = zarr.Array(self._async_array)
            bad = damaged_chunks(plain, selection)
            if not bad:
                raise
            store, seq = self._where
            raise DamagedStoreError(f"{store}: sequence {seq}: {bad[0]}; {REPAIR_HINT.format(store=store)}") from None


def damaged_chunks(arr: zarr.Array, selection) -> list:
    """The chunks among those ``selection`` reads that do not decode (empty: the failure was not a chunk's)."""
    from .chunks import narrow

    first = selection[0] if isinstance(selection, tuple) and selection else selection
    n = int(arr.shape[0]) if arr.ndim else 0
    try:
        rows = np.atleast_1d(np.arange(n)[first])
    except (IndexError, TypeError, ValueError):
        return []
    size = chunk_rows(arr)
    out = []
    for c in np.unique(rows // size).tolist():
        s, e = c * size, min((c + 1) * size, n)
        try:
            arr[s:e]
        except Exception as chunk_exc:  # noqa: BLE001 - any decode failure is this chunk's
            out.extend(narrow(arr, c, s, e, chunk_exc, arr.shards is not None))
    return out


class NamedGroup:
    """A sequence group whose arrays are `NamedArray`s; everything else is the zarr group's own."""

    __slots__ = ("_g", "_store", "_seq")

    def __init__(self, g: zarr.Group, store: Path, seq: str):
        self._g, self._store, self._seq = g, store, seq

    def __getattr__(self, name: str):
        if name in NamedGroup.__slots__:
            raise AttributeError(name)
        return getattr(self._g, name)

    def __getitem__(self, key: str):
        v = self._g[key]
        return NamedArray(v, self._store, self._seq) if isinstance(v, zarr.Array) else v

    def __contains__(self, key: str) -> bool:
        return key in self._g

    def __iter__(self):
        return iter(self._g)


class SequenceStore:
    """One prepared sequence: the arrays of CONTRACTS.md as zarr arrays, plus its parameters."""

    def __init__(self, group: zarr.Group, name: str, path: Path):
        self.group = group if isinstance(group, NamedGroup) else NamedGroup(group, path, name)
        self.name = name
        self.path = path
        self.attrs: dict[str, Any] = dict(group.attrs)

    def __getitem__(self, name: str) -> zarr.Array:
        if name not in schema.ARRAY_NAMES and name not in schema.DONE_ARRAYS:
            raise KeyError(f"{name!r} is not an array of the label store (see data_spec.md)")
        try:
            return self.group[name]
        except KeyError:
            raise StoreError(f"{self.path}/{schema.group_path(self.name)}: array {name!r} is missing") from None

    def __getattr__(self, name: str):
        if name in schema.ARRAY_NAMES:
            return self[name]
        raise AttributeError(name)

    def __repr__(self) -> str:
        return f"SequenceStore({self.name!r}, frames={self.n_frames}, pairs={self.n_pairs}, corr_pairs={self.n_corr_pairs})"

    @property
    def dataset(self) -> str:
        """The store group (dataset layout) the sequence belongs to: ``kitti`` or ``kitti360``."""
        return schema.split_name(self.name)[0]

    @property
    def config(self) -> PrepConfig:
        return PrepConfig.from_dict(self.attrs["config"])

    @property
    def fov_rule(self) -> str:
        """``pair.fov_rule`` the sequence was made with (data_spec.md §3.2)."""
        return str(self.attrs["config"]["pair"]["fov_rule"])

    @property
    def K_net(self) -> np.ndarray:
        return np.asarray(self.attrs["K_net"], dtype=np.float64)

    @property
    def K_raw(self) -> np.ndarray:
        return np.asarray(self.attrs["K_raw"], dtype=np.float64)

    @property
    def T_L_C2(self) -> np.ndarray:
        return np.asarray(self.attrs["T_L_C2"], dtype=np.float64)

    @property
    def n_frames(self) -> int:
        return int(self.group["frame_id"].shape[0])

    @property
    def n_pairs(self) -> int:
        return int(self.group["pairs"].shape[0])

    @property
    def n_corr_pairs(self) -> int:
        return int(self.group["corr_pair"].shape[0])

    def pair(self, i: int) -> dict[str, Any]:
        """Every label of pair row ``i`` (correspondences trimmed to their count, or None)."""
        t1, t2 = (int(v) for v in self.group["pairs"][i])
        out: dict[str, Any] = {
            "t1": t1,
            "t2": t2,
            "distance": float(self.group["pair_distance"][i]),
            "visible_columns": np.asarray(self.group["visible_columns"][i]),
            "view_similarity": np.asarray(self.group["view_similarity"][i]),
            "camera_points": int(self.group["camera_points"][t1]),
            "corr_image_uv": None,
            "corr_range_rc": None,
        }
        q = int(self.group["pair_corr"][i])
        if q >= 0:
            n = int(self.group["corr_count"][q])
            out["corr_image_uv"] = np.asarray(self.group["corr_image_uv"][q, :n])
            out["corr_range_rc"] = np.asarray(self.group["corr_range_rc"][q, :n])
        return out

    def views(self, rows: slice | np.ndarray, view_width: int, stride: int) -> np.ndarray:
        """View similarities of pair ``rows`` for another view setting (L, Δ), from visible_columns."""
        from ..labels import view_similarity

        rows_idx = np.arange(self.n_pairs)[rows] if isinstance(rows, slice) else np.asarray(rows)
        vc = np.asarray(self.group["visible_columns"].get_orthogonal_selection((rows_idx, slice(None))), dtype=np.int32)
        t1 = np.asarray(self.group["pairs"].get_orthogonal_selection((rows_idx, 0)))
        cam = np.asarray(self.group["camera_points"][:])[t1]
        return view_similarity(vc, cam, view_width, stride)


class Store:
    """A finished label store (``open_store``)."""

    def __init__(self, path: Path, root: zarr.Group):
        self.path = path
        self.root = root
        self.attrs: dict[str, Any] = dict(root.attrs)
        self.sequences: list[str] = list_sequences(root)

    def resolve(self, seq: str) -> str:
        """The store name of ``seq``: a listed name, ``kitti/00`` for ``00``, or a bare name
        (``0000``) that exactly one group holds."""
        seq = str(seq)
        if seq in self.sequences:
            return seq
        if seq.startswith(schema.SEQUENCES_GROUP + "/") and seq.split("/", 1)[1] in self.sequences:
            return seq.split("/", 1)[1]
        matches = [s for s in self.sequences if schema.split_name(s)[1] == seq]
        if len(matches) == 1:
            return matches[0]
        hint = f"; name it by group: {' or '.join(matches)}" if matches else ""
        raise StoreInputError(f"{self.path}: no sequence {seq!r} (holds: {', '.join(self.sequences) or 'none'}){hint}")

    def __getitem__(self, seq: str) -> SequenceStore:
        name = self.resolve(seq)
        return SequenceStore(schema.group_of(self.root, schema.group_path(name)), name, self.path)

    def __iter__(self) -> Iterator[SequenceStore]:
        return (self[s] for s in self.sequences)

    def __len__(self) -> int:
        return len(self.sequences)

    def __repr__(self) -> str:
        return f"Store({str(self.path)!r}, sequences={self.sequences})"


def list_sequences(root: zarr.Group) -> list[str]:
    """Store names (`schema.store_name`) of every sequence group, KITTI's first, then by group."""
    names: list[str] = []
    for group, g in sorted(root.groups(), key=lambda kv: (kv[0] != schema.SEQUENCES_GROUP, kv[0])):
        names.extend(schema.store_name(group, seq) for seq, _ in sorted(g.groups()))
    return names


def open_store(path: str | Path, require_complete: bool = True) -> Store:
    """Open a label store for reading.

    Raises StoreError when nothing is there, when it is not a kitti-xmodal store, when its format
    version differs from this toolkit's, or (unless ``require_complete=False``, used by
    ``xmodal-info --check`` to report on half-written stores) when it is not finished.
    """
    path = Path(path)
    if not path.exists():
        raise StoreInputError(f"{path}: no label store here")
    attrs = read_root_attrs(path)
    if attrs is None:
        raise StoreInputError(lost_root_message(path) or f"{path}: not a zarr v3 store (no zarr.json)")
    check_format(path, attrs)
    if require_complete and attrs.get(schema.COMPLETE_ATTR) is not True:
        raise StoreInputError(
            f"{path}: store is incomplete (an interrupted or failed run); rerun the same "
            f"xmodal-prep command to resume it"
        )
    try:
        with quiet_consolidated():
            root = zarr.open_group(path, mode="r", use_consolidated=True if require_complete else False)
    except ValueError:
        raise StoreInputError(
            f"{path}: store is incomplete (no consolidated metadata: finalisation did not finish); "
            f"rerun the same xmodal-prep command to finish it"
        ) from None
    if not list_sequences(root):
        raise StoreInputError(
            f"{path}: store holds no sequence group ({', '.join(g + '/<seq>' for g in schema.DATASET_GROUPS)})"
        )
    if require_complete:
        # Every reader comes through here: a lost or misplaced chunk is refused before any read.
        for seq in list_sequences(root):
            verify_open(path, seq, schema.group_of(root, schema.group_path(seq)))
    return Store(path, root)
