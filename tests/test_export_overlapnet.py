"""`xmodal-export overlapnet --root`: OverlapNet's own ground truth and images, checked against a
second implementation written the way its scripts are (tests/overlapnet_reference.py), and read
back the way its training loader reads them (depth + normals, its default network.yml)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import overlapnet_reference as onr
import pytest

from kitti_xmodal.export import overlapnet as on
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.readers import KittiOdometrySequence
from kitti_xmodal.readers.kitti import load_poses
from kitti_xmodal.testing.fixtures import write_sequence

REPO = Path(__file__).resolve().parents[1]
N = 9


def _turning_route(n: int, step: float = 3.0, turn_deg: float = 20.0) -> np.ndarray:
    """T_W_C0 along a curve: 3 m forward, then a 20° turn about the camera's vertical (−y) axis,
    so pairs span yaws of all signs and overlaps from 1 down to 0."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(1, n):
        a = math.radians(turn_deg * i)
        T[i, :3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
        T[i, :3, 3] = T[i - 1, :3, 3] + step * T[i - 1, :3, :3] @ [0, 0, 1.0]
    return T


def _extra_points(seed: int) -> np.ndarray:
    """Points OverlapNet treats specially: above +3° (clipped into row 0), beyond 50 m, at the origin."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, 40)
    el = np.radians(np.r_[np.full(30, 8.0), np.full(10, -1.0)])
    r = np.r_[np.full(30, 15.0), np.full(10, 60.0)]
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el), rng.uniform(0, 1, 40)], 1)
    return np.vstack([pts, np.zeros((1, 4))]).astype(np.float32)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    r = tmp_path_factory.mktemp("kitti")
    write_sequence(r, "00", n=N, poses_cam0=_turning_route(N), seed=5, rays=(64, 900))
    for i in range(N):
        f = r / "sequences/00/velodyne" / f"{i:06d}.bin"
        np.vstack([np.fromfile(f, np.float32).reshape(-1, 4), _extra_points(i)]).tofile(f)
    return r


@pytest.fixture(scope="module")
def store(root, tmp_path_factory) -> Path:
    return prepare(root, ["00"], tmp_path_factory.mktemp("st") / "s.zarr", options=PrepOptions(progress=False)).store


@pytest.fixture(scope="module")
def scans(root) -> list[np.ndarray]:
    return [np.fromfile(root / "sequences/00/velodyne" / f"{i:06d}.bin", np.float32).reshape(-1, 4) for i in range(N)]


@pytest.fixture(scope="module")
def poses_L(root) -> np.ndarray:
    reader = KittiOdometrySequence(root, "00")
    return onr.lidar_poses(load_poses(reader.poses_path), reader.calib.T_C0_L)


@pytest.fixture(scope="module")
def want_rows(scans, poses_L) -> np.ndarray:
    """The reference's rows for every current frame (yaw bins as its formula gives them)."""
    return np.concatenate([onr.overlap_yaw(scans, poses_L, c) for c in range(N)])


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "kitti_xmodal.cli.export", *map(str, args)], capture_output=True, text=True, env=env
    )


def _check_images(scan: np.ndarray, proj: on.Projection) -> None:
    kw = dict(H=proj.height, W=proj.width, up_deg=proj.fov_up_deg, down_deg=proj.fov_down_deg, max_range=proj.max_range)
    want_r, want_v, want_i = onr.project(scan, **kw)
    rng, vertex, intensity = on.project_scan(scan, proj)
    np.testing.assert_array_equal(rng, want_r)
    np.testing.assert_array_equal(vertex, want_v[..., :3])
    np.testing.assert_array_equal(intensity, want_i)
    _check_normals(on.normal_image(rng, vertex), onr.normals(want_r, want_v))


def _check_normals(got: np.ndarray, want: np.ndarray) -> None:
    """The same pixels defined; values equal to float32 rounding. Its 1-D norms go through BLAS
    dot products, whose summation order differs, and the cross product of two nearly parallel
    edges magnifies that (up to 2e-5 on a real scan, in 1 pixel of 10^4)."""
    np.testing.assert_array_equal(got == -1, want == -1)
    diff = np.abs(got - want)
    assert diff.max() < 1e-4 and (diff > 1e-6).mean() < 1e-3


