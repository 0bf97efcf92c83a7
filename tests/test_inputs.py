"""What prep accepts as input, and what it refuses: every frame the sequence defines has its
files, inputs edited in place never mix into a store, the libraries that made a store are
recorded, one driver at a time, settings in range, workers that die with their driver, and
one-line messages for bad checkpoints and settings."""

from __future__ import annotations

import binascii
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from kitti_xmodal.config import PREP_BOUNDS, PrepConfig
from kitti_xmodal.errors import ConfigError, InputError, StoreError, XmodalError
from kitti_xmodal.prep import PrepOptions, prepare, scratch
from kitti_xmodal.prep import plan as prep_plan
from kitti_xmodal.readers import KittiOdometrySequence
from kitti_xmodal.store import open_store, schema, writer
from kitti_xmodal.store.check import check_store
from kitti_xmodal.testing.fixtures import small_blocks_config, write_straight_sequence

CFG = small_blocks_config()
N = 16


@pytest.fixture(scope="module")
def base_root(tmp_path_factory) -> Path:
    return write_straight_sequence(tmp_path_factory.mktemp("kitti"), N)


@pytest.fixture
def root(base_root, tmp_path) -> Path:
    # copytree keeps the mtimes (copy2), as a user's copy with `cp -a` would
    return Path(shutil.copytree(base_root, tmp_path / "k"))


@pytest.fixture(scope="module")
def clean_store(base_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "c.zarr"
    prepare(base_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    return out


def _seq(root: Path) -> Path:
    return root / "sequences" / "00"


def _refused(root: Path, out: Path, **kw) -> InputError:
    with pytest.raises(InputError) as info:
        prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False, **kw))
    if out.exists():  # never a store that looks complete
        with pytest.raises(StoreError):
            open_store(out)
    return info.value


def _scale_in_place(path: Path, factor: float = 1.05) -> None:
    """Edit a scan's content keeping its size (the edit the name+size fingerprint cannot see)."""
    pts = np.fromfile(path, np.float32).reshape(-1, 4)
    size = path.stat().st_size
    pts[:, :3] *= np.float32(factor)
    with open(path, "r+b") as f:  # in place: same inode, same size, new mtime
        f.write(pts.tobytes())
    assert path.stat().st_size == size


# ------------------------------------------------------- every frame has its scan and image
def test_missing_scan_is_refused_naming_it(root, tmp_path):
    scan = _seq(root) / "velodyne" / "000011.bin"
    scan.unlink()
    err = _refused(root, tmp_path / "s.zarr")
    assert err.path == scan and "scan file is missing for frame 11" in str(err)


def test_missing_scan_with_skip_bad_is_a_skipped_frame(root, tmp_path):
    scan = _seq(root) / "velodyne" / "000011.bin"
    scan.unlink()
    q = open_store(
        prepare(root, ["00"], tmp_path / "s.zarr", config=CFG, options=PrepOptions(progress=False, skip_bad=True)).store
    )["00"]
    assert q.frame_id[:].tolist() == list(range(N))  # frame 11 keeps its row: nothing shifts
    assert q.frame_ok[:].tolist() == [i != 11 for i in range(N)]
    (skipped,) = q.attrs["skipped_frames"]
    assert skipped["frame_id"] == 11 and str(scan) in skipped["reason"] and "missing" in skipped["reason"]
    assert not (q.pairs[:] == 11).any()
    assert check_store(tmp_path / "s.zarr") == []


def test_scan_without_a_pose_is_refused(root, tmp_path):
    extra = _seq(root) / "velodyne" / f"{N:06d}.bin"
    shutil.copyfile(_seq(root) / "velodyne" / "000000.bin", extra)
    for skip_bad in (False, True):  # a sequence-level problem: --skip-bad does not hide it
        err = _refused(root, tmp_path / f"s{skip_bad}.zarr", skip_bad=skip_bad)
        assert err.path == root / "poses" / "00.txt"
        assert str(extra) in str(err) and "fewer poses than scans" in str(err)


def test_image_without_a_pose_is_refused(root, tmp_path):
    extra = _seq(root) / "image_2" / f"{N + 2:06d}.png"
    shutil.copyfile(_seq(root) / "image_2" / "000000.png", extra)
    err = _refused(root, tmp_path / "s.zarr")
    assert err.path == root / "poses" / "00.txt" and str(extra) in str(err) and "fewer poses than images" in str(err)


def test_scan_without_an_image_is_refused(root, tmp_path):
    image = _seq(root) / "image_2" / "000007.png"
    image.unlink()
    err = _refused(root, tmp_path / "s.zarr")
    assert err.path == image and "image file is missing for frame 7" in str(err)


