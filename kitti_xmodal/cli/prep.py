"""Compute every label of KITTI-format sequences into one zarr store (data_spec.md describes it)."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from kitti_xmodal.cli._app import check_out_path, command, run, usage_error, version_option
from kitti_xmodal.cli._args import expand_list_flags  # noqa: F401  (the list expansion tests use it)

app = typer.Typer(add_completion=False, help=__doc__, no_args_is_help=True)


@app.callback()
def _root(version: bool = version_option("prep")) -> None:
    """Prepare label stores (see data_spec.md for what they hold)."""
    # A callback keeps `kitti` a named subcommand: Typer collapses a one-command app otherwise,
    # and other datasets get their own subcommand later.


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1024 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TB"


_KEPT = "finished blocks are kept in {out}; rerun the same command to resume"


# Options every layout's subcommand takes, declared once.
_WORKERS = typer.Option(1, "--workers", min=1, help="local worker processes (1 = in this process)")
_DASK = typer.Option(None, "--dask", help="run on a Dask cluster, e.g. tcp://HOST:8786 (shared filesystem)")
_OVERWRITE = typer.Option(False, "--overwrite", help="replace a store made with other settings or inputs")
_SKIP_BAD = typer.Option(False, "--skip-bad", help="record frames with bad input as skipped instead of stopping")
_REPAIR = typer.Option(
    False,
    "--repair",
    help="re-verify every chunk of the store this command made and "
    "recompute exactly the blocks owning a bad or missing one",
)
_DRY_RUN = typer.Option(False, "--dry-run", help="print the plan (frames, pairs, blocks, size) and write nothing")
_QUIET = typer.Option(False, "--quiet", help="no progress bars")
_NO_SCRATCH = typer.Option(
    False,
    "--no-scratch",
    help="recompute each frame's geometry in the pair phase instead of keeping it beside the store "
    "in STORE.scratch/ during the run (about 0.8 MB a KITTI frame, 3.7 GB for KITTI-00; slower, no extra disk)",
)


@app.command()
@command("prep", kept=_KEPT)
def kitti(
    root: Path | None = typer.Option(
        None, "--root", help="KITTI odometry folder (holds sequences/ and poses/); default $KITTI_ROOT"
    ),
    seq: list[str] = typer.Option(..., "--seq", help="sequence(s), e.g. --seq 00 01 02"),
    out: Path | None = typer.Option(None, "--out", help="label store to write (a directory, e.g. kitti.zarr)"),
    workers: int = _WORKERS,
    dask: str | None = _DASK,
    overwrite: bool = _OVERWRITE,
    poses: Path | None = typer.Option(
        None, "--poses", help="poses file (e.g. SemanticKITTI poses for 11-21); one sequence only"
    ),
    start: int | None = typer.Option(None, "--start", help="first frame (index into the sequence)"),
    stop: int | None = typer.Option(None, "--stop", help="stop before this frame index"),
    set_: list[str] = typer.Option(
        [], "--set", help="override a setting, e.g. --set pair.epsilon=0.5 range.width=1024"
    ),
    skip_bad: bool = _SKIP_BAD,
    repair: bool = _REPAIR,
    dry_run: bool = _DRY_RUN,
    quiet: bool = _QUIET,
    no_scratch: bool = _NO_SCRATCH,
) -> None:
    """Prepare KITTI odometry sequences: range images, network images, pairs, views, correspondences."""
    root, cfg = _root_folder(root, "KITTI_ROOT"), _settings(set_)
    options = _options("kitti", workers, dask, overwrite, poses, start, stop, skip_bad, repair, quiet, no_scratch)
    _prep(root, seq, out, cfg, options, dry_run)


@app.command()
@command("prep", kept=_KEPT)
def kitti360(
    root: Path | None = typer.Option(
        None,
        "--root",
        help="KITTI-360 folder (holds calibration/, data_poses/, data_2d_raw/, data_3d_raw/); default $KITTI360_ROOT",
    ),
    seq: list[str] = typer.Option(
        ..., "--seq", help="drive number(s), e.g. --seq 0000 0002 (store groups kitti360/0000, ...)"
    ),
    out: Path | None = typer.Option(None, "--out", help="label store to write (a directory, e.g. kitti360.zarr)"),
    workers: int = _WORKERS,
    dask: str | None = _DASK,
    overwrite: bool = _OVERWRITE,
    poses: Path | None = typer.Option(
        None,
        "--poses",
        help="cam0_to_world-format poses file instead of data_poses/DRIVE/cam0_to_world.txt; one drive only",
    ),
    start: int | None = typer.Option(None, "--start", help="first posed frame (index into cam0_to_world.txt)"),
    stop: int | None = typer.Option(None, "--stop", help="stop before this posed frame index"),
    set_: list[str] = typer.Option([], "--set", help="override a setting, e.g. --set pair.epsilon=0.5"),
    skip_bad: bool = _SKIP_BAD,
    repair: bool = _REPAIR,
    dry_run: bool = _DRY_RUN,
    quiet: bool = _QUIET,
    no_scratch: bool = _NO_SCRATCH,
) -> None:
    """Prepare KITTI-360 drives (posed frames of rectified camera 0 and the Velodyne) into groups kitti360/<drive>."""
    root, cfg = _root_folder(root, "KITTI360_ROOT"), _settings(set_)
    options = _options("kitti360", workers, dask, overwrite, poses, start, stop, skip_bad, repair, quiet, no_scratch)
    _prep(root, seq, out, cfg, options, dry_run)


def _options(layout, workers, dask, overwrite, poses, start, stop, skip_bad, repair, quiet, no_scratch):
    """The `PrepOptions` of a subcommand's flags (both layouts take the same ones)."""
    from kitti_xmodal.prep import PrepOptions

    return PrepOptions(
        workers=workers,
        overwrite=overwrite,
        repair=repair,
        poses=poses,
        start=start,
        stop=stop,
        skip_bad=skip_bad,
        layout=layout,
        dask_address=dask,
        progress=not quiet,
        keep_geometry=not no_scratch,
    )


