"""Recall@N of checkpoints on a prepared sequence."""

from __future__ import annotations

from pathlib import Path

import typer

from kitti_xmodal.cli._app import LIST_FLAGS, check_out_path, command, run, usage_error
from kitti_xmodal.cli._args import expand_list_flags

app = typer.Typer(add_completion=False, help=__doc__)


@app.command()
@command("eval", kept="the descriptors computed so far are cached in {out}/cache; the same command reuses them")
def eval_cmd(
    ctx: typer.Context,
    store: Path = typer.Option(..., "--store", help="label store written by xmodal-prep"),
    seq: list[str] = typer.Option(..., "--seq", help="sequence(s) to evaluate (repeat for several)"),
    checkpoint: list[str] = typer.Option(
        [], "--checkpoint", help="checkpoint .pt file(s), each optionally LABEL=PATH; repeat or list several"
    ),
    out: Path = typer.Option(..., "--out", help="output directory (results.json, results.md, plots, cache)"),
    view_stride: int = typer.Option(30, "--view-stride", help="Δ at test time, in stored range columns"),
    random_yaw: bool = typer.Option(
        False, "--random-yaw", help="also rotate every database cloud by a seeded random yaw"
    ),
    root: Path | None = typer.Option(
        None,
        "--root",
        envvar="KITTI_ROOT",
        show_envvar=True,
        help="with --random-yaw: KITTI-layout folder the store was made from; rotate raw "
        "scans by continuous yaws and re-project them instead of rolling columns; "
        "default $KITTI_ROOT",
    ),
    seed: int = typer.Option(0, "--seed", help="seed of the random yaws, example picks and untrained weights"),
    batch: int = typer.Option(16, "--batch", help="images / clouds per forward pass"),
    threshold: float = typer.Option(10.0, "--threshold", help="success radius, metres"),
    untrained: list[str] = typer.Option(
        [], "--untrained", help="also evaluate seeded random weights of this preset (chance level)"
    ),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
    index: str = typer.Option(
        "chunked",
        "--index",
        help="top-K search: chunked (NumPy) | faiss (exact FAISS flat index, needs faiss-cpu; same rankings)",
    ),
    length: list[str] = typer.Option(
        ["full"],
        "--length",
        help="sequence length(s), one row each: full | third "
        "(the first third of the frames in recording order); the paper's Table III "
        "protocol is --length full third",
    ),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bars"),
) -> None:
    """Evaluate checkpoints: database = every cloud (multi-view), queries = every image."""
    from kitti_xmodal.eval import UNTRAINED_PREFIX, EvalConfig, evaluate

    specs = [c for c in checkpoint] + [UNTRAINED_PREFIX + p for p in untrained]
    if not specs:
        usage_error("give --checkpoint CKPT and/or --untrained PRESET")
    check_out_path(out)
    source = ctx.get_parameter_source("root")
    if root is not None and random_yaw and source is not None and source.name == "ENVIRONMENT":
        # Named, because a $KITTI_ROOT left set for another dataset would feed other scans in.
        typer.echo(
            f"note: re-projecting the raw scans of {root} ($KITTI_ROOT); they must be the inputs of {store}", err=True
        )
    cfg = EvalConfig(
        view_stride=view_stride,
        random_yaw=random_yaw,
        seed=seed,
        batch=batch,
        threshold=threshold,
        device=device,
        index=index,
        lengths=tuple(v for part in length for v in part.split(",") if v),
    )
    evaluate(store, seq, specs, out, cfg, root=root, progress=not quiet)
    typer.echo((out / "results.md").read_text())
    typer.echo(f"wrote {out / 'results.json'}, {out / 'results.md'} and the plots in {out}")


_LIST_FLAGS = ("--checkpoint", "--seq", "--untrained", "--length")


def _expand_checkpoint_lists(argv: list[str]) -> list[str]:
    """``--checkpoint A B C`` means three checkpoints; the same for ``--seq`` and ``--untrained``."""
    return expand_list_flags(argv, (*LIST_FLAGS, *_LIST_FLAGS))


def main(argv: list[str] | None = None) -> None:
    run(app, "eval", argv, _LIST_FLAGS)


if __name__ == "__main__":
    main()
