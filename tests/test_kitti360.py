"""KITTI-360: the reader and its conventions, `xmodal-prep kitti360`, the KITTI-360-layout synthetic
drive, stores holding both layouts, training from several stores and the Table III lengths."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from kitti_xmodal.config import PrepConfig
from kitti_xmodal.errors import InputError, StoreError
from kitti_xmodal.geometry import invert_se3
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.readers import Kitti360Sequence, load_kitti360_calib
from kitti_xmodal.store import open_store
from kitti_xmodal.testing.fixtures import write_kitti360_drive, write_sequence

DRIVE = "2013_05_28_drive_0000_sync"
UNPOSED = (5, 6)  # frames where the car stands: scans and images, no pose


def _rot(axis: int, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    """30 posed frames 1.5 m apart (45 m: far negatives exist) and two unposed ones after frame 4."""
    return write_kitti360_drive(tmp_path_factory.mktemp("k360") / "root", n=30, unposed=UNPOSED, seed=2)


@pytest.fixture(scope="module")
def tiny_store(tiny_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("k360store") / "k360.zarr"
    prepare(tiny_root, ["0000"], out, options=PrepOptions(layout="kitti360", progress=False))
    return out


@pytest.fixture(scope="module")
def kitti_store(tmp_path_factory) -> Path:
    """A KITTI-layout store of the same kind (analytic scans), for the several-stores cases."""
    root = tmp_path_factory.mktemp("kroot")
    write_sequence(root, "00", n=30, seed=4, image_size=(376, 1241))
    out = tmp_path_factory.mktemp("kstore") / "kitti.zarr"
    prepare(root, ["00"], out, options=PrepOptions(progress=False))
    return out


def _copy(root: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(root, dst)
    return dst


# ------------------------------------------------------------------------------ conventions
def _write_calib(d: Path, P: np.ndarray, R_rect: np.ndarray, T_L_C0: np.ndarray, size=(1408, 376)) -> None:
    d.mkdir(parents=True, exist_ok=True)
    row = lambda a: " ".join(f"{v:.15e}" for v in np.asarray(a).reshape(-1))  # noqa: E731
    (d / "perspective.txt").write_text(
        f"calib_time: 09-Jan-2014 00:00:00\nS_rect_00: {size[0]} {size[1]}\nR_rect_00: {row(R_rect)}\n"
        f"P_rect_00: {row(P)}\nS_rect_01: {size[0]} {size[1]}\nR_rect_01: {row(R_rect)}\nP_rect_01: {row(P)}\n"
    )
    (d / "calib_cam_to_velo.txt").write_text(row(T_L_C0[:3]) + "\n")


def test_conventions_closed_form(tmp_path):
    """A point at a known place in rectified camera 0 lands on its pixel through the Velodyne, and the
    stored pose maps it to where cam0_to_world puts it (data_spec.md §3.1)."""
    fx, cx, cy = 500.0, 700.0, 180.0
    P = np.array([[fx, 0, cx, 0], [0, fx, cy, 0], [0, 0, 1, 0.0]])
    R_rect = _rot(2, 2.0) @ _rot(0, -1.0)
    T_L_C0 = np.eye(4)  # unrectified camera 0 -> Velodyne
    T_L_C0[:3, :3] = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]) @ _rot(1, 3.0)
    T_L_C0[:3, 3] = [0.8, 0.3, -0.18]
    _write_calib(tmp_path / "calibration", P, R_rect, T_L_C0)
    calib, size, raw = load_kitti360_calib(tmp_path / "calibration")
    assert size == (376, 1408)
    p_rect = np.array([1.0, -0.5, 10.0])  # 10 m ahead, 1 m right, 0.5 m up, in rectified camera 0
    # Rectified = R_rect · unrectified; the Velodyne sees the unrectified camera through T_L_C0.
    p_L = T_L_C0[:3, :3] @ (R_rect.T @ p_rect) + T_L_C0[:3, 3]
    q = calib.T_C2_L[:3, :3] @ p_L + calib.T_C2_L[:3, 3]
    np.testing.assert_allclose(q, p_rect, atol=1e-12)
    uv = calib.K @ q
    np.testing.assert_allclose(uv[:2] / uv[2], [fx * 0.1 + cx, fx * -0.05 + cy], atol=1e-9)  # (750, 155)
    np.testing.assert_allclose(calib.T_C0_C2, np.eye(4), atol=1e-15)  # the image camera is camera 0 itself
    # A world point through cam0_to_world (rectified camera 0 -> world) and back through the stored pose.
    T = np.eye(4)
    T[:3, :3] = _rot(1, 30.0)
    T[:3, 3] = [5.0, 0.2, -3.0]
    drive = tmp_path / "data_poses" / DRIVE
    drive.mkdir(parents=True)
    (drive / "cam0_to_world.txt").write_text("7 " + " ".join(f"{v:.15e}" for v in T.reshape(-1)) + "\n")
    for sub in (f"data_3d_raw/{DRIVE}/velodyne_points/data", f"data_2d_raw/{DRIVE}/image_00/data_rect"):
        (tmp_path / sub).mkdir(parents=True)
    r = Kitti360Sequence(tmp_path, "0", require_files=False)
    assert r.frame_ids.tolist() == [7] and r.name == "0000"
    p_W = T[:3, :3] @ p_rect + T[:3, 3]
    back = invert_se3(r.poses[0])
    np.testing.assert_allclose(back[:3, :3] @ p_W + back[:3, 3], p_rect, atol=1e-12)


def test_conventions_match_kitti360scripts(tmp_path):
    """The devkit's own loaders give the same projection: P_rect_00 · R_rect_00 · calib_cam_to_velo⁻¹."""
    pytest.importorskip("kitti360scripts", reason="kitti360scripts does not install here (pip install kitti360scripts)")
    from kitti360scripts.devkits.commons.loadCalibration import loadCalibrationRigid, loadPerspectiveIntrinsic

    P = np.array([[552.55, 0, 682.05, 0], [0, 552.55, 238.77, 0], [0, 0, 1, 0.0]])
    R_rect = _rot(2, 0.4) @ _rot(0, -0.2)
    T_L_C0 = np.eye(4)
    T_L_C0[:3, :3] = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]) @ _rot(0, 5.0)
    T_L_C0[:3, 3] = [0.8, 0.3, -0.18]
    _write_calib(tmp_path, P, R_rect, T_L_C0)
    calib, _, _ = load_kitti360_calib(tmp_path)
    intr = loadPerspectiveIntrinsic(str(tmp_path / "perspective.txt"))
    velo_to_rect = np.eye(4)
    velo_to_rect[:3, :3] = intr["R_rect_00"]
    velo_to_rect = velo_to_rect @ np.linalg.inv(loadCalibrationRigid(str(tmp_path / "calib_cam_to_velo.txt")))
    np.testing.assert_allclose(calib.T_C2_L, velo_to_rect, atol=1e-12)
    np.testing.assert_allclose(calib.P2, intr["P_rect_00"][:3], atol=1e-12)


