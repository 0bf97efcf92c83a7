"""A store that cannot rot or lose data silently: a checksum on every chunk, `--check` naming each
bad or missing chunk, `--repair` recomputing exactly the blocks that own one, and a finalisation
that a rerun finishes after a full disk."""

from __future__ import annotations

import errno
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from kitti_xmodal.errors import StoreError
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.prep.run import PrepRun
from kitti_xmodal.store import open_store, schema, writer
from kitti_xmodal.store.check import check_store
from kitti_xmodal.testing.fixtures import (
    assert_same_store,
    small_blocks_config,
    write_straight_sequence,
)

# Small blocks: 16 frames make 4 frame blocks, several pair blocks and correspondence chunks, and
# some correspondence chunks are owned by a pair block other than the one of their rows.
CFG = small_blocks_config()
SETS = ["--set", "frames_per_block=4", "--set", "pairs_per_block=24", "--set", "corr_pairs_per_block=5"]
N_FRAMES = 16
SHARDED = ("range", "image", "corr_image_uv", "corr_range_rc", "visible_columns")  # data_spec.md §1


@pytest.fixture(scope="module")
def small_root(tmp_path_factory) -> Path:
    return write_straight_sequence(tmp_path_factory.mktemp("kitti"), N_FRAMES)


@pytest.fixture(scope="module")
def clean(small_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "s.zarr"
    prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    return out


def _copy(src: Path, tmp_path: Path, name: str = "d.zarr") -> Path:
    out = tmp_path / name
    shutil.copytree(src, out)
    return out


def _seq_dir(store: Path) -> Path:
    return store / "kitti" / "00"


def _chunk_file(store: Path, name: str, chunk: int) -> Path:
    meta = json.loads((_seq_dir(store) / name / "zarr.json").read_text())
    tail = ["0"] * (len(meta["shape"]) - 1)
    return _seq_dir(store) / name / "c" / "/".join([str(chunk), *tail])


def _inner_chunk_at(path: Path, offset: int, per_shard: int) -> int:
    """The inner chunk of a shard whose bytes hold ``offset`` (from the index at the shard's end:
    per inner chunk an offset and a length, little-endian uint64, then a 4-byte CRC-32C)."""
    raw = path.read_bytes()
    index = np.frombuffer(raw[-(per_shard * 16 + 4) : -4], "<u8").reshape(per_shard, 2)
    for i, (start, length) in enumerate(index.tolist()):
        if start <= offset < start + length:
            return i
    raise AssertionError(f"offset {offset} is in no inner chunk")


def _flip(path: Path, at: int, n: int) -> None:
    raw = bytearray(path.read_bytes())
    for k in range(n):
        raw[at + k] ^= 0xFF
    path.write_bytes(bytes(raw))


# ------------------------------------------------------------------------------ the format
def test_every_codec_chain_ends_with_a_checksum(clean):
    """Read from the zarr.json files, as any zarr v3 reader would: plain chunks, the inner chunks
    of every shard and every shard index end with crc32c; the done-masks too."""
    seen = 0
    for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS):
        codecs = json.loads((_seq_dir(clean) / name / "zarr.json").read_text())["codecs"]
        if name in SHARDED:
            assert [c["name"] for c in codecs] == ["sharding_indexed"], name
            conf = codecs[0]["configuration"]
            assert conf["codecs"][-1]["name"] == "crc32c", name
            assert conf["index_codecs"][-1]["name"] == "crc32c", name
            assert any(c["name"] == "blosc" for c in conf["codecs"]), name
        else:
            assert codecs[-1]["name"] == "crc32c", name
        seen += 1
    assert seen == len(schema.ARRAYS) + 2


