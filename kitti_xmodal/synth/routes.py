"""Driven routes: the default route with revisits, or a KITTI poses file, as T_W_C0 poses.

Frames: W is KITTI's world (camera 0 at frame 0; x right, y down, z forward); S is the z-up scene
frame the town is built in, with ``p_S = R_S_W p_W`` (forward -> +x, left -> +y, up -> +z).

The town is built along `extend_path` of the driven path, not the path itself: a town that ended
where the car turned round would show every frame before a U-turn a field at the end of the road,
and a model trained on such frames learns dead ends (docs/experiments.md, E6).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.transforms import invert_se3
from ..readers.kitti import load_poses
from .sensors import CAMERA_HEIGHT

R_S_W = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_S_W = np.eye(4)
T_S_W[:3, :3] = R_S_W

LANE = 3.5  # m between the two directions' lanes: the return pass drives the other lane
UTURN_RADIUS = LANE / 2
CORNER_RADIUS = 8.0


def _segments(frames: int) -> list[tuple]:
    """Plan of ("line", length) / ("arc", radius, signed angle) pieces long enough for ``frames``.

    Short sequences: out, U-turn, back past the start (every place seen twice, opposite ways).
    Long ones first drive a block (right turns) back onto the first street, which they then
    drive again in the same direction, before the U-turn brings them back the other way.
    """
    uturn = ("arc", UTURN_RADIUS, np.pi)
    uturn_frames = int(np.ceil(np.pi * UTURN_RADIUS / 0.4))
    L1, L2 = 100.0, 70.0
    loop = [
        ("line", L1),
        ("arc", CORNER_RADIUS, -np.pi / 2),
        ("line", L2),
        ("arc", CORNER_RADIUS, -np.pi / 2),
        ("line", L1),
        ("arc", CORNER_RADIUS, -np.pi / 2),
        ("line", L2),
        ("arc", CORNER_RADIUS, -np.pi / 2),
    ]
    loop_frames = 2 * L1 + 2 * L2 + int(np.ceil(4 * (np.pi / 2 * CORNER_RADIUS) / 0.8))
    if frames >= loop_frames + uturn_frames + 2 * (L1 + 20):
        rest = frames - loop_frames - uturn_frames
        return loop + [("line", max(L1 + 10, 0.45 * rest)), uturn, ("line", 1e9)]
    out = max(4.0, 0.45 * (frames - uturn_frames))
    return [("line", out), uturn, ("line", 1e9)]


def _step(kind: str, radius: float) -> float:
    """Metres per frame: about 1 m (10 m/s at 10 Hz) on straights, slower in tight turns."""
    return 1.0 if kind == "line" else float(np.clip(radius / 10.0, 0.4, 1.0))


def default_route(frames: int) -> np.ndarray:
    """(frames, 4, 4) T_W_C0 of the default route; the first pose is the identity."""
    if frames <= 0:
        raise ValueError(f"frames must be positive, got {frames}")
    return _drive(_segments(frames), frames, _step)


def drive_route(frames: int, seed: int, step: float = 2.0) -> np.ndarray:
    """(frames, 4, 4) T_W_C0 of a one-way drive through a town: straights of 25-60 m joined by
    left and right turns (90° corners of radius 10-20 m, or gentle 20-40° bends), ``step`` m a frame.

    Every frame shows another stretch of street, so ``frames`` frames hold about ``frames · step / 10``
    distinct 10 m places, where the default route's out-and-back pass at 1 m a frame holds a
    fifth of that. Neighbours ``step`` m apart stay positives (τd+ = 3 m) for steps up to 3 m.
    The turns' signs alternate more often than not, so the drive zigzags across the map
    instead of circling back onto itself. The same seed gives the same route.
    """
    if frames <= 0:
        raise ValueError(f"frames must be positive, got {frames}")
    if not 0 < step <= 3.0:
        raise ValueError(f"step must be in (0, 3] m so that neighbouring frames stay positives, got {step}")
    rng = np.random.default_rng([seed, 7])
    segs, length, sign = [], 0.0, 1.0
    while length < frames * step + 50:
        line = float(rng.uniform(25, 60))
        segs.append(("line", line))
        sign = -sign if rng.random() < 0.7 else sign
        if rng.random() < 0.6:
            r, a = float(rng.uniform(10, 20)), np.pi / 2
        else:
            r, a = float(rng.uniform(30, 60)), float(np.radians(rng.uniform(20, 40)))
        segs.append(("arc", r, sign * a))
        length += line + r * a
    return _drive(segs, frames, lambda kind, radius: step)


def _drive(segments, frames: int, step_of) -> np.ndarray:
    """Poses along ("line", length) / ("arc", radius, signed angle) pieces, ``step_of(kind, radius)`` m a frame."""
    xy, yaw = np.array([0.0, -LANE / 2]), 0.0
    out = []
    for seg in segments:
        kind = seg[0]
        ds = step_of(kind, seg[1] if kind == "arc" else 0.0)
        length = seg[1] if kind == "line" else abs(seg[2]) * seg[1]
        s = 0.0
        while s < length - 1e-9 and len(out) < frames:
            out.append((xy.copy(), yaw))
            s_new = min(s + ds, length)
            if kind == "line":
                xy = xy + (s_new - s) * np.array([np.cos(yaw), np.sin(yaw)])
            else:
                r, sign = seg[1], np.sign(seg[2])
                centre = xy + sign * r * np.array([-np.sin(yaw), np.cos(yaw)])
                yaw = yaw + sign * (s_new - s) / r
                xy = centre - sign * r * np.array([-np.sin(yaw), np.cos(yaw)])
            s = s_new
        if len(out) >= frames:
            break
    i = np.arange(frames)
    # A little body roll and pitch, so poses are not pure yaw rotations and every axis of the
    # pose convention is exercised.
    roll = np.radians(0.3) * np.sin(i / 7.3)
    pitch = np.radians(0.3) * np.sin(i / 11.1)  # zero at frame 0: W stays level
    T_S_C0 = np.tile(np.eye(4), (frames, 1, 1))
    for k, ((p, psi), r, th) in enumerate(zip(out, roll, pitch)):
        T_S_C0[k, :3, :3] = _rot_z(psi) @ _rot_y(-th) @ _rot_x(r) @ R_S_W
        T_S_C0[k, :3, 3] = [p[0], p[1], CAMERA_HEIGHT]
    T_W_C0 = invert_se3(T_S_C0[0]) @ T_S_C0  # rebased: first pose = identity
    return T_W_C0


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def load_trajectory(path: str | Path, frames: int | None) -> np.ndarray:
    """First ``frames`` poses (all if None) of a KITTI poses file, rebased so the first is the identity."""
    T = load_poses(path)  # names the file and the line on any malformed input
    if frames is not None and frames > len(T):
        raise InputError(path, f"holds {len(T)} poses, fewer than the {frames} frames asked for")
    T = T[: frames or len(T)]
    return invert_se3(T[0]) @ T


def scene_frame_poses(T_W_C0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_S_W (4, 4), ground points (N, 3) in S): where the road is under each camera-0 pose.

    The scene frame is W rotated to z-up around the first camera, so for any trajectory the town
    is built level with the first frame's camera; the road lies CAMERA_HEIGHT below each camera
    along that camera's own down axis (its y axis).
    """
    T_S_C0 = T_S_W @ T_W_C0
    ground = T_S_C0[:, :3, 3] + CAMERA_HEIGHT * T_S_C0[:, :3, 1]
    return T_S_W.copy(), ground


