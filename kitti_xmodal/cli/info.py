"""`xmodal-info STORE`: what a label store holds; `--check` verifies it (thin: parse, call, print)."""
from __future__ import annotations

import os
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, help=__doc__)


def _du(path: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(dirpath, f))
            except OSError:
                pass
    return total


def _fmt(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def _flat(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out.extend(_flat(v, f"{prefix}{k}."))
        else:
            out.append((f"{prefix}{k}", v))
    return out


def _progress_of_unfinished(store: Path) -> None:
    """For a half-written store, say how far each sequence got (from its done-masks)."""
    import numpy as np

    from kitti_xmodal.errors import StoreError
    from kitti_xmodal.store import open_store, schema

    try:
        s = open_store(store, require_complete=False)
    except StoreError:
        return
    for seq in s:
        parts = []
        for name, label in ((schema.DONE_FRAMES, "frame blocks"), (schema.DONE_PAIRS, "pair blocks")):
            if name in seq.group:
                d = np.asarray(seq.group[name][:], dtype=bool)
                parts.append(f"{label} {int(d.sum())}/{len(d)} done")
            else:
                parts.append(f"{label} not started")
        typer.echo(f"sequence {seq.name}: " + ", ".join(parts), err=True)


@app.command()
def info(
    store: Path = typer.Argument(..., help="label store written by xmodal-prep"),
    check: bool = typer.Option(False, "--check", help="verify the store, reading every chunk; exit 1 if it has problems"),
    quick: bool = typer.Option(False, "--quick", help="with --check: layout, chunk files present, masks and counts; chunks not all decoded, values not checked"),
) -> None:
    """Print sequences, frames, pairs, parameters and sizes of a label store."""
    from rich.console import Console
    from rich.table import Table

    from kitti_xmodal.errors import StoreError
    from kitti_xmodal.store import open_store, schema
    from kitti_xmodal.store.check import check_store

    console = Console()
    if check:
        problems = check_store(store, deep=not quick)
        if problems:
            for p in problems:
                # Plain echo: one line per problem whatever the terminal width, for grep and logs.
                typer.echo(f"problem: {p}")
            typer.echo(f"{store}: {len(problems)} problem(s)")
            raise typer.Exit(1)
        console.print(f"{store}: OK (complete, format version {schema.FORMAT_VERSION}, every check passed)")
        return
    try:
        s = open_store(store)
    except StoreError as exc:
        typer.echo(f"error: {exc}", err=True)
        _progress_of_unfinished(store)
        raise typer.Exit(1)
    console.print(f"[bold]{store}[/bold]  format {s.attrs.get('format')} v{s.attrs.get('format_version')}, "
                  f"toolkit {s.attrs.get('toolkit_version')}, complete, {_fmt(_du(store))} on disk")
    t = Table(title="sequences")
    for col in ("sequence", "frames", "skipped", "pairs", "corr pairs", "raw image", "crop box (raw px)", "size"):
        t.add_column(col, justify="right")
    for seq in s:
        c = seq.attrs.get("counts", {})
        h, w = seq.attrs.get("raw_image_size", ["?", "?"])
        t.add_row(seq.name, str(c.get("frames")), str(c.get("frames_skipped")), str(c.get("pairs")),
                  str(c.get("corr_pairs")), f"{w}x{h}", str(seq.attrs.get("crop_box_raw_px")),
                  _fmt(_du(store / schema.SEQUENCES_GROUP / seq.name)))
    console.print(t)
    first = s[s.sequences[0]]
    p = Table(title=f"parameters (sequence {first.name}; every sequence records its own)")
    p.add_column("setting")
    p.add_column("value", justify="right")
    for k, v in _flat(first.attrs["config"]):
        p.add_row(k, str(v))
    p.add_row("K_net", str([[round(x, 3) for x in r] for r in first.K_net.tolist()]))
    console.print(p)
    a = Table(title=f"arrays (sequence {first.name})")
    for col in ("array", "dtype", "shape", "chunks", "stored"):
        a.add_column(col, justify="right")
    for name in schema.ARRAY_NAMES:
        arr = first.group[name]
        a.add_row(name, str(arr.dtype), str(tuple(arr.shape)), str(tuple(arr.chunks)),
                  _fmt(_du(store / schema.SEQUENCES_GROUP / first.name / name)))
    console.print(a)
    for seq in s:
        for sk in seq.attrs.get("skipped_frames", []):
            console.print(f"sequence {seq.name}: frame {sk['frame_id']} skipped: {sk['reason']}", highlight=False)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