def test_every_chunk_is_stored_even_when_it_holds_the_fill_value(clean):
    g = zarr.open_group(clean, mode="r")["kitti/00"]
    for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS):
        arr = g[name]
        rows = arr.shards[0] if arr.shards else arr.chunks[0]
        n_chunks = -(-arr.shape[0] // rows)
        files = [p for p in (_seq_dir(clean) / name / "c").rglob("*") if p.is_file()]
        assert len(files) == n_chunks, name
    # Inner chunks too: the index of every shard has an entry for every row it holds.
    arr = g["range"]
    for c in range(-(-N_FRAMES // CFG.frames_per_block)):
        raw = _chunk_file(clean, "range", c).read_bytes()
        index = np.frombuffer(raw[-(CFG.frames_per_block * 16 + 4) : -4], "<u8").reshape(-1, 2)
        assert (index != np.iinfo(np.uint64).max).all()
    assert arr.shape[0] == N_FRAMES


def test_a_chunk_of_fill_values_is_stored(tmp_path):
    """zarr skips chunks that hold only the fill value unless told otherwise; the store keeps them,
    so that an absent chunk always means a lost one."""
    from kitti_xmodal.store import writer

    g = zarr.open_group(tmp_path / "w.zarr", mode="w")
    P = 2 * CFG.pairs_per_block
    pairs = np.stack([np.arange(P), np.arange(P)], 1)
    writer.init_pairs(g, CFG, pairs, np.full(P, 10.0), np.zeros(0, np.int64))  # no pair within 3 m
    assert (np.asarray(g["pair_corr"][:]) == -1).all()  # every chunk is the fill value ...
    assert sorted(p.name for p in (tmp_path / "w.zarr" / "pair_corr" / "c").iterdir()) == ["0", "1"]  # ... and stored


@pytest.mark.parametrize("name", ["range", "image"])
def test_three_flipped_bytes_in_a_shard_fail_a_plain_zarr_read(clean, tmp_path, name):
    out = _copy(clean, tmp_path)
    shard = _chunk_file(out, name, 1)
    mid = len(shard.read_bytes()) // 2
    inner = _inner_chunk_at(shard, mid, CFG.frames_per_block)
    _flip(shard, mid, 3)
    row = CFG.frames_per_block + inner
    arr = zarr.open_group(out, mode="r")["kitti/00"][name]
    with pytest.raises(ValueError, match="checksum"):
        arr[row]
    # The other rows of the shard still read, and equal the clean store.
    ref = zarr.open_group(clean, mode="r")["kitti/00"][name]
    other = CFG.frames_per_block + (inner + 1) % CFG.frames_per_block
    assert np.array_equal(arr[other], ref[other])
    problems = check_store(out)
    assert (
        f"sequence 00: {name} chunk 1 (rows 4..7), inner chunk {inner} (row {row}): bad (checksum mismatch)" in problems
    )


def test_a_flipped_byte_in_a_plain_chunk_fails_a_plain_zarr_read(clean, tmp_path):
    out = _copy(clean, tmp_path)
    f = _chunk_file(out, "view_similarity", 0)
    _flip(f, len(f.read_bytes()) // 2, 1)
    with pytest.raises(ValueError, match="checksum"):
        zarr.open_group(out, mode="r")["kitti/00"]["view_similarity"][0]
    assert any(
        p.startswith("sequence 00: view_similarity chunk 0 (rows 0..23): bad (checksum mismatch)")
        for p in check_store(out)
    )


def test_a_flipped_byte_in_a_done_mask_reads_as_an_error(clean, tmp_path):
    out = _copy(clean, tmp_path)
    _flip(_chunk_file(out, schema.DONE_FRAMES, 2), 0, 1)
    with pytest.raises(ValueError, match="checksum"):
        zarr.open_group(out, mode="r")["kitti/00"][schema.DONE_FRAMES][2]


def test_check_names_each_bad_or_missing_chunk_in_one_line_without_a_traceback(clean, tmp_path):
    from typer.testing import CliRunner

    from kitti_xmodal.cli import info as info_cli

    out = _copy(clean, tmp_path)
    _flip(_chunk_file(out, "range", 0), len(_chunk_file(out, "range", 0).read_bytes()) // 2, 3)
    _chunk_file(out, "corr_image_uv", 1).unlink()
    # A chunk whose checksum holds but whose blosc payload is garbage: the decoder itself fails.
    import google_crc32c

    junk = b"\x02\x01\x21\x04" + b"\x00" * 60
    _chunk_file(out, "camera_points", 3).write_bytes(junk + np.uint32(google_crc32c.value(junk)).tobytes())
    _chunk_file(out, "image", 2).write_bytes(b"")  # a shard cut to nothing (a full disk)
    res = CliRunner().invoke(info_cli.app, ["--check", str(out)])
    assert res.exit_code == 1 and isinstance(res.exception, SystemExit), res.output
    lines = res.output.splitlines()
    assert "problem: sequence 00: image chunk 2 (rows 8..11): bad (truncated: 0 bytes, shorter than its index)" in lines
    assert any(
        ln.startswith("problem: sequence 00: range chunk 0 (rows 0..3), inner chunk ") and "checksum" in ln
        for ln in lines
    )
    assert "problem: sequence 00: corr_image_uv chunk 1 (rows 5..9): missing" in lines
    assert any(ln.startswith("problem: sequence 00: camera_points chunk 3 (rows 12..15): bad (") for ln in lines)
    assert "outside the network image" not in res.output and "Traceback" not in res.output
    # --quick reads no chunk but still finds the lost one.
    res = CliRunner().invoke(info_cli.app, ["--check", "--quick", str(out)])
    assert res.exit_code == 1 and "corr_image_uv chunk 1 (rows 5..9): missing" in res.output


def test_a_missing_inner_chunk_is_reported_as_missing(clean, tmp_path):
    out = _copy(clean, tmp_path)
    shard = _chunk_file(out, "corr_range_rc", 0)
    raw = bytearray(shard.read_bytes())
    per = CFG.corr_pairs_per_block
    index = np.frombuffer(bytes(raw[-(per * 16 + 4) : -4]), "<u8").reshape(per, 2).copy()
    index[2] = np.iinfo(np.uint64).max  # the index says: no bytes for inner chunk 2
    import google_crc32c

    body = index.tobytes()
    raw[-(per * 16 + 4) :] = body + np.uint32(google_crc32c.value(body)).tobytes()
    shard.write_bytes(bytes(raw))
    # zarr itself reads the lost row as padding without a word ...
    assert (zarr.open_group(out, mode="r")["kitti/00"]["corr_range_rc"][2] == schema.CORR_PAD_RC).all()
    # ... --check does not.
    assert "sequence 00: corr_range_rc chunk 0 (rows 0..4), inner chunk 2 (row 2): missing" in check_store(out)


# --------------------------------------------------------------------------------- repair
class _Interrupt(BaseException):
    """Stands in for a kill: not an Exception, so nothing on the way catches it."""


def _damage_three(out: Path) -> None:
    shard = _chunk_file(out, "range", 1)
    _flip(shard, len(shard.read_bytes()) // 2, 3)
    vs = _chunk_file(out, "view_similarity", 2)
    _flip(vs, len(vs.read_bytes()) // 2, 1)
    _chunk_file(out, "corr_image_uv", 1).unlink()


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


def test_repair_recomputes_exactly_the_owning_blocks_and_equals_a_clean_run(clean, small_root, tmp_path, monkeypatch):
    out = _copy(clean, tmp_path)
    _damage_three(out)
    assert len(check_store(out)) == 4  # three chunks, and the note that value checks were skipped
    corr_pair = np.asarray(zarr.open_group(clean, mode="r")["kitti/00"]["corr_pair"][:])
    corr_owner = int(corr_pair[1 * CFG.corr_pairs_per_block]) // CFG.pairs_per_block
    written = _count_block_writes(monkeypatch)
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True)).stats
    assert sorted(written["frames"]) == [1]
    assert sorted(written["pairs"]) == sorted({2, corr_owner})
    assert stats["repair"]["recomputed"] == {"00": {"frame_blocks": [1], "pair_blocks": sorted({2, corr_owner})}}
    assert len(stats["repair"]["problems"]) == 3
    assert check_store(out) == []
    assert_same_store(clean, out)


def test_repair_rewrites_driver_arrays_and_redoes_a_block_whose_mask_is_bad(clean, small_root, tmp_path, monkeypatch):
    out = _copy(clean, tmp_path)
    for name, chunk in (("pairs", 1), ("pose", 0), ("corr_pair", 2)):  # driver arrays: rewritten from the plan
        f = _chunk_file(out, name, chunk)
        _flip(f, len(f.read_bytes()) // 2, 2)
    _flip(_chunk_file(out, schema.DONE_PAIRS, 3), 0, 1)  # reads as not done: its block is redone
    _chunk_file(out, "frame_ok", 2).unlink()
    _chunk_file(out, "image", 2).write_bytes(b"")  # a shard cut to nothing: rewritten, not merged into
    written = _count_block_writes(monkeypatch)
    prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True))
    assert sorted(written["frames"]) == [2] and sorted(written["pairs"]) == [3]
    assert check_store(out) == []
    assert_same_store(clean, out)


def test_repair_with_worker_processes(clean, small_root, tmp_path):
    out = _copy(clean, tmp_path)
    _damage_three(out)
    prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True, workers=2))
    assert check_store(out) == []
    assert_same_store(clean, out)


def test_check_of_an_interrupted_store_reports_unwritten_blocks_not_missing_chunks(small_root, tmp_path, monkeypatch):
    out = tmp_path / "cut.zarr"
    real = writer.write_pair_block
    calls = {"n": 0}

    def cut(*a, **k):
        if calls["n"] == 1:
            raise _Interrupt()
        calls["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(writer, "write_pair_block", cut)
    with pytest.raises(_Interrupt):
        prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    problems = check_store(out)
    assert any("not marked complete" in p for p in problems)
    assert any("done_pair_blocks" in p and "blocks not done" in p for p in problems)
    assert not any("missing" in p or "bad" in p for p in problems), problems


def test_repair_of_a_sound_store_changes_no_array(clean, small_root, tmp_path, monkeypatch):
    out = _copy(clean, tmp_path)
    written = _count_block_writes(monkeypatch)
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True)).stats
    assert written == {"frames": [], "pairs": []} and stats["repair"]["problems"] == []
    assert check_store(out) == []
    assert_same_store(clean, out)


def test_repair_uncompletes_the_store_first_and_a_cut_repair_resumes(clean, small_root, tmp_path, monkeypatch):
    out = _copy(clean, tmp_path)
    _damage_three(out)

    def killed(*a, **k):
        raise _Interrupt()

    with monkeypatch.context() as m:
        m.setattr(writer, "write_frame_block", killed)
        with pytest.raises(_Interrupt):
            prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True))
    # Cut short: no reader takes it for finished, and the repair's own marks survive.
    with pytest.raises(StoreError, match="incomplete"):
        open_store(out)
    assert "consolidated_metadata" not in json.loads((out / "zarr.json").read_text())
    assert not np.asarray(zarr.open_group(out, mode="r")["kitti/00"][schema.DONE_FRAMES][1])
    # The rerun goes on repairing, even without --repair: the pair blocks that were not yet
    # marked when the repair was cut still hold their bad chunks.
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
    assert stats["state"] == "repair"
    assert schema.REPAIR_ATTR not in json.loads((out / "zarr.json").read_text())["attributes"]
    assert check_store(out) == []
    assert_same_store(clean, out)


