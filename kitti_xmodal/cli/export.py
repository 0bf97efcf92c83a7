"""Copy a finished label store into the formats other tools read.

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
_QUIET = typer.Option(False, "--quiet", help="no progress bar (it goes to stderr)")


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
    quiet: bool = _QUIET,
) -> None:
    """Every array and attribute of the store in one netCDF-4 / HDF5 file (dimensions, gzip, Fletcher-32)."""
    from kitti_xmodal.store.export import export_h5

    with _store_is_input():
        path = export_h5(store, out, progress=not quiet)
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
        help="KITTI root the store was made from: OverlapNet's own ground truth and images, "
        "recomputed from the raw scans its way (every pair; depth, normal and intensity at 64x900). "
        "Default: the store's labels and range images",
    ),
    val_fraction: float = typer.Option(0.1, "--val-fraction", help="share of the pairs in validation_set.npz"),
    seed: int = typer.Option(0, "--seed", help="seed of the train / validation split (and of --balance)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace OUT/<seq> if it exists"),
    height: int | None = typer.Option(None, "--height", help="with --root: range image rows [64]"),
    width: int | None = typer.Option(None, "--width", help="with --root: range image columns [900]"),
    fov_up: float | None = typer.Option(None, "--fov-up", help="with --root: upper field of view, degrees [3]"),
    fov_down: float | None = typer.Option(None, "--fov-down", help="with --root: lower field of view, degrees [-25]"),
    max_range: float | None = typer.Option(None, "--max-range", help="with --root: returns kept below, m [50]"),
    yaw_bins: int | None = typer.Option(None, "--yaw-bins", help="with --root: yaw bins, the leg_output_width [360]"),
    every: int | None = typer.Option(
        None, "--every", help="with --root: every K-th frame is a current frame (paired with all frames) [1]"
    ),
    balance: bool = typer.Option(
        False, "--balance", help="with --root: train / validation from OverlapNet's rebalanced pairs (normalize_data)"
    ),
    quiet: bool = _QUIET,
) -> None:
    """The depth images and ground-truth overlap / yaw files OverlapNet's training reads for one sequence."""
    from kitti_xmodal.store.export import export_overlapnet

    exact = _recompute_options(root, height, width, fov_up, fov_down, max_range, yaw_bins, every, balance)
    with _store_is_input():
        r = export_overlapnet(
            store,
            seq,
            out,
            root=root,
            val_fraction=val_fraction,
            seed=seed,
            overwrite=overwrite,
            progress=not quiet,
            **exact,
        )
    _report_overlapnet(r)


def _recompute_options(root, height, width, fov_up, fov_down, max_range, yaw_bins, every, balance) -> dict:
    """The options of ``overlapnet --root`` as `export_overlapnet` arguments; a usage error where
    one is given without --root."""
    from kitti_xmodal.cli._app import usage_error

    given = {
        "--height": height,
        "--width": width,
        "--fov-up": fov_up,
        "--fov-down": fov_down,
        "--max-range": max_range,
        "--yaw-bins": yaw_bins,
        "--every": every,
        "--balance": balance or None,
    }
    exact = {}
    if root is None:
        if any(v is not None for v in given.values()):
            usage_error(f"{', '.join(k for k, v in given.items() if v is not None)}: only with --root")
    else:
        from kitti_xmodal.export.overlapnet import DEFAULT, Projection

        proj = Projection(
            height=DEFAULT.height if height is None else height,
            width=DEFAULT.width if width is None else width,
            fov_up_deg=DEFAULT.fov_up_deg if fov_up is None else fov_up,
            fov_down_deg=DEFAULT.fov_down_deg if fov_down is None else fov_down,
            max_range=DEFAULT.max_range if max_range is None else max_range,
        )
        exact = dict(proj=proj, every=every or 1, balanced=balance)
        if yaw_bins is not None:
            exact["yaw_bins"] = yaw_bins
    return exact


def _report_overlapnet(r: dict) -> None:
    """The result line, and what OverlapNet's own settings must then say."""
    h, w = r["depth_shape"] or (0, 0)
    what = "depth, normal and intensity images recomputed from the raw scans" if r["recomputed"] else "depth images"
    typer.echo(
        f"wrote {r['dir']}: {r['frames']} {what} {h}x{w}, "
        f"{r['pairs']} pairs ({r['train']} train, {r['validation']} validation)"
    )
    if not r["recomputed"] and (h, w) != (64, 900):
        typer.echo(
            f"note: OverlapNet's network.yml must then set inputShape: [{h}, {w}] and use_normals: False "
            "(or pass --root for its own 64x900 depth and normals)",
            err=True,
        )


@app.command()
@command("export", kept="an export cut short leaves no partial output")
def liploc(
    store: Path = typer.Argument(..., help="finished label store (xmodal-prep)"),
    seq: str = typer.Option(..., "--seq", help="sequence to export, e.g. 00"),
    root: Path = typer.Option(..., "--root", help="KITTI root the store was made from (image_2 and velodyne)"),
    out: Path = typer.Option(..., "--out", help="writes OUT/<seq>/{camera,lidar,frame_id,pose}.npy and liploc.json"),
    crop: bool = typer.Option(
        True, "--crop/--no-crop", help="LIP-Loc's crop of the range image (rows 0-31, columns 300-599)"
    ),
    size: int = typer.Option(224, "--size", help="side of the square images (LIP-Loc's CFG.size)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace OUT/<seq> if it exists"),
) -> None:
    """LIP-Loc's camera and range-image inputs, preprocessed as its KITTI loader does (read them with LipLocDataset)."""
    from kitti_xmodal.export.liploc import export_liploc

    with _store_is_input():
        r = export_liploc(store, seq, out, root, crop=crop, size=size, overwrite=overwrite)
    typer.echo(f"wrote {r['dir']}: {r['frames']} camera and range images {r['size']}x{r['size']}")


def main(argv: list[str] | None = None) -> None:
    run(app, "export", argv)


if __name__ == "__main__":
    main()
