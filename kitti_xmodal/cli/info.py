"""What a label store holds; --check verifies it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer

from kitti_xmodal.cli._app import check_out_path, classify, command, run, usage_error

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


FOV_RULE_TEXT = {
    "sensor": "points outside the LiDAR's vertical field of view are not visible",
    "clip": "points outside the LiDAR's vertical field of view are clipped into the border rows, as in the paper",
}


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


def _describe(path: Path, s) -> dict:
    """Everything the text output shows, as JSON-ready values (``--json`` prints this)."""
    from kitti_xmodal.store import schema
    from kitti_xmodal.store.stats import store_stats

    first = s[s.sequences[0]]
    return {
        "store": str(path),
        "format": s.attrs.get("format"),
        "format_version": s.attrs.get("format_version"),
        "toolkit_version": s.attrs.get("toolkit_version"),
        "complete": True,
        "bytes_on_disk": _du(path),
        "fov_rule": {seq.name: seq.fov_rule for seq in s},
        "sequences": [
            {
                "sequence": seq.name,
                **{k: seq.attrs.get("counts", {}).get(k) for k in ("frames", "frames_skipped", "pairs", "corr_pairs")},
                "raw_image_size": seq.attrs.get("raw_image_size"),
                "crop_box_raw_px": seq.attrs.get("crop_box_raw_px"),
                "bytes_on_disk": _du(path / schema.group_path(seq.name)),
                "unposed_frames": seq.attrs.get("unposed_frames"),
                "skipped_frames": list(seq.attrs.get("skipped_frames", [])),
            }
            for seq in s
        ],
        "parameters": {"sequence": first.name, "config": first.attrs["config"], "K_net": first.K_net.tolist()},
        "arrays": {
            "sequence": first.name,
            "arrays": [
                {
                    "array": name,
                    "dtype": str(first.group[name].dtype),
                    "shape": list(first.group[name].shape),
                    "chunks": list(first.group[name].chunks),
                    "bytes_on_disk": _du(path / schema.group_path(first.name) / name),
                }
                for name in schema.ARRAY_NAMES
            ],
        },
        "statistics": store_stats(s),
    }


def _num(v, fmt: str = ".1f") -> str:
    return "-" if v is None else format(v, fmt)


#: The width tables may take where stdout is no terminal: unbounded in practice.
PIPE_WIDTH = 10_000


def _console():
    """A console whose output is never cut: results stay one line, and where stdout is a pipe or
    a file (where Rich would lay tables out for 80 columns and cut cells, "kitti3…") every
    table takes the width its cells need."""
    from rich.console import Console

    console = Console(soft_wrap=True)
    return console if console.is_terminal else Console(soft_wrap=True, width=PIPE_WIDTH)


def _table(title: str, *columns: str):
    """A table of right-aligned columns ("<name": left-aligned) whose cells fold onto more
    lines in a narrow terminal rather than lose characters."""
    from rich.table import Table

    t = Table(title=title)
    for col in columns:
        t.add_column(col.lstrip("<"), justify="left" if col.startswith("<") else "right", overflow="fold")
    return t


def _print_text(console, doc: dict) -> None:
    """The human-readable report: summary and sequences, settings and arrays, label statistics,
    skipped frames."""
    console.print(
        f"[bold]{doc['store']}[/bold]  format {doc['format']} v{doc['format_version']}, "
        f"toolkit {doc['toolkit_version']}, complete, {_fmt(doc['bytes_on_disk'])} on disk"
    )
    fov_rules = sorted(set(doc["fov_rule"].values()))
    text = FOV_RULE_TEXT.get(fov_rules[0], "?") if len(fov_rules) == 1 else "differs by sequence"
    console.print(f"field-of-view rule: {', '.join(fov_rules)} ({text})", highlight=False)
    t = _table(
        "sequences", "sequence", "frames", "skipped", "pairs", "corr pairs", "raw image", "crop box (raw px)", "size"
    )
    for q in doc["sequences"]:
        h, w = q["raw_image_size"] or ["?", "?"]
        t.add_row(
            q["sequence"],
            str(q["frames"]),
            str(q["frames_skipped"]),
            str(q["pairs"]),
            str(q["corr_pairs"]),
            f"{w}x{h}",
            str(q["crop_box_raw_px"]),
            _fmt(q["bytes_on_disk"]),
        )
    console.print(t)
    for q in doc["sequences"]:
        if q.get("unposed_frames"):  # KITTI-360: frames without a pose (the car stood) are not used
            console.print(
                f"sequence {q['sequence']}: {q['unposed_frames']} scans/images without a pose, not used",
                highlight=False,
            )
    _print_settings(console, doc)
    rules = doc["statistics"]["rules"]
    for name, q in doc["statistics"]["sequences"].items():
        _print_labels(console, name, q, rules)
    for q in doc["sequences"]:
        for sk in q["skipped_frames"]:
            console.print(f"sequence {q['sequence']}: frame {sk['frame_id']} skipped: {sk['reason']}", highlight=False)


def _print_settings(console, doc: dict) -> None:
    """The parameters and the arrays of the first sequence."""
    par = doc["parameters"]
    p = _table(f"parameters (sequence {par['sequence']}; every sequence records its own)", "<setting", "value")
    for k, v in _flat(par["config"]):
        p.add_row(k, str(v))
    p.add_row("K_net", str([[round(x, 3) for x in r] for r in par["K_net"]]))
    console.print(p)
    a = _table(f"arrays (sequence {doc['arrays']['sequence']})", "array", "dtype", "shape", "chunks", "stored")
    for r in doc["arrays"]["arrays"]:
        a.add_row(r["array"], r["dtype"], str(tuple(r["shape"])), str(tuple(r["chunks"])), _fmt(r["bytes_on_disk"]))
    console.print(a)


def _count_cells(d: dict) -> tuple[str, ...]:
    """count, mean, median, min, max of a per-item count (min and max are whole numbers)."""
    return str(d["count"]), _num(d["mean"]), _num(d["median"]), _num(d["min"], ".0f"), _num(d["max"], ".0f")


def _print_labels(console, name: str, q: dict, rules: dict) -> None:
    """The label statistics of one sequence: a table and the revisit line."""
    v = q["views"]
    lt = _table(
        f"labels of sequence {name} (pairs t1 != t2 of usable frames; best of the stored views, "
        f"L = {v['width']}, Δ = {v['stride']}; positive: S >= τs+ = {rules['tau_s_pos']})",
        "<statistic",
        "count",
        "mean",
        "median",
        "min",
        "max",
    )
    pi = q["positives_per_image"]
    lt.add_row(f"positives per image ({pi['images_without_positive']} images without one)", *_count_cells(pi))
    cp = q["correspondences_per_pair"]
    lt.add_row(f"correspondences per pair ({cp['at_cap']} at the cap of {cp['cap']})", *_count_cells(cp))
    for b in q["best_view_similarity_by_distance"]:
        lo, hi = b["band_m"]
        frac = "-" if b["positive_fraction"] is None else f"{100 * b['positive_fraction']:.0f}% positive"
        lt.add_row(
            f"best-view S, {lo:g}-{hi:g} m ({frac})",
            str(b["count"]),
            _num(b["mean"], ".3f"),
            _num(b["median"], ".3f"),
            _num(b["min"], ".3f"),
            _num(b["max"], ".3f"),
        )
    console.print(lt)
    rv = q["revisit_pairs"]
    console.print(
        f"sequence {name}: {q['pairs']} pairs, {q['positives']} positive; revisits (frames more than "
        f"{rules['revisit_frames']} apart): {rv['pairs']} pairs, {rv['positives']} positive, from "
        f"{rv['images']} images",
        highlight=False,
    )


@app.command()
@command("info", kept="nothing was changed")
def info(
    store: Path = typer.Argument(..., help="label store written by xmodal-prep"),
    check: bool = typer.Option(
        False, "--check", help="verify the store, reading every chunk; exit 1 if it has problems"
    ),
    quick: bool = typer.Option(
        False,
        "--quick",
        help="with --check: layout, chunk files present, masks and counts; chunks not all decoded, values not checked",
    ),
    as_json: bool = typer.Option(False, "--json", help="print everything as one JSON document instead of tables"),
    show_pair: int | None = typer.Option(
        None, "--show-pair", help="draw pair row I (image, range image, S per view) into the PNG given by --out"
    ),
    seq: str | None = typer.Option(None, "--seq", help="with --show-pair: the sequence (default: the only one)"),
    out: Path | None = typer.Option(None, "--out", help="with --show-pair: the PNG file to write"),
) -> None:
    """Print sequences, frames, pairs, parameters, sizes and label statistics of a label store."""

    from kitti_xmodal.errors import DamagedStoreError, StoreError
    from kitti_xmodal.store import open_store, schema
    from kitti_xmodal.store.check import check_store

    console = _console()
    if check:
        open_store(store, require_complete=False)  # no store there at all: exit 2, as in every command
        problems = check_store(store, deep=not quick)
        if problems:
            for p in problems:
                # Plain echo: one line per problem whatever the terminal width, for grep and logs.
                typer.echo(f"problem: {p}")
            typer.echo(f"{store}: {len(problems)} problem(s)")
            raise typer.Exit(1)
        console.print(f"{store}: OK (complete, format version {schema.FORMAT_VERSION}, every check passed)")
        return
    if show_pair is not None and out is None:
        usage_error("--show-pair needs --out FILE.png")
    try:
        s = open_store(store)
    except DamagedStoreError:
        raise  # one line, exit 2: the command's error handling says it
    except StoreError as exc:
        typer.echo(f"error: {exc}", err=True)
        _progress_of_unfinished(store)
        raise typer.Exit(classify(exc)[0]) from None
    if show_pair is not None:
        from kitti_xmodal.store.show import show_pair as draw

        if seq is None and len(s) > 1:
            usage_error(f"{store} holds sequences {', '.join(s.sequences)}; choose one with --seq")
        check_out_path(out.parent if out.parent != Path("") else Path("."))
        path = draw(s[seq or s.sequences[0]], show_pair, out)
        typer.echo(f"wrote {path}")
        return
    doc = _describe(store, s)
    if as_json:
        typer.echo(json.dumps(doc, indent=1))
    else:
        _print_text(console, doc)


def main(argv: list[str] | None = None) -> None:
    run(app, "info", argv)


if __name__ == "__main__":
    main()