def test_repair_cli(clean, small_root, tmp_path):
    from typer.testing import CliRunner

    from kitti_xmodal.cli import prep as prep_cli

    out = _copy(clean, tmp_path)
    _damage_three(out)
    args = ["kitti", "--root", str(small_root), "--seq", "00", "--out", str(out), "--quiet", *SETS]
    res = CliRunner().invoke(prep_cli.app, [*args, "--repair"])
    assert res.exit_code == 0, res.output
    assert "found: sequence 00: corr_image_uv chunk 1 (rows 5..9): missing" in res.output
    assert "3 bad or missing chunk(s)" in res.output
    assert check_store(out) == []
    res = CliRunner().invoke(prep_cli.app, [*args, "--repair", "--overwrite"])
    assert res.exit_code == 2 and "--repair" in res.output  # two flags that exclude each other: usage
    res = CliRunner().invoke(
        prep_cli.app,
        [
            "kitti",
            "--root",
            str(small_root),
            "--seq",
            "00",
            "--out",
            str(tmp_path / "none.zarr"),
            "--quiet",
            *SETS,
            "--repair",
        ],
    )
    assert res.exit_code == 1 and "no label store here to repair" in res.output


# --------------------------------------------------------------------------- finalisation
def test_a_disk_full_during_finalisation_is_finished_by_the_rerun(clean, small_root, tmp_path, monkeypatch):
    out = tmp_path / "f.zarr"
    real = zarr.consolidate_metadata
    calls = {"n": 0}

    def full_disk(*a, **k):
        calls["n"] += 1
        if calls["n"] == 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*a, **k)

    monkeypatch.setattr(writer.zarr, "consolidate_metadata", full_disk)
    with pytest.raises(StoreError, match="No space left on device.*rerun the same xmodal-prep command"):
        prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    assert json.loads((out / "zarr.json").read_text())["attributes"]["complete"] is True
    with pytest.raises(StoreError, match="rerun the same xmodal-prep command to finish it"):
        open_store(out)
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
    assert stats["state"] == "finalise" and calls["n"] == 2
    assert check_store(out) == []
    assert_same_store(clean, out)
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
    assert stats["state"] == "complete"


