"""The compiled hit, material and light kernels against the whole-array NumPy formulation they replace."""

from __future__ import annotations

import numpy as np
import pytest

from kitti_xmodal.synth import build_world
from kitti_xmodal.synth.scene import CAR_BODY, CAR_GLASS, FACADE, FOLIAGE, GROUND, KIND_NAMES, WALL, MeshBuilder, Scene
from kitti_xmodal.synth.sensors import Appearance, LidarModel, cast, pixel_rays, render_camera, rotate, surface
from kitti_xmodal.synth.shading import _hash2, _hash3, ray_array
from kitti_xmodal.synth.shading import _value_noise as value_noise_kernel
from kitti_xmodal.testing.synth_shading_reference import (
    _hash,
    _value_noise,
    cast_reference,
    render_camera_reference,
    surface_reference,
)

FRAMES = (3, 31, 58)  # the way out, the U-turn, the way back of conftest's 60-frame town


@pytest.fixture(scope="module")
def world():
    return build_world(seq="00", frames=60, seed=7)


def _camera_hits(world, i, reference=False):
    T = world.T_S_C2(i)
    d_S = rotate(T[:3, :3], pixel_rays(world.K)).astype(np.float32)
    return (cast_reference if reference else cast)(world.scene, T[:3, 3], d_S, world.epoch(i))


def _lidar_hits(world, i, reference=False):
    T = world.T_S_L(i)
    d_S = rotate(T[:3, :3], LidarModel().directions())
    return (cast_reference if reference else cast)(world.scene, T[:3, 3], d_S, world.epoch(i))


def test_hash_and_value_noise_match_numpy():
    rng = np.random.default_rng(0)
    a, b, c = (rng.integers(-(2**40), 2**40, 500) for _ in range(3))
    a[:3], b[:3] = [0, -1, 2**32 + 5], [-(2**33), 7, -3]  # wrap-around and negative cells
    for salt in (0, 3, 7, 0xFFFF):
        np.testing.assert_array_equal([_hash2(x, y, salt) for x, y in zip(a, b)], _hash(a, b, salt=salt))
        np.testing.assert_array_equal([_hash3(x, y, z, salt) for x, y, z in zip(a, b, c)], _hash(a, b, c, salt=salt))
    x, y = (rng.uniform(-500, 500, 2000).astype(np.float32) for _ in range(2))
    for scale, salt in ((6.0, 11), (3.0, 21), (0.5, 22)):
        got = [value_noise_kernel(u, v, scale, salt) for u, v in zip(x, y)]
        np.testing.assert_array_equal(got, _value_noise(x, y, scale, salt))


@pytest.mark.parametrize("i", FRAMES)
def test_cast_keeps_the_hits_of_the_numpy_compaction(world, i):
    got, want = _camera_hits(world, i), _camera_hits(world, i, reference=True)
    assert got["count"] == want["count"] and 0 < len(want["index"]) < want["count"]  # sky and hits both present
    for key in ("index", "t", "object", "normal", "point"):
        assert got[key].dtype == want[key].dtype, key
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


def test_materials_match_numpy_on_every_kind(world):
    """Camera and LiDAR hits of three frames: albedo, reflectance and glass bit for bit."""
    seen = set()
    for i in FRAMES:
        for hits in (_camera_hits(world, i), _lidar_hits(world, i)):
            for app in (world.appearance, None):
                got, want = surface(world.scene, hits, app), surface_reference(world.scene, hits, app)
                for g, w, name in zip(got, want, ("albedo", "reflectance", "glass")):
                    assert g.dtype == w.dtype, name
                    np.testing.assert_array_equal(g, w, err_msg=f"frame {i}: {name}")
            seen |= set(world.scene.kinds[hits["object"]].tolist())
    # The town's street rules (road, marks, sidewalk, kerb, grass) and facades ran on real layouts;
    # the kinds this route lacks are covered by the hand-built ring below.
    assert {GROUND, FACADE, FOLIAGE, CAR_BODY, CAR_GLASS} <= seen


