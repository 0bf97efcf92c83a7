"""The prep pipeline: labels land where the spec says, any executor gives the same store, runs
resume, changed settings are refused, and bad input never yields a store that looks complete."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from kitti_xmodal.config import PrepConfig
from kitti_xmodal.errors import InputError, StoreError
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.prep import run as prep_run
from kitti_xmodal.prep import tasks as prep_tasks
from kitti_xmodal.readers import load_odometry_calib, load_poses
from kitti_xmodal.store import open_store, schema, writer
from kitti_xmodal.store.check import check_store
from kitti_xmodal.testing.fixtures import assert_same_store, straight_route, write_sequence

# Small blocks, so that even 16 frames make several frame, pair and correspondence blocks, and
# correspondence chunks straddle pair blocks (the "spill" path of the chunk ownership rule).
CFG = PrepConfig(frames_per_block=4, pairs_per_block=24, corr_pairs_per_block=5)
N_FRAMES = 16
STEP = 3.0  # metres per frame: the route spans 21 m out and back, so some pairs exceed 20 m


def _write(root: Path, seq: str = "00", n: int = N_FRAMES, seed: int = 3) -> Path:
    return write_sequence(root, seq, n=n, poses_cam0=straight_route(n, step=STEP), seed=seed, rays=(64, 240))


@pytest.fixture(scope="module")
def small_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti")
    _write(root)
    return root


@pytest.fixture(scope="module")
def serial_store(small_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("serial") / "s.zarr"
    prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(workers=1, progress=False))
    return out


def _copy_root(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# ------------------------------------------------------------------ what lands in the store
def test_layout_counts_and_check(serial_store):
    s = open_store(serial_store)
    assert s.sequences == ["00"]
    q = s["00"]
    assert q.n_frames == N_FRAMES
    assert q.attrs["counts"]["frames_skipped"] == 0
    assert q.config == CFG
    assert len(schema.ARRAY_NAMES) == 19
    # Several blocks of every kind, and at least one correspondence chunk that a pair block
    # writes for pairs of the next block.
    assert q.group[schema.DONE_FRAMES].shape[0] == 4
    assert q.group[schema.DONE_PAIRS].shape[0] > 2
    corr_pair = q.corr_pair[:]
    first_of_chunk_block = corr_pair[::5] // 24
    last_of_chunk_block = corr_pair[np.minimum(np.arange(len(corr_pair))[::5] + 4, len(corr_pair) - 1)] // 24
    assert (last_of_chunk_block > first_of_chunk_block).any()
    assert check_store(serial_store) == []


def test_poses_and_pairs_follow_the_inputs(serial_store, small_root):
    q = open_store(serial_store)["00"]
    calib = load_odometry_calib(small_root / "sequences" / "00" / "calib.txt")
    T_W_C0 = load_poses(small_root / "poses" / "00.txt")
    # Independently of the reader: P2 = K [I | t] maps camera-0 points into camera 2 as
    # x_C2 = x_C0 + t, so camera 2 sits at -t in camera-0 coordinates.
    t = np.linalg.solve(calib.P2[:, :3], calib.P2[:, 3])
    T_C0_C2 = np.eye(4)
    T_C0_C2[:3, 3] = -t
    np.testing.assert_allclose(q.pose[:], T_W_C0 @ T_C0_C2, atol=1e-12)
    pos = (T_W_C0 @ T_C0_C2)[:, :3, 3]
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    want = np.argwhere(d <= CFG.pair.max_distance)  # row-major order = sorted by (t1, t2)
    np.testing.assert_array_equal(q.pairs[:], want)
    np.testing.assert_allclose(q.pair_distance[:], d[want[:, 0], want[:, 1]], atol=1e-4)
    assert len(want) < N_FRAMES**2  # the threshold removes pairs: the test is not vacuous
    near = np.flatnonzero(d[want[:, 0], want[:, 1]] <= CFG.pair.corr_distance)
    np.testing.assert_array_equal(q.corr_pair[:], near)
    pc = q.pair_corr[:]
    assert (pc[near] == np.arange(len(near))).all() and (np.delete(pc, near) == -1).all()
    np.testing.assert_array_equal(q.frame_id[:], np.arange(N_FRAMES))


def test_labels_equal_the_kernels(serial_store, small_root):
    from kitti_xmodal.labels import compute_frame, pair_labels, view_similarity
    from kitti_xmodal.readers import KittiOdometrySequence

    q = open_store(serial_store)["00"]
    r = KittiOdometrySequence(small_root, "00")
    frames = {i: compute_frame(r.load_scan(i), r.load_image(i), r.calib, CFG) for i in range(N_FRAMES)}
    for i in (0, 5, 15):
        np.testing.assert_array_equal(q.range[i], frames[i].range)
        np.testing.assert_array_equal(q.image[i], frames[i].image)
        assert q.camera_points[i] == frames[i].camera_points > 0
    np.testing.assert_allclose(q.K_net, frames[0].K_net)
    assert q.attrs["crop_box_raw_px"] == list(frames[0].crop_box)
    pairs = q.pairs[:]
    for row in (0, 7, len(pairs) // 2, len(pairs) - 1):
        t1, t2 = pairs[row]
        near = q.pair_corr[row] >= 0
        seed = prep_tasks.pair_seed(CFG.seed, "00", t1, t2)
        lab = pair_labels(frames[t1], frames[t2], r.poses[t1], r.poses[t2], r.calib, CFG, bool(near), seed)
        np.testing.assert_array_equal(q.visible_columns[row], lab.visible_columns)
        np.testing.assert_allclose(
            q.view_similarity[row], view_similarity(lab.visible_columns, frames[t1].camera_points, 200, 10)
        )
        if near:
            got = q.pair(row)
            np.testing.assert_array_equal(got["corr_image_uv"], lab.corr_image_uv)
            np.testing.assert_array_equal(got["corr_range_rc"], lab.corr_range_rc)
            k = int(q.pair_corr[row])
            assert (q.corr_range_rc[k, q.corr_count[k] :] == schema.CORR_PAD_RC).all()
    # The view facing the camera at t2 = t1 sees most of the camera's points.
    self_rows = np.flatnonzero(pairs[:, 0] == pairs[:, 1])
    assert (q.view_similarity.get_orthogonal_selection((self_rows, slice(None))).max(1) > 0.6).all()


# ------------------------------------------------------------------------- executors agree
def test_two_workers_equal_serial(serial_store, small_root, tmp_path):
    out = prepare(
        small_root, ["00"], tmp_path / "p.zarr", config=CFG, options=PrepOptions(workers=2, progress=False)
    ).store
    assert_same_store(serial_store, out)


@pytest.mark.slow
def test_dask_local_cluster_equals_serial(serial_store, small_root, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as c:
        # By address, as `--dask tcp://HOST:PORT` does: the pipeline makes and closes its own client.
        out = prepare(
            small_root,
            ["00"],
            tmp_path / "d.zarr",
            config=CFG,
            options=PrepOptions(dask_address=c.scheduler_address, progress=False),
        ).store
        assert_same_store(serial_store, out)
        with distributed.Client(c) as client:  # and with a client the caller owns
            out2 = prepare(
                small_root,
                ["00"],
                tmp_path / "d2.zarr",
                config=CFG,
                options=PrepOptions(dask_client=client, progress=False),
            ).store
            assert client.status == "running"
    assert_same_store(serial_store, out2)


# ------------------------------------------------------------------------------ resuming
class _Interrupt(BaseException):
    """Stands in for a kill: not an Exception, so nothing on the way catches it."""


def _interrupt_after(monkeypatch, fn_name: str, calls: int):
    real = getattr(writer, fn_name)
    state = {"n": 0}

    def wrapped(*a, **k):
        if state["n"] == calls:
            raise _Interrupt()
        state["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(writer, fn_name, wrapped)


@pytest.mark.parametrize("phase,calls", [("write_frame_block", 2), ("write_pair_block", 2)])
def test_interrupted_run_resumes_to_the_same_store(serial_store, small_root, tmp_path, monkeypatch, phase, calls):
    out = tmp_path / "r.zarr"
    with monkeypatch.context() as m:
        _interrupt_after(m, phase, calls)
        with pytest.raises(_Interrupt):
            prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    with pytest.raises(StoreError, match="incomplete"):
        open_store(out)
    problems = check_store(out)
    assert any("not marked complete" in p for p in problems)
    g = open_store(out, require_complete=False)["00"].group
    mask = schema.DONE_FRAMES if phase == "write_frame_block" else schema.DONE_PAIRS
    assert int(np.asarray(g[mask][:]).sum()) == calls
    from typer.testing import CliRunner

    from kitti_xmodal.cli import info as info_cli

    res = CliRunner().invoke(info_cli.app, [str(out)])
    label = "frame blocks" if phase == "write_frame_block" else "pair blocks"
    assert res.exit_code == 2 and "incomplete" in res.output  # an unfinished store is bad input (docs/cli.md)
    assert f"{label} {calls}/{g[mask].shape[0]} done" in res.output
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
    assert stats["state"] == "resume"
    assert_same_store(serial_store, out)
    assert check_store(out) == []


def test_torn_done_mask_counts_as_not_done(serial_store, small_root, tmp_path):
    out = tmp_path / "t.zarr"
    shutil.copytree(serial_store, out)
    root_meta = json.loads((out / "zarr.json").read_text())
    root_meta["attributes"]["complete"] = False  # as if the run died before finalising
    (out / "zarr.json").write_text(json.dumps(root_meta))
    chunk = out / "kitti" / "00" / schema.DONE_PAIRS / "c" / "1"
    chunk.write_bytes(b"\x01\x02")  # a write cut short: not a valid chunk
    (out / "kitti" / "00" / "visible_columns" / "c" / "1" / "0").unlink()  # and that block's data lost
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
    assert stats["state"] == "resume"
    assert_same_store(serial_store, out)


def test_finished_store_rerun_does_nothing(serial_store, small_root):
    before = {p: p.stat().st_mtime_ns for p in serial_store.rglob("*") if p.is_file()}
    stats = prepare(small_root, ["00"], serial_store, config=CFG, options=PrepOptions(progress=False)).stats
    assert stats["state"] == "complete"
    assert before == {p: p.stat().st_mtime_ns for p in serial_store.rglob("*") if p.is_file()}


def test_changed_settings_or_inputs_are_refused(serial_store, small_root, tmp_path):
    with pytest.raises(StoreError, match=r"pair\.epsilon: 1\.0 -> 0\.5.*--overwrite"):
        prepare(
            small_root,
            ["00"],
            serial_store,
            config=CFG.with_overrides(["pair.epsilon=0.5"]),
            options=PrepOptions(progress=False),
        )
    root = _copy_root(small_root, tmp_path / "k")
    out = tmp_path / "c.zarr"
    prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False, stop=8))
    with pytest.raises(StoreError, match="fingerprint"):
        prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False, stop=9))
    scan = root / "sequences" / "00" / "velodyne" / "000003.bin"
    scan.write_bytes(scan.read_bytes()[:-16])  # a different (still valid) input file
    with pytest.raises(StoreError, match="fingerprint"):
        prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False, stop=8))
    prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False, stop=8, overwrite=True))
    assert open_store(out)["00"].n_frames == 8


def test_overwrite_never_deletes_a_foreign_directory(small_root, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    with pytest.raises(StoreError, match="not a zarr store"):
        prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, overwrite=True))
    assert (out / "thesis.tex").read_text() == "precious"


def test_store_of_another_format_version_is_refused(serial_store, small_root, tmp_path):
    out = tmp_path / "v4.zarr"
    shutil.copytree(serial_store, out)
    meta = json.loads((out / "zarr.json").read_text())
    meta["attributes"]["format_version"] = 4
    (out / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="format version 4"):
        prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    with pytest.raises(StoreError, match="format version 4"):
        open_store(out)


@pytest.mark.parametrize("complete", [False, True])
def test_version_1_store_is_not_resumed_and_overwrite_rebuilds_it(serial_store, small_root, tmp_path, complete):
    # A store of the clipped-row rule, finished or interrupted: the new code must neither resume
    # it (its blocks would mix two rules) nor call it complete; --overwrite rebuilds it.
    out = tmp_path / "v1.zarr"
    shutil.copytree(serial_store, out)
    meta = json.loads((out / "zarr.json").read_text())
    meta["attributes"].update(format_version=1, complete=complete)
    meta["attributes"]["signature"]["format_version"] = 1
    del meta["attributes"]["signature"]["config"]["pair"]["fov_rule"]
    (out / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="format version 1, made with the old clipped-row rule.*--overwrite"):
        prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    assert json.loads((out / "zarr.json").read_text())["attributes"]["format_version"] == 1  # left alone
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, overwrite=True)).stats
    assert stats["state"] == "new" and open_store(out).attrs["format_version"] == 3
    assert_same_store(serial_store, out)


def test_bad_settings_are_refused_before_any_work(small_root, tmp_path):
    with pytest.raises(ValueError, match="view.stride"):
        prepare(
            small_root,
            ["00"],
            tmp_path / "x.zarr",
            config=CFG.with_overrides(["view.stride=7"]),
            options=PrepOptions(progress=False),
        )
    with pytest.raises(ValueError, match="pair.fov_rule='wide' must be one of 'sensor', 'clip'"):
        prepare(
            small_root,
            ["00"],
            tmp_path / "x.zarr",
            config=CFG.with_overrides(["pair.fov_rule=wide"]),
            options=PrepOptions(progress=False),
        )
    assert not (tmp_path / "x.zarr").exists()


# ----------------------------------------------------------------------------- bad input
def _damage(kind: str, root: Path, kitti_raw: Path | None = None) -> Path:
    """Damage frame 5 (or the sequence) in one way; return the file the error must name."""
    seq = root / "sequences" / "00"
    scan = seq / "velodyne" / "000005.bin"
    if kind == "truncated":
        scan.write_bytes(scan.read_bytes()[:-6])
    elif kind == "nan":
        pts = np.fromfile(scan, np.float32).reshape(-1, 4)
        pts[10, 1] = np.nan
        pts[11, 2] = np.inf
        pts.tofile(scan)
    elif kind == "empty":
        scan.write_bytes(b"")
    elif kind == "cut_short":
        shutil.copyfile(kitti_raw / "velodyne_points" / "data" / "0000000077.bin", scan)
    elif kind == "missing_image":
        (seq / "image_2" / "000005.png").unlink()
        return seq / "image_2" / "000005.png"
    elif kind == "few_poses":
        p = root / "poses" / "00.txt"
        p.write_text("".join(p.read_text().splitlines(keepends=True)[:10]))
        return p
    elif kind in ("no_p2", "no_tr"):
        c = seq / "calib.txt"
        key = "P2:" if kind == "no_p2" else "Tr:"
        c.write_text("".join(l for l in c.read_text().splitlines(keepends=True) if not l.startswith(key)))
        return c
    return scan


BAD = ["truncated", "nan", "empty", "missing_image", "few_poses", "no_p2", "no_tr"]
MESSAGES = {
    "truncated": "truncated",
    "nan": "NaN or infinite",
    "empty": "empty scan",
    "missing_image": "image",
    "few_poses": "fewer poses than scans",
    "no_p2": "no P2",
    "no_tr": "no Tr",
    "cut_short": "cut short",
}


def _bad_case(kind, small_root, tmp_path, request):
    root = _copy_root(small_root, tmp_path / "k")
    raw = request.getfixturevalue("kitti_raw_drive") if kind == "cut_short" else None
    return root, _damage(kind, root, raw)


@pytest.mark.parametrize("kind", BAD + ["cut_short"])
def test_bad_input_names_the_file_and_leaves_no_complete_store(kind, small_root, tmp_path, request):
    root, path = _bad_case(kind, small_root, tmp_path, request)
    out = tmp_path / "bad.zarr"
    with pytest.raises(InputError, match=MESSAGES[kind]) as info:
        prepare(root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    assert info.value.path == path
    assert str(path) in str(info.value)
    if out.exists():
        with pytest.raises(StoreError):
            open_store(out)
        assert check_store(out) != []


@pytest.mark.parametrize("kind", ["truncated", "nan", "empty", "missing_image", "cut_short"])
def test_skip_bad_records_the_frame_and_its_reason(kind, small_root, tmp_path, request):
    root, path = _bad_case(kind, small_root, tmp_path, request)
    out = prepare(
        root, ["00"], tmp_path / "skip.zarr", config=CFG, options=PrepOptions(progress=False, skip_bad=True, workers=1)
    ).store
    q = open_store(out)["00"]
    ok = q.frame_ok[:]
    assert ok.tolist() == [i != 5 for i in range(N_FRAMES)]
    assert (q.range[5] == 0).all() and q.camera_points[5] == 0
    (skipped,) = q.attrs["skipped_frames"]
    assert skipped["row"] == 5 and skipped["frame_id"] == 5
    assert str(path) in skipped["reason"] and MESSAGES[kind] in skipped["reason"]
    pairs = q.pairs[:]
    assert len(pairs) and not (pairs == 5).any()
    assert q.attrs["counts"]["frames_skipped"] == 1
    assert check_store(out) == []


@pytest.mark.parametrize("kind", ["few_poses", "no_p2"])
def test_skip_bad_does_not_hide_sequence_level_problems(kind, small_root, tmp_path, request):
    root, path = _bad_case(kind, small_root, tmp_path, request)
    with pytest.raises(InputError) as info:
        prepare(root, ["00"], tmp_path / "s.zarr", config=CFG, options=PrepOptions(progress=False, skip_bad=True))
    assert info.value.path == path


def test_image_of_another_size_is_refused(small_root, tmp_path):
    import cv2

    root = _copy_root(small_root, tmp_path / "k")
    img = root / "sequences" / "00" / "image_2" / "000006.png"
    cv2.imwrite(str(img), np.zeros((100, 300, 3), np.uint8))
    with pytest.raises(InputError, match="300x100 px") as info:
        prepare(root, ["00"], tmp_path / "s.zarr", config=CFG, options=PrepOptions(progress=False))
    assert info.value.path == img


def test_bad_input_in_a_worker_process_arrives_intact(small_root, tmp_path):
    root = _copy_root(small_root, tmp_path / "k")
    path = _damage("truncated", root)
    with pytest.raises(InputError, match="truncated") as info:
        prepare(root, ["00"], tmp_path / "w.zarr", config=CFG, options=PrepOptions(progress=False, workers=2))
    assert info.value.path == path


# ------------------------------------------------------------------------ several sequences
def test_two_sequences_and_frame_range(small_root, tmp_path, monkeypatch):
    from kitti_xmodal.prep import run as prep_run
    from kitti_xmodal.prep import scratch

    root = _copy_root(small_root, tmp_path / "k")
    _write(root, "01", n=6, seed=11)
    kept, real = [], scratch.save_block

    def save_block(directory, block, records):
        real(directory, block, records)
        # what the scratch holds once this block's geometry is kept
        kept.append((Path(directory).name, sorted(p.name for p in Path(directory).parent.iterdir())))

    monkeypatch.setattr(scratch, "save_block", save_block)
    opts = PrepOptions(progress=False, start=2, stop=6)
    # Two 4-frame sequences share a batch: their frame blocks run together, both kept at once.
    together = prepare(root, ["00", "01"], tmp_path / "two.zarr", config=CFG, options=opts).store
    assert any(k[1] == ["00", "01"] for k in kept)
    # One batch a sequence (a sequence as long as the batch size): when 01's frame blocks keep
    # their geometry, 00's is gone.
    kept.clear()
    monkeypatch.setattr(prep_run, "BATCH_BLOCKS", 0)
    alone = prepare(root, ["00", "01"], tmp_path / "alone.zarr", config=CFG, options=opts).store
    assert [k for k in kept if k[0] == "01"] and all(k[1] in ([], ["01"]) for k in kept if k[0] == "01")
    assert [k for k in kept if k[0] == "00"]
    assert_same_store(alone, together)
    for out in (together, alone):
        s = open_store(out)
        assert s.sequences == ["00", "01"]
        assert s["00"].frame_id[:].tolist() == [2, 3, 4, 5]
        assert s["01"].n_frames == 4
        assert check_store(out) == []


def test_sequence_batches_gather_short_sequences_until_the_batch_is_full():
    from types import SimpleNamespace

    from kitti_xmodal.prep.run import sequence_batches

    seqs = [SimpleNamespace(name=str(i), n_frames=n) for i, n in enumerate([60, 60, 60, 4541, 30, 2000, 10])]
    names = [[sp.name for sp in b] for b in sequence_batches(seqs, 128)]
    # at most 128 frames a batch, or one sequence that is longer alone
    assert names == [["0", "1"], ["2"], ["3"], ["4"], ["5"], ["6"]]
    names = [[sp.name for sp in b] for b in sequence_batches(seqs, 1024)]
    assert names == [["0", "1", "2"], ["3"], ["4"], ["5"], ["6"]]
    assert [[sp.name for sp in b] for b in sequence_batches(seqs, 0)] == [[sp.name] for sp in seqs]
    assert sequence_batches([], 128) == []


# ---------------------------------------------------------------------------------- CLI
def test_cli_prep_dry_run_info_and_check(small_root, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from kitti_xmodal.cli import info as info_cli
    from kitti_xmodal.cli import prep as prep_cli

    runner = CliRunner()
    monkeypatch.setenv("KITTI_ROOT", str(small_root))
    args = prep_cli.expand_list_flags(
        ["kitti", "--seq", "00", "--dry-run", "--set", "pairs_per_block=24", "view.stride=20"], prep_cli._LIST_FLAGS
    )
    assert args.count("--set") == 2
    res = runner.invoke(prep_cli.app, args)
    assert res.exit_code == 0, res.output
    assert "16" in res.output and '"stride": 20' in res.output
    assert not (tmp_path / "c.zarr").exists()
    out = tmp_path / "c.zarr"
    res = runner.invoke(
        prep_cli.app,
        [
            "kitti",
            "--seq",
            "00",
            "--out",
            str(out),
            "--quiet",
            "--set",
            "frames_per_block=4",
            "--set",
            "pairs_per_block=24",
        ],
    )
    assert res.exit_code == 0, res.output
    assert open_store(out)["00"].config.pairs_per_block == 24
    res = runner.invoke(info_cli.app, [str(out)])
    assert res.exit_code == 0 and "visible_columns" in res.output and "pair.epsilon" in res.output
    res = runner.invoke(info_cli.app, ["--check", str(out)])
    assert res.exit_code == 0 and "OK" in res.output
    # A lost chunk is a problem --check must find.
    shutil.rmtree(out / "kitti" / "00" / schema.DONE_FRAMES / "c")
    res = runner.invoke(info_cli.app, ["--check", str(out)])
    assert res.exit_code == 1 and "not done" in res.output
    res = runner.invoke(prep_cli.app, ["kitti", "--seq", "00", "--out", str(out), "--set", "pair.epsilon=2"])
    assert res.exit_code == 1 and "--overwrite" in res.output
    res = runner.invoke(prep_cli.app, ["kitti", "--seq", "00", "--out", str(out), "--set", "nonsense=1"])
    assert res.exit_code == 2 and "unknown setting" in res.output


def test_console_scripts_run(serial_store):
    import subprocess
    import sys

    bin_dir = Path(sys.executable).parent
    res = subprocess.run(
        [str(bin_dir / "xmodal-info"), "--check", str(serial_store)], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    res = subprocess.run([str(bin_dir / "xmodal-prep"), "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "kitti" in res.stdout


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_store(serial_store, small_root, tmp_path):
    """A real SIGKILL in the middle of the pair phase, then the same call again."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed.zarr"
    child = f"""
import time
from kitti_xmodal.config import PrepConfig
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.store import writer
real = writer.write_pair_block
def slow(*a, **k):
    real(*a, **k)
    time.sleep(0.5)  # leaves time to be killed between blocks, or in the middle of the next one
writer.write_pair_block = slow
prepare({str(small_root)!r}, ["00"], {str(out)!r}, config=PrepConfig.from_dict({CFG.to_dict()!r}), options=PrepOptions(progress=False))
"""
    proc = subprocess.Popen([sys.executable, "-c", child])
    done_dir = out / "kitti" / "00" / schema.DONE_PAIRS / "c"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if done_dir.is_dir() and len(list(done_dir.iterdir())) >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    with pytest.raises(StoreError, match="incomplete"):
        open_store(out)
    n_done = int(np.asarray(open_store(out, require_complete=False)["00"].group[schema.DONE_PAIRS][:]).sum())
    assert 2 <= n_done < open_store(serial_store)["00"].group[schema.DONE_PAIRS].shape[0]
    stats = prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False)).stats
    assert stats["state"] == "resume"
    assert_same_store(serial_store, out)