# ------------------------------------------------- readers: no lost or misplaced chunk used
def _swap(a: Path, b: Path) -> None:
    t = a.with_name("swap.tmp")
    a.rename(t)
    b.rename(a)
    t.rename(b)


def _one_line_exit_2(res) -> str:
    """The output of a command refused in one line with exit 2, no traceback."""
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit), res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.output, res.output
    return lines[0]


HINT = "run `xmodal-info --check {store}`, then `xmodal-prep … --repair`"


def test_every_reader_refuses_a_store_with_lost_chunks(clean, tmp_path):
    """The issue's fault: two chunks removed. Every reader of the package refuses the store at
    open, in one line naming the store, the arrays and their rows, and what to run."""
    from typer.testing import CliRunner

    from kitti_xmodal.cli import export as export_cli
    from kitti_xmodal.cli import info as info_cli
    from kitti_xmodal.data import FrameDataset, PairDataset, XModalDataset
    from kitti_xmodal.data.multi import MultiStoreDataset
    from kitti_xmodal.errors import DamagedStoreError
    from kitti_xmodal.eval.run import evaluate

    out = _copy(clean, tmp_path)
    _chunk_file(out, "range", 2).unlink()
    _chunk_file(out, "visible_columns", 1).unlink()
    # zarr alone reads the lost rows as zeros.
    assert not zarr.open_group(out, mode="r")["kitti/00"]["range"][8:12].any()
    with pytest.raises(DamagedStoreError) as exc:
        open_store(out)
    msg = str(exc.value)
    assert msg.startswith(
        f"{out}: sequence 00: range rows 8..11 (chunk 2) missing; visible_columns rows 24..47 (chunk 1) missing; "
    )
    assert HINT.format(store=out) in msg and "\n" not in msg
    for make in (
        lambda: XModalDataset(out),
        lambda: FrameDataset(out, "00"),
        lambda: PairDataset(out, "00"),
        lambda: MultiStoreDataset([out]),
        lambda: evaluate(out, "00", ["untrained:cnn"], tmp_path / "eval", progress=False),
    ):
        with pytest.raises(DamagedStoreError, match="range rows 8..11"):
            make()
    runner = CliRunner()
    assert "range rows 8..11 (chunk 2) missing" in _one_line_exit_2(runner.invoke(info_cli.app, [str(out)]))
    png = tmp_path / "p.png"
    _one_line_exit_2(runner.invoke(info_cli.app, [str(out), "--show-pair", "0", "--out", str(png)]))
    h5 = tmp_path / "d.h5"
    assert "visible_columns rows 24..47" in _one_line_exit_2(runner.invoke(export_cli.app, ["hdf5", str(out), str(h5)]))
    assert not h5.exists() and not png.exists()


