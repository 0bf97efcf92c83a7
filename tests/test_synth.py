"""xmodal-synth: ground truth by construction, sensor agreement, layout, ecosystem, determinism, bad input."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from kitti_xmodal.errors import InputError
from kitti_xmodal.geometry import invert_se3
from kitti_xmodal.readers import KittiOdometrySequence, load_odometry_calib, load_poses
from kitti_xmodal.synth import SynthError, build_world, generate, generate_towns
from kitti_xmodal.synth.routes import T_S_W
from kitti_xmodal.synth.scene import FACADE, GROUND, WALL, MeshBuilder, Scene
from kitti_xmodal.synth.sensors import LidarModel, cast_lidar, kitti_rig, render_camera

# conftest's `synth_root` is generate(root, seq="00", frames=60, seed=7): the same world, rebuilt here.
FIXTURE_ARGS = dict(seq="00", frames=60, seed=7)
W, H = 1241, 376


@pytest.fixture(scope="module")
def world():
    return build_world(**FIXTURE_ARGS)


def _cam2_from_p2(P2):
    """T_C2_C0 from P2 alone, written out independently of the code under test: x_C2 = x_C0 + K^-1 p4."""
    T = np.eye(4)
    T[:3, 3] = np.linalg.inv(P2[:, :3]) @ P2[:, 3]
    return T


def _read_calib_rows(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        out[key] = np.array([float(v) for v in rest.split()])
    return out


# --- ground truth by construction -------------------------------------------------------------


def _wall_scene(distance: float, reflectance: float = 0.5) -> Scene:
    b = MeshBuilder()
    wall = b.new_object(WALL, (0.7, 0.7, 0.7), (0, 0, 0, 0, 0, reflectance))
    b.add_box(wall, (distance + 0.5, 0.0), -50.0, (1.0, 400.0, 100.0))  # front face exactly at x = distance
    return Scene.from_builder(b)


def test_wall_at_known_distance_noiseless_returns_lie_on_it():
    D = 17.0
    model = LidarModel().noiseless()
    scan = cast_lidar(_wall_scene(D), np.eye(4), rng=None, model=model)
    pts = scan["points"]
    # The wall spans y = +-200 m at 17 m: every beam looking forward within atan(200/17) hits it,
    # i.e. all 64 beams over the forward half of the sweep (azimuth within +-85.1 deg).
    assert len(pts) > 64 * model.columns * 0.45
    np.testing.assert_allclose(pts[:, 0], D, atol=2e-4)
    # Closed form range along each beam: D / (cos(el) cos(az)).
    az = np.arctan2(pts[:, 1], pts[:, 0])
    el = np.arcsin(pts[:, 2] / np.linalg.norm(pts[:, :3], axis=1))
    np.testing.assert_allclose(np.linalg.norm(pts[:, :3], axis=1), D / (np.cos(el) * np.cos(az)), rtol=2e-5)
    # Reflectance: material 0.5 scaled by the incidence term 0.35 + 0.65 cos(theta), cos = cos(el) cos(az).
    expected = np.round(np.clip(0.5 * (0.35 + 0.65 * np.cos(el) * np.cos(az)), 0, 0.99) * 100) / 100
    np.testing.assert_allclose(pts[:, 3], expected, atol=0.0101)
    # Elevations: the 64 beams of the HDL-64E, +2 deg to -24.9 deg.
    assert np.degrees(el.max()) == pytest.approx(2.0, abs=0.05)
    assert np.degrees(el.min()) == pytest.approx(-24.9, abs=0.05)


def test_wall_at_known_distance_with_noise_and_dropout():
    D = 30.0
    model = LidarModel()
    scan = cast_lidar(_wall_scene(D), np.eye(4), rng=np.random.default_rng(3), model=model)
    x = scan["points"][:, 0].astype(np.float64)
    r = np.linalg.norm(scan["points"][:, :3], axis=1)
    err = (x - D) * r / x  # range error along the beam
    assert abs(np.median(err)) < 0.003
    assert np.std(err) == pytest.approx(model.range_noise, rel=0.1)
    # Dropout: about 1.5% of the forward beams go missing (no distance term: reflectance >= 0.2).
    forward = len(cast_lidar(_wall_scene(D), np.eye(4), rng=None, model=model.noiseless())["points"])
    assert 0.005 < 1 - len(x) / forward < 0.03


def _landmark_scene(X_S):
    b = MeshBuilder()
    ground = b.new_object(GROUND, (0.3, 0.3, 0.3))
    b.add_box(ground, (0.0, 0.0), -10.0, (400, 400, 10.0))  # ground top at z = 0
    mark = b.new_object(WALL, (1.0, 0.2, 0.1), (0, 0, 0, 0, 0, 0.9))
    # A thin square facing the camera (the camera looks along scene +x): its image centroid is the
    # projection of its centre.
    b.add_box(mark, (X_S[0], X_S[1]), X_S[2] - 0.15, (0.01, 0.3, 0.3))
    return Scene.from_builder(b), mark


def test_landmark_lands_on_its_pixel_through_P2_Tr():
    P, Tr = kitti_rig()
    # Camera 0 somewhere in the world, 1.65 m above the ground, KITTI world frame (y down).
    T_W_C0 = np.eye(4)
    T_W_C0[:3, 3] = [3.0, -1.65, 12.0]
    T_S_C0 = T_S_W @ T_W_C0
    X_S = T_S_C0[:3, 3] + np.array([9.0, 1.3, 0.4])  # 9 m ahead, a little left and up
    scene, mark = _landmark_scene(X_S)
    T_S_L = T_S_C0 @ Tr
    T_S_C2 = T_S_C0 @ invert_se3(_cam2_from_p2(P[2]))
    img = render_camera(scene, T_S_C2, P[2][:, :3])
    vs, us = np.nonzero(img["object"] == mark)
    assert len(us) > 100
    centroid = np.array([us.mean(), vs.mean()])
    X_L = invert_se3(T_S_L) @ np.r_[X_S, 1.0]
    x = P[2] @ Tr @ X_L
    # The square's edges snap to pixel centres, so its centroid is within half a pixel per axis.
    assert np.all(np.abs(centroid - x[:2] / x[2]) <= 0.5)
    # Camera 0's projection of the same point is ~5 px off: the check above can tell them apart.
    x0 = P[0] @ Tr @ X_L
    assert np.linalg.norm(centroid - x0[:2] / x0[2]) > 3.0
    # And the LiDAR sees the landmark where it is: its returns lie on the square's front face.
    scan = cast_lidar(scene, T_S_L, rng=None, model=LidarModel().noiseless())
    on = scan["points"][scan["object"] == mark, :3]
    assert len(on) > 0
    on_S = on @ T_S_L[:3, :3].T + T_S_L[:3, 3]
    np.testing.assert_allclose(on_S[:, 0], X_S[0] - 0.005, atol=1e-3)
    assert np.all(np.abs(on_S[:, 1] - X_S[1]) <= 0.151) and np.all(np.abs(on_S[:, 2] - X_S[2]) <= 0.151)


# --- the written sequence ---------------------------------------------------------------------


def test_layout(synth_root):
    seq = synth_root / "sequences" / "00"
    scans = sorted((seq / "velodyne").iterdir())
    images = sorted((seq / "image_2").iterdir())
    assert [p.name for p in scans] == [f"{i:06d}.bin" for i in range(60)]
    assert [p.name for p in images] == [f"{i:06d}.png" for i in range(60)]
    assert sorted(p.name for p in synth_root.iterdir()) == ["poses", "sequences"]  # no temp leftovers
    assert sorted(p.name for p in seq.iterdir()) == ["calib.txt", "image_2", "times.txt", "velodyne"]
    rows = _read_calib_rows(seq / "calib.txt")
    assert list(rows) == ["P0", "P1", "P2", "P3", "Tr"] and all(len(v) == 12 for v in rows.values())
    # KITTI-00's calibration, as published (P2's baseline offset 4.538225e+01, Tr's first entry).
    assert rows["P2"][3] == 4.538225e01 and rows["P2"][0] == 7.18856e02
    assert rows["Tr"][0] == pytest.approx(4.276802385584e-04, rel=1e-12)
    times = np.loadtxt(seq / "times.txt")
    np.testing.assert_allclose(times, 0.1 * np.arange(60), atol=1e-9)
    poses = load_poses(synth_root / "poses" / "00.txt")
    assert poses.shape == (60, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    pts = np.fromfile(scans[0], dtype=np.float32).reshape(-1, 4)
    assert 100_000 <= len(pts) <= 130_000
    assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1
    assert np.linalg.norm(pts[:, :3], axis=1).max() <= 120.1
    import cv2

    img = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8


def test_readers_load_the_output(synth_root):
    s = KittiOdometrySequence(synth_root, "00")  # includes the lower-laser-block check of every scan loaded
    assert len(s) == 60 and s.image_size == (H, W)
    for i in (0, 30, 59):
        assert len(s.load_scan(i)) > 100_000
    P, Tr = kitti_rig()
    np.testing.assert_allclose(s.calib.P2, P[2])
    np.testing.assert_allclose(s.calib.T_C0_L, Tr)


def test_route_revisits_places_in_the_opposite_direction(synth_root):
    T = load_poses(synth_root / "poses" / "00.txt")
    c = T[:, :3, 3]
    steps = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert 0.8 < np.median(steps) <= 1.0 + 1e-9 and steps.max() < 1.3
    fwd = T[:, :3, 2]  # camera z = driving direction
    revisits = [
        (i, j)
        for i in range(60)
        for j in range(i + 20, 60)
        if np.linalg.norm(c[i] - c[j]) < 5.0 and fwd[i] @ fwd[j] < -0.9
    ]
    assert len(revisits) >= 10
    # Camera height stays KITTI's: the world's y axis points down, the road is 1.65 m below.
    np.testing.assert_allclose(c[:, 1], 0.0, atol=0.02)


def test_pykitti_round_trip(synth_root):
    import pykitti

    d = pykitti.odometry(str(synth_root), "00")
    ours = load_odometry_calib(synth_root / "sequences" / "00" / "calib.txt")
    assert len(d.poses) == 60
    np.testing.assert_allclose(np.asarray(d.poses), load_poses(synth_root / "poses" / "00.txt"), atol=1e-12)
    np.testing.assert_allclose(d.calib.P_rect_20, ours.P2)
    np.testing.assert_allclose(d.calib.T_cam0_velo, ours.T_C0_L)
    # pykitti keeps only the x part of P2's offset (fx * tx = P2[0, 3]); the rotations agree exactly.
    np.testing.assert_allclose(d.calib.T_cam2_velo[:3, :3], ours.T_C2_L[:3, :3], atol=1e-12)
    tx = ours.P2[0, 3] / ours.P2[0, 0]
    np.testing.assert_allclose(d.calib.T_cam2_velo[:3, 3], ours.T_C0_L[:3, 3] + [tx, 0, 0], atol=1e-12)
    assert abs(ours.T_C2_L[0, 3] - d.calib.T_cam2_velo[0, 3]) < 0.01  # ours also has -cx*tz/fx
    velo = d.get_velo(7)
    np.testing.assert_array_equal(velo, KittiOdometrySequence(synth_root, "00").load_scan(7))
    assert np.asarray(d.get_cam2(7)).shape == (H, W, 3)


def _projection_agreement(points, point_object, image_object, image_distance, P, Tr):
    """Share of points whose pixel (through P · Tr) shows the same object at the same distance (10 cm)."""
    X = np.c_[points[:, :3].astype(np.float64), np.ones(len(points))] @ Tr.T
    x = X @ P.T
    z = x[:, 2]
    ok = z > 1.0
    u = np.floor(x[:, 0] / np.where(ok, z, 1) + 0.5).astype(int)
    v = np.floor(x[:, 1] / np.where(ok, z, 1) + 0.5).astype(int)
    ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
    centre = -np.linalg.solve(P[:, :3], P[:, 3])  # this projection's camera centre, C0 frame
    dist = np.linalg.norm(X[:, :3] - centre, axis=1)
    same_object = image_object[v[ok], u[ok]] == point_object[ok]
    same_depth = np.abs(image_distance[v[ok], u[ok]] - dist[ok]) < 0.1
    return int(ok.sum()), float(same_object.mean()), float(same_depth.mean())


@pytest.mark.parametrize("frame", [5, 40])
def test_lidar_and_camera_agree_through_written_calibration(synth_root, world, frame):
    s = KittiOdometrySequence(synth_root, "00")
    f = world.render(frame)
    # The rebuilt world reproduces the written frame exactly, so its object and depth buffers are
    # those of the written image.
    np.testing.assert_array_equal(f["points"], s.load_scan(frame))
    np.testing.assert_array_equal(f["rgb"], s.load_image(frame))
    calib = _read_calib_rows(synth_root / "sequences" / "00" / "calib.txt")
    P2, P0 = calib["P2"].reshape(3, 4), calib["P0"].reshape(3, 4)
    Tr = np.eye(4)
    Tr[:3] = calib["Tr"].reshape(3, 4)
    pts, obj = f["points"], f["point_object"]
    # Near, above-ground points: where a 6 cm camera offset is many pixels and changes what is seen
    # (the road itself looks the same when shifted sideways).
    near = (pts[:, 2] > -1.3) & (np.linalg.norm(pts[:, :3], axis=1) < 25)
    args = (f["image_object"], f["image_distance"])
    n, same_obj, same_depth = _projection_agreement(pts[near], obj[near], *args, P2, Tr)
    assert n > 500  # enough for the shares below to mean something (frame 5 sees a few hundred)
    assert same_obj > 0.95 and same_depth > 0.9
    n_all, same_obj_all, _ = _projection_agreement(pts, obj, *args, P2, Tr)
    assert n_all > 10_000 and same_obj_all > 0.95
    # Wrong conventions fail the same check: camera 0's projection, a transposed Tr rotation.
    _, _, depth_cam0 = _projection_agreement(pts[near], obj[near], *args, P0, Tr)
    assert depth_cam0 < 0.7
    TrT = Tr.copy()
    TrT[:3, :3] = Tr[:3, :3].T
    _, obj_t, depth_t = _projection_agreement(pts, obj, *args, P2, TrT)
    assert obj_t < 0.6 and depth_t < 0.1


def _overlap(a, b, T_W_a, T_W_b, perturb=np.eye(4)):
    """Share of b's above-ground points within 10 cm of a's, both moved into the world.

    Only points within 40 m count: further out the beams lie more than 10 cm apart, so even
    exact poses would not find a neighbour that close."""
    a = a[(a[:, 2] > -1.3) & (np.linalg.norm(a[:, :3], axis=1) < 40), :3]
    b = b[(b[:, 2] > -1.3) & (np.linalg.norm(b[:, :3], axis=1) < 40), :3]
    sel = np.random.default_rng(0).choice(len(b), min(4000, len(b)), replace=False)
    A = a @ T_W_a[:3, :3].T + T_W_a[:3, 3]
    Tb = T_W_b @ perturb
    B = b[sel] @ Tb[:3, :3].T + Tb[:3, 3]
    return float((cKDTree(A).query(B)[0] < 0.1).mean())


@pytest.mark.parametrize("i,j", [(3, 4), (20, 21), (44, 45)])
def test_poses_and_scans_agree(synth_root, i, j):
    s = KittiOdometrySequence(synth_root, "00")
    Tr = s.calib.T_C0_L
    T_W_L = s.poses_cam0 @ Tr  # LiDAR poses: T_W_C0 · Tr
    a, b = s.load_scan(i), s.load_scan(j)
    good = _overlap(a, b, T_W_L[i], T_W_L[j])
    assert good > 0.8
    shift = np.eye(4)
    shift[0, 3] = 0.5  # half a metre along the LiDAR's forward axis
    yaw = np.eye(4)
    yaw[:2, :2] = [[np.cos(0.05), -np.sin(0.05)], [np.sin(0.05), np.cos(0.05)]]
    for wrong in (
        _overlap(a, b, T_W_L[i], T_W_L[j], shift),
        _overlap(a, b, T_W_L[i], T_W_L[j], yaw),
        _overlap(a, b, T_W_L[i], s.poses_cam0[j] @ invert_se3(Tr)),
    ):
        assert wrong < good - 0.15


@pytest.mark.parametrize("frame", [5, 40])
def test_lidar_returns_lie_inside_the_stores_vertical_fov(world, frame):
    # The store drops returns outside the range image's window (data_spec.md §3.2); the synthetic
    # HDL-64E's beams (+2° ... -24.9°) lie inside it, so preparing a synthetic scan drops none.
    from kitti_xmodal.config import RangeConfig
    from kitti_xmodal.geometry import range_projection, spherical_project

    rc = RangeConfig()
    pts = world.render(frame)["points"][:, :3].copy()
    rows, _, _ = spherical_project(pts, rc.height, rc.width, rc.fov_up_deg, rc.fov_down_deg)
    assert len(pts) > 50_000 and (rows >= 0).all()
    el = np.degrees(np.arcsin(pts[:, 2] / np.linalg.norm(pts, axis=1)))
    assert el.max() < rc.fov_up_deg and el.min() > rc.fov_down_deg
    np.testing.assert_array_equal(
        range_projection(pts, rc.height, rc.width, rc.fov_up_deg, rc.fov_down_deg, rc.min_range, rc.max_range)[0],
        range_projection(pts, rc.height, rc.width, rc.fov_up_deg, rc.fov_down_deg, rc.min_range, rc.max_range, True)[0],
    )


def test_parked_cars_differ_between_passes(world):
    assert world.scene.epochs >= 2
    first, last = world.epoch(5), world.epoch(55)
    assert first != last  # frames 5 and 55 drive the same street in opposite directions

    def car_positions(e):
        d = world.scene.dynamic[e]
        return {tuple(np.round(world.scene.frames[o, :2], 1)) for o in np.unique(d.tri_object)}

    a, b = car_positions(first), car_positions(last)
    assert a and b and a != b


def test_determinism_byte_identical(tmp_path):
    def digest(root):
        return {
            str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))
            if p.is_file()
        }

    r1 = generate(tmp_path / "a", seq="03", frames=4, seed=11, progress=False)
    r2 = generate(tmp_path / "b", seq="03", frames=4, seed=11, progress=False, workers=2)  # processes too
    r3 = generate(tmp_path / "c", seq="03", frames=4, seed=12, progress=False)
    d1, d2, d3 = digest(r1), digest(r2), digest(r3)
    assert len(d1) == 4 * 2 + 3 and d1 == d2
    assert d1["sequences/03/image_2/000000.png"] != d3["sequences/03/image_2/000000.png"]
    assert d1["sequences/03/velodyne/000000.bin"] != d3["sequences/03/velodyne/000000.bin"]


def _digest(root):
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_towns_in_parallel_are_the_towns_written_alone(tmp_path):
    """generate_towns over two processes writes, file for file, what generate writes for each town
    on its own; a route file is followed as generate follows it."""
    n = 3
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = np.arange(n) * 2.0
    route = tmp_path / "route.txt"
    route.write_text("".join(" ".join(f"{v:.12e}" for v in t[:3].ravel()) + "\n" for t in T))
    towns = [
        {"seq": "00", "frames": 2, "seed": 5},
        {"seq": "01", "frames": None, "seed": 6, "trajectory": route},
    ]
    alone = tmp_path / "alone"
    for t in towns:
        generate(alone, **t, progress=False)
    together = generate_towns(tmp_path / "together", towns, workers=2, progress=False)
    d_alone, d_together = _digest(alone), _digest(together)
    assert len(d_alone) == (2 + 3) * 2 + 2 * 3 and d_alone == d_together


def test_towns_are_all_checked_before_any_is_written(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0\n")
    out = tmp_path / "out"
    good = {"seq": "00", "frames": 2, "seed": 1}
    with pytest.raises(InputError, match="bad.txt"):
        generate_towns(out, [good, {"seq": "01", "frames": None, "trajectory": bad}], workers=2, progress=False)
    with pytest.raises(SynthError, match="asked for twice"):
        generate_towns(out, [good, dict(good)], workers=2, progress=False)
    with pytest.raises(SynthError, match="unknown setting 'frame'"):
        generate_towns(out, [good, {"seq": "01", "frame": 2}], workers=2, progress=False)
    with pytest.raises(SynthError, match="workers"):
        generate_towns(out, [good], workers=0, progress=False)
    assert not out.exists()


def test_trajectory_is_followed_and_town_avoids_the_path(tmp_path):
    # A KITTI-style poses file that does not start at the identity, turning gently left.
    n = 12
    T = np.tile(np.eye(4), (n, 1, 1))
    yaw = np.radians(np.linspace(0, 30, n))
    T[:, :3, :3] = np.stack([[[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]] for a in -yaw])
    T[:, :3, 3] = np.c_[np.cumsum(-np.sin(yaw)), np.zeros(n), np.cumsum(np.cos(yaw))]
    offset = np.eye(4)
    offset[:3, 3] = [100.0, 2.0, -50.0]
    path = tmp_path / "traj.txt"
    path.write_text("".join(" ".join(f"{v:.12e}" for v in (offset @ t)[:3].ravel()) + "\n" for t in T))
    root = generate(tmp_path / "out", seq="05", frames=None, seed=1, trajectory=path, progress=False)
    written = load_poses(root / "poses" / "05.txt")
    assert len(written) == n
    np.testing.assert_allclose(written, invert_se3(T[0]) @ T, atol=1e-9)
    world = build_world(seq="05", frames=None, seed=1, trajectory=path)
    # Nothing but the ground comes near the volume the vehicle drives through.
    import open3d as o3d
    import open3d.core as o3c

    sc = world.scene
    for e in range(sc.epochs):
        parts = [sc.static, sc.dynamic[e]]
        V = np.concatenate([p.vertices for p in parts])
        offs = [0, len(parts[0].vertices)]
        Tri = np.concatenate([p.triangles.astype(np.int64) + o for p, o in zip(parts, offs)])
        objs = np.concatenate([p.tri_object for p in parts])
        solid = sc.kinds[objs] != GROUND
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3c.Tensor(V), o3c.Tensor(Tri[solid].astype(np.uint32)))
        T_S_C0 = world.T_S_W @ world.T_W_C0
        probe = np.concatenate([T_S_C0[:, :3, 3] + [0, 0, dz] for dz in (-1.2, -0.6, 0.0)]).astype(np.float32)
        assert rc.compute_distance(o3c.Tensor(probe)).numpy().min() > 1.5
    assert (sc.kinds == FACADE).sum() >= 4  # a town was built along it


def test_calib_is_byte_identical_to_kitti00(synth_root, kitti_odometry):
    ours = (synth_root / "sequences" / "00" / "calib.txt").read_bytes()
    assert ours == (kitti_odometry / "sequences" / "00" / "calib.txt").read_bytes()


def test_kitti00_trajectory_builds_a_town(kitti_odometry, tmp_path):
    world = build_world(seq="00", frames=120, seed=0, trajectory=kitti_odometry / "poses" / "00.txt")
    f = world.render(100)
    assert 90_000 < len(f["points"]) < 135_000
    assert (f["image_object"] >= 0).mean() > 0.5


# --- bad arguments ----------------------------------------------------------------------------


@pytest.mark.parametrize("frames", [0, -3])
def test_bad_frame_count(tmp_path, frames):
    with pytest.raises(SynthError, match="frames must be at least 1"):
        generate(tmp_path / "out", frames=frames, progress=False)
    assert not (tmp_path / "out").exists()


def test_output_is_a_file_or_below_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SynthError, match="not a folder"):
        generate(f, frames=2, progress=False)
    with pytest.raises(SynthError, match="is a file"):
        generate(f / "sub", frames=2, progress=False)
    assert f.read_text() == "x"


def test_non_empty_output_needs_overwrite(tmp_path):
    root = tmp_path / "out"
    root.mkdir()
    (root / "notes.txt").write_text("mine")
    with pytest.raises(SynthError, match="not empty"):
        generate(root, frames=2, progress=False)
    assert sorted(p.name for p in root.iterdir()) == ["notes.txt"]
    generate(root, frames=2, overwrite=True, progress=False)
    assert (root / "notes.txt").read_text() == "mine"  # only the sequence itself is replaced
    with pytest.raises(SynthError, match="already holds sequence 00"):
        generate(root, frames=3, progress=False)
    assert len(list((root / "sequences" / "00" / "velodyne").iterdir())) == 2
    generate(root, frames=3, overwrite=True, progress=False)
    assert len(list((root / "sequences" / "00" / "velodyne").iterdir())) == 3
    assert len(load_poses(root / "poses" / "00.txt")) == 3
    assert sorted(p.name for p in root.iterdir()) == ["notes.txt", "poses", "sequences"]


def test_another_sequence_beside_an_existing_one(tmp_path):
    root = generate(tmp_path / "kitti", seq="00", frames=2, progress=False)
    generate(root, seq="01", frames=3, progress=False)  # a KITTI root with other sequences is fine
    assert sorted(p.name for p in (root / "sequences").iterdir()) == ["00", "01"]
    assert len(load_poses(root / "poses" / "00.txt")) == 2 and len(load_poses(root / "poses" / "01.txt")) == 3


@pytest.mark.parametrize(
    "content,problem",
    [
        ("1 0 0 0 0 1 0 0 0 0 1\n", "has 11 numbers"),
        ("1 0 0 0 0 1 0 0 0 0 1 zero\n", "not a number"),
        ("", "empty"),
        ("2 0 0 0 0 1 0 0 0 0 1 0\n", "not a rigid transform"),
    ],
)
def test_malformed_trajectory(tmp_path, content, problem):
    path = tmp_path / "traj.txt"
    path.write_text(content)
    with pytest.raises(InputError, match=problem) as e:
        generate(tmp_path / "out", frames=None, trajectory=path, progress=False)
    assert str(path) in str(e.value)
    assert not (tmp_path / "out").exists()


def test_trajectory_shorter_than_frames(tmp_path):
    path = tmp_path / "traj.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 3)
    with pytest.raises(InputError, match="holds 3 poses, fewer than the 5 frames"):
        generate(tmp_path / "out", frames=5, trajectory=path, progress=False)
    assert not (tmp_path / "out").exists()


def test_failure_midway_leaves_nothing(tmp_path, monkeypatch):
    from kitti_xmodal.synth import writer

    real = writer.SynthWorld.render

    def failing(self, i):
        if i == 2:
            raise OSError(28, "No space left on device")
        return real(self, i)

    monkeypatch.setattr(writer.SynthWorld, "render", failing)
    with pytest.raises(SynthError, match="No space left"):
        generate(tmp_path / "new", frames=4, progress=False)
    assert not (tmp_path / "new").exists()
    # An existing sequence survives a failed --overwrite untouched.
    monkeypatch.setattr(writer.SynthWorld, "render", real)
    root = generate(tmp_path / "old", frames=2, progress=False)
    before = (root / "poses" / "00.txt").read_bytes()
    monkeypatch.setattr(writer.SynthWorld, "render", failing)
    with pytest.raises(SynthError):
        generate(root, frames=4, overwrite=True, progress=False)
    assert (root / "poses" / "00.txt").read_bytes() == before
    assert sorted(p.name for p in root.iterdir()) == ["poses", "sequences"]


# --- command line -----------------------------------------------------------------------------


def test_cli_help_and_errors(tmp_path):
    from typer.testing import CliRunner

    from kitti_xmodal.cli.synth import app

    runner = CliRunner()
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    for opt in ("--out", "--seq", "--frames", "--seed", "--trajectory", "--overwrite", "KITTI"):
        assert opt in res.output
    res = runner.invoke(app, ["--out", str(tmp_path / "o"), "--frames", "0"])
    assert res.exit_code == 2 and "frames must be at least 1" in res.output
    assert not (tmp_path / "o").exists()
    res = runner.invoke(app, ["--out", str(tmp_path / "o"), "--frames", "2", "--seq", "04"])
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "o" / "sequences" / "04" / "image_2").iterdir())) == 2


def test_scene_pickles_without_its_ray_casters(world):
    import pickle

    world.scene.caster(0)  # an open3d RaycastingScene is cached now; it cannot be pickled
    clone = pickle.loads(pickle.dumps(world.scene))
    T = world.T_S_L(3)
    a = cast_lidar(world.scene, T, rng=None, model=LidarModel().noiseless(), epoch=0)
    b = cast_lidar(clone, T, rng=None, model=LidarModel().noiseless(), epoch=0)
    np.testing.assert_array_equal(a["points"], b["points"])


# --- the street goes on past a U-turn ---------------------------------------------------------


def _out_and_back(straight: float, radius: float, arc_step: float = 0.4) -> np.ndarray:
    """Ground path (N, 3), scene frame: +x for ``straight`` m, a left half circle, back along -x."""
    out = np.c_[np.arange(0.0, straight + 1e-9, 1.0), np.zeros(int(straight) + 1)]
    a = np.arange(arc_step / radius, np.pi, arc_step / radius)
    arc = np.c_[straight + radius * np.sin(a), radius - radius * np.cos(a)]
    back = np.c_[np.arange(straight, -1e-9, -1.0), np.full(int(straight) + 1, 2 * radius)]
    return np.c_[np.vstack([out, arc, back]), np.zeros(len(out) + len(arc) + len(back))]


def test_turnarounds_finds_a_u_turn_and_no_corner():
    from kitti_xmodal.synth.routes import turnarounds

    g = _out_and_back(30.0, 1.75)  # samples 0-30 out, 31-43 the half circle, 44- back
    # Headings point 0.5 m ahead: sample 29 (x = 29) is the last one still heading +x (sample 30's
    # chord reaches into the turn, 13° off); the turn's last sample (a = 2.97 rad) already heads
    # -x to within 3° because its chord skips sample 44, 0.3 m away, for sample 45.
    assert turnarounds(g) == [(29, 43)]
    # Standing still (a thousand samples of millimetre jitter) on the straight is not a turn.
    rng = np.random.default_rng(0)
    still = np.vstack([g[:16], g[15] + rng.normal(scale=0.003, size=(1000, 3)), g[16:]])
    assert turnarounds(still) == [(29 + 1000, 43 + 1000)]
    # A right-angle corner, an S-bend and a straight are not turnarounds.
    corner = np.c_[np.r_[np.arange(30.0), np.full(30, 29.0)], np.r_[np.zeros(30), -np.arange(30.0)], np.zeros(60)]
    s = np.linspace(0, 60, 61)
    s_bend = np.c_[s, 6 * np.sin(s / 10), np.zeros_like(s)]
    assert turnarounds(corner) == turnarounds(s_bend) == turnarounds(g[:31]) == []
    # A wide loop that comes back 40 m to the side is a block, not a U-turn.
    assert turnarounds(_out_and_back(30.0, 20.0)) == []


def test_real_kitti_routes_have_no_u_turns(kitti_odometry):
    """KITTI odometry 00-10 never turn round; 07 and others stand at lights for hundreds of frames,
    which a heading from one pose to the next would read as turning back and forth."""
    from kitti_xmodal.synth.routes import load_trajectory, scene_frame_poses, turnarounds

    for seq in [f"{i:02d}" for i in range(11)]:
        _, g = scene_frame_poses(load_trajectory(kitti_odometry / "poses" / f"{seq}.txt", None))
        assert turnarounds(g) == [], seq


def test_extend_path_continues_both_lanes_past_a_u_turn():
    from kitti_xmodal.synth.routes import extend_path

    g = _out_and_back(30.0, 1.75)
    e = extend_path(g, length=100.0)
    # In order: 100 m before the start, the way out up to the turn's entry (sample 29), 100 m on
    # in the way-out lane, 100 m back in the return lane (from the turn's exit, sample 43), the
    # turn, the way back, 100 m past the end.
    assert len(e) == 100 + 30 + 100 + 100 + (len(g) - 30) + 100
    np.testing.assert_allclose(e[:100, :2], np.c_[-np.arange(100, 0, -1), np.zeros(100)], atol=1e-9)
    np.testing.assert_allclose(e[100:130], g[:30])
    np.testing.assert_allclose(e[130:230, :2], np.c_[29.0 + np.arange(1, 101), np.zeros(100)], atol=1e-9)
    np.testing.assert_allclose(e[230:330, :2], g[43, :2] + np.c_[np.arange(100, 0, -1), np.zeros(100)], atol=1e-9)
    assert abs(g[43, 1] - 3.5) < 0.05  # the return lane
    np.testing.assert_allclose(e[330:-100], g[30:])


def test_town_goes_on_past_the_u_turn(world):
    """The fixture route turns round after ~21 m: ahead of the turn there is road and there are houses."""
    from kitti_xmodal.synth.routes import scene_frame_poses, turnarounds
    from kitti_xmodal.synth.scene import ROAD_HALF_WIDTH

    _, g = scene_frame_poses(world.T_W_C0)
    ((entry, _),) = turnarounds(g)
    ahead = g[entry, :2] - g[entry - 1, :2]
    ahead /= np.linalg.norm(ahead)
    p = g[entry, :2] + np.arange(10.0, 91.0, 10.0)[:, None] * ahead
    lateral, _ = world.scene.ground.lookup(p)
    np.testing.assert_allclose(lateral, 0.0, atol=0.05)  # the way-out lane goes on: asphalt ahead
    left = np.array([-ahead[1], ahead[0]])
    lateral, _ = world.scene.ground.lookup(p + (ROAD_HALF_WIDTH - 1.0 + 1.75) * left)
    assert np.all(np.abs(lateral) < ROAD_HALF_WIDTH)  # and so does the return lane, 3.5 m to the left
    sc = world.scene
    facades = np.nonzero(sc.kinds == FACADE)[0]
    beyond = (sc.frames[facades, :2] - g[entry, :2]) @ ahead
    assert (beyond > 40.0).sum() >= 3  # past anything a house beside the turn itself could reach