def test_poses_from_another_file_or_the_sequence_folder(small_root, tmp_path):
    """Sequences 11-21 have no poses/SEQ.txt: SemanticKITTI poses come by --poses or sequences/SEQ/poses.txt."""
    root = _copy_root(small_root, tmp_path / "k")
    moved = tmp_path / "semantic_poses_00.txt"
    shutil.move(root / "poses" / "00.txt", moved)
    with pytest.raises(InputError, match="poses file is missing"):
        prepare(root, ["00"], tmp_path / "a.zarr", config=CFG, options=PrepOptions(progress=False))
    a = prepare(root, ["00"], tmp_path / "a.zarr", config=CFG, options=PrepOptions(progress=False, poses=moved)).store
    assert open_store(a)["00"].attrs["poses_file"] == str(moved)
    shutil.copyfile(moved, root / "sequences" / "00" / "poses.txt")
    b = prepare(root, ["00"], tmp_path / "b.zarr", config=CFG, options=PrepOptions(progress=False)).store
    np.testing.assert_array_equal(open_store(a)["00"].pose[:], open_store(b)["00"].pose[:])
    with pytest.raises(ValueError, match="several sequences"):
        prepare(root, ["00", "01"], tmp_path / "c.zarr", config=CFG, options=PrepOptions(progress=False, poses=moved))