def test_a_swap_of_two_valid_shards_is_refused_named_by_check_and_repaired(clean, small_root, tmp_path):
    out = _copy(clean, tmp_path)
    _swap(_chunk_file(out, "range", 2), _chunk_file(out, "range", 3))
    # Both shards decode: their checksums cover their bytes, not where they sit.
    zarr.open_group(out, mode="r")["kitti/00"]["range"][:]
    with pytest.raises(StoreError, match=r"range rows 8..11 \(chunk 2\) of \d+ bytes, \d+ recorded; range rows 12..15"):
        open_store(out)
    problems = check_store(out)
    assert problems[:2] == [
        f"sequence 00: range chunk {c} (rows {4 * c}..{4 * c + 3}): misplaced (not the chunk recorded at this "
        "position: moved or replaced)"
        for c in (2, 3)
    ]
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True)).stats
    assert stats["repair"]["recomputed"]["00"]["frame_blocks"] == [2, 3]
    assert check_store(out) == [] and stats["repair"]["remaining"] == []
    assert_same_store(clean, out)


def test_a_chunk_of_equal_size_in_another_place_is_told_by_its_digest(clean, tmp_path):
    """Two plain chunks of one size but other bytes: the open test (size, last four bytes) and
    --check (CRC-32C of the whole file) both tell them apart."""
    out = _copy(clean, tmp_path)
    a, b = _chunk_file(out, "frame_id", 0), _chunk_file(out, "frame_id", 1)
    assert a.stat().st_size == b.stat().st_size and a.read_bytes() != b.read_bytes()
    _swap(a, b)
    with pytest.raises(StoreError, match=r"frame_id rows 0..3 \(chunk 0\) not the chunk recorded at this position"):
        open_store(out)
    assert "sequence 00: frame_id chunk 0 (rows 0..3): misplaced" in " ".join(check_store(out))