def _root_folder(root: Path | None, env_name: str) -> Path:
    """``--root``, else the folder the environment variable ``env_name`` names."""
    if root is None:
        env = os.environ.get(env_name)
        if not env:
            usage_error(f"give --root or set {env_name}")
        root = Path(env)
    return root


def _settings(assignments: list[str]):
    from kitti_xmodal.config import PrepConfig

    return PrepConfig().with_overrides(assignments)


def _prep(root: Path, seq: list[str], out: Path | None, cfg, options, dry_run: bool) -> None:
    """Print the plan (``--dry-run``), or prepare the store and say what was done."""
    from rich.console import Console

    from kitti_xmodal.prep import prepare

    # Results on stdout, progress and errors on stderr: `> file` captures the results only.
    console = Console(soft_wrap=True)  # a line of results stays one line in a file
    if dry_run:
        _print_plan(console, root, seq, cfg, options)
        return
    if out is None:
        usage_error("give --out STORE")
    check_out_path(out)
    result = prepare(root, seq, out, config=cfg, options=options)
    _report(console, result, options.repair)


def _print_plan(console, root: Path, seq: list[str], cfg, options) -> None:
    """The plan's table (frames, pairs, blocks, size) and the resolved settings, on stdout."""
    from rich.table import Table

    from kitti_xmodal.prep import plan_only

    _, est = plan_only(root, seq, cfg, options)
    table = Table(title=f"plan for {root}")
    for col in (
        "sequence",
        "frames",
        "pairs",
        "corr pairs",
        "frame blocks",
        "pair blocks",
        "corr chunks",
        "raw image",
        "size (uncompressed)",
    ):
        table.add_column(col, justify="right")
    for e in est:
        table.add_row(
            e["sequence"],
            str(e["frames"]),
            str(e["pairs"]),
            str(e["corr_pairs"]),
            str(e["frame_blocks"]),
            str(e["pair_blocks"]),
            str(e["corr_chunks"]),
            f"{e['raw_image_size'][1]}x{e['raw_image_size'][0]}",
            _fmt_bytes(e["bytes_uncompressed"]),
        )
    console.print(table)
    console.print(f"settings: {cfg.to_json()}")


def _report(console, result, repair: bool) -> None:
    """What the run did: the repair's findings, nothing to do, or the store written."""
    stats, path = result.stats, result.store
    if "repair" in stats:  # asked for, or taken up by the run (a damaged record, a repair cut short)
        for line in stats.get("repair_cause", []) if not repair else []:
            typer.echo(f"damaged record: {line}; repairing the store")
        found = stats.get("repair", {}).get("problems", [])
        for line in found:
            typer.echo(f"found: {line}")
        redone = [
            f"sequence {s}: {len(r.get('frame_blocks', []))} frame block(s), {len(r.get('pair_blocks', []))} pair block(s)"
            for s, r in stats.get("repair", {}).get("recomputed", {}).items()
        ]
        verdict = (
            f"{len(found)} bad or missing chunk(s), recomputed {'; '.join(redone)}"
            if found
            else "every chunk verified, nothing to recompute"
        )
        typer.echo(f"repaired {path}: {verdict}; inspect it with: xmodal-info --check {path}")
    elif stats.get("state") == "complete":
        console.print(f"{path}: already complete with these settings and inputs; nothing to do")
    else:
        console.print(
            f"wrote {path} in {stats.get('total_s', 0):.1f} s ({stats.get('executor')}, "
            f"{stats.get('workers')} worker(s)); inspect it with: xmodal-info {path}"
        )


_LIST_FLAGS = ("--seq", "--set")


def main(argv: list[str] | None = None) -> None:
    run(app, "prep", argv, _LIST_FLAGS)


if __name__ == "__main__":
    main()