def test_a_second_driver_is_refused_and_a_stale_lock_taken_over(small_root, tmp_path):
    out = tmp_path / "l.zarr"
    lock = tmp_path / "l.zarr.lock"
    with prep_run._driver_lock(out):  # a live driver (flock is per open file: this process counts as another)
        with pytest.raises(StoreError, match="another xmodal-prep"):
            prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    assert not out.exists()
    lock.write_text("otherhost 999999999")  # left behind by a dead driver: no process holds its flock
    prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    assert not lock.exists() and check_store(out) == []


def test_frame_cache_stays_bounded_and_does_not_change_labels(serial_store, small_root, tmp_path):
    """Memory per worker is the frame cache: bounded by its capacity plus one block's own frames."""
    prep_tasks._FRAMES.clear()
    out = prepare(
        small_root, ["00"], tmp_path / "tiny.zarr", config=CFG, options=PrepOptions(progress=False, frame_cache=3)
    ).store
    q = open_store(out)["00"]
    last = q.pairs[(q.group[schema.DONE_PAIRS].shape[0] - 1) * CFG.pairs_per_block :]
    assert 0 < len(prep_tasks._FRAMES) <= 3 + len(np.unique(last)) < N_FRAMES
    assert_same_store(serial_store, out)


def test_pair_blocks_read_the_geometry_their_frame_blocks_kept(serial_store, small_root, tmp_path, monkeypatch):
    """Kept, recomputed or a mix of both (one kept file damaged between the phases): one store."""
    from kitti_xmodal.prep import scratch

    runs = {}
    for name, keep in (("kept", True), ("recomputed", False), ("damaged", True)):
        prep_tasks._FRAMES.clear()
        out = tmp_path / f"{name}.zarr"
        with monkeypatch.context() as m:
            if name == "damaged":
                real = writer.init_pairs

                def damage_then_init(g, *a, out=out, real=real, **k):
                    path, offset, size = scratch.locate(scratch.sequence_dir(out, "00"), 5, CFG.frames_per_block)
                    data = bytearray(path.read_bytes())
                    data[offset + size // 2] ^= 0xFF
                    path.write_bytes(bytes(data))
                    return real(g, *a, **k)

                m.setattr(writer, "init_pairs", damage_then_init)
            stats = prepare(
                small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False, keep_geometry=keep)
            ).stats
        assert_same_store(serial_store, out)
        assert not scratch.root(out).exists()
        runs[name] = (stats["frames_kept_for_pair_blocks"], stats["frames_computed_in_pair_blocks"])
    assert runs["kept"] == (N_FRAMES, 0)
    assert runs["recomputed"] == (0, N_FRAMES)
    assert runs["damaged"] == (N_FRAMES - 1, 1)


