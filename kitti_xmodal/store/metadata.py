"""Every group's and array's ``zarr.json`` of a store, read from disk (``--check``) and rewritten
where lost or garbled (``--repair``), never taken on trust from the consolidated copy.

A plain zarr reader without consolidated metadata cannot open a group whose ``zarr.json`` is
gone, so ``--check`` reads each one itself. ``--repair`` rewrites a lost or garbled file from the
consolidated copy in the root ``zarr.json`` where it holds one (the exact metadata, attributes
and chunk inventory included), else from the schema and the run's plan (data_spec.md §7).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import zarr

from ..config import PrepConfig
from . import schema


def read_node(path: Path) -> tuple[dict[str, Any] | None, str]:
    """(metadata, "") of the node stored at folder ``path``, or (None, what is wrong with its zarr.json)."""
    meta = Path(path) / "zarr.json"
    if not meta.is_file():
        return None, "missing (metadata lost)"
    try:
        doc = json.loads(meta.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"unreadable ({type(exc).__name__}: {str(exc).splitlines()[0]})"
    if not isinstance(doc, dict) or doc.get("zarr_format") != 3 or doc.get("node_type") not in ("group", "array"):
        return None, "not zarr v3 metadata (zarr_format 3, node_type group or array)"
    return doc, ""


def expected_nodes(path: Path, sequences: list[str]) -> list[tuple[str, str]]:
    """(path in the store, "group" | "array") of every node the schema asks of ``sequences``."""
    out: list[tuple[str, str]] = []
    for group in dict.fromkeys(schema.split_name(s)[0] for s in sequences):
        out.append((group, "group"))
    for seq in sequences:
        gp = schema.group_path(seq)
        out.append((gp, "group"))
        out.extend((f"{gp}/{name}", "array") for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS))
    return out


def stored_sequences(path: Path, root_attrs: dict[str, Any]) -> list[str]:
    """The sequences the run record lists, and any other sequence folder found on disk."""
    listed = list((root_attrs.get("signature") or {}).get("sequences") or [])
    for group in schema.DATASET_GROUPS:
        d = Path(path) / group
        if d.is_dir():
            listed.extend(schema.store_name(group, p.name) for p in sorted(d.iterdir()) if p.is_dir())
    return list(dict.fromkeys(str(s) for s in listed))


def metadata_problems(path: Path, root_attrs: dict[str, Any]) -> list[str]:
    """One line per group or array of the store whose ``zarr.json`` is lost, garbled or of the wrong kind."""
    out = []
    for rel, kind in expected_nodes(path, stored_sequences(path, root_attrs)):
        doc, problem = read_node(Path(path) / rel)
        if doc is not None and doc.get("node_type") != kind:
            problem = f"is a {doc.get('node_type')}, expected a {kind}"
        if problem:
            out.append(f"{rel}/zarr.json: {problem}")
    return out


def consolidated_entries(path: Path) -> dict[str, dict]:
    """The consolidated copy of every node's metadata in the root ``zarr.json`` (empty if none)."""
    doc, _ = read_node(Path(path))
    cons = (doc or {}).get("consolidated_metadata") or {}
    entries = cons.get("metadata") if isinstance(cons, dict) else None
    return entries if isinstance(entries, dict) else {}


def restore(path: Path, plans: dict[str, tuple[dict[str, Any], PrepConfig, int]]) -> list[str]:
    """Rewrite every lost or garbled ``zarr.json`` of the sequences in ``plans``; returns one line each.

    ``plans`` maps a sequence to (its group attributes as the plan makes them, its settings, its
    frame count). The consolidated copy wins; without one, a group gets the plan's attributes
    (the finalisation adds the rest) and an array the schema's metadata, its length taken from
    the plan (frames) or from a readable array of the same family (pairs, correspondences). An
    array whose length nothing tells is left missing: the repair then writes it afresh.
    """
    path = Path(path)
    cons = consolidated_entries(path)
    done: list[str] = []
    for rel, kind in expected_nodes(path, list(plans)):
        doc, problem = read_node(path / rel)
        if doc is not None and doc.get("node_type") == kind:
            continue
        entry = cons.get(rel)
        if isinstance(entry, dict) and entry.get("node_type") == kind:
            # A group's entry carries an empty consolidated stub: written back, zarr would take
            # the group for one without members.
            entry = {k: v for k, v in entry.items() if k != "consolidated_metadata"}
            _write(path / rel, json.dumps(entry, indent=2).encode(), problem, done, rel, "the consolidated copy")
            continue
        if kind == "group":
            seq = next((s for s in plans if schema.group_path(s) == rel), None)
            attrs = plans[seq][0] if seq is not None else {}
            meta = {"zarr_format": 3, "node_type": "group", "attributes": attrs}
            _write(path / rel, json.dumps(meta, indent=2).encode(), problem, done, rel, "the run's plan")
            continue
        seq_dir, name = rel.rsplit("/", 1)
        seq = next(s for s in plans if schema.group_path(s) == seq_dir)
        raw = _schema_metadata(path / seq_dir, name, *plans[seq][1:])
        if raw is not None:
            _write(path / rel, raw, problem, done, rel, "the schema")
    return done


def _write(folder: Path, raw: bytes, problem: str, done: list[str], rel: str, source: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / "zarr.json.tmp"
    tmp.write_bytes(raw)
    tmp.replace(folder / "zarr.json")
    done.append(f"{rel}/zarr.json: {problem}; rewritten from {source}")


def _family_length(seq_dir: Path, family: str) -> int | None:
    for spec in schema.ARRAYS:
        if spec.family == family:
            doc, _ = read_node(seq_dir / spec.name)
            if doc is not None and doc.get("node_type") == "array" and doc.get("shape"):
                return int(doc["shape"][0])
    return None


def _schema_metadata(seq_dir: Path, name: str, cfg: PrepConfig, n_frames: int) -> bytes | None:
    """The ``zarr.json`` bytes the writer gives array ``name`` (None if its length is unknown)."""
    from zarr.core.buffer import default_buffer_prototype

    from . import writer

    mem = zarr.open_group(zarr.storage.MemoryStore(), mode="w")
    if name in schema.DONE_ARRAYS:
        family, size = ("frame", cfg.frames_per_block) if name == schema.DONE_FRAMES else ("pair", cfg.pairs_per_block)
        length = n_frames if family == "frame" else _family_length(seq_dir, "pair")
        if length is None:
            return None
        arr = writer._done_mask(mem, name, schema.n_blocks(length, size))
    else:
        spec = schema.BY_NAME[name]
        length = n_frames if spec.family == "frame" else _family_length(seq_dir, spec.family)
        if length is None:
            return None
        arr = writer._create(mem, spec, length, cfg)
    return arr.metadata.to_buffer_dict(default_buffer_prototype())["zarr.json"].to_bytes()
