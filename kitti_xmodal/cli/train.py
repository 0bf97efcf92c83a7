"""Train the cross-modal model on a label store.

Settings resolve in this order, later winning: the preset, the --config file (JSON or TOML with
optional "model" and "train" sections, e.g. a previous run's config.json), then --set
assignments (``model.KEY=V`` / ``train.KEY=V``; a bare KEY goes to the training settings when it
names one, else to the model), then --epochs / --steps
(`kitti_xmodal.train.config.resolve_configs`, which the demo uses too). Run it under
``torchrun --nproc_per_node K`` for multi-process (DDP) training.
"""

from __future__ import annotations

from pathlib import Path

import typer

from kitti_xmodal.cli._app import LIST_FLAGS, check_out_path, command, run
from kitti_xmodal.cli._args import expand_list_flags

app = typer.Typer(add_completion=False, help=__doc__)


@app.command()
@command(
    "train",
    kept="the checkpoints written so far are kept in {out}; the same command with --resume continues from the last one",
)
def train_cmd(
    store: list[Path] = typer.Option(
        ...,
        "--store",
        help="label store(s) written by xmodal-prep, e.g. --store "
        "kitti.zarr kitti360.zarr (items of every store, in the order given)",
    ),
    preset: str = typer.Option("tiny", "--preset", help="model preset: tiny | paper"),
    out: Path = typer.Option(..., "--out", help="run directory (config.json, log.csv, last.pt)"),
    config: Path | None = typer.Option(None, "--config", help="JSON/TOML file with 'model' / 'train' sections"),
    set_: list[str] = typer.Option(
        [], "--set", help="KEY=VALUE override(s) (model.KEY / train.KEY), e.g. --set model.d_g=32 train.lr=2e-4"
    ),
    epochs: int | None = typer.Option(None, "--epochs", min=1, help="train this many epochs"),
    steps: int | None = typer.Option(None, "--steps", min=1, help="train this many steps (instead of --epochs)"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out where it stopped"),
    seq: list[str] = typer.Option(
        [],
        "--seq",
        help="sequence(s) to train on, as the stores name them (00, "
        "kitti360/0000; default: all); with several stores, each store's that it holds",
    ),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
) -> None:
    """Train on a label store and write checkpoints, the resolved config and a CSV log to --out."""
    import os

    from kitti_xmodal.train import config as train_config
    from kitti_xmodal.train.loop import train

    check_out_path(out)
    model_cfg, train_cfg = train_config.resolve_configs(preset, config, set_, epochs, steps)
    ckpt = train(list(store), out, model_cfg, train_cfg, resume=resume, progress=not quiet, seqs=seq or None)

    if int(os.environ.get("RANK", "0")) == 0:
        typer.echo(f"wrote {ckpt}, {out / 'config.json'} and {out / 'log.csv'}")


_LIST_FLAGS = ("--seq", "--store")


def _expand_lists(argv: list[str]) -> list[str]:
    """``--seq 00 05`` means two sequences; ``--set A=1 B=2`` two settings."""
    return expand_list_flags(argv, (*LIST_FLAGS, *_LIST_FLAGS))


def main(argv: list[str] | None = None) -> None:
    run(app, "train", argv, _LIST_FLAGS)


if __name__ == "__main__":
    main()