def test_a_new_store_starts_without_the_scratch_of_an_earlier_one(small_root, tmp_path, monkeypatch):
    """A scratch left by a run whose store was then deleted by hand belongs to no run: a run that
    creates the store afresh removes it before its frame blocks write their own."""
    from kitti_xmodal.prep import scratch

    out = tmp_path / "s.zarr"
    stale = scratch.block_path(scratch.sequence_dir(out, "00"), 40)
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"from a run of another sequence length")
    seen = {}
    real = writer.init_pairs

    def look_then_init(g, *a, **k):
        seen["files"] = sorted(p.name for p in stale.parent.iterdir())
        return real(g, *a, **k)

    monkeypatch.setattr(writer, "init_pairs", look_then_init)
    prepare(small_root, ["00"], out, config=CFG, options=PrepOptions(progress=False))
    assert seen["files"] == [scratch.block_path(stale.parent, b).name for b in range(N_FRAMES // CFG.frames_per_block)]
    assert not scratch.root(out).exists()


def test_runs_of_other_settings_in_one_process_never_share_frames(serial_store, small_root, tmp_path):
    """The per-process frame cache outlives a run (a notebook's inline runs): its keys carry the
    settings and the scan's digest, so a second run of other settings computes its own frames."""
    other = CFG.with_overrides(["range.height=32", "range.fov_up_deg=2.0"])
    prepare(small_root, ["00"], tmp_path / "a.zarr", config=CFG, options=PrepOptions(progress=False))  # fills the cache
    after = prepare(small_root, ["00"], tmp_path / "b.zarr", config=other, options=PrepOptions(progress=False)).store
    prep_tasks._FRAMES.clear()
    alone = prepare(small_root, ["00"], tmp_path / "c.zarr", config=other, options=PrepOptions(progress=False)).store
    assert_same_store(alone, after)