def _headings(g: np.ndarray, chord: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(unit xy heading at each sample, arclength at each sample).

    The heading at sample k points to the first later sample at least ``chord`` metres away, not
    to the next sample: a car standing at a light jitters by millimetres, and those steps point
    anywhere (real KITTI poses stand still for hundreds of frames). Samples with nothing that far
    ahead keep the last heading.
    """
    xy = g[:, :2]
    h = np.zeros_like(xy)
    last, j = np.array([1.0, 0.0]), 1
    for k in range(len(xy)):  # one pass with a forward pointer: the first sample `chord` away is never behind
        j = max(j, k + 1)
        while j < len(xy) and np.hypot(*(xy[j] - xy[k])) < chord:
            j += 1
        if j < len(xy):
            d = xy[j] - xy[k]
            last = d / np.linalg.norm(d)
        h[k] = last
    return h, np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]


def turnarounds(
    ground: np.ndarray, within: float = 30.0, width: float = 12.0, headings: tuple[np.ndarray, np.ndarray] | None = None
) -> list[tuple[int, int]]:
    """(entry, exit) sample indices of every U-turn of a driven path in the scene frame.

    A U-turn is where the heading reverses (to within 18°) over at most ``within`` metres of path
    and comes back at most ``width`` metres to the side of the way in. ``entry`` is the last
    sample still heading the old way (within 3°), ``exit`` the first heading back. A street does
    not end where a car turns round on it, so the town is built on past these points (see
    `extend_path`). Headings come from `_headings`, so standing still is not turning; pass
    ``headings`` = `_headings(ground)` where they are at hand already.
    """
    g = np.asarray(ground, dtype=np.float64)
    if len(g) < 3:
        return []
    h, arc = _headings(g) if headings is None else headings
    cos3 = np.cos(np.radians(3))
    out, i = [], 0
    while i < len(g):
        # arc never decreases: the samples after i within `within` metres are one index range
        ahead = np.arange(np.searchsorted(arc, arc[i], "right"), np.searchsorted(arc, arc[i] + within, "right"))
        d = g[ahead, :2] - g[i, :2]
        lateral = np.abs(h[i, 0] * d[:, 1] - h[i, 1] * d[:, 0])
        rev = ahead[(h[ahead] @ h[i] < -0.95) & (lateral <= width)]
        if not len(rev):
            i += 1
            continue
        entry = i
        while entry + 1 < len(g) and h[entry + 1] @ h[i] > cos3:
            entry += 1
        exit_ = int(rev[0])
        while exit_ + 1 < len(g) and h[exit_] @ h[i] > -cos3 and arc[exit_ + 1] - arc[entry] <= within:
            exit_ += 1
        out.append((entry, exit_))
        i = exit_ + 1
    return out


def extend_path(ground: np.ndarray, length: float = 100.0, step: float = 1.0) -> np.ndarray:
    """Ground path continued straight for ``length`` m before its start, after its end and past
    every U-turn (`turnarounds`), in an order that the town builder can walk.

    The town is built along this longer road, so that the first and last frames, and the frames
    before a U-turn, look down a street of houses instead of at the edge of the world. Past a
    U-turn the road goes on in both lanes: out along the entry lane, back along the exit lane,
    then the turn itself.
    """
    g = np.asarray(ground, dtype=np.float64)

    def direction(a, b):
        for k in range(1, len(g)):
            d = g[b(k)] - g[a]
            if np.linalg.norm(d[:2]) > 0.5:
                return d / np.linalg.norm(d[:2])
        return np.array([1.0, 0.0, 0.0])

    s = np.arange(1, int(length / step) + 1)[:, None] * step
    back = direction(0, lambda k: k)
    fwd = direction(len(g) - 1, lambda k: len(g) - 1 - k)
    back[2] = fwd[2] = 0.0  # level extensions: they only carry the town, nobody drives them
    pieces, start = [(g[0] - s * back)[::-1]], 0
    h, arc = _headings(g)
    for entry, exit_ in turnarounds(g, headings=(h, arc)):
        ahead = np.r_[h[entry], 0.0]
        pieces += [g[start : entry + 1], g[entry] + s * ahead, (g[exit_] + s * ahead)[::-1]]
        start = entry + 1
    pieces += [g[start:], g[-1] - s * fwd]
    return np.concatenate(pieces)


def _smooth_signal(s: np.ndarray, rng: np.random.Generator, std: float, wavelengths: tuple[float, float]) -> np.ndarray:
    """A smooth random signal over arc length ``s`` (m): four sinusoids of wavelengths drawn in
    ``wavelengths``, random phases, of standard deviation about ``std``, zero at s = 0."""
    lam = rng.uniform(*wavelengths, 4)
    phase = rng.uniform(0, 2 * np.pi, 4)
    # each sin(.) - sin(phase) has variance 1/2 + sin²(phase), 1 on average over the phases: four
    # of them sum to variance 4
    return std * (np.sin(2 * np.pi * s[:, None] / lam + phase) - np.sin(phase)).sum(1) / 2.0


class _Hills:
    """A smooth random height field H(x, y) over the scene's ground plane: four plane waves of
    wavelengths 80-400 m in random directions. Each wave's amplitude is set so that its slope along
    a random heading has variance ``grade``² / 4, so the road's grade along any drive has a
    standard deviation of about ``grade`` radians."""

    def __init__(self, rng: np.random.Generator, grade: float):
        self.lam = rng.uniform(80.0, 400.0, 4)
        ang = rng.uniform(0, 2 * np.pi, 4)
        self.dirs = np.stack([np.cos(ang), np.sin(ang)], 1)  # (4, 2)
        self.phase = rng.uniform(0, 2 * np.pi, 4)
        # slope of a * sin(k u.p + φ) along h: a k cos(.) (u.h), variance a² k² / 2 · 1/2
        self.amp = grade * self.lam / (2 * np.pi)

    def _arg(self, xy):
        return 2 * np.pi * (xy @ self.dirs.T) / self.lam + self.phase

    def height(self, xy: np.ndarray) -> np.ndarray:
        return (self.amp * np.sin(self._arg(xy))).sum(1)

    def grade(self, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """The slope dH/ds along the unit ``heading`` (N, 2) at ``xy`` (N, 2)."""
        k = 2 * np.pi / self.lam
        return (self.amp * k * np.cos(self._arg(xy)) * (heading @ self.dirs.T)).sum(1)


def with_attitude(T_W_C0: np.ndarray, seed: int, attitude: float) -> np.ndarray:
    """``T_W_C0`` (N, 4, 4) driven over hills, with a real car's body roll and pitch.

    The synthetic routes are level and almost upright (0.3° of roll and pitch), while a real
    drive's camera is not: KITTI's odometry poses hold 1.3-3.0° (standard deviation) of roll and
    1.1-3.5° of pitch in every sequence but 04, and a model trained on level towns falls to chance
    on a town built along a real route, though it carries over to the same route levelled
    (docs/experiments.md, E21). This adds
    - hills: a smooth random height field over the ground plane (`_Hills`), whose grade along the
      drive has a standard deviation of about ``attitude`` degrees. The height is a function of
      the place, so a route that comes back along a street meets it at the same height, and the
      camera pitches with the road (the town's ground follows the route's heights);
    - the car's body roll (about ``attitude`` degrees, wavelengths 15-80 m of driving) and extra
      pitch (half of that, 10-50 m) against the road, smooth random functions of the arc length.
    Heading and the horizontal path are kept, and the first pose stays the identity (the town is
    built level with it). ``attitude`` = 0 returns the poses unchanged; the same seed gives the
    same hills and attitudes.
    """
    T_W_C0 = np.asarray(T_W_C0, dtype=np.float64)
    if attitude < 0:
        raise ValueError(f"attitude must be >= 0 degrees, got {attitude}")
    if attitude == 0 or len(T_W_C0) == 0:
        return T_W_C0.copy()
    T_S_C0 = T_S_W @ T_W_C0
    xy = T_S_C0[:, :2, 3]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    fwd = T_S_C0[:, :3, :3] @ np.array([0.0, 0.0, 1.0])  # camera z in S
    psi = np.arctan2(fwd[:, 1], fwd[:, 0])
    heading = np.stack([np.cos(psi), np.sin(psi)], 1)
    rng = np.random.default_rng([int(seed), 0xA77])
    a = np.radians(attitude)
    hills = _Hills(rng, a)
    # less the plane through the start that has the field's slope there, so that the first pose
    # is level (the town is built level with it) and the heights stay a function of the place
    g0 = hills.grade(xy[:1], heading[:1])[0]
    height = hills.height(xy) - hills.height(xy[:1]) - g0 * ((xy - xy[0]) @ heading[0])
    grade = hills.grade(xy, heading) - g0 * (heading @ heading[0])
    pitch = np.arctan(grade) + _smooth_signal(s, rng, a / 2, (10.0, 50.0))
    roll = _smooth_signal(s, rng, a, (15.0, 80.0))
    out = np.tile(np.eye(4), (len(T_W_C0), 1, 1))
    for k in range(len(T_W_C0)):
        out[k, :3, :3] = _rot_z(psi[k]) @ _rot_y(-pitch[k]) @ _rot_x(roll[k]) @ R_S_W
        out[k, :3, 3] = [xy[k, 0], xy[k, 1], T_S_C0[k, 2, 3] + height[k]]
    return invert_se3(out[0]) @ out