# --------------------------------------------------------------------------------- reader
def test_only_posed_frames_are_used(tiny_root):
    r = Kitti360Sequence(tiny_root, "0000")
    ids = r.frame_ids.tolist()
    assert len(ids) == 30 and ids[:6] == [0, 1, 2, 3, 4, 7] and ids[-1] == 31
    assert r.unposed_frames == 2 and r.image_size == (376, 1408)
    assert (tiny_root / f"data_3d_raw/{DRIVE}/velodyne_points/data/0000000005.bin").is_file()
    scan, img = r.load_scan(5), r.load_image(5)
    assert scan.shape[1] == 4 and img.shape == (376, 1408, 3)


@pytest.mark.parametrize(
    "remove, message",
    [
        ("calibration/perspective.txt", "calibration file is missing"),
        ("calibration/calib_cam_to_velo.txt", "calibration file is missing"),
        (f"data_poses/{DRIVE}/cam0_to_world.txt", "poses file is missing"),
        (f"data_3d_raw/{DRIVE}/velodyne_points/data/0000000008.bin", "scan file is missing for frame 8"),
        (f"data_2d_raw/{DRIVE}/image_00/data_rect/0000000009.png", "image file is missing for frame 9"),
    ],
)
def test_bad_input_names_the_file(tiny_root, tmp_path, remove, message):
    root = _copy(tiny_root, tmp_path)
    (root / remove).unlink()
    with pytest.raises(InputError, match=message) as e:
        Kitti360Sequence(root, "0000")
    assert Path(e.value.path) == root / remove


def test_calibration_without_s_rect_and_malformed_poses(tiny_root, tmp_path):
    root = _copy(tiny_root, tmp_path)
    persp = root / "calibration" / "perspective.txt"
    persp.write_text("\n".join(line for line in persp.read_text().splitlines() if not line.startswith("S_rect_00")))
    with pytest.raises(InputError, match="no S_rect_00"):
        Kitti360Sequence(root, "0000")
    root2 = _copy(tiny_root, tmp_path / "b")
    poses = root2 / "data_poses" / DRIVE / "cam0_to_world.txt"
    lines = poses.read_text().splitlines()
    poses.write_text("\n".join([lines[1], lines[0], *lines[2:]]) + "\n")
    with pytest.raises(InputError, match="frame numbers must increase"):
        Kitti360Sequence(root2, "0000")


def test_image_of_another_size_is_refused_naming_it(tiny_root, tmp_path):
    root = _copy(tiny_root, tmp_path)
    bad = root / f"data_2d_raw/{DRIVE}/image_00/data_rect/0000000010.png"
    cv2.imwrite(str(bad), np.zeros((370, 1408, 3), np.uint8))
    with pytest.raises(InputError, match="S_rect_00") as e:
        prepare(root, ["0000"], tmp_path / "s.zarr", options=PrepOptions(layout="kitti360", progress=False))
    assert Path(e.value.path) == bad and "1408x370" in str(e.value)


def test_skip_bad_records_a_posed_frame_without_scan(tiny_root, tmp_path):
    root = _copy(tiny_root, tmp_path)
    (root / f"data_3d_raw/{DRIVE}/velodyne_points/data/0000000008.bin").unlink()
    with pytest.raises(InputError, match="scan file is missing for frame 8"):
        prepare(root, ["0000"], tmp_path / "a.zarr", options=PrepOptions(layout="kitti360", progress=False))
    out = prepare(
        root, ["0000"], tmp_path / "b.zarr", options=PrepOptions(layout="kitti360", progress=False, skip_bad=True)
    ).store
    q = open_store(out)["kitti360/0000"]
    row = int(np.flatnonzero(q["frame_id"][:] == 8)[0])
    assert not q["frame_ok"][row] and q["frame_ok"][:].sum() == 29
    (skipped,) = q.attrs["skipped_frames"]
    assert skipped["frame_id"] == 8 and "0000000008.bin" in skipped["reason"]
    assert not np.isin(q["pairs"][:], row).any()


# ---------------------------------------------------------------------------------- store
def test_store_groups_and_attributes(tiny_store):
    st = open_store(tiny_store)
    assert st.sequences == ["kitti360/0000"]
    q = st["0000"]  # a bare name that one group holds
    assert q.name == "kitti360/0000" and q.dataset == "kitti360"
    assert (tiny_store / "kitti360" / "0000" / "zarr.json").is_file() and not (tiny_store / "kitti").exists()
    fid = q["frame_id"][:]
    assert fid[:6].tolist() == [0, 1, 2, 3, 4, 7] and fid[-1] == 31  # KITTI-360's own frame numbers
    a = q.attrs
    # KITTI camera 2's 81.59° about cx = 682.05: edges 682.05 ∓ 552.55·tan(40.79°) = 205.2, 1158.9 (§3.1)
    # and the band whose top edge looks 4.18° above the Velodyne's level, camera 0 pitched 4.81° down:
    # v = 238.77 - 552.55·tan(8.98°) = 151.4, y0 = 152; 953/5 -> 191 rows
    assert a["raw_image_size"] == [376, 1408] and a["crop_box_raw_px"] == [206, 152, 1159, 343]
    assert a["layout"] == "kitti360" and a["drive"] == DRIVE and a["unposed_frames"] == 2
    calib, _, _ = load_kitti360_calib(Path(a["poses_file"]).parents[2] / "calibration")
    np.testing.assert_allclose(q.T_L_C2, calib.T_L_C2, atol=1e-12)
    np.testing.assert_allclose(np.asarray(a["T_C0_C2"]), np.eye(4), atol=1e-15)
    assert st.attrs["signature"]["sequences"] == ["kitti360/0000"]
    ok = q["frame_ok"][:]
    assert ok.all() and q.n_pairs > 30 and q.n_corr_pairs > 0
    # A frame paired with itself sees its own points (S of its best view near 1, as on KITTI).
    self_rows = np.flatnonzero(q["pairs"][:, 0] == q["pairs"][:, 1])
    assert q["view_similarity"][self_rows].max(axis=1).min() > 0.5


