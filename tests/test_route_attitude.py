"""`with_attitude`: hills, body roll and pitch laid over a level route, checked against the pose
geometry itself (KITTI's camera axes: x right, y down, z forward; W's y axis points down)."""

from __future__ import annotations

import numpy as np
import pytest

from kitti_xmodal.synth.routes import default_route, drive_route, with_attitude


def _horizontal(T):
    """(x, z) positions and unit horizontal headings of the camera's forward axis, in W."""
    pos = T[:, [0, 2], 3]
    fwd = T[:, [0, 2], 2]
    return pos, fwd / np.linalg.norm(fwd, axis=1, keepdims=True)


def _roll_pitch(T):
    """Roll (camera x out of the horizontal plane) and pitch (camera z above it), radians; up is -y."""
    return np.arcsin(-T[:, 1, 0]), np.arcsin(-T[:, 1, 2])


def test_zero_attitude_is_the_route_itself():
    T = drive_route(120, seed=3)
    np.testing.assert_array_equal(with_attitude(T, 5, 0.0), T)


def test_negative_attitude_is_refused():
    with pytest.raises(ValueError, match="attitude"):
        with_attitude(default_route(60), 1, -1.0)


@pytest.mark.parametrize("route", ["drive", "default"])
def test_path_and_heading_stay_and_the_first_pose_is_level(route):
    T = drive_route(400, seed=4) if route == "drive" else default_route(200)
    A = with_attitude(T, 8, 2.5)
    np.testing.assert_allclose(A[0], np.eye(4), atol=1e-12)
    pos_t, fwd_t = _horizontal(T)
    pos_a, fwd_a = _horizontal(A)
    np.testing.assert_allclose(pos_a, pos_t, atol=1e-9)
    np.testing.assert_allclose(fwd_a, fwd_t, atol=1e-9)
    # still rotations: orthonormal, right-handed
    R = A[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_roll_and_pitch_are_of_the_asked_size():
    """Over long drives and several seeds the roll's spread is about ``attitude`` and the pitch's
    about sqrt(1 + 1/4) of it (grade plus half as much body pitch), as on real KITTI drives."""
    att = 2.0
    rolls, pitches = [], []
    for seed in range(6):
        A = with_attitude(drive_route(1500, seed=seed), seed, att)
        r, p = _roll_pitch(A)
        rolls.append(np.degrees(r).std())
        pitches.append(np.degrees(p).std())
    assert 0.6 * att < np.mean(rolls) < 1.4 * att
    assert 0.6 * att * np.sqrt(1.25) < np.mean(pitches) < 1.4 * att * np.sqrt(1.25)


def test_the_car_climbs_where_it_points_up():
    """The height comes from the road grade, which is most of the pitch: over 10 m the climb's
    angle follows the camera's mean pitch there."""
    A = with_attitude(drive_route(1500, seed=2, step=1.0), 9, 3.0)
    up = -A[:, 1, 3]  # W's y points down
    _, pitch = _roll_pitch(A)
    k = 10  # frames, 10 m at 1 m a frame
    climb = np.arctan2(up[k:] - up[:-k], np.linalg.norm(A[k:, [0, 2], 3] - A[:-k, [0, 2], 3], axis=1))
    mean_pitch = np.array([pitch[i : i + k + 1].mean() for i in range(len(pitch) - k)])
    assert np.corrcoef(climb, mean_pitch)[0, 1] > 0.8
    assert np.ptp(up) > 5.0  # there are hills


def test_same_seed_same_attitude_other_seed_other():
    T = drive_route(300, seed=1)
    np.testing.assert_array_equal(with_attitude(T, 7, 2.0), with_attitude(T, 7, 2.0))
    assert not np.allclose(with_attitude(T, 7, 2.0), with_attitude(T, 8, 2.0))


def test_a_place_driven_twice_is_met_at_the_same_height():
    """Heights are a function of the place, not of the distance driven: out along a straight and
    back along the same line, the camera is at the same height wherever it passes twice."""
    n = 101
    T = np.tile(np.eye(4), (2 * n, 1, 1))
    T[:n, 2, 3] = np.arange(n)  # forward along z, 1 m a frame
    T[n:, 2, 3] = np.arange(n)[::-1]
    T[n:, :3, :3] = np.diag([-1.0, 1.0, -1.0])  # turned round (a rotation by 180° about y)
    A = with_attitude(T, 4, 3.0)
    up = -A[:, 1, 3]
    np.testing.assert_allclose(up[n:], up[:n][::-1], atol=1e-9)
    assert np.ptp(up) > 0.5
