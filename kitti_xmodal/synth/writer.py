"""The synthetic world as a whole (`SynthWorld`) and its writer in the KITTI odometry layout (`generate`).

Output, exactly as KITTI's odometry benchmark lays it out::

    ROOT/sequences/SEQ/velodyne/%06d.bin   float32 x, y, z, reflectance (LiDAR frame)
    ROOT/sequences/SEQ/image_2/%06d.png    1241x376 RGB, camera 2
    ROOT/sequences/SEQ/calib.txt           P0..P3, Tr (KITTI-00's numbers)
    ROOT/sequences/SEQ/times.txt           seconds, 10 Hz
    ROOT/poses/SEQ.txt                     3x4 T_W_C0 per line, first = identity

Everything is written into a hidden folder inside ROOT and moved into place only when every
frame is done, so a failed or interrupted run leaves nothing half-written behind.
"""

from __future__ import annotations

import inspect
import os
import shutil
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..atomic import replace_together
from ..errors import XmodalError
from ..progress import Bars
from ..readers.calib import format_odometry_calib
from .routes import default_route, extend_path, load_trajectory, scene_frame_poses
from .scene import build_town, epoch_of
from .sensors import Appearance, LidarModel, Rig, cast_lidar, kitti_rig, kitti_sensor_rig, pixel_rays, render_camera

TMP_PREFIX = ".xmodal-synth-"
#: Parked-car layouts over a sequence: frame i of N sees layout floor(i * EPOCHS / N).
EPOCHS = 3