def test_cli_prep_info_check_resume_repair(tiny_root, tmp_path, monkeypatch):
    from kitti_xmodal.cli import info as info_cli
    from kitti_xmodal.cli import prep as prep_cli

    monkeypatch.setenv("KITTI360_ROOT", str(tiny_root))  # --root defaults to it
    out = tmp_path / "s.zarr"
    runner = CliRunner()
    args = ["kitti360", "--seq", "0000", "--out", str(out), "--quiet"]
    r = runner.invoke(prep_cli.app, args)
    assert r.exit_code == 0, r.output
    r = runner.invoke(prep_cli.app, args)
    assert r.exit_code == 0 and "nothing to do" in r.output
    r = runner.invoke(info_cli.app, [str(out)])
    assert r.exit_code == 0 and "kitti360/0000" in r.output
    assert "2 scans/images without a pose" in r.output
    r = runner.invoke(info_cli.app, ["--check", str(out)])
    assert r.exit_code == 0, r.output
    clean = np.asarray(zarr.open_group(out, mode="r")["kitti360/0000"]["range"][:])
    chunk = out / "kitti360" / "0000" / "range" / "c" / "0" / "0" / "0"
    assert chunk.is_file()
    chunk.unlink()
    r = runner.invoke(info_cli.app, ["--check", str(out)])
    assert r.exit_code == 1 and "sequence kitti360/0000: range chunk 0" in r.output and "missing" in r.output
    r = runner.invoke(prep_cli.app, [*args, "--repair"])
    assert r.exit_code == 0, r.output
    assert runner.invoke(info_cli.app, ["--check", str(out)]).exit_code == 0
    np.testing.assert_array_equal(zarr.open_group(out, mode="r")["kitti360/0000"]["range"][:], clean)


def test_cli_bad_input_is_one_line_exit_2(tiny_root, tmp_path):
    from kitti_xmodal.cli import prep as prep_cli

    root = _copy(tiny_root, tmp_path)
    (root / "calibration" / "calib_cam_to_velo.txt").unlink()
    code = None
    try:
        prep_cli.main(["kitti360", "--root", str(root), "--seq", "0000", "--out", str(tmp_path / "s.zarr"), "--quiet"])
    except SystemExit as e:
        code = e.code
    assert code == 2
    assert not (tmp_path / "s.zarr").exists()


def test_workers_give_the_inline_store(tiny_root, tiny_store, tmp_path):
    out = prepare(
        tiny_root, ["0000"], tmp_path / "w.zarr", options=PrepOptions(layout="kitti360", workers=2, progress=False)
    ).store
    a, b = open_store(tiny_store)["kitti360/0000"], open_store(out)["kitti360/0000"]
    for name in ("range", "image", "visible_columns", "view_similarity", "corr_image_uv", "corr_range_rc", "pose"):
        np.testing.assert_array_equal(a[name][:], b[name][:], err_msg=name)


def test_one_store_holds_both_layouts(tiny_root, tmp_path):
    kroot = tmp_path / "kitti"
    write_sequence(kroot, "0000", n=12, seed=4, image_size=(376, 1241))
    out = prepare(
        None,
        [],
        tmp_path / "both.zarr",
        options=PrepOptions(progress=False, sources=[("kitti", kroot, ["0000"]), ("kitti360", tiny_root, ["0000"])]),
    ).store
    st = open_store(out)
    assert st.sequences == ["0000", "kitti360/0000"]
    assert st["0000"].dataset == "kitti" and st["kitti/0000"].name == "0000"
    assert st["kitti360/0000"].attrs["raw_image_size"] == [376, 1408]
    assert st["0000"].attrs["raw_image_size"] == [376, 1241]
    with pytest.raises(StoreError, match="no sequence"):
        st["kitti360/0001"]
    from kitti_xmodal.store.check import check_store

    assert check_store(out) == []


# ----------------------------------------------------------------------- synthetic drive
@pytest.fixture(scope="module")
def synth_pair(tmp_path_factory):
    """One town written in both layouts through the same sensors (KITTI-00's rig), with a stop in the
    KITTI-360 one, and both prepared."""
    from kitti_xmodal.synth import generate
    from kitti_xmodal.synth.sensors import kitti_sensor_rig

    base = tmp_path_factory.mktemp("synthpair")
    generate(base / "kitti", seq="0000", frames=6, seed=5, progress=False)
    generate(
        base / "k360",
        seq="0000",
        frames=6,
        seed=5,
        progress=False,
        layout="kitti360",
        rig=kitti_sensor_rig(),
        r_rect=np.eye(3),
        stop_frames=2,
        stop_at=2,
    )
    cfg = PrepConfig()
    a = prepare(base / "kitti", ["0000"], base / "a.zarr", config=cfg, options=PrepOptions(progress=False)).store
    b = prepare(
        base / "k360", ["0000"], base / "b.zarr", config=cfg, options=PrepOptions(progress=False, layout="kitti360")
    ).store
    return base, a, b