def test_times_of_another_count_is_refused(root, tmp_path):
    times = _seq(root) / "times.txt"
    times.write_text("".join(times.read_text().splitlines(keepends=True)[:-1]))
    for skip_bad in (False, True):
        err = _refused(root, tmp_path / f"s{skip_bad}.zarr", skip_bad=skip_bad)
        assert err.path == times and f"{N - 1} timestamps" in str(err) and f"holds {N} poses" in str(err)
    times.unlink()  # times.txt is optional: without it the poses define the frames alone
    assert len(KittiOdometrySequence(root, "00")) == N


def test_a_directory_named_like_a_scan_is_not_a_file(root, tmp_path):
    scan = _seq(root) / "velodyne" / "000005.bin"
    scan.unlink()
    scan.mkdir()
    err = _refused(root, tmp_path / "s.zarr")
    assert err.path == scan and "not a file (a directory)" in str(err) and "missing" not in str(err)
    q = open_store(
        prepare(root, ["00"], tmp_path / "k.zarr", config=CFG, options=PrepOptions(progress=False, skip_bad=True)).store
    )["00"]
    (skipped,) = q.attrs["skipped_frames"]
    assert skipped["frame_id"] == 5 and "not a file (a directory)" in skipped["reason"]


# ---------------------------------------------------------------------- digests of inputs
def _crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli, reflected 0x82F63B78), table-driven: independent of google_crc32c."""
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    crc = 0xFFFFFFFF
    for b in data:
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def test_input_digests_are_crc32c_of_the_files_read(clean_store, base_root):
    assert _crc32c(b"123456789") == 0xE3069283  # the standard check value of CRC-32C
    q = open_store(clean_store)["00"]
    digest, stat = q.group["input_digest"][:], q.group["input_stat"][:]
    assert json.loads(json.dumps(dict(open_store(clean_store).attrs)["signature"]))["input_digest"] == "crc32c"
    for i in (0, N - 1):
        for k, p in enumerate(
            (_seq(base_root) / "velodyne" / f"{i:06d}.bin", _seq(base_root) / "image_2" / f"{i:06d}.png")
        ):
            assert int(digest[i, k]) == _crc32c(p.read_bytes())
            assert stat[i, k].tolist() == [p.stat().st_size, p.stat().st_mtime_ns]


def test_a_store_with_zlib_digests_is_still_checked_with_them(clean_store, root, tmp_path):
    """Stores made before CRC-32C record zlib's CRC-32 and no ``input_digest`` in their signature:
    a finished one stays finished, and its inputs are checked with the digest it recorded."""
    import zarr

    out = Path(shutil.copytree(clean_store, tmp_path / "old.zarr"))
    z = zarr.open_group(out, mode="r+", use_consolidated=False)
    sig = dict(z.attrs["signature"])
    del sig["input_digest"]
    z.attrs["signature"] = sig
    g = z[schema.group_path("00")]
    old = np.asarray(g["input_digest"][:])
    for i in range(N):
        for k, p in enumerate((_seq(root) / "velodyne" / f"{i:06d}.bin", _seq(root) / "image_2" / f"{i:06d}.png")):
            old[i, k] = binascii.crc32(p.read_bytes())
    g["input_digest"][:] = old
    zarr.consolidate_metadata(out)
    _a_touch_is_not_an_edit_and_an_edit_is_refused(root, out)


def _a_touch_is_not_an_edit_and_an_edit_is_refused(root: Path, out: Path) -> None:
    image = _seq(root) / "image_2" / "000004.png"
    os.utime(image, ns=(time.time_ns(), time.time_ns()))  # same bytes, new mtime: hashed again
    stats = prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
    assert stats["state"] == "complete"
    scan = _seq(root) / "velodyne" / "000009.bin"
    _scale_in_place(scan)
    with pytest.raises(InputError) as info:
        prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    assert info.value.path == scan and "content changed" in str(info.value)


class _Interrupt(BaseException):
    pass


def _stop_after_frame_phase(monkeypatch):
    def stop(*a, **k):
        raise _Interrupt()

    monkeypatch.setattr(writer, "init_pairs", stop)


def test_scan_edited_in_place_between_runs_is_refused(root, tmp_path, monkeypatch, clean_store):
    out = tmp_path / "e.zarr"
    with monkeypatch.context() as m:
        _stop_after_frame_phase(m)
        with pytest.raises(_Interrupt):
            prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    scan = _seq(root) / "velodyne" / "000003.bin"
    _scale_in_place(scan)
    err = _refused(root, out)
    assert err.path == scan and "content changed" in str(err) and "--overwrite" in str(err)
    prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False, overwrite=True))
    got = open_store(out)["00"].range[3]
    assert not np.array_equal(got, open_store(clean_store)["00"].range[3])  # from the edited scan


def _edit_between_the_phases(monkeypatch, scan: Path, drop_kept_row: int | None = None) -> None:
    real = writer.init_pairs

    def edit_then_init(g, *a, **k):
        _scale_in_place(scan)
        if drop_kept_row is not None:
            d = scratch.sequence_dir(Path(g.store.root), "00")
            scratch.block_path(d, drop_kept_row // CFG.frames_per_block).unlink()
        return real(g, *a, **k)

    monkeypatch.setattr(writer, "init_pairs", edit_then_init)


def test_scan_edited_between_the_phases_leaves_a_store_of_the_content_its_frames_read(
    root, tmp_path, monkeypatch, clean_store
):
    # The pair blocks take each frame's geometry from what its frame block computed, so the edit
    # reaches no label of this run: the store is the clean one, and a rerun sees the edit.
    scan = _seq(root) / "velodyne" / "000002.bin"
    out = tmp_path / "p.zarr"
    with monkeypatch.context() as m:
        _edit_between_the_phases(m, scan)
        prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    got, want = open_store(out)["00"], open_store(clean_store)["00"]
    assert np.array_equal(got.range[:], want.range[:])
    assert np.array_equal(got.visible_columns[:], want.visible_columns[:])
    assert np.array_equal(got.corr_image_uv[:], want.corr_image_uv[:])
    assert not scratch.root(out).exists()
    with pytest.raises(InputError) as info:
        prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    assert info.value.path == scan and "content changed" in str(info.value)


def test_scan_edited_between_the_phases_is_refused_where_its_geometry_must_be_recomputed(root, tmp_path, monkeypatch):
    scan = _seq(root) / "velodyne" / "000002.bin"
    _edit_between_the_phases(monkeypatch, scan, drop_kept_row=2)
    err = _refused(root, tmp_path / "p.zarr")
    assert err.path == scan and "content changed since this store's frame blocks read it" in str(err)


def test_finished_store_on_edited_inputs_is_refused_and_a_touch_is_not(root, tmp_path, clean_store):
    out = Path(shutil.copytree(clean_store, tmp_path / "f.zarr"))
    _a_touch_is_not_an_edit_and_an_edit_is_refused(root, out)
    assert open_store(out)["00"].n_frames == N  # the store itself stays what it was: consistent, old inputs


# -------------------------------------------------------------------- library versions
def _interrupted(root: Path, out: Path, monkeypatch) -> None:
    real = writer.write_frame_block
    n = {"calls": 0}

    def one_block(*a, **k):
        if n["calls"] == 1:
            raise _Interrupt()
        n["calls"] += 1
        return real(*a, **k)

    with monkeypatch.context() as m:
        m.setattr(writer, "write_frame_block", one_block)
        with pytest.raises(_Interrupt):
            prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False))


def _versions_with(monkeypatch, **change):
    real = prep_plan.library_versions()
    monkeypatch.setattr(prep_plan, "library_versions", lambda: {**real, **change})


def test_signature_records_library_versions(clean_store):
    import cv2
    import numba
    import zarr

    libs = json.loads((clean_store / "zarr.json").read_text())["attributes"]["signature"]["libraries"]
    assert set(libs) == {"python", "numpy", "numba", "zarr", "opencv", "open3d"}
    assert libs["numpy"] == np.__version__ and libs["opencv"] == cv2.__version__
    assert libs["numba"] == numba.__version__ and libs["zarr"] == zarr.__version__
    assert libs["python"] == ".".join(map(str, sys.version_info[:3]))


@pytest.mark.parametrize("lib", ["numba", "opencv", "numpy"])
def test_resume_under_another_array_library_is_refused(lib, root, tmp_path, monkeypatch):
    out = tmp_path / "v.zarr"
    _interrupted(root, out, monkeypatch)
    _versions_with(monkeypatch, **{lib: "0.0.1"})
    with pytest.raises(StoreError, match=rf"libraries\.{lib}: .* -> '0\.0\.1'.*--overwrite"):
        prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False))


def test_versions_that_cannot_change_arrays_may_differ(root, tmp_path, monkeypatch, clean_store):
    out = tmp_path / "v.zarr"
    _interrupted(root, out, monkeypatch)
    with monkeypatch.context() as m:
        _versions_with(m, python="3.99.0", zarr="9.9", open3d=None)
        stats = prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
        assert stats["state"] == "resume" and check_store(out) == []
    for name in schema.ARRAY_NAMES:
        assert np.array_equal(
            open_store(out)["00"][name][:],
            open_store(clean_store)["00"][name][:],
            equal_nan=name in ("lidar_overlap", "lidar_yaw"),
        ), name
    # a finished store stays finished under a new numba: nothing is added to it, nothing mixes
    with monkeypatch.context() as m:
        _versions_with(m, numba="0.0.1")
        stats = prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
        assert stats["state"] == "complete"


# ------------------------------------------------------------------------- driver lock
def _lock_contender(out: str, rounds: int, barrier, results) -> None:
    from kitti_xmodal.errors import StoreError as SE
    from kitti_xmodal.prep.run import _driver_lock

    for _ in range(rounds):
        barrier.wait()  # both try at once
        got = False
        try:
            with _driver_lock(Path(out)):
                got = True
                barrier.wait()  # hold it while the other one tries
        except SE:
            barrier.wait()
        results.put(got)
        barrier.wait()  # the parent resets the lock file between rounds


@pytest.mark.parametrize("stale", [False, True])
def test_driver_lock_admits_exactly_one_of_two(tmp_path, stale):
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    rounds = 20
    out = tmp_path / "l.zarr"
    lock = tmp_path / "l.zarr.lock"
    barrier = ctx.Barrier(3, timeout=120)
    results = ctx.Queue()
    procs = [ctx.Process(target=_lock_contender, args=(str(out), rounds, barrier, results)) for _ in range(2)]
    for p in procs:
        p.start()
    wins = []
    try:
        for _ in range(rounds):
            if stale:
                lock.write_text("somehost 999999")  # left by a dead driver: no one holds its flock
            barrier.wait()
            barrier.wait()
            got = [results.get(timeout=120), results.get(timeout=120)]
            wins.append(sum(got))
            barrier.wait()
    finally:
        for p in procs:
            p.join(timeout=60)
            if p.is_alive():
                p.kill()
    assert wins == [1] * rounds
    assert not lock.exists()


# ------------------------------------------------------------------------------- settings
def _bad_value(bound):
    if bound.choices is not None:
        return "sideways"
    if bound.lo is not None:
        return bound.lo if bound.lo_open else bound.lo - 1
    return bound.hi + 1 if not bound.hi_open else bound.hi


def _leaf_keys(cfg, prefix=""):
    import dataclasses

    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            yield from _leaf_keys(v, f"{prefix}{f.name}.")
        else:
            yield prefix + f.name


def test_every_prep_setting_has_a_range_and_bad_values_are_refused():
    assert set(_leaf_keys(PrepConfig())) == set(PREP_BOUNDS)
    for key, bound in PREP_BOUNDS.items():
        bad = _bad_value(bound)
        # A boolean setting is refused when parsed, before its range is looked at.
        msg = (
            "expected a boolean"
            if bound.choices == (True, False)
            else rf"{re.escape(key)}=\S+ must be {re.escape(bound.text())}"
        )
        with pytest.raises(ValueError, match=msg):
            PrepConfig().with_overrides([f"{key}={bad}"])


@pytest.mark.parametrize(
    "sets,match",
    [
        (["range.fov_up_deg=-30"], "fov_up_deg=-30.0 must exceed range.fov_down_deg=-25.0"),
        (["range.min_range=130"], "min_range=130.0 must be below range.max_range=120.0"),
        (["pair.corr_distance=25"], "corr_distance=25.0 must not exceed pair.max_distance=20.0"),
        (["view.stride=7"], "view.stride=7 must divide range.width=900"),
        (["pair.epsilon=nan"], "pair.epsilon=nan must be a number > 0"),
    ],
)
def test_inconsistent_settings_are_refused(sets, match):
    with pytest.raises(ConfigError, match=match):
        PrepConfig().with_overrides(sets)


def test_settings_are_validated_together_after_all_overrides():
    cfg = PrepConfig().with_overrides(["range.width=1024", "view.stride=8", "view.width=256"])
    assert cfg.range.width == 1024 and cfg.view.stride == 8


def test_cli_refuses_a_bad_setting_with_exit_2(base_root, tmp_path):
    from typer.testing import CliRunner

    from kitti_xmodal.cli import prep as prep_cli

    out = tmp_path / "x.zarr"
    r = CliRunner().invoke(
        prep_cli.app,
        ["kitti", "--root", str(base_root), "--seq", "00", "--out", str(out), "--set", "pair.epsilon=-1", "--quiet"],
    )
    assert r.exit_code == 2, r.output
    assert "pair.epsilon=-1.0 must be a number > 0" in r.output and "Traceback" not in r.output
    assert not out.exists()


def test_train_and_model_settings_have_ranges():
    from kitti_xmodal.model import ModelConfig
    from kitti_xmodal.train.config import TRAIN_BOUNDS, TrainConfig

    for key, bound in TRAIN_BOUNDS.items():
        with pytest.raises(ConfigError, match=rf"train\.{key}="):
            TrainConfig(**{key: _bad_value(bound)})
    with pytest.raises(ConfigError, match="both 0"):
        TrainConfig(epochs=0, steps=0)
    with pytest.raises(ConfigError, match=r"model\.clusters=0 must be an integer >= 1"):
        ModelConfig.preset("tiny").with_overrides(["clusters=0"])
    with pytest.raises(ConfigError, match="τs- < τs\\+"):
        ModelConfig.preset("tiny").with_overrides(["view_thresholds=[0.2, 0.6]"])
    with pytest.raises(ConfigError, match=r"model\.loss_scale=-1\.0"):
        ModelConfig(loss_scale=-1.0)


# -------------------------------------------------------------- workers exit with driver
_DRIVER = """
import sys, time
from kitti_xmodal.prep.executors import ProcessPoolExecutorAdapter
ex = ProcessPoolExecutorAdapter(2)
for _ in ex.map_unordered(time.sleep, [600, 600, 600]):  # a task slowed down to outlast the test
    pass
