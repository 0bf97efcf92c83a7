"""The held-out test town's route (`held_out_route`) and the KITTI poses files the demo writes.

The training towns follow the synthesiser's default route (out along a street, U-turn, back in
the other lane; a block loop first when it is long enough). The test town follows the route
built here: a straight, a left-hand bend onto a second street, a U-turn and back. So the test
places differ from the training places both in what stands there (seed) and in the shape of the
road.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["held_out_route"]


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def held_out_route(frames: int, lane: float = 3.5, step: float = 1.0) -> np.ndarray:
    """(frames, 4, 4) KITTI camera-0 poses T_W_C0: straight, 90° left bend, straight, U-turn, and
    back the same way in the other lane.

    KITTI's world frame is camera 0 at frame 0: x right, y down, z forward, so driving is motion
    in the x-z plane and a heading ψ (from +z towards +x) is the rotation R_y(ψ); a left turn
    lowers ψ. The way back runs one lane (``lane`` m) to the left of the way out (right-hand
    traffic, like the synthesiser's own route), through a half circle of radius lane / 2 at 0.4 m
    per frame.
    """
    if frames < 8:
        raise ValueError(f"the test route needs at least 8 frames, got {frames}")
    r_u = lane / 2
    u_frames = int(np.ceil(np.pi * r_u / 0.4))
    out_len = max(4.0, (frames - u_frames) / 2 * step)
    straight1, bend, straight2 = 0.5 * out_len, 0.2 * out_len, 0.3 * out_len
    r_bend = bend / (np.pi / 2)
    pts: list[tuple[np.ndarray, float]] = []
    p, psi = np.zeros(2), 0.0  # (x, z), heading

    def fwd(psi):
        return np.array([np.sin(psi), np.cos(psi)])

    def drive(length, ds, curvature):
        nonlocal p, psi
        s = 0.0
        while s < length - 1e-9 and len(pts) < frames:
            pts.append((p.copy(), psi))
            d = min(ds, length - s)
            if curvature == 0:
                p = p + d * fwd(psi)
            else:  # exact arc: chord along the mean heading
                dpsi = d * curvature
                chord = 2.0 / curvature * np.sin(dpsi / 2) if abs(curvature) > 1e-12 else d
                p = p + abs(chord) * fwd(psi + dpsi / 2)
                psi = psi + dpsi
            s += d

    drive(straight1, step, 0.0)
    drive(bend, step, -1.0 / r_bend)  # left
    drive(straight2, step, 0.0)
    drive(np.pi * r_u, 0.4, -1.0 / r_u)  # U-turn to the left, into the oncoming lane
    drive(straight2, step, 0.0)
    r_back = r_bend - lane  # the way back takes the bend on its inside lane, turning right
    if r_back > 1.0:
        drive(r_back * np.pi / 2, step, 1.0 / r_back)
    drive(1e9, step, 0.0)
    T = np.tile(np.eye(4), (frames, 1, 1))
    for k, (pk, pk_psi) in enumerate(pts):
        T[k, :3, :3] = _rot_y(pk_psi)
        T[k, :3, 3] = [pk[0], 0.0, pk[1]]
    return T


def _write_poses(path: Path, T: np.ndarray) -> Path:
    """``T`` (N, 4, 4) as a KITTI poses file (N rows of 12 numbers) at ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, T[:, :3, :].reshape(len(T), 12), fmt="%.9e")
    return path