def test_a_damaged_chunk_read_names_store_array_and_chunk(clean, tmp_path):
    """Bytes flipped inside a chunk keep its size and last four bytes: the store opens, and the
    read that meets the chunk fails in one line naming it (zarr's own error names nothing)."""
    from typer.testing import CliRunner

    from kitti_xmodal.cli import info as info_cli
    from kitti_xmodal.errors import DamagedStoreError

    out = _copy(clean, tmp_path)
    shard = _chunk_file(out, "range", 1)
    mid = len(shard.read_bytes()) // 2
    inner = _inner_chunk_at(shard, mid, CFG.frames_per_block)
    _flip(shard, mid, 3)
    vc = _chunk_file(out, "visible_columns", 0)
    _flip(vc, len(vc.read_bytes()) // 2, 1)
    seq = open_store(out)["00"]
    row = CFG.frames_per_block + inner
    with pytest.raises(DamagedStoreError) as exc:
        seq["range"][row]
    assert str(exc.value) == (
        f"{out}: sequence 00: range chunk 1 (rows 4..7), inner chunk {inner} (row {row}): bad (checksum mismatch); "
        f"{HINT.format(store=out)} (the command that made the store)"
    )
    assert np.array_equal(seq["range"][0], zarr.open_group(clean, mode="r")["kitti/00"]["range"][0])  # others read
    res = CliRunner().invoke(info_cli.app, [str(out)])  # the statistics read visible_columns
    # visible_columns is sharded (format 3): the message names the shard and the inner chunk
    assert re.search(
        r"visible_columns chunk 0 \(rows 0\.\.23\), inner chunk \d+ \(rows \d+\.\.\d+\): bad \(checksum mismatch\)",
        _one_line_exit_2(res),
    )


def test_repair_recomputes_a_pair_block_whose_values_do_not_follow(clean, small_root, tmp_path):
    """A view_similarity chunk that decodes, sits where the inventory says, but holds values of
    other settings: --check names it, --repair recomputes its block and ends in a clean check."""
    from kitti_xmodal.store import shards, writer

    out = _copy(clean, tmp_path)
    arr = zarr.open_group(out, mode="r+")["kitti/00"]["view_similarity"]
    rows = np.asarray(arr[24:48])
    assert shards.write_chunk(arr, 1, rows * 0.5)
    writer.finalise(out, {"00": {}})  # the inventory records the new chunk: only the values tell
    assert open_store(out)
    assert check_store(out) == ["sequence 00: pairs 24..: view_similarity does not follow from visible_columns"]
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True)).stats
    assert stats["repair"]["recomputed"]["00"] == {"frame_blocks": [], "pair_blocks": [1]}
    assert check_store(out) == []
    assert_same_store(clean, out)


def test_repair_that_cannot_mend_a_store_says_so_and_fails(clean, small_root, tmp_path, monkeypatch):
    from kitti_xmodal.store import shards, writer

    out = _copy(clean, tmp_path)
    arr = zarr.open_group(out, mode="r+")["kitti/00"]["view_similarity"]
    assert shards.write_chunk(arr, 1, np.asarray(arr[24:48]) * 0.5)
    writer.finalise(out, {"00": {}})
    monkeypatch.setattr(PrepRun, "_unmark_values", lambda self, seq, families: [])
    with pytest.raises(StoreError) as exc:
        prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True))
    assert str(exc.value) == (
        f"{out}: --repair could not repair 1 problem(s): sequence 00: pairs 24..: view_similarity does not follow "
        f"from visible_columns; `xmodal-info --check {out}` lists them"
    )


# --------------------------------------------------------------------------- metadata
def _drop_consolidated_entry(store: Path, rel: str) -> None:
    meta = json.loads((store / "zarr.json").read_text())
    del meta["consolidated_metadata"]["metadata"][rel]
    (store / "zarr.json").write_text(json.dumps(meta))


