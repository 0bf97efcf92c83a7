"""A store whose own record is damaged, reached through a symlink, or written on a full disk:
every rerun, resume and repair still gets through, or stops in one line naming the path.

The record is what a rerun reads before anything else: which frames loaded (``frame_ok``), what
their inputs were (``input_stat``, ``input_digest``) and which blocks are done. A damaged chunk
of it leaves its rows unknown, so the blocks owning it are recomputed, like any bad data chunk.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from kitti_xmodal.errors import StoreError
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.prep.executors import InlineExecutor
from kitti_xmodal.prep.run import _driver_lock
from kitti_xmodal.store import open_store, schema, writer
from kitti_xmodal.store.check import check_store
from kitti_xmodal.store.writer import quiet_consolidated
from kitti_xmodal.testing.fixtures import (
    assert_same_store,
    small_blocks_config,
    write_straight_sequence,
)

CFG = small_blocks_config()
SETS = ["--set", "frames_per_block=4", "--set", "pairs_per_block=24", "--set", "corr_pairs_per_block=5"]
N_FRAMES = 16


@pytest.fixture(scope="module")
def small_root(tmp_path_factory) -> Path:
    return write_straight_sequence(tmp_path_factory.mktemp("kitti"), N_FRAMES)


@pytest.fixture(scope="module")
def clean(small_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "s.zarr"
    prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    return out


def _copy(src: Path, tmp_path: Path, name: str = "d.zarr") -> Path:
    return Path(shutil.copytree(src, tmp_path / name))


def _chunk_file(store: Path, name: str, chunk: int) -> Path:
    d = store / "kitti" / "00" / name
    tail = ["0"] * (len(json.loads((d / "zarr.json").read_text())["shape"]) - 1)
    return d / "c" / "/".join([str(chunk), *tail])


def _flip(path: Path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


def _damage(store: Path, name: str, chunk: int, how: str) -> None:
    f = _chunk_file(store, name, chunk)
    f.unlink() if how == "lost" else _flip(f)


def _count_block_writes(monkeypatch) -> dict[str, list[int]]:
    written: dict[str, list[int]] = {"frames": [], "pairs": []}
    real_f, real_p = writer.write_frame_block, writer.write_pair_block

    def frame_block(g, cfg, block, *a, **k):
        written["frames"].append(int(block))
        return real_f(g, cfg, block, *a, **k)

    def pair_block(g, cfg, block, *a, **k):
        written["pairs"].append(int(block))
        return real_p(g, cfg, block, *a, **k)

    monkeypatch.setattr(writer, "write_frame_block", frame_block)
    monkeypatch.setattr(writer, "write_pair_block", pair_block)
    return written


def _args(root: Path, out: Path) -> list[str]:
    return ["kitti", "--root", str(root), "--seq", "00", "--out", str(out), "--quiet", *SETS]


# ----------------------------------------------------------------------- the store's record
@pytest.mark.parametrize(
    "name,chunk,how,cause,frames,pairs",
    [
        ("frame_ok", 2, "bad", "frame_ok chunk 2 (rows 8..11): bad (checksum mismatch)", [2], []),
        ("input_stat", 1, "bad", "input_stat chunk 1 (rows 4..7): bad (checksum mismatch)", [1], []),
        ("input_digest", 3, "lost", "input_digest chunk 3 (rows 12..15): missing", [3], []),
        ("frame_ok", 0, "lost", "frame_ok chunk 0 (rows 0..3): missing", [0], []),
        (schema.DONE_FRAMES, 1, "lost", f"{schema.DONE_FRAMES} element 1: not done", [1], []),
        (schema.DONE_PAIRS, 2, "bad", f"{schema.DONE_PAIRS} element 2: not done", [], [2]),
    ],
)
def test_a_rerun_recomputes_the_blocks_of_a_damaged_record(
    clean, small_root, tmp_path, monkeypatch, name, chunk, how, cause, frames, pairs
):
    out = _copy(clean, tmp_path)
    _damage(out, name, chunk, how)
    written = _count_block_writes(monkeypatch)
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
    assert stats["repair_cause"] == [f"sequence 00: {cause}"]
    assert stats["state"] == "repair"
    assert sorted(written["frames"]) == frames and sorted(written["pairs"]) == pairs
    assert check_store(out) == []
    assert_same_store(clean, out)


def test_repair_and_check_of_a_damaged_frame_ok_chunk_in_one_line_each(clean, small_root, tmp_path):
    from kitti_xmodal.cli import info as info_cli
    from kitti_xmodal.cli import prep as prep_cli

    out = _copy(clean, tmp_path)
    _damage(out, "frame_ok", 2, "bad")
    res = CliRunner().invoke(info_cli.app, ["--check", str(out)])
    assert res.exit_code == 1
    assert "problem: sequence 00: frame_ok chunk 2 (rows 8..11): bad (checksum mismatch)" in res.output.splitlines()
    res = CliRunner().invoke(prep_cli.app, [*_args(small_root, out), "--repair"])
    assert res.exit_code == 0, res.output
    assert res.output.splitlines() == [
        "found: sequence 00: frame_ok chunk 2 (rows 8..11): bad (checksum mismatch)",
        f"repaired {out}: 1 bad or missing chunk(s), recomputed sequence 00: 1 frame block(s), 0 pair block(s); "
        f"inspect it with: xmodal-info --check {out}",
    ]
    assert check_store(out) == []
    # The plain rerun says why it repairs.
    _damage(out, "input_stat", 0, "bad")
    res = CliRunner().invoke(prep_cli.app, _args(small_root, out))
    assert res.exit_code == 0, res.output
    assert res.output.splitlines()[0] == (
        "damaged record: sequence 00: input_stat chunk 0 (rows 0..3): bad (checksum mismatch); repairing the store"
    )
    assert check_store(out) == []
    assert_same_store(clean, out)


def test_a_resume_recomputes_a_done_block_whose_record_is_damaged(clean, small_root, tmp_path, monkeypatch):
    out = tmp_path / "r.zarr"

    def stop(*a, **k):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(writer, "init_pairs", stop)  # every frame block done, no pair block
        with pytest.raises(KeyboardInterrupt):
            prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    _damage(out, "input_digest", 1, "bad")
    _damage(out, "frame_ok", 3, "lost")
    written = _count_block_writes(monkeypatch)
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
    assert stats["repair_cause"] == [
        "sequence 00: frame_ok chunk 3 (rows 12..15): missing",
        "sequence 00: input_digest chunk 1 (rows 4..7): bad (checksum mismatch)",
    ]
    assert sorted(written["frames"]) == [1, 3]
    assert check_store(out) == []
    assert_same_store(clean, out)


def test_a_finished_store_of_other_array_libraries_with_a_damaged_record_is_refused(clean, small_root, tmp_path):
    out = _copy(clean, tmp_path)
    root = zarr.open_group(out, mode="r+", use_consolidated=False)
    sig = dict(root.attrs["signature"])
    sig["libraries"] = {**sig["libraries"], "numba": "0.0.1"}
    root.attrs["signature"] = sig
    with quiet_consolidated():
        zarr.consolidate_metadata(str(out))
    _damage(out, "frame_ok", 1, "bad")
    with pytest.raises(StoreError) as info:
        prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    msg = str(info.value)
    assert msg.startswith(f"{out}: sequence 00: frame_ok chunk 1 (rows 4..7): bad (checksum mismatch)")
    assert "libraries.numba: '0.0.1' ->" in msg and msg.endswith("prepare it again with --overwrite")
    assert "\n" not in msg


# ------------------------------------------------------------------------------ symlinks
def test_the_lock_follows_the_store_not_the_name(tmp_path):
    real = tmp_path / "real" / "s.zarr"
    real.parent.mkdir()
    link = tmp_path / "link.zarr"
    link.symlink_to(real)  # dangling until the store exists
    (tmp_path / "via").symlink_to(real.parent)  # a symlinked folder above the store
    lock = f"{os.path.realpath(real)}.lock"
    with _driver_lock(real):
        for other in (link, tmp_path / "via" / "s.zarr"):
            with pytest.raises(StoreError, match=f"another xmodal-prep .* lock is {re.escape(lock)}\\)$"):
                with _driver_lock(other):
                    pass
    assert not (tmp_path / "link.zarr.lock").exists() and not Path(lock).exists()


def test_a_second_driver_through_a_symlink_is_refused_and_overwrite_through_it_works(clean, small_root, tmp_path):
    from kitti_xmodal.cli import prep as prep_cli

    real = _copy(clean, tmp_path, "real.zarr")
    link = tmp_path / "link.zarr"
    link.symlink_to(real)
    with _driver_lock(real):
        res = CliRunner().invoke(prep_cli.app, _args(small_root, link))
    assert res.exit_code == 1 and res.output.startswith(f"error: {link}: another xmodal-prep (")
    # --overwrite through the link replaces the store it leads to; the link stays a link.
    res = CliRunner().invoke(prep_cli.app, [*_args(small_root, link), "--set", "pair.epsilon=0.5", "--overwrite"])
    assert res.exit_code == 0, res.output
    assert link.is_symlink() and link.resolve() == real.resolve() and real.is_dir() and not real.is_symlink()
    assert json.loads((real / "zarr.json").read_text())["attributes"]["signature"]["config"]["pair"]["epsilon"] == 0.5
    assert check_store(link) == []


# ------------------------------------------------------------------------------ full disk
def _full_disk_in(monkeypatch, module, name: str, after: int) -> None:
    """``module.name`` raises ENOSPC without a file name (as a failed write does) after ``after`` calls."""
    real = getattr(module, name)
    calls = {"n": 0}

    def full(*a, **k):
        calls["n"] += 1
        if calls["n"] > after:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*a, **k)

    monkeypatch.setattr(module, name, full)


@pytest.mark.parametrize("phase", ["frames", "pairs", "scratch"])
def test_a_full_disk_in_a_block_names_the_path_and_the_rerun_resumes(clean, small_root, tmp_path, monkeypatch, phase):
    from kitti_xmodal.cli import prep as prep_cli
    from kitti_xmodal.prep import scratch
    from kitti_xmodal.store import shards

    out = tmp_path / "f.zarr"
    with monkeypatch.context() as m:
        if phase == "frames":  # range: the first array of a frame block, sharded
            _full_disk_in(m, shards, "write_shard", after=2)
            where = out / "kitti" / "00" / "range"
        elif (
            phase == "pairs"
        ):  # view_similarity: the first plain-chunk array of a pair block (visible_columns is sharded)
            m.setattr(writer, "init_pairs", _wrap_after(writer.init_pairs, m, shards))
            where = out / "kitti" / "00" / "view_similarity"
        else:
            m.setattr(scratch, "open", _full_file, raising=False)  # the builtin, as scratch sees it
            where = scratch.block_path(scratch.sequence_dir(out, "00"), 0)
        res = CliRunner().invoke(prep_cli.app, _args(small_root, out))
    assert res.exit_code == 1, res.output
    assert res.output.splitlines() == [
        f"error: {where}: writing failed (no space left on device); the finished blocks are kept: free the "
        f"space (or fix the problem) and rerun the same xmodal-prep command to resume"
    ]
    if phase == "scratch":
        assert not list(scratch.sequence_dir(out, "00").glob("*.tmp"))  # no partial file left taking space
    res = CliRunner().invoke(prep_cli.app, _args(small_root, out))
    assert res.exit_code == 0, res.output
    assert check_store(out) == []
    assert_same_store(clean, out)


def _wrap_after(init_pairs, m, shards):
    """init_pairs, after which the disk is full for plain chunk writes (the pair phase's)."""

    def init_then_fill(*a, **k):
        init_pairs(*a, **k)
        _full_disk_in(m, shards, "write_chunk", after=0)

    return init_then_fill


class _FullFile:
    def __init__(self, path, mode):
        self._f = open(path, mode)  # noqa: SIM115 - closed in __exit__

    def __enter__(self):
        return self

    def write(self, data):
        self._f.write(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    def __exit__(self, *exc):
        self._f.close()


def _full_file(path, mode="r", *a, **k):
    return _FullFile(path, mode) if "w" in mode else open(path, mode, *a, **k)


# --------------------------------------------------------------------------- Dask, relative
class _ClusterElsewhere(InlineExecutor):
    """Stands in for Dask workers: each task runs in a folder of its own, as a cluster's do."""

    name = "dask"

    def __init__(self, folder: Path):
        self.folder = folder

    def map_unordered(self, fn, tasks):
        for task in tasks:
            here = os.getcwd()
            os.chdir(self.folder)
            try:
                res = fn(task)
            finally:
                os.chdir(here)
            yield res


def test_relative_paths_reach_cluster_workers_resolved(clean, small_root, tmp_path, monkeypatch):
    from kitti_xmodal.prep import executors

    elsewhere = tmp_path / "worker-folder"
    elsewhere.mkdir()
    monkeypatch.setattr(executors, "make_executor", lambda *a, **k: _ClusterElsewhere(elsewhere))
    monkeypatch.chdir(small_root.parent)
    prepare(
        Path(small_root.name),
        ["00"],
        Path("rel.zarr"),
        config=CFG,
        options=PrepOptions(progress=False, dask_address="tcp://x:1"),
    )
    assert not any(elsewhere.iterdir())  # nothing went to the worker's own folder
    out = small_root.parent / "rel.zarr"
    assert check_store(out) == []
    a, b = open_store(clean)["00"], open_store(out)["00"]
    for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS):
        assert np.array_equal(a[name][:], b[name][:], equal_nan=True), name
    assert b.attrs["poses_file"] == str(Path(small_root.name) / "poses" / "00.txt")  # as given