def test_images_equal_overlapnets_projection_and_normals(scans):
    rng = on.project_scan(scans[0])[0]
    assert rng.shape == (64, 900) and rng.dtype == np.float32
    assert (rng[0] > 0).sum() >= 25  # the returns above +3° are clipped into row 0, not dropped
    assert rng.max() < 50.0 and ((rng == -1) | (rng > 0)).all()
    _check_images(scans[0], on.DEFAULT)
    _check_images(scans[3], on.Projection(height=32, width=360, fov_up_deg=5.0, fov_down_deg=-20.0, max_range=30.0))


def test_images_equal_on_a_real_kitti_scan(kitti_raw_drive):
    scan = np.fromfile(kitti_raw_drive / "velodyne_points/data/0000000000.bin", np.float32).reshape(-1, 4)
    _check_images(scan, on.DEFAULT)


def test_overlap_and_yaw_equal_com_overlap_yaw(scans, poses_L, want_rows):
    ov = on.overlap_matrix(lambda i: scans[i][:, :3].astype(np.float64), poses_L, list(range(N)))
    rows = on.mapping_rows(ov, poses_L, list(range(N)), np.arange(N))
    want = want_rows
    np.testing.assert_array_equal(rows[:, :2], want[:, :2])
    np.testing.assert_allclose(rows[:, 2], want[:, 2], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(rows[:, 3], np.mod(want[:, 3], 360))
    # The sequence spans the whole range: self pairs near 1, far pairs 0, and yaws of both signs.
    assert rows[rows[:, 0] == rows[:, 1], 2].min() > 0.9
    assert (rows[:, 2] < 0.1).sum() >= 5 and (rows[:, 2] >= 0.5).sum() >= 10
    assert rows[:, 3].min() < 130 and rows[:, 3].max() > 230


def test_yaw_of_matches_the_scalar_decomposition_and_gimbal_lock():
    rng = np.random.default_rng(0)
    Rs = []
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        Rs.append(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
    Rs.append([[0, 0, -1.0], [0, 1, 0], [1, 0, 0]])  # R20 = 1: gimbal lock, yaw 0
    Rs = np.array(Rs)
    np.testing.assert_allclose(on.yaw_of(Rs), [onr.euler_yaw(R) for R in Rs], rtol=0, atol=1e-15)


def _normalize_reference(rows, rng):
    """OverlapNet's normalize_data bins, as a count per bin (its draws are random)."""
    ov = rows[:, 2]
    lo = [((ov >= a) & (ov < a + 0.1)).sum() for a in np.arange(10) / 10]
    lo[-1] = ((ov >= 0.9) & (ov <= 1)).sum()
    return [lo[4]] * 5 + lo[5:]


def test_balance_draws_the_low_bins_to_the_size_of_bin_4():
    rng = np.random.default_rng(1)
    rows = np.zeros((400, 4))
    rows[:, 2] = np.r_[
        rng.uniform(0, 0.1, 200), rng.uniform(0.1, 0.4, 60), rng.uniform(0.4, 0.5, 7), rng.uniform(0.5, 1, 133)
    ]
    rows[-1, 2] = 1.0
    out = on.balance(rows, np.random.default_rng(0))
    counts = [((out[:, 2] >= a) & (out[:, 2] < a + 0.1)).sum() for a in np.arange(9) / 10]
    counts.append(((out[:, 2] >= 0.9) & (out[:, 2] <= 1)).sum())
    assert counts == _normalize_reference(rows, None)
    assert {tuple(r) for r in out} <= {tuple(r) for r in rows}
    rows[(rows[:, 2] >= 0.2) & (rows[:, 2] < 0.3), 2] = 0.05
    with pytest.raises(ValueError, match=r"\[0.2, 0.3\)"):
        on.balance(rows, np.random.default_rng(0))


def _read_like_overlapnet(data_root: Path, npz: Path, height=64, width=900):
    """Its training loader's steps with use_depth and use_normals (network.yml's defaults): the npz
    rows, %06d names, depth/<name>.npy into channel 0 and normal/<name>.npy into 1..3."""
    h = np.load(npz, allow_pickle=True)
    names1 = np.char.mod("%06d", h["overlaps"][:, 0]).tolist()
    names2 = np.char.mod("%06d", h["overlaps"][:, 1]).tolist()
    dirs = h["seq"][:, 0].tolist()
    x = np.zeros((len(names1), 2, height, width, 4))
    for i in range(len(names1)):
        for leg, name in enumerate((names1[i], names2[i])):
            x[i, leg, :, :, 0] = np.load(os.path.join(data_root, dirs[i], "depth", name + ".npy"))
            x[i, leg, :, :, 1:4] = np.load(os.path.join(data_root, dirs[i], "normal", name + ".npy"))
    return h["overlaps"], x


def test_cli_writes_overlapnets_whole_training_folder(store, root, scans, want_rows, tmp_path):
    r = _cli("overlapnet", store, "--seq", "00", "--out", tmp_path / "data", "--root", root, "--balance")
    assert r.returncode == 0, r.stderr
    assert f"{N * N} pairs" in r.stdout
    seq_dir = tmp_path / "data" / "00"
    full, x = _read_like_overlapnet(tmp_path / "data", seq_dir / "ground_truth/ground_truth_overlap_yaw.npz")
    want = want_rows
    np.testing.assert_allclose(full, np.c_[want[:, :3], np.mod(want[:, 3], 360)], rtol=0, atol=1e-12)
    rng, vert, inten = onr.project(scans[4])
    i = int(np.flatnonzero((full[:, 0] == 4) & (full[:, 1] == 4))[0])
    np.testing.assert_array_equal(x[i, 0, :, :, 0], rng)
    np.testing.assert_allclose(
        x[i, 0, :, :, 1:], onr.normals(rng, vert), atol=1e-5
    )  # float32 cross products of near-parallel edges
    np.testing.assert_array_equal(np.load(seq_dir / "intensity/000004.npy"), inten)
    # train + validation: OverlapNet's rebalanced pairs, 10 % of them for validation.
    train = np.load(seq_dir / "ground_truth/train_set.npz", allow_pickle=True)["overlaps"]
    val = np.load(seq_dir / "ground_truth/validation_set.npz", allow_pickle=True)["overlaps"]
    both = np.concatenate([train, val])
    assert len(val) == int(len(both) * 0.1)
    counts = [((both[:, 2] >= a) & (both[:, 2] < a + 0.1)).sum() for a in np.arange(5) / 10]
    assert len(set(counts)) == 1 and counts[0] == ((full[:, 2] >= 0.4) & (full[:, 2] < 0.5)).sum()
    assert sorted(p.name for p in seq_dir.iterdir()) == ["depth", "ground_truth", "intensity", "normal"]


def test_cli_every_and_options(store, root, tmp_path):
    r = _cli("overlapnet", store, "--seq", "00", "--out", tmp_path, "--root", root, "--every", "4", "--height", "32")
    assert r.returncode == 0, r.stderr
    full = np.load(tmp_path / "00/ground_truth/ground_truth_overlap_yaw.npz", allow_pickle=True)["overlaps"]
    assert sorted(set(full[:, 0].tolist())) == [0, 4, 8] and len(full) == 3 * N
    assert np.load(tmp_path / "00/depth/000000.npy").shape == (32, 900)
    bad = _cli("overlapnet", store, "--seq", "00", "--out", tmp_path / "x", "--every", "2")
    assert bad.returncode == 2 and "--every" in bad.stderr and "--root" in bad.stderr
    bad = _cli("overlapnet", store, "--seq", "00", "--out", tmp_path / "x", "--root", root, "--fov-up", "-1")
    assert bad.returncode == 2 and "fov_up" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "x").exists()