def test_lost_or_garbled_metadata_is_named_by_check_and_rewritten_by_repair(clean, small_root, tmp_path):
    """A lost array zarr.json, a garbled group zarr.json, and an array gone with its folder and
    its consolidated entry: --check reads every file itself, readers refuse in one line (no
    KeyError), --repair rewrites the metadata (from the consolidated copy, else the schema) and
    recomputes the lost chunks."""
    from typer.testing import CliRunner

    from kitti_xmodal.cli import export as export_cli
    from kitti_xmodal.cli import info as info_cli

    out = _copy(clean, tmp_path)
    (_seq_dir(out) / "camera_points" / "zarr.json").unlink()
    (_seq_dir(out) / "zarr.json").write_text('{"zarr_format": 3, "node_type": "gr')
    shutil.rmtree(_seq_dir(out) / "view_similarity")
    _drop_consolidated_entry(out, "kitti/00/view_similarity")
    problems = check_store(out)
    assert problems[:3] == [
        "kitti/00/zarr.json: unreadable (JSONDecodeError: Unterminated string starting at: line 1 column 33 (char 32))",
        "kitti/00/camera_points/zarr.json: missing (metadata lost)",
        "kitti/00/view_similarity/zarr.json: missing (metadata lost)",
    ]
    runner = CliRunner()
    for args in ([str(out)], ["hdf5", str(out), str(tmp_path / "x.h5")]):
        app = info_cli.app if len(args) == 1 else export_cli.app
        line = _one_line_exit_2(runner.invoke(app, args))
        assert "array(s) camera_points, view_similarity missing (metadata lost)" in line and "KeyError" not in line
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True)).stats
    assert stats["repair"]["problems"][:3] == [
        "kitti/00/zarr.json: unreadable (JSONDecodeError: Unterminated string starting at: line 1 column 33 "
        "(char 32)); rewritten from the consolidated copy",
        "kitti/00/camera_points/zarr.json: missing (metadata lost); rewritten from the consolidated copy",
        "kitti/00/view_similarity/zarr.json: missing (metadata lost); rewritten from the schema",
    ]
    assert stats["repair"]["recomputed"]["00"]["pair_blocks"] == list(
        range(len(list((_seq_dir(clean) / "view_similarity" / "c").iterdir())))
    )
    assert check_store(out) == []
    assert_same_store(clean, out)


def test_metadata_without_a_consolidated_copy_is_rewritten_from_the_plan(clean, small_root, tmp_path):
    out = _copy(clean, tmp_path)
    meta = json.loads((out / "zarr.json").read_text())
    del meta["consolidated_metadata"]
    (out / "zarr.json").write_text(json.dumps(meta))
    (_seq_dir(out) / "zarr.json").write_text("not json")
    (_seq_dir(out) / "corr_count" / "zarr.json").unlink()
    assert check_store(out)[:2] == [
        "kitti/00/zarr.json: unreadable (JSONDecodeError: Expecting value: line 1 column 1 (char 0))",
        "kitti/00/corr_count/zarr.json: missing (metadata lost)",
    ]
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=True)).stats
    assert [p.rsplit("; ", 1)[1] for p in stats["repair"]["problems"][:2]] == [
        "rewritten from the run's plan",
        "rewritten from the schema",
    ]
    assert check_store(out) == []
    assert_same_store(clean, out)


@pytest.mark.parametrize("fault", ["lost", "garbled"])
def test_a_store_whose_root_metadata_is_unreadable_says_what_to_do(clean, small_root, tmp_path, fault):
    from typer.testing import CliRunner

    from kitti_xmodal.cli import info as info_cli

    out = _copy(clean, tmp_path)
    if fault == "lost":
        (out / "zarr.json").unlink()
    else:
        (out / "zarr.json").write_text("{")
    want = f"and cannot be rebuilt: delete {out} and prepare it again with xmodal-prep"
    with pytest.raises(StoreError, match=want):
        open_store(out)
    res = CliRunner().invoke(info_cli.app, [str(out)])  # an unreadable input store: exit 2 (docs/cli.md)
    assert res.exit_code == 2 and res.output.count("\n") == 1 and want in res.output
    with pytest.raises(StoreError, match=want):
        prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, repair=fault == "garbled"))
