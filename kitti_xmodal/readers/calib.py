"""KITTI calibration: parsing and the frame conventions everything else relies on.

Frames (docs/paper-notes.md §1):
- ``L``  LiDAR (Velodyne), x forward, y left, z up.
- ``C0`` rectified camera 0 (left grey); KITTI odometry poses are T_W_C0.
- ``C2`` rectified camera 2 (left colour), the camera whose images we use. Its projection
  ``P2 = K [I | t]`` carries the baseline offset ``t = K^-1 P2[:, 3]`` from camera 0, so
  ``T_C2_C0 = [I | t]``.
- ``Tr`` (odometry calib) is T_C0_L. The paper's T_LC is ``T_L_C2 = (T_C2_C0 · Tr)^-1``.

pykitti's ``T_cam2_velo`` keeps only the x part of that offset; we keep all three components.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.transforms import invert_se3


@dataclass(frozen=True)
class Calibration:
    P2: np.ndarray  # (3, 4) projection of rectified camera 2
    T_C0_L: np.ndarray  # (4, 4) LiDAR -> rectified camera 0 (odometry "Tr")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsics of camera 2 in raw image pixels."""
        return self.P2[:, :3].copy()

    @property
    def T_C2_C0(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = np.linalg.solve(self.P2[:, :3], self.P2[:, 3])
        return T

    @property
    def T_C0_C2(self) -> np.ndarray:
        return invert_se3(self.T_C2_C0)

    @property
    def T_C2_L(self) -> np.ndarray:
        return self.T_C2_C0 @ self.T_C0_L

    @property
    def T_L_C2(self) -> np.ndarray:
        """The paper's T_LC: camera 2 -> LiDAR."""
        return invert_se3(self.T_C2_L)


class CalibValues(dict):
    """The numbers of a calibration file by key; ``text`` keeps the lines that are not numbers
    (``calib_time: 09-Jan-2012 13:57:47``), so that a key asked for names what it holds instead."""

    def __init__(self):
        super().__init__()
        self.text: dict[str, str] = {}


def parse_calib_text(text: str, path: str | Path = "<calib>") -> dict[str, np.ndarray]:
    """Parse ``KEY: v1 v2 ...`` lines into float arrays; non-numeric lines (dates) are skipped.

    A line of numbers but for a word (``P2: 7.0 abc 0 ...``, mostly numbers) is a damaged
    matrix, not a date, and is refused naming the word.
    """
    out = CalibValues()
    for lineno, line in enumerate(text.splitlines(), 1):
        if ":" not in line:
            if line.strip():
                raise InputError(path, f"line {lineno} is not 'KEY: values': {line[:60]!r}")
            continue
        key, _, rest = line.partition(":")
        words = rest.split()
        numbers = [_number(v) for v in words]
        if None in numbers:
            if sum(v is not None for v in numbers) > len(numbers) / 2:  # a matrix, not a date
                bad = words[numbers.index(None)]
                raise InputError(path, f"line {lineno}: {key.strip()} holds {bad[:20]!r}, which is not a number")
            out.text[key.strip()] = rest.strip()  # e.g. "calib_time: 09-Jan-2012 13:57:47"
            continue
        values = np.array(numbers, dtype=np.float64)
        if not np.all(np.isfinite(values)):
            raise InputError(path, f"{key.strip()} holds a non-finite number")
        out[key.strip()] = values
    return out


def _number(word: str) -> float | None:
    try:
        return float(word)
    except ValueError:
        return None


def _need(values: dict[str, np.ndarray], key: str, size: int, path) -> np.ndarray:
    text = getattr(values, "text", {})
    if key not in values and key in text:
        raise InputError(path, f"{key} holds {text[key][:40]!r}, not {size} numbers")
    if key not in values:
        raise InputError(path, f"no {key} in calibration (found: {', '.join(sorted(values)) or 'nothing'})")
    v = values[key]
    if v.size != size:
        raise InputError(path, f"{key} has {v.size} numbers, expected {size}")
    return v


def _check_projection(P2: np.ndarray, path) -> None:
    K = P2[:, :3]
    if not (
        K[0, 0] > 0
        and K[1, 1] > 0
        and abs(K[2, 2] - 1.0) < 1e-9
        and abs(K[1, 0]) < 1e-9
        and abs(K[2, 0]) < 1e-9
        and abs(K[2, 1]) < 1e-9
    ):
        raise InputError(path, "P2 is not a rectified pinhole projection K[I|t] (fx, fy > 0, K[2] = [0 0 1])")


def _check_rigid(T: np.ndarray, key: str, path) -> None:
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise InputError(path, f"{key} is not a rigid transform (its rotation is not orthonormal)")


def load_odometry_calib(path: str | Path) -> Calibration:
    """Read an odometry ``calib.txt`` (P0..P3, Tr)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "calibration file is missing")
    values = parse_calib_text(path.read_text(), path)
    P2 = _need(values, "P2", 12, path).reshape(3, 4)
    Tr = np.eye(4)
    Tr[:3, :] = _need(values, "Tr", 12, path).reshape(3, 4)
    _check_projection(P2, path)
    _check_rigid(Tr, "Tr", path)
    return Calibration(P2=P2, T_C0_L=Tr)


def load_raw_calib(drive_date_dir: str | Path) -> Calibration:
    """Read KITTI *raw* calibration (``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt``).

    Projection into image_02 is ``P_rect_02 · R_rect_00 · [R|T]_velo_to_cam``, so here
    ``T_C0_L = R_rect_00 · [R|T]`` (rectified camera 0).
    """
    d = Path(drive_date_dir)
    c2c_path, v2c_path = d / "calib_cam_to_cam.txt", d / "calib_velo_to_cam.txt"
    for p in (c2c_path, v2c_path):
        if not p.is_file():
            raise InputError(p, "calibration file is missing")
    c2c = parse_calib_text(c2c_path.read_text(), c2c_path)
    v2c = parse_calib_text(v2c_path.read_text(), v2c_path)
    P2 = _need(c2c, "P_rect_02", 12, c2c_path).reshape(3, 4)
    R0 = np.eye(4)
    R0[:3, :3] = _need(c2c, "R_rect_00", 9, c2c_path).reshape(3, 3)
    V = np.eye(4)
    V[:3, :3] = _need(v2c, "R", 9, v2c_path).reshape(3, 3)
    V[:3, 3] = _need(v2c, "T", 3, v2c_path)
    _check_projection(P2, c2c_path)
    _check_rigid(V, "R|T", v2c_path)
    return Calibration(P2=P2, T_C0_L=R0 @ V)


def format_odometry_calib(P: list[np.ndarray], Tr: np.ndarray) -> str:
    """Write P0..P3 and Tr the way KITTI's odometry ``calib.txt`` does (12 numbers, %.12e)."""
    lines = []
    for i, Pi in enumerate(P):
        lines.append(f"P{i}: " + " ".join(f"{v:.12e}" for v in np.asarray(Pi).reshape(-1)[:12]))
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.asarray(Tr)[:3, :].reshape(-1)))
    return "\n".join(lines) + "\n"