def test_materials_of_every_kind_without_a_ground_map():
    """A hand-built ring of one box per kind around the sensor, on a ground slab and with no
    ground map (plain asphalt): every branch of the material rules, fence slats and car
    wheels included, against NumPy."""
    b = MeshBuilder()
    floor = b.new_object(GROUND, (0.3, 0.3, 0.3), (0, 0, 0, 0, 0, 0.2))
    b.add_box(floor, (0.0, 0.0), -2.5, (200.0, 200.0, 0.5))
    kinds = [k for k in range(len(KIND_NAMES)) if k != GROUND]
    for n, kind in enumerate(kinds):
        az = 2 * np.pi * n / len(kinds)
        c, yaw = (10 * np.cos(az), 10 * np.sin(az)), az + 0.3
        # Facade pattern: storey 3 m, bay 2 m, window 0.8 x 0.5 of the bay and storey, a shop front.
        params = (3.0, 2.0, 0.8, 0.5, 1.0, 0.4, 0.25, 0.6)
        obj = b.new_object(kind, (0.6, 0.5, 0.4), params, frame=(*c, yaw, -2.0))
        b.add_box(obj, c, -2.0, (3.0, 4.0, 12.0), yaw=yaw)
    scene = Scene.from_builder(b)
    assert scene.ground is None
    hits = cast(scene, np.zeros(3), LidarModel().directions())
    assert set(scene.kinds[hits["object"]].tolist()) == set(range(len(KIND_NAMES)))
    for app in (None, Appearance.random(np.random.default_rng(2))):
        got, want = surface(scene, hits, app), surface_reference(scene, hits, app)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
    albedo, _, glass = got
    assert glass.any() and (albedo == np.float32(0.04)).all(axis=1).any()  # windows and wheels were hit


@pytest.mark.parametrize("i, noisy", [(3, False), (31, True), (58, True)])
def test_render_camera_matches_numpy(world, i, noisy):
    """Same objects and distances; the colour may differ by one grey level where float32 exp or
    pow round the last bit differently from NumPy's, on a handful of the 1.4M values."""
    kw = dict(appearance=world.appearance, epoch=world.epoch(i), rays=pixel_rays(world.K))
    got = render_camera(world.scene, world.T_S_C2(i), world.K, rng=np.random.default_rng(5) if noisy else None, **kw)
    want = render_camera_reference(
        world.scene, world.T_S_C2(i), world.K, rng=np.random.default_rng(5) if noisy else None, **kw
    )
    np.testing.assert_array_equal(got["object"], want["object"])
    np.testing.assert_array_equal(got["distance"], want["distance"])
    diff = np.abs(got["rgb"].astype(int) - want["rgb"])
    assert diff.max() <= 1 and np.count_nonzero(diff) <= 1e-4 * diff.size, (diff.max(), np.count_nonzero(diff))
    assert (got["object"] < 0).any() and (got["object"] >= 0).any()  # sky and scene both shaded


def test_sky_only_image_matches_numpy():
    b = MeshBuilder()
    wall = b.new_object(WALL, (0.7, 0.6, 0.5), (0, 0, 0, 0, 0, 0.5))
    b.add_box(wall, (0.0, -500.0), -50.0, (1.0, 1.0, 1.0))  # behind the camera: nothing in view
    scene = Scene.from_builder(b)
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # camera z (forward) along scene +x
    app = Appearance.random(np.random.default_rng(4))
    got = render_camera(scene, T, K, app, width=80, height=60)
    want = render_camera_reference(scene, T, K, app, width=80, height=60)
    assert (got["object"] == -1).all()
    assert np.abs(got["rgb"].astype(int) - want["rgb"]).max() <= 1


def test_ray_array_is_the_rotated_directions_rounded_once():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    d = rng.standard_normal((1000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origin = np.array([12.3456789, -7.1, 1.65])
    rays = ray_array(origin, q, d)
    assert rays.dtype == np.float32 and rays.shape == (1000, 6)
    np.testing.assert_array_equal(rays[:, 3:], (d @ q.T).astype(np.float32))
    np.testing.assert_array_equal(rays[:, :3], np.broadcast_to(origin.astype(np.float32), (1000, 3)))


def test_ground_lookup_on_a_straight_street():
    """A path along +x from (10, 5): a point's lateral offset is its y - 5 (left positive) and its
    along-path coordinate x - 10, also where the raster clamps points beyond its margin."""
    from kitti_xmodal.synth.scene import build_ground_map

    path = np.stack([np.linspace(10, 110, 201), np.full(201, 5.0), np.zeros(201)], axis=1)
    gm = build_ground_map(path, margin=20.0)
    rng = np.random.default_rng(0)
    xy = np.stack([rng.uniform(12, 108, 500), rng.uniform(-12, 22, 500)], axis=1)
    xy[:3] = [[50.0, 60.0], [50.0, -40.0], [60.0, 5.0]]  # 55 m and 45 m to the side: clamped cells
    lat, along = gm.lookup(xy.astype(np.float32))
    np.testing.assert_allclose(lat, np.float32(xy[:, 1]) - 5.0, atol=1e-9)
    np.testing.assert_allclose(along, np.float32(xy[:, 0]) - 10.0, atol=1e-9)
