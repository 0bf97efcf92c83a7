"""`xmodal-export`: copy a finished label store into the formats other tools read (thin: parse, call, print).

Exit status: 0 written; 2 bad input (no finished store, no such sequence, a store without the
labels the format needs, an output that exists); 1 a failure while writing.
"""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(add_completion=False, help=__doc__, no_args_is_help=True)


@app.callback()
def _root() -> None:
    """Export a label store (data_spec.md §8 describes each format)."""
    # A callback keeps each format a named subcommand (Typer collapses a one-command app).


def _fail(exc: Exception) -> None:
    from kitti_xmodal.store.export import ExportWriteError

    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(1 if isinstance(exc, ExportWriteError) else 2)


@app.command()
def hdf5(
    store: Path = typer.Argument(..., help="finished label store (xmodal-prep)"),
    out: Path = typer.Argument(..., help="HDF5 file to write (replaced if it exists)"),
) -> None:
    """Every array and attribute of the store in one gzip-compressed HDF5 file."""
    from kitti_xmodal.errors import XmodalError
    from kitti_xmodal.store.export import export_h5

    try:
        path = export_h5(store, out)
    except (XmodalError, ValueError) as exc:
        _fail(exc)
    typer.echo(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MB)")


@app.command()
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
    from kitti_xmodal.errors import XmodalError
    from kitti_xmodal.store.export import export_overlapnet

    try:
        r = export_overlapnet(store, seq, out, root=root, val_fraction=val_fraction, seed=seed, overwrite=overwrite)
    except (XmodalError, ValueError) as exc:
        _fail(exc)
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


def main() -> None:
    app()


if __name__ == "__main__":
    main()