def test_same_town_in_both_layouts_gives_the_same_labels(synth_pair):
    base, a, b = synth_pair
    ka, kb = open_store(a)["0000"], open_store(b)["kitti360/0000"]
    assert ka["frame_id"][:].tolist() == [0, 1, 2, 3, 4, 5]
    assert kb["frame_id"][:].tolist() == [0, 1, 2, 5, 6, 7]  # two unposed frames after route frame 2
    for i, fid in enumerate(kb["frame_id"][:].tolist()):  # the posed frames' files are byte-identical
        assert (base / "kitti/sequences/0000/velodyne" / f"{i:06d}.bin").read_bytes() == (
            base / f"k360/data_3d_raw/{DRIVE}/velodyne_points/data/{fid:010d}.bin"
        ).read_bytes()
    np.testing.assert_allclose(kb["pose"][:], ka["pose"][:], atol=1e-9)
    np.testing.assert_allclose(kb.T_L_C2, ka.T_L_C2, atol=1e-9)
    for name in (
        "range",
        "image",
        "camera_points",
        "pairs",
        "pair_distance",
        "visible_columns",
        "view_similarity",
        "corr_pair",
        "corr_count",
    ):
        np.testing.assert_array_equal(kb[name][:], ka[name][:], err_msg=name)
    assert ka.attrs["crop_box_raw_px"] == kb.attrs["crop_box_raw_px"]


def test_kitti360_rig_drive_and_kitti360scripts_reads_it(tmp_path):
    from kitti_xmodal.synth import generate

    root = generate(
        tmp_path / "r", seq="0002", frames=3, seed=1, progress=False, layout="kitti360", stop_frames=1, stop_at=0
    )
    r = Kitti360Sequence(root, "0002")
    assert r.frame_ids.tolist() == [0, 2, 3] and r.unposed_frames == 1 and r.image_size == (376, 1408)
    assert r.load_image(0).shape == (376, 1408, 3)
    pytest.importorskip("kitti360scripts", reason="kitti360scripts does not install here (pip install kitti360scripts)")
    from kitti360scripts.devkits.commons.loadCalibration import loadCalibrationRigid
    from kitti360scripts.helpers.project import CameraPerspective

    cam = CameraPerspective(str(root), "2013_05_28_drive_0002_sync", 0)
    assert (cam.width, cam.height) == (1408, 376)
    for k, fid in enumerate(r.frame_ids.tolist()):
        # The devkit composes poses.txt (IMU) with calib_cam_to_pose and R_rect_00⁻¹: the same camera pose.
        np.testing.assert_allclose(cam.cam2world[fid], r.poses[k], atol=1e-9)
    velo_to_rect = np.eye(4)
    velo_to_rect[:3, :3] = cam.R_rect[:3, :3]
    velo_to_rect = velo_to_rect @ np.linalg.inv(loadCalibrationRigid(str(root / "calibration/calib_cam_to_velo.txt")))
    np.testing.assert_allclose(velo_to_rect, r.calib.T_C2_L, atol=1e-9)
    # A LiDAR return projects into the image where the devkit projects it, and inside it.
    pts = r.load_scan(0)[:, :3].astype(np.float64)
    p = (r.calib.T_C2_L[:3, :3] @ pts.T).T + r.calib.T_C2_L[:3, 3]
    front = p[:, 2] > 1
    uv = (r.calib.K @ p[front].T).T
    uv = uv[:, :2] / uv[:, 2:]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 1408) & (uv[:, 1] >= 0) & (uv[:, 1] < 376)
    assert inside.sum() > 1000


def test_synth_cli_layout_kitti360(tmp_path):
    from kitti_xmodal.cli import synth as synth_cli

    r = CliRunner().invoke(
        synth_cli.app,
        ["--out", str(tmp_path / "r"), "--layout", "kitti360", "--seq", "0003", "--frames", "2", "--stop-frames", "1"],
    )
    assert r.exit_code == 0, r.output
    r360 = Kitti360Sequence(tmp_path / "r", "0003")  # stops after route frame 2 // 2 = 1: frame 2 has no pose
    assert r360.frame_ids.tolist() == [0, 1] and r360.unposed_frames == 1
    r = CliRunner().invoke(
        synth_cli.app, ["--out", str(tmp_path / "r"), "--layout", "kitti360", "--seq", "0003", "--frames", "2"]
    )
    assert r.exit_code == 2 and "already holds drive 0003" in r.output


# ------------------------------------------------------------------ training and Table III
def _main(module, argv):
    """Run a command's ``main`` (list flags expanded as on the command line); its exit code."""
    try:
        module.main(argv)
    except SystemExit as e:
        return e.code
    return None


def _cfgs(**kw):
    from kitti_xmodal.model import ModelConfig
    from kitti_xmodal.train.config import TrainConfig

    args = dict(steps=2, batch_size=2, n_s=48, limit=4, seed=1, log_every=1)
    args.update(kw)
    return ModelConfig.preset("tiny"), TrainConfig(**args)


def test_dataset_over_several_stores(kitti_store, tiny_store):
    from kitti_xmodal.data import XModalDataset
    from kitti_xmodal.data.multi import MultiStoreDataset
    from kitti_xmodal.train.config import TrainConfig

    cfg = TrainConfig(n_s=48, seed=1)
    a, b = XModalDataset(kitti_store, cfg), XModalDataset(tiny_store, cfg)
    m = MultiStoreDataset([kitti_store, tiny_store], cfg)
    assert len(m) == len(a) + len(b) and m.seqs == ["0:00", "1:kitti360/0000"]
    for ds, j in ((a, 0), (b, 0), (b, len(b) - 1)):
        k = 0 if ds is a else len(a) + j
        x, y = m[k], ds[j]
        assert x["seq"] == y["seq"]
        for key in ("image", "range_pos", "view_sim"):
            assert np.array_equal(np.asarray(x[key]), np.asarray(y[key])), key
    only = MultiStoreDataset([kitti_store, tiny_store], cfg, seqs=["00", "kitti360/0000"])
    assert len(only) == len(m)
    with pytest.raises(StoreError, match="no store holds"):
        MultiStoreDataset([kitti_store, tiny_store], cfg, seqs=["07"])
    with pytest.raises(StoreError, match="holds none"):
        MultiStoreDataset([kitti_store, tiny_store], cfg, seqs=["00"])