class SynthError(XmodalError, ValueError):
    """Bad arguments or an output folder that cannot be used; names the path and the problem."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if path is not None else problem)


class SynthOutputError(SynthError):
    """An output that cannot be written (read-only, no permission, a full disk): a failure while
    running, exit code 1, as every command gives it (docs/cli.md), not bad input."""

    exit_code = 1


def _seq_salt(seq: str) -> int:
    return zlib.crc32(seq.encode())  # stable across runs, unlike hash()


class SynthWorld:
    """A town built once along a route, and the KITTI rig driving it.

    Parameters
    ----------
    T_W_R: (N, 4, 4) route poses (KITTI world frame), first = identity: KITTI camera-0 poses,
        which for another rig are the poses of its car's level frame (`Rig.T_R_C0`).
    seed: town layout and sensor noise; ``seq`` also selects the lighting, so two sequences with
        the same seed and route show the same town under different light.
    """

    def __init__(self, T_W_R: np.ndarray, seed: int = 0, seq: str = "00", epochs: int = EPOCHS, rig: Rig | None = None):
        T_W_R = np.asarray(T_W_R, dtype=np.float64)
        self.seed, self.seq = int(seed), str(seq)
        self.P, self.Tr = kitti_rig()  # what the KITTI layout's calib.txt holds
        # ``rig``: another mounting of the sensors on the same route (the KITTI-360 layout's).
        self.rig = kitti_sensor_rig() if rig is None else rig
        self.K = np.asarray(self.rig.K, dtype=np.float64)
        self.T_C0_C2 = np.asarray(self.rig.T_C0_C, dtype=np.float64)
        self.Tr = np.asarray(self.rig.T_C0_L, dtype=np.float64)
        mount = self.rig.T_R_C0
        self.T_W_C0 = T_W_R.copy() if mount is None else T_W_R @ np.asarray(mount, dtype=np.float64)
        # The road lies under the car, not under a camera that looks down from it.
        self.T_S_W, ground = scene_frame_poses(T_W_R)
        self.scene = build_town(extend_path(ground), self.seed, epochs=epochs)
        self.appearance = Appearance.random(np.random.default_rng([self.seed, _seq_salt(self.seq), 0xA99]))
        self.lidar = LidarModel()
        self._rays = None

    def __len__(self) -> int:
        return len(self.T_W_C0)

    def epoch(self, i: int) -> int:
        return epoch_of(i, len(self), self.scene.epochs)

    def T_S_L(self, i: int) -> np.ndarray:
        """LiDAR pose of frame i in the scene frame: T_S_W · T_W_C0 · Tr."""
        return self.T_S_W @ self.T_W_C0[i] @ self.Tr

    def T_S_C2(self, i: int) -> np.ndarray:
        """Camera-2 pose of frame i in the scene frame: T_S_W · T_W_C0 · T_C0_C2."""
        return self.T_S_W @ self.T_W_C0[i] @ self.T_C0_C2

    def render(self, i: int, noise_key: int | None = None) -> dict:
        """Frame i: ``points`` (N, 4) float32, ``point_object`` (N,), ``rgb`` (376, 1241, 3) uint8,
        ``image_object`` (376, 1241) int32 (-1 sky), ``image_distance`` (376, 1241) float32 metres
        (image size: the rig's). ``noise_key`` (default i) seeds the sensor noise: a car standing
        at pose i takes other frames there, with fresh noise."""
        rng = np.random.default_rng([self.seed, _seq_salt(self.seq), int(i if noise_key is None else noise_key)])
        e = self.epoch(i)
        scan = cast_lidar(self.scene, self.T_S_L(i), rng, self.lidar, epoch=e)
        w, h = int(self.rig.width), int(self.rig.height)
        if self._rays is None:
            self._rays = pixel_rays(self.K, w, h)
        cam = render_camera(
            self.scene, self.T_S_C2(i), self.K, self.appearance, rng=rng, epoch=e, width=w, height=h, rays=self._rays
        )
        return {
            "points": scan["points"],
            "point_object": scan["object"],
            "rgb": cam["rgb"],
            "image_object": cam["object"],
            "image_distance": cam["distance"],
        }


def build_world(
    seq: str = "00", frames: int | None = 200, seed: int = 0, trajectory: str | Path | None = None
) -> SynthWorld:
    """The world `generate` would write, without writing it (tests and notebooks use this)."""
    frames = _check_frames(frames, trajectory)
    poses = load_trajectory(trajectory, frames) if trajectory is not None else default_route(frames)
    return SynthWorld(poses, seed=seed, seq=seq)


def _check_frames(frames, trajectory) -> int | None:
    if frames is None:
        if trajectory is None:
            raise SynthError(None, "frames must be given for the default route (e.g. frames=200)")
        return None
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)):
        raise SynthError(None, f"frames must be a whole number, got {frames!r}")
    if frames <= 0:
        raise SynthError(None, f"frames must be at least 1, got {frames}")
    return int(frames)


def _check_seq(seq: str) -> str:
    seq = str(seq)
    if not seq or seq in (".", "..") or any(c in seq for c in "/\\\0") or seq.startswith("."):
        raise SynthError(None, f"sequence name {seq!r} is not a plain folder name (e.g. '00')")
    return seq


def _check_output(root: Path, seq: str, overwrite: bool) -> None:
    """Refuse unusable or occupied outputs before any work is done."""
    if root.exists() and not root.is_dir():
        raise SynthError(root, "output exists and is not a folder")
    probe = root
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise SynthError(root, f"cannot create the output folder: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise SynthOutputError(root, f"output is not writable ({_why_unwritable(probe)})")
    if not root.exists() or overwrite:
        return
    mine = [p for p in (root / "sequences" / seq, root / "poses" / f"{seq}.txt") if p.exists()]
    if mine:
        raise SynthError(root, f"output already holds sequence {seq} ({mine[0]}); pass --overwrite to replace it")
    other = sorted(
        p.name for p in root.iterdir() if p.name not in ("sequences", "poses") and not p.name.startswith(TMP_PREFIX)
    )
    if other:
        raise SynthError(
            root,
            f"output folder is not empty and is not a KITTI odometry root (it holds {other[0]!r}"
            f"{' and more' if len(other) > 1 else ''}); choose an empty folder or pass --overwrite",
        )


def _why_unwritable(folder: Path) -> str:
    """Read-only file system or missing permission, as the user fixes them differently."""
    try:
        readonly = bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError:
        readonly = False
    return f"{folder} is on a read-only file system" if readonly else f"no write permission on {folder}"


def _write_png(path: Path, rgb: np.ndarray) -> None:
    ok = cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise OSError(f"{path}: PNG could not be written")


def _format_poses(T: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.12e}" for v in Ti[:3, :].reshape(-1)) + "\n" for Ti in T)


def generate(
    out_root,
    seq: str = "00",
    frames: int | None = 200,
    seed: int = 0,
    trajectory=None,
    overwrite: bool = False,
    progress: bool = True,
    workers: int = 1,
    layout: str = "kitti",
    rig: Rig | None = None,
    stop_frames: int = 5,
    stop_at: int | None = None,
    r_rect=None,
) -> Path:
    """Synthesise one sequence in the KITTI odometry layout (or KITTI-360's) under ``out_root``; returns ``out_root``.

    Parameters
    ----------
    out_root: KITTI root folder (created if missing). Other sequences already in it are kept.
    seq: sequence name, e.g. "00".
    frames: number of frames (10 Hz, about 1 m apart); None = every pose of ``trajectory``.
    seed: town layout, lighting and sensor noise. Same arguments give byte-identical files.
    trajectory: optional KITTI poses file to drive (the town is built along it).
    overwrite: replace this sequence if ``out_root`` already holds it, or write into a folder
        that holds other things.
    progress: show a progress bar.
    workers: processes rendering frames (each builds its own ray casters); the files do not depend
        on it. Workers are spawned, so a script calling this with workers > 1 needs the usual
        ``if __name__ == "__main__":`` guard.

    layout: ``"kitti"`` (odometry layout, KITTI-00's rig) or ``"kitti360"`` (KITTI-360's layout and
        a KITTI-360-like rig; `kitti_xmodal.synth.kitti360`): ``seq`` is then a drive number
        (``0000``), and the car stops once for ``stop_frames`` unposed frames after route frame
        ``stop_at`` (default the middle).
    rig, r_rect: KITTI-360 layout only: another sensor mounting (e.g. `kitti_sensor_rig()`, so that
        both layouts see the same town through the same sensors) and its rectifying rotation
        (default KITTI-360-like; identity suits a rig without one).

    Raises `SynthError` for bad arguments or an unusable output, `InputError` for a malformed
    trajectory; in both cases before anything is written.
    """
    if layout == "kitti360":
        return _generate_kitti360(
            Path(out_root),
            seq,
            frames,
            seed,
            trajectory,
            overwrite,
            progress,
            workers,
            rig,
            stop_frames,
            stop_at,
            r_rect,
        )
    if layout != "kitti":
        raise SynthError(None, f"layout must be kitti or kitti360, got {layout!r}")
    if rig is not None:
        raise SynthError(None, "rig is a setting of the kitti360 layout (the KITTI layout writes KITTI-00's rig)")
    return _generate_kitti(Path(out_root), seq, frames, seed, trajectory, overwrite, progress, workers)


def generate_towns(out_root, towns: Sequence[Mapping[str, Any]], workers: int = 1, progress: bool = True) -> Path:
    """Synthesise several KITTI-layout sequences under one root; returns ``out_root``.

    ``towns``: one mapping of `generate`'s arguments per sequence (``seq``, ``frames``, ``seed``,
    ``trajectory``, ``overwrite``). With at least as many towns as ``workers``, whole towns run in
    ``workers`` spawned processes, one frame at a time each: a short town spends most of its time
    starting processes and building its ray casters when its frames are spread over processes
    instead (a 60-frame town took as long on two processes as on one). With fewer towns, each is
    written in turn with its frames spread over ``workers``. The files are those `generate` writes
    for each town alone.

    Every town's arguments and output are checked before anything is written. Each sequence is
    installed whole when its frames are done, so a failure leaves the towns finished before it
    in place and nothing half-written (the error names the failing sequence).
    """
    root = Path(out_root)
    for t in towns:
        unknown = sorted(set(t) - set(_TOWN_DEFAULTS))
        if unknown:
            raise SynthError(
                None, f"generate_towns: unknown setting {unknown[0]!r} (known: {', '.join(sorted(_TOWN_DEFAULTS))})"
            )
    specs = [{**_TOWN_DEFAULTS, **t} for t in towns]
    seqs: list[str] = []
    frames: list[int] = []
    for spec in specs:
        seq = _check_seq(spec["seq"])
        n = _check_frames(spec["frames"], spec["trajectory"])
        _check_seed_and_workers(spec["seed"], workers)
        _check_output(root, seq, bool(spec["overwrite"]))
        if spec["trajectory"] is not None:  # a malformed file stops the run before any town is written
            n = len(load_trajectory(spec["trajectory"], n))
        seqs.append(seq)
        frames.append(n)
    if len(set(seqs)) != len(seqs):
        dup = next(s for s in seqs if seqs.count(s) > 1)
        raise SynthError(root, f"sequence {dup} is asked for twice")
    if workers == 1 or len(specs) < workers:
        for spec in specs:
            generate(root, **spec, progress=progress, workers=workers)
        return root
    created = _create_output(root)  # once, here: processes creating it together would race
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    try:
        with (
            Bars(progress) as bars,
            ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool,
        ):
            task = bars.add(f"xmodal-synth {len(specs)} sequences", sum(frames))
            futures = {pool.submit(_generate_town, root, spec): n for spec, n in zip(specs, frames)}
            try:
                for fut in as_completed(futures):
                    fut.result()
                    bars.advance(task, futures[fut])
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
    except BaseException:
        _remove_empty(created)
        raise
    return root


#: The settings a town of generate_towns may give, with generate's own defaults.
_TOWN_DEFAULTS = {
    k: p.default
    for k, p in inspect.signature(generate).parameters.items()
    if k in ("seq", "frames", "seed", "trajectory", "overwrite")
}


def _generate_town(root: Path, spec: Mapping[str, Any]) -> Path:
    return generate(root, **spec, progress=False, workers=1)


def _check_seed_and_workers(seed, workers) -> None:
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise SynthError(None, f"seed must be a non-negative whole number, got {seed!r}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise SynthError(None, f"workers must be at least 1, got {workers!r}")


@contextmanager
def _staged(root: Path, seq: str, on_failure: Callable[[], None] = lambda: None) -> Iterator[Path]:
    """Yield the hidden folder inside ``root`` that a sequence is written to before it is moved
    into place; it is removed either way. A failure runs ``on_failure`` (to remove the folders
    this run created), and an OSError becomes `SynthOutputError`."""
    tmp = root / f"{TMP_PREFIX}{seq}.{os.getpid()}.tmp"
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        yield tmp
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        on_failure()
        if isinstance(e, OSError):
            raise SynthOutputError(root, f"writing failed: {e}") from e
        raise
    shutil.rmtree(tmp, ignore_errors=True)


def _generate_kitti(root: Path, seq, frames, seed, trajectory, overwrite, progress, workers) -> Path:
    seq = _check_seq(seq)
    frames = _check_frames(frames, trajectory)
    _check_seed_and_workers(seed, workers)
    _check_output(root, seq, overwrite)
    poses = load_trajectory(trajectory, frames) if trajectory is not None else default_route(frames)
    world = SynthWorld(poses, seed=seed, seq=seq)
    created = _create_output(root)

    def undo() -> None:
        _remove_empty([root / "sequences", root / "poses"] if created else [])
        _remove_empty(created)

    with _staged(root, seq, undo) as tmp:
        seq_tmp = tmp / "sequences" / seq
        (seq_tmp / "velodyne").mkdir(parents=True)
        (seq_tmp / "image_2").mkdir()
        (tmp / "poses").mkdir()
        (seq_tmp / "calib.txt").write_text(format_odometry_calib(list(world.P), world.Tr))
        (seq_tmp / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(len(world))))
        (tmp / "poses" / f"{seq}.txt").write_text(_format_poses(world.T_W_C0))
        _write_frames(world, _kitti_jobs(world, seq_tmp), progress, int(workers))
        _install(tmp, root, seq)
    return root


def _create_output(root: Path) -> list[Path]:
    """Create ``root`` and its missing parents; returns those it created, outermost first."""
    created: list[Path] = []
    for d in reversed([root, *root.parents]):
        if not d.exists():
            try:
                d.mkdir()
            except OSError as e:
                _remove_empty(created)
                raise SynthOutputError(root, f"cannot create the output folder: {e.strerror or e}") from None
            created.append(d)
    return created


def _generate_kitti360(
    root: Path, seq, frames, seed, trajectory, overwrite, progress, workers, rig, stop_frames, stop_at, r_rect
) -> Path:
    from ..errors import InputError
    from ..readers.kitti360 import sequence_number
    from . import kitti360 as k360

    try:
        seq = sequence_number(seq)
    except InputError as exc:
        raise SynthError(None, exc.problem) from None
    frames = _check_frames(frames, trajectory)
    _check_seed_and_workers(seed, workers)
    if isinstance(stop_frames, bool) or not isinstance(stop_frames, (int, np.integer)) or stop_frames < 0:
        raise SynthError(None, f"stop_frames must be a whole number >= 0, got {stop_frames!r}")
    _check_kitti360_output(root, seq, overwrite)
    poses = load_trajectory(trajectory, frames) if trajectory is not None else default_route(frames)
    if stop_at is not None and not 0 <= int(stop_at) < len(poses):
        raise SynthError(None, f"stop_at must be a route frame 0..{len(poses) - 1}, got {stop_at}")
    world = SynthWorld(poses, seed=seed, seq=seq, rig=k360.kitti360_rig() if rig is None else rig)
    _check_calibration(root, k360.calibration_files(world.rig, r_rect), overwrite)
    root.mkdir(parents=True, exist_ok=True)
    with _staged(root, seq) as tmp:
        plan = k360.stop_plan(len(world), stop_at, int(stop_frames))
        drive = k360.write_layout(
            world,
            tmp,
            seq,
            plan,
            None if r_rect is None else np.asarray(r_rect, float),
            progress,
            int(workers),
            _write_frames,
        )
        k360.install(tmp, root, drive)
    return root


def _check_kitti360_output(root: Path, seq: str, overwrite: bool) -> None:
    """Refuse an output that is a file, or (without ``overwrite``) one holding this drive or
    anything that is not a KITTI-360 root."""
    from . import kitti360 as k360

    if root.exists() and not root.is_dir():
        raise SynthError(root, "output exists and is not a folder")
    if not root.exists() or overwrite:
        return
    mine = k360.occupied(root, seq)
    if mine:
        raise SynthError(root, f"output already holds drive {seq} ({mine[0]}); pass --overwrite to replace it")
    other = sorted(p.name for p in root.iterdir() if p.name not in k360.TOP_LEVEL and not p.name.startswith(TMP_PREFIX))
    if other:
        raise SynthError(
            root,
            f"output folder is not empty and is not a KITTI-360 root (it holds {other[0]!r}); "
            f"choose an empty folder or pass --overwrite",
        )


def _check_calibration(root: Path, new_calib: dict[str, str], overwrite: bool) -> None:
    """Refuse (without ``overwrite``) a root whose calibration files differ from this rig's."""
    if (root / "calibration").is_dir() and not overwrite:
        for name, text in new_calib.items():
            f = root / "calibration" / name
            if f.is_file() and f.read_text() != text:
                raise SynthError(
                    f,
                    "the root's calibration differs from this rig's (every drive of a KITTI-360 "
                    "root shares it); choose another folder or pass --overwrite",
                )


def _kitti_jobs(world: SynthWorld, seq_dir: Path) -> list[tuple[int, int, str, str]]:
    """(route frame, noise key, scan path, image path) of every frame in the KITTI layout."""
    return [
        (i, i, str(seq_dir / "velodyne" / f"{i:06d}.bin"), str(seq_dir / "image_2" / f"{i:06d}.png"))
        for i in range(len(world))
    ]


def _render_frames(world: SynthWorld, jobs) -> int:
    """Render and write frames (``jobs``: route frame, noise key, scan path, image path). Files are
    written by a helper thread while the next frame is cast (PNG encoding and ray casting both
    release the GIL)."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = []
        for i, key, scan_path, image_path in jobs:
            f = world.render(i) if key == i else world.render(i, noise_key=key)
            pending.append(pool.submit(f["points"].tofile, scan_path))
            pending.append(pool.submit(_write_png, Path(image_path), f["rgb"]))
            while len(pending) > 4:
                pending.pop(0).result()  # surfaces write errors early and bounds memory
        for p in pending:
            p.result()
    return len(jobs)


_WORKER_WORLD: SynthWorld | None = None


def _worker_init(world: SynthWorld) -> None:
    global _WORKER_WORLD
    _WORKER_WORLD = world  # arrives pickled, without ray casters: each process builds its own


def _worker_chunk(jobs) -> int:
    return _render_frames(_WORKER_WORLD, jobs)


def _write_frames(world: SynthWorld, jobs, progress: bool, workers: int = 1) -> None:
    """Render and write ``jobs`` (`_render_frames`) in this process or in ``workers`` spawned
    ones, with a progress bar on stderr."""
    n = len(jobs)
    # Chunks in frame order: parked-car epochs are consecutive, so a process rebuilds its caster rarely.
    chunk = 1 if workers == 1 else 8
    spans = [(a, min(a + chunk, n)) for a in range(0, n, chunk)]
    with Bars(progress) as bars:
        task = bars.add(f"xmodal-synth sequence {world.seq}", n)
        if workers == 1:
            for a, b in spans:
                bars.advance(task, _render_frames(world, jobs[a:b]))
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn, not fork: open3d and OpenMP/TBB thread pools do not survive a fork reliably.
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(world,)
        ) as pool:
            futures = [pool.submit(_worker_chunk, jobs[a:b]) for a, b in spans]
            try:
                for fut in as_completed(futures):
                    bars.advance(task, fut.result())
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise


def _install(tmp: Path, root: Path, seq: str) -> None:
    """Move the finished sequence into place, replacing an old copy only now."""
    for sub in ("sequences", "poses"):
        (root / sub).mkdir(exist_ok=True)
    targets = [
        (tmp / "sequences" / seq, root / "sequences" / seq),
        (tmp / "poses" / f"{seq}.txt", root / "poses" / f"{seq}.txt"),
    ]
    replace_together(targets, tmp / "old")


def _remove_empty(dirs: list[Path]) -> None:
    for d in reversed(dirs):
        try:
            d.rmdir()
        except OSError:
            pass


__all__ = ["SynthError", "SynthWorld", "build_world", "generate", "generate_towns"]
