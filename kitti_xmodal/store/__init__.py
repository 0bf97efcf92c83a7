"""The label store: a chunked zarr v3 directory store, format version 3 (`schema.FORMAT_VERSION`; see data_spec.md)."""

from .reader import SequenceStore, Store, open_store
from .schema import FORMAT, FORMAT_VERSION

__all__ = ["FORMAT", "FORMAT_VERSION", "SequenceStore", "Store", "open_store"]