def test_train_on_kitti_evaluate_on_kitti360_full_and_third(kitti_store, tiny_store, tmp_path):
    """The Table III protocol: a model trained on KITTI-layout data, evaluated on a KITTI-360 store at
    full length and on the first third, both rows in one results file."""
    import json

    from kitti_xmodal.cli import eval as eval_cli
    from kitti_xmodal.cli import train as train_cli

    assert _main(
        train_cli,
        [
            "--store",
            str(kitti_store),
            "--out",
            str(tmp_path / "run"),
            "--steps",
            "2",
            "--set",
            "train.batch_size=2",
            "train.n_s=48",
            "train.limit=4",
            "--quiet",
        ],
    ) in (None, 0)
    out = tmp_path / "eval"
    assert _main(
        eval_cli,
        [
            "--store",
            str(tiny_store),
            "--seq",
            "kitti360/0000",
            "--checkpoint",
            str(tmp_path / "run" / "last.pt"),
            "--out",
            str(out),
            "--length",
            "full",
            "third",
            "--quiet",
            "--batch",
            "8",
        ],
    ) in (None, 0)
    res = json.loads((out / "results.json").read_text())
    assert list(res["sequences"]) == ["kitti360/0000", "kitti360/0000@third"]
    full, third = res["lengths"]["kitti360/0000"], res["lengths"]["kitti360/0000@third"]
    assert full["frames"] == 30 and third["frames"] == 10  # rows 0..9: ceil(30 / 3)
    assert third["frame_ids"] == [0, 11]  # frames 0-4 and 7-11 (5, 6 have no pose)
    (entry,) = res["sequences"]["kitti360/0000@third"].values()
    assert entry["database"] == 10
    # The third's recall is the recall of its own ranking, recomputed here from the saved ranking.
    rk = np.load(next(out.glob("ranking-kitti360-0000-third-*.npz")))
    st = open_store(tiny_store)["kitti360/0000"]
    pose = st["pose"][:][rk["rows"]]
    q = pose[:, :3, 3]
    db = (pose @ np.linalg.inv(st.T_L_C2))[:, :3, 3]
    hit1 = np.linalg.norm(db[rk["index"][:, 0]] - q, axis=1) <= res["config"]["threshold"]
    assert entry["standard"]["R@1"] == pytest.approx(hit1.mean())
    assert (out / "recall-kitti360-0000-third.png").is_file()
    md = (out / "results.md").read_text()
    assert "kitti360/0000@third" in md and "| kitti360/0000 |" in md


def test_train_cli_several_stores_and_one_store_with_both_groups(kitti_store, tiny_store, tmp_path):
    import json

    from kitti_xmodal.cli import train as train_cli

    sets = ["--set", "train.batch_size=2", "train.n_s=48", "train.limit=4", "--quiet"]
    assert _main(
        train_cli, ["--store", str(kitti_store), str(tiny_store), "--out", str(tmp_path / "a"), "--steps", "2", *sets]
    ) in (None, 0)
    cfg = json.loads((tmp_path / "a" / "config.json").read_text())
    assert cfg["store"]["sequences"] == ["0:00", "1:kitti360/0000"] and len(cfg["store"]["parts"]) == 2
    from kitti_xmodal.train.loop import train

    mc, tc = _cfgs()
    both = tmp_path / "both.zarr"
    root = Path(open_store(tiny_store)["kitti360/0000"].attrs["poses_file"]).parents[2]
    kroot = tmp_path / "kitti"
    write_sequence(kroot, "00", n=30, seed=4, image_size=(376, 1241))
    prepare(
        None,
        [],
        both,
        options=PrepOptions(progress=False, sources=[("kitti", kroot, ["00"]), ("kitti360", root, ["0000"])]),
    )
    ck = train(both, tmp_path / "b", mc, tc, progress=False, seqs=["00", "kitti360/0000"])
    assert ck.is_file()
    assert json.loads((tmp_path / "b" / "config.json").read_text())["store"]["sequences"] == ["00", "kitti360/0000"]


def test_eval_lengths_setting_is_checked():
    from kitti_xmodal.eval.config import EvalConfig
    from kitti_xmodal.eval.sequences import length_rows

    assert EvalConfig(lengths=["full", "third"]).lengths == ("full", "third")
    with pytest.raises(ValueError, match="lengths"):
        EvalConfig(lengths=("half",))
    assert length_rows(30, "third").tolist() == list(range(10))
    assert length_rows(31, "third").tolist() == list(range(11))  # ceil(31 / 3)
    assert length_rows(4, "full").tolist() == [0, 1, 2, 3]


def test_kitti360_demo_smoke(tmp_path, monkeypatch):
    """The demo's stages and report, with the towns swapped for analytic ones (seconds, not minutes)."""
    import dataclasses

    import kitti_xmodal.synth as synth
    from kitti_xmodal.demo import DemoConfig
    from kitti_xmodal.demo.kitti360 import run_kitti360_demo

    def fake_generate(out, seq, frames, seed, layout="kitti", **kw):
        if layout == "kitti360":
            return write_kitti360_drive(out, seq, n=frames, seed=seed, unposed=(3,))
        write_sequence(out, seq, n=frames, seed=seed, image_size=(376, 1241))
        return out

    monkeypatch.setattr(synth, "generate", fake_generate)
    cfg = dataclasses.replace(DemoConfig.quick(), train_towns=1, train_frames=30, test_frames=30, steps=2, workers=1)
    res = run_kitti360_demo(tmp_path / "demo", cfg, progress=False)
    assert set(res["sequences"]) == {"kitti360/0000", "kitti360/0000@third"}
    text = (tmp_path / "demo" / "report-kitti360.md").read_text()
    assert "Table III" in text and "kitti360/0000@third" in text and "trained-tiny" in text
    assert (tmp_path / "demo" / ".stages" / "eval_kitti360.json").is_file()


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("XMODAL_DEMO_SMOKE") != "1",
    reason="set XMODAL_DEMO_SMOKE=1 to run the real quick KITTI-360 demo (a few minutes)",
)
def test_kitti360_demo_quick_for_real(tmp_path):
    from kitti_xmodal.demo.kitti360 import run_kitti360_demo

    res = run_kitti360_demo(tmp_path / "demo", quick=True, progress=False)
    assert set(res["sequences"]) == {"kitti360/0000", "kitti360/0000@third"}


