"""`xmodal-synth`: write a synthetic sequence in the KITTI odometry layout."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.console import Console

from kitti_xmodal.cli._app import check_out_path, command, run

HELP = (
    "Synthesise a KITTI-format sequence: a town of streets, buildings, trees, poles and parked cars, "
    "seen by an HDL-64E-like LiDAR and KITTI's colour camera (real KITTI-00 calibration).\n\n"
    "Writes ROOT/sequences/SEQ/{velodyne/*.bin, image_2/*.png, calib.txt, times.txt} and "
    "ROOT/poses/SEQ.txt, exactly like the KITTI odometry benchmark, so every other xmodal command "
    "reads it as it reads real KITTI.\n\n"
    "The default route drives a street out and back (longer sequences first drive around a block), "
    "so every place is seen again, at least once from the opposite direction; parked cars differ "
    "between the passes. The same --seed with another --seq gives the same town in other light.\n\n"
    "Example: xmodal-synth --out data/synth --seq 00 --frames 300 --seed 0"
)
# One command, so no callback: Typer then runs it directly as `xmodal-synth --out ...`.
app = typer.Typer(add_completion=False, no_args_is_help=True)
console = Console(stderr=True)


@app.command(help=HELP)
@command(
    "synth",
    kept="the frames written so far are kept in {out}; the same command with --overwrite writes the sequence again",
)
def synth(
    out: Path = typer.Option(
        ..., "--out", help="KITTI root folder to write (created if missing; other sequences in it are kept)."
    ),
    seq: str = typer.Option("00", "--seq", help="Sequence name, e.g. 00: the folder sequences/SEQ and poses/SEQ.txt."),
    frames: int | None = typer.Option(
        None, "--frames", help="Number of frames (10 Hz, about 1 m apart). Default: 200, or every pose of --trajectory."
    ),
    seed: int = typer.Option(
        0, "--seed", help="Town layout, lighting and noise. The same arguments give byte-identical files."
    ),
    trajectory: Path | None = typer.Option(
        None,
        "--trajectory",
        help="Drive a KITTI poses file (12 numbers a line, T_W_C0) instead of the default route; the town is built along it.",
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace sequence SEQ if ROOT already holds it, or write into a non-empty folder."
    ),
    workers: int = typer.Option(
        1,
        "--workers",
        min=1,
        help="Processes rendering frames (2 on an idle 2-core machine). The files do not depend on it.",
    ),
    layout: str = typer.Option(
        "kitti",
        "--layout",
        help="kitti (odometry layout, KITTI-00's rig) or kitti360 "
        "(KITTI-360's layout and a KITTI-360-like rig: 1408x376 camera 0, its Velodyne "
        "mounting; --seq is then a drive number, e.g. 0000)",
    ),
    stop_frames: int = typer.Option(
        5,
        "--stop-frames",
        min=0,
        help="kitti360 layout: frames the car stands still "
        "half-way, with scans and images but no poses (as in KITTI-360)",
    ),
) -> None:
    from kitti_xmodal.optional import require

    require("synth", "xmodal-synth")  # before the town is built, not at its first ray
    from kitti_xmodal.synth import generate

    if frames is None and trajectory is None:
        frames = 200
    check_out_path(out)
    t0 = time.perf_counter()
    root = generate(
        out,
        seq=seq,
        frames=frames,
        seed=seed,
        trajectory=trajectory,
        overwrite=overwrite,
        progress=True,
        workers=workers,
        layout=layout,
        stop_frames=stop_frames,
    )
    dt = time.perf_counter() - t0
    if layout == "kitti360":
        from kitti_xmodal.readers.kitti360 import drive_name

        scans = root / "data_3d_raw" / drive_name(seq) / "velodyne_points" / "data"
    else:
        scans = root / "sequences" / seq / "velodyne"
    n = len(list(scans.glob("*.bin")))
    console.print(
        f"wrote {n} frames of sequence {seq} ({layout} layout) to {root} in {dt:.1f} s "
        f"({n / dt:.2f} frames/s, scene building included)"
    )


def main(argv: list[str] | None = None) -> None:
    run(app, "synth", argv)


if __name__ == "__main__":
    main()
