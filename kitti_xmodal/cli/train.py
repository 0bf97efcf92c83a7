"""`xmodal-train`: train the cross-modal model on a label store (thin: parse, call, print).

Settings resolve in this order, later winning: the preset, the --config file (JSON or TOML with
optional "model" and "train" sections, e.g. a previous run's config.json), then --set
assignments (``model.KEY=V`` / ``train.KEY=V``; a bare KEY goes to the training settings when it
names one, else to the model), then --epochs / --steps. Run it under
``torchrun --nproc_per_node K`` for multi-process (DDP) training.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, List, Optional

import typer

from kitti_xmodal.cli._args import expand_list_flags

app = typer.Typer(add_completion=False, help=__doc__)


def _read_config_file(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ValueError(f"{path}: no such config file")
    text = path.read_text()
    try:
        if path.suffix.lower() == ".toml":
            import tomllib

            doc = tomllib.loads(text)
        else:
            doc = json.loads(text)
    except Exception as exc:
        raise ValueError(f"{path}: not valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'} ({exc})") from None
    if not isinstance(doc, dict) or not set(doc) & {"model", "train"}:
        raise ValueError(f"{path}: expected a 'model' and/or 'train' section")
    return doc


def resolve_configs(preset: str, config_file: Optional[Path], assignments: List[str],
                    epochs: Optional[int], steps: Optional[int]):
    """(ModelConfig, TrainConfig) from the preset, a file, --set strings and the length flags."""
    from kitti_xmodal.model import ModelConfig
    from kitti_xmodal.train.config import TrainConfig

    model_cfg = ModelConfig.preset(preset)
    train_cfg = TrainConfig()
    if config_file is not None:
        doc = _read_config_file(config_file)
        if "model" in doc:
            model_cfg = ModelConfig.from_dict({**model_cfg.to_dict(), **doc["model"]})
        if "train" in doc:
            train_cfg = TrainConfig.from_dict({**train_cfg.to_dict(), **doc["train"]})
    train_keys = TrainConfig.field_names()
    m_set, t_set = [], []
    for item in assignments:
        key = item.split("=", 1)[0].strip()
        if key.startswith("model."):
            m_set.append(item.split(".", 1)[1])
        elif key.startswith("train."):
            t_set.append(item.split(".", 1)[1])
        elif key.split(".")[0] in train_keys:
            t_set.append(item)
        else:
            m_set.append(item)
    model_cfg = model_cfg.with_overrides(m_set)
    train_cfg = train_cfg.with_overrides(t_set)
    if epochs is not None and steps is not None:
        raise ValueError("give --epochs or --steps, not both")
    for flag, value in (("--epochs", epochs), ("--steps", steps)):
        if value is not None and value < 1:
            from kitti_xmodal.errors import ConfigError

            # steps=0 inside TrainConfig means "train by epochs": a flag of 0 must not turn into that
            raise ConfigError(f"{flag} {value}: must be an integer >= 1")
    if epochs is not None:
        train_cfg = train_cfg.with_overrides([f"epochs={epochs}", "steps=0"])
    if steps is not None:
        train_cfg = train_cfg.with_overrides([f"steps={steps}"])
    return model_cfg, train_cfg


@app.command()
def train_cmd(
    store: Path = typer.Option(..., "--store", help="label store written by xmodal-prep"),
    preset: str = typer.Option("tiny", "--preset", help="model preset: tiny | paper"),
    out: Path = typer.Option(..., "--out", help="run directory (config.json, log.csv, last.pt)"),
    config: Optional[Path] = typer.Option(None, "--config", help="JSON/TOML file with 'model' / 'train' sections"),
    set_: List[str] = typer.Option([], "--set", help="KEY=VALUE override (model.KEY / train.KEY); repeatable"),
    epochs: Optional[int] = typer.Option(None, "--epochs", min=1, help="train this many epochs"),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="train this many steps (instead of --epochs)"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out where it stopped"),
    seq: List[str] = typer.Option([], "--seq", help="sequence(s) to train on (default: all in the store)"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
) -> None:
    """Train on a label store and write checkpoints, the resolved config and a CSV log to --out."""
    from kitti_xmodal.errors import XmodalError
    from kitti_xmodal.train.loop import train

    try:
        model_cfg, train_cfg = resolve_configs(preset, config, set_, epochs, steps)
        ckpt = train(store, out, model_cfg, train_cfg, resume=resume, progress=not quiet, seqs=seq or None)
    except (XmodalError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1)
    import os

    if int(os.environ.get("RANK", "0")) == 0:
        typer.echo(f"wrote {ckpt}, {out / 'config.json'} and {out / 'log.csv'}")


_LIST_FLAGS = ("--seq",)


def _expand_lists(argv: list[str]) -> list[str]:
    """``--seq 00 05`` means two sequences."""
    return expand_list_flags(argv, _LIST_FLAGS)


def main() -> None:
    app(args=_expand_lists(sys.argv[1:]), prog_name="xmodal-train")


if __name__ == "__main__":
    main()