def test_random_yaw_reprojects_kitti360_scans_at_a_length(tiny_root, tiny_store, tmp_path):
    """--random-yaw --root reads the raw scans of the store group's layout; with a zero yaw the
    re-projected clouds equal the stored range images."""
    from kitti_xmodal.eval.retrieve import RotatedScans

    q = open_store(tiny_store)["kitti360/0000"]
    fid = q["frame_id"][:]
    rs = RotatedScans(tiny_root, "0000", fid, np.zeros(len(fid)), q.config.range, q.fov_rule, layout="kitti360")
    np.testing.assert_array_equal(rs[3], q["range"][3])
    from kitti_xmodal.eval import EvalConfig, evaluate

    res = evaluate(
        tiny_store,
        "kitti360/0000",
        ["untrained:tiny"],
        tmp_path / "ev",
        EvalConfig(random_yaw=True, lengths=("third",), examples=0, batch=8),
        root=tiny_root,
        progress=False,
    )
    (entry,) = res["sequences"]["kitti360/0000@third"].values()
    assert entry["database"] == 10 and "random_yaw" in entry


def test_interrupted_run_resumes_to_the_clean_store(tiny_root, tiny_store, tmp_path, monkeypatch):
    import kitti_xmodal.prep.run as prep_run

    real = prep_run.run_pair_task

    def dies(task):
        raise RuntimeError("killed in the pair phase")

    monkeypatch.setattr(prep_run, "run_pair_task", dies)
    out = tmp_path / "r.zarr"
    with pytest.raises(RuntimeError, match="killed"):
        prepare(tiny_root, ["0000"], out, options=PrepOptions(layout="kitti360", progress=False))
    with pytest.raises(StoreError, match="incomplete"):
        open_store(out)
    monkeypatch.setattr(prep_run, "run_pair_task", real)
    stats = prepare(tiny_root, ["0000"], out, options=PrepOptions(layout="kitti360", progress=False)).stats
    assert stats["state"] != "new"
    a, b = open_store(tiny_store)["kitti360/0000"], open_store(out)["kitti360/0000"]
    for name in ("range", "visible_columns", "corr_image_uv", "frame_id"):
        np.testing.assert_array_equal(a[name][:], b[name][:], err_msg=name)


# ------------------------------------------------------------- the network image at KITTI's angle
#: KITTI odometry sequence 00's camera 2 (calib.txt P2) and image width, the reference field.
KITTI_FX, KITTI_CX, KITTI_W = 718.856, 607.1928, 1241


def _field(fx: float, cx: float, x0: float, x1: float) -> float:
    """Degrees between the left edge of raw column x0 and the right edge of column x1 − 1."""
    return float(np.degrees(np.arctan2(cx - (x0 - 0.5), fx) + np.arctan2((x1 - 0.5) - cx, fx)))


def test_crop_spans_kitti_camera2_field_closed_form():
    """The KITTI-360 crop spans KITTI camera 2's field to 0.1°, about the optical axis, at 5:1; so
    does its network image (K_net); KITTI's own camera keeps its full-width band."""
    from kitti_xmodal.config import KITTI_CAMERA2_FIELD_DEG
    from kitti_xmodal.geometry.pinhole import adjust_intrinsics, crop_box, field_crop_box

    target = _field(KITTI_FX, KITTI_CX, 0, KITTI_W)
    assert abs(KITTI_CAMERA2_FIELD_DEG - target) < 1e-9 and 81.5 < target < 81.7
    for fx, cx, cy in ((552.55, 682.05, 238.77), (552.554261, 682.049453, 238.769549), (552.55, 300.0, 238.77)):
        K = np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1.0]])
        assert _field(fx, cx, 0, 1408) > target + 10  # camera 0's full width is wider
        x0, y0, x1, y1 = field_crop_box(K, 376, 1408, 120, 600, target)
        assert 0 <= x0 < x1 <= 1408 and y1 == 376  # bottom band unless a band is asked for
        assert abs(_field(fx, cx, x0, x1) - target) < 0.1
        assert abs((x1 - x0) - 5 * (y1 - y0)) <= 2.5  # 5:1 up to the rounding of the height
        if cx > 600:  # room for both halves: θ/2 either side of the optical axis, to a pixel
            assert abs(((x0 - 0.5) + (x1 - 0.5)) / 2 - cx) <= 1.0
        else:  # the left half would leave the image: cut at its edge, the rest to the right
            assert x0 == 0
        Kn = adjust_intrinsics(K, (x0, y0, x1, y1), 120, 600)
        assert abs(_field(Kn[0, 0], Kn[0, 2], 0, 600) - target) < 0.1
        np.testing.assert_allclose(_field(Kn[0, 0], Kn[0, 2], 0, 600), _field(fx, cx, x0, x1), atol=1e-9)
    K = np.array([[KITTI_FX, 0, KITTI_CX], [0, KITTI_FX, 185.2157], [0, 0, 1.0]])
    assert field_crop_box(K, 376, KITTI_W, 120, 600, target) == crop_box(376, KITTI_W, 120, 600) == (0, 128, 1241, 376)
    narrow = np.array([[900.0, 0, 620], [0, 900, 188], [0, 0, 1.0]])  # 69° across 1241 px
    with pytest.raises(ValueError, match=r"spans 69\.\d+° .* less than the 81\.59°"):
        field_crop_box(narrow, 376, 1241, 120, 600, target)


