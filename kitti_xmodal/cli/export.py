"""`xmodal-export`: copy a finished label store into the formats other tools read (thin: parse, call, print).

Exit status: 0 written; 2 bad input (no finished store, no such sequence, a store without the
labels the format needs, an OverlapNet folder that exists without --overwrite); 1 a failure while
writing.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import typer

from kitti_xmodal.cli._app import command, run, version_option

app = typer.Typer(add_completion=False, help=__doc__, no_args_is_help=True)


@app.callback()
def _root(version: bool = version_option("export")) -> None:
    """Export a label store (data_spec.md §8 describes each format)."""
    # A callback keeps each format a named subcommand (Typer collapses a one-command app).


@contextmanager
def _store_is_input():
    """A store that is missing, unfinished or lacks the labels a format needs is bad input here
    (exit 2), unlike in the commands that make or train on stores; a failed write stays exit 1."""
    from kitti_xmodal.errors import StoreError
    from kitti_xmodal.store.export import ExportWriteError

    try:
        yield
    except StoreError as exc:
        if not isinstance(exc, ExportWriteError):
            exc.exit_code = 2
        raise


@app.command()
@command("export", kept="an export cut short leaves no partial output")
def hdf5(
    store: Path = typer.Argument(..., help="finished label store (xmodal-prep)"),
    out: Path = typer.Argument(..., help="HDF5 file to write (replaced if it exists)"),
) -> None:
    """Every array and attribute of the store in one netCDF-4 / HDF5 file (dimensions, gzip, Fletcher-32)."""
    from kitti_xmodal.store.export import export_h5

    with _store_is_input():
        path = export_h5(store, out)
    typer.echo(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MB)")


@app.command()
@command("export", kept="an export cut short leaves no partial output")
def overlapnet(
    store: Path = typer.Argument(..., help="finished label store made with --set pair.lidar_overlap=true"),
    seq: str = typer.Option(..., "--seq", help="sequence to export, e.g. 00"),
    out: Path = typer.Option(
        ..., "--out", help="OverlapNet's data_root_folder: writes OUT/<seq>/depth and OUT/<seq>/ground_truth"
    ),
    root: Path | None = typer.Option(
        None,
        "--root",
        help="KITTI root the store was made from: recompute the depth "
        "images at OverlapNet's 64x900 from the raw scans (default: "
        "the store's own range images, at the store's size)",
    ),
    val_fraction: float = typer.Option(0.1, "--val-fraction", help="share of the pairs in validation_set.npz"),
    seed: int = typer.Option(0, "--seed", help="seed of the train / validation split"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace OUT/<seq> if it exists"),
) -> None:
    """The depth images and ground-truth overlap / yaw files OverlapNet's training reads for one sequence."""
    from kitti_xmodal.store.export import export_overlapnet

    with _store_is_input():
        r = export_overlapnet(store, seq, out, root=root, val_fraction=val_fraction, seed=seed, overwrite=overwrite)
    h, w = r["depth_shape"] or (0, 0)
    typer.echo(
        f"wrote {r['dir']}: {r['frames']} depth images {h}x{w} "
        f"({'recomputed from the raw scans' if r['recomputed'] else 'the store range images'}), "
        f"{r['pairs']} pairs ({r['train']} train, {r['validation']} validation)"
    )
    if not r["recomputed"] and (h, w) != (64, 900):
        typer.echo(
            f"note: OverlapNet's network.yml must then set inputShape: [{h}, {w}] (or pass --root for 64x900)", err=True
        )


def main(argv: list[str] | None = None) -> None:
    run(app, "export", argv)


if __name__ == "__main__":
    main()