"""


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited; only its reaper is missing (pid 1 in some containers)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_workers_exit_when_their_driver_is_killed(sig):
    driver = subprocess.Popen([sys.executable, "-c", _DRIVER])
    kids: set[int] = set()
    try:
        deadline = time.time() + 120
        while time.time() < deadline:  # two workers and the resource tracker
            kids = {p for p in _descendants(driver.pid) if _alive(p)}
            if len(kids) >= 3:
                break
            time.sleep(0.1)
        assert len(kids) >= 3, f"the pool did not start: {kids}"
        time.sleep(1.0)  # let the workers finish their initializer
        os.kill(driver.pid, sig)
        driver.wait(timeout=30)
        deadline = time.time() + 10
        while time.time() < deadline and any(_alive(p) for p in kids):
            time.sleep(0.1)
        left = [p for p in kids if _alive(p)]
        assert left == [], f"still running after the driver died: {left}"
    finally:
        if driver.poll() is None:
            driver.kill()
        for p in kids | _descendants(driver.pid):  # never leave a pool behind, whatever failed
            try:
                os.kill(p, signal.SIGKILL)
            except OSError:
                pass


# -------------------------------------------------------- checkpoints and eval settings
def test_eval_batch_0_is_a_bad_setting(tmp_path):
    from kitti_xmodal.eval import EvalConfig, evaluate

    for kw, match in (
        ({"batch": 0}, "batch=0 must be an integer >= 1"),
        ({"threshold": -1.0}, "threshold=-1.0 must be a number > 0"),
        ({"view_stride": 0}, "view_stride=0 must be an integer >= 1"),
    ):
        with pytest.raises(ConfigError, match=match):
            evaluate(
                tmp_path / "none.zarr", "00", ["untrained:tiny"], tmp_path / "out", EvalConfig(**kw), progress=False
            )
    assert not (tmp_path / "out").exists()  # refused before any work


class _NotWeights:
    pass


def test_a_file_that_is_not_a_checkpoint_gets_one_line(tmp_path):
    import torch

    from kitti_xmodal.train.loop import load_checkpoint

    path = tmp_path / "pickle.pt"
    torch.save({"obj": _NotWeights()}, path)  # torch's safe loader refuses it and advises weights_only=False
    with pytest.raises(XmodalError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and "\n" not in msg and "weights_only" not in msg


def test_weights_of_another_preset_are_named(tmp_path):
    import torch

    from kitti_xmodal.model import ModelConfig, build_model
    from kitti_xmodal.train.loop import CKPT_FORMAT, CKPT_VERSION, CheckpointError, load_checkpoint

    tiny = build_model(ModelConfig.preset("tiny")).state_dict()
    path = tmp_path / "swapped.pt"
    torch.save(
        {
            "format": CKPT_FORMAT,
            "version": CKPT_VERSION,
            "model_config": ModelConfig.preset("paper").to_dict(),
            "model": tiny,
            "step": 1,
        },
        path,
    )
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert msg == f"{path}: holds weights of preset 'tiny', not of the 'paper' model its config describes"