def _elevation_deg(T_L_C: np.ndarray, K: np.ndarray, v: float) -> float:
    """Degrees above the LiDAR's horizontal plane of the ray through (cx, v) of a camera at T_L_C."""
    ray = np.array([0.0, (v - K[1, 2]) / K[1, 1], 1.0])
    d = T_L_C[:3, :3] @ ray
    return float(np.degrees(np.arcsin(d[2] / np.linalg.norm(d))))


def test_crop_band_looks_as_high_as_kittis_closed_form():
    """The band's top edge looks KITTI_CAMERA2_TOP_ELEVATION_DEG above the LiDAR's level, to half a
    pixel, for cameras pitched up, level and down; at KITTI's own camera 2 the rule gives KITTI's
    bottom band (the constant is that band's edge); a band that would leave the image is refused."""
    from kitti_xmodal.config import KITTI_CAMERA2_FIELD_DEG
    from kitti_xmodal.config import KITTI_CAMERA2_TOP_ELEVATION_DEG as top
    from kitti_xmodal.geometry.pinhole import camera_pitch_deg, field_crop_box

    assert 4.1 < top < 4.3

    def pitched(deg):  # camera -> LiDAR: optical axis along LiDAR x, tilted `deg` below the level
        c, s_ = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        T = np.eye(4)
        T[:3, :3] = np.array([[0.0, -s_, c], [-1.0, 0.0, 0.0], [0.0, -c, -s_]])
        return T

    K360 = np.array([[552.55, 0, 682.05], [0, 552.55, 238.77], [0, 0, 1.0]])
    centred = np.array([[552.55, 0, 682.05], [0, 552.55, 188.0], [0, 0, 1.0]])
    for K, deg in ((centred, -2.0), (centred, 0.0), (K360, 3.0), (K360, 4.8052), (K360, 9.0)):
        T = pitched(deg)
        assert camera_pitch_deg(T) == pytest.approx(deg, abs=1e-9)
        x0, y0, x1, y1 = field_crop_box(
            K, 376, 1408, 120, 600, KITTI_CAMERA2_FIELD_DEG, top_elevation_deg=top, pitch_deg=deg
        )
        half_px = np.degrees(0.5 / K[1, 1])
        assert abs(_elevation_deg(T, K, y0 - 0.5) - top) <= half_px + 1e-9
        assert y1 - y0 == round((x1 - x0) / 5)
    # KITTI sequence 00's camera 2 (Tr's axis 0.41° below the level): its own bottom band, rows 128-375
    Tr = np.array(
        [
            [4.276802e-04, -9.999672e-01, -8.084491e-03, -1.198459e-02],
            [-7.210626e-03, 8.081198e-03, -9.999413e-01, -5.403984e-02],
            [9.999738e-01, 4.859485e-04, -7.206933e-03, -2.921968e-01],
            [0, 0, 0, 1],
        ]
    )
    K2 = np.array([[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1.0]])
    p2 = camera_pitch_deg(np.linalg.inv(Tr))
    assert p2 == pytest.approx(0.413, abs=1e-3)
    band = field_crop_box(K2, 376, 1241, 120, 600, KITTI_CAMERA2_FIELD_DEG, top_elevation_deg=top, pitch_deg=p2)
    assert band == (0, 128, 1241, 376)
    with pytest.raises(ValueError, match=r"would span rows -\d+ to"):  # looking far down: the band is above the image
        field_crop_box(K360, 376, 1408, 120, 600, KITTI_CAMERA2_FIELD_DEG, top_elevation_deg=top, pitch_deg=25.0)


def test_store_network_image_and_camera_columns_at_kitti_scale(tiny_root, tiny_store, kitti_store):
    """Prep applies the crop: the stored image is the recorded box resized, K_net spans KITTI's
    field, the correspondences project through that K_net, and the camera covers the range
    columns it covers on KITTI (about 204 of 900, against L = 200)."""
    from kitti_xmodal.config import KITTI_CAMERA2_FIELD_DEG as target
    from kitti_xmodal.data import camera_columns
    from kitti_xmodal.geometry.camera_view import range_pixel_directions

    q, k = open_store(tiny_store)["kitti360/0000"], open_store(kitti_store)["00"]
    a = q.attrs
    x0, y0, x1, y1 = a["crop_box_raw_px"]
    crop = a["image_crop"]
    assert crop["rule"] == "kitti_camera2_view" and crop["field_deg"] == target
    K = q.K_raw
    assert abs(crop["crop_field_deg"] - _field(K[0, 0], K[0, 2], x0, x1)) < 1e-9
    assert abs(crop["camera_field_deg"] - _field(K[0, 0], K[0, 2], 0, 1408)) < 1e-9
    Kn = q.K_net
    assert abs(_field(Kn[0, 0], Kn[0, 2], 0, 600) - target) < 0.1
    raw = Kitti360Sequence(tiny_root, "0000").load_image(0)
    want = cv2.resize(np.ascontiguousarray(raw[y0:y1, x0:x1]), (600, 120), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(q["image"][0], want)
    # Self pairs: each correspondence's range pixel, put back in 3D at its pixel centre, projects
    # through K_net to its image pixel within the range pixel's own size (~1.5 x 1.8 network px
    # at the centre, up to 1.7x that at the image's edges).
    pairs = q["pairs"][:]
    dirs = range_pixel_directions(48, 900, 3.0, -25.0)
    T_C_L = np.linalg.inv(q.T_L_C2)
    errs = []
    for p in np.flatnonzero((pairs[:, 0] == pairs[:, 1]) & (q["pair_corr"][:] >= 0))[:5]:
        c = q.pair(int(p))
        r, col = c["corr_range_rc"][:, 0].astype(int), c["corr_range_rc"][:, 1].astype(int)
        pts = dirs[r, col] * q["range"][int(pairs[p, 1])][r, col][:, None]
        cam = pts @ T_C_L[:3, :3].T + T_C_L[:3, 3]
        uv = cam @ Kn.T
        errs.append(np.linalg.norm(uv[:, :2] / uv[:, 2:] - c["corr_image_uv"], axis=1))
    errs = np.concatenate(errs)
    assert len(errs) > 100 and np.median(errs) < 1.5 and errs.max() < 4.5
    c0, c1 = camera_columns(q.K_net, q.T_L_C2, 600, 900)
    k0, k1 = camera_columns(k.K_net, k.T_L_C2, 600, 900)
    assert (k0, k1) == (349, 554)  # KITTI camera 2: 81.6° of 900 columns, floor and ceil
    assert abs((c1 - c0) - (k1 - k0)) <= 1 and abs((c1 - c0) - target / 360 * 900) <= 2  # 354..559 here
    assert abs((c1 - c0) - 200) <= 5  # L = 200 stays the camera's span (full width: 261 columns)


def test_kitti360_stores_record_the_crop_and_kitti_stores_do_not(tiny_root, tiny_store, kitti_store, tmp_path):
    """The crop rule is part of a KITTI-360 store's run record: a store made before it (full-width
    crop) is refused, not resumed; a KITTI store records nothing new."""
    sig = open_store(tiny_store).attrs["signature"]
    assert sig["image_crops"]["kitti360/0000"] == open_store(tiny_store)["kitti360/0000"].attrs["image_crop"]
    assert "image_crops" not in open_store(kitti_store).attrs["signature"]
    assert "image_crop" not in open_store(kitti_store)["00"].attrs
    old = tmp_path / "old.zarr"
    shutil.copytree(tiny_store, old)
    meta = json.loads((old / "zarr.json").read_text())
    del meta["attributes"]["signature"]["image_crops"]
    (old / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="image_crops: None -> .*--overwrite"):
        prepare(tiny_root, ["0000"], old, options=PrepOptions(layout="kitti360", progress=False))


def test_synthetic_kitti360_rig_is_cut_to_kitti_field(tmp_path):
    """`xmodal-synth --layout kitti360`'s camera (1408x376, 104°) gets KITTI camera 2's field, and
    the same town through KITTI's camera in that layout keeps KITTI's full width."""
    from kitti_xmodal.config import ImageConfig
    from kitti_xmodal.synth.kitti360 import calibration_files, kitti360_rig
    from kitti_xmodal.synth.sensors import kitti_sensor_rig

    for rig, want in ((kitti360_rig(), None), (kitti_sensor_rig(), (0, 128, 1241, 376))):
        root = tmp_path / str(rig.width)
        (root / "calibration").mkdir(parents=True)
        for name, text in calibration_files(rig, np.eye(3)).items():
            (root / "calibration" / name).write_text(text)
        for sub in (f"data_3d_raw/{DRIVE}/velodyne_points/data", f"data_2d_raw/{DRIVE}/image_00/data_rect"):
            (root / sub).mkdir(parents=True)
        (root / f"data_poses/{DRIVE}").mkdir(parents=True)
        (root / f"data_poses/{DRIVE}/cam0_to_world.txt").write_text("0 " + " ".join(map(str, np.eye(4).ravel())))
        r = Kitti360Sequence(root, "0000", require_files=False)
        box = r.network_crop(ImageConfig())
        K = rig.K
        assert abs(_field(K[0, 0], K[0, 2], box[0], box[2]) - _field(KITTI_FX, KITTI_CX, 0, KITTI_W)) < 0.1
        if want is not None:
            assert box == want
        else:
            assert box[2] - box[0] < 0.7 * rig.width


def _road_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """(unit normal pointing from the road to the sensor, the sensor's height above it) of road points
    in a sensor's frame: the least-squares plane."""
    n = np.linalg.svd(points - points.mean(0), full_matrices=False)[2][-1]
    n = n if n @ -points.mean(0) > 0 else -n
    return n, float(-(points @ n).mean())


@pytest.mark.parametrize("rig_name", ["kitti360", "kitti"])
def test_synthetic_car_drives_level_and_kitti360s_camera_looks_down(rig_name):
    """On a level road the Velodyne drives level and camera 0 looks down by its mounting, as on
    KITTI-360's car (its Velodyne lies within 0.6° of the IMU's level, its camera 5.6° below it),
    not the camera level and the Velodyne tilted: the road measured in the rendered scan and
    image, against the pitch the reader takes from the written calibration."""
    from kitti_xmodal.geometry.pinhole import camera_pitch_deg
    from kitti_xmodal.synth.kitti360 import kitti360_rig
    from kitti_xmodal.synth.routes import default_route
    from kitti_xmodal.synth.scene import GROUND
    from kitti_xmodal.synth.sensors import CAMERA_HEIGHT, kitti_sensor_rig, pixel_rays
    from kitti_xmodal.synth.writer import SynthWorld

    rig = kitti360_rig() if rig_name == "kitti360" else kitti_sensor_rig()
    world = SynthWorld(default_route(2), seed=4, seq="0000", rig=rig)
    frame = world.render(0)
    kinds = np.asarray(world.scene.kinds)

    def road(obj, near):
        keep = (obj >= 0) & near
        keep[keep] &= kinds[obj[keep]] == GROUND
        return keep

    dist = frame["image_distance"].ravel()
    px = road(frame["image_object"].ravel(), dist < 15)
    n_cam, h_cam = _road_plane(pixel_rays(world.K, rig.width, rig.height)[px] * dist[px, None])
    pts = frame["points"][:, :3].astype(np.float64)
    pt = road(frame["point_object"], np.hypot(pts[:, 0], pts[:, 1]) < 15)
    n_lidar, _ = _road_plane(pts[pt])
    assert px.sum() > 10_000 and pt.sum() > 10_000
    assert np.degrees(np.arccos(n_lidar[2])) < 0.7  # the Velodyne's z axis is the road's up
    assert abs(h_cam - CAMERA_HEIGHT) < 0.01
    look_down = np.degrees(np.arcsin(-n_cam[2]))  # the optical axis (z) against the road's plane
    T_C_L = invert_se3(world.T_C0_C2) @ world.Tr
    assert abs(look_down - camera_pitch_deg(invert_se3(T_C_L))) < 0.7
    if rig_name == "kitti360":
        assert 4.0 < look_down < 5.5
    else:
        assert abs(look_down) < 0.1  # KITTI's camera 0 is the route's level frame
