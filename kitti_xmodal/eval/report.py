"""Tables and recall plots from the results of :func:`kitti_xmodal.eval.evaluate` (the per-model
figures: :mod:`kitti_xmodal.eval.figures`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .figures import colourise_range, plot_examples

__all__ = ["markdown_table", "figure_links", "plot_recall_curves", "plot_examples", "colourise_range"]

#: The figures every model gets per sequence, as (results key, what the link says).
FIGURES = (
    ("examples_png", "retrieval examples"),
    ("map_png", "map of the top-1 distances"),
    ("top1_histogram_png", "top-1 distance histogram"),
)


def file_part(key: str) -> str:
    """A results key as part of a file name (store names hold a '/': ``kitti360/0000`` -> ``kitti360-0000``)."""
    return key.replace("/", "-").replace("@", "-")


def recall_png(key: str) -> str:
    """The file name of the Recall@N plot of a results key."""
    return f"recall-{file_part(key)}.png"


def _pct(v) -> str:
    if v is None or v != v:  # none measured, or NaN
        return "–"
    return f"{100.0 * v:.1f}"


def markdown_table(results: dict[str, Any]) -> str:
    """One row per (sequence, checkpoint): recalls in %, random-yaw recalls beside them when measured."""
    seqs = results["sequences"]
    any_yaw = any("random_yaw" in r for s in seqs.values() for r in s.values())
    head = ["seq", "model", "views", "R@1", "R@5", "R@10", "R@1%"]
    if any_yaw:
        head += ["yaw R@1", "yaw R@5", "yaw R@10", "yaw R@1%", "roll Δcos (k=1)", "unrelated Δcos"]
    head += ["spread", "hubs", "ms/image", "ms/cloud"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for seq, by_model in seqs.items():
        for label, r in by_model.items():
            st = r["standard"]
            row = [
                seq,
                label,
                str(r["n_views"]),
                _pct(st["R@1"]),
                _pct(st["R@5"]),
                _pct(st["R@10"]),
                f"{_pct(st['R@1%'])} (N={st['n_1pct']})",
            ]
            if any_yaw:
                y = r.get("random_yaw")
                if y is None:
                    row += ["–"] * 6
                else:
                    rc = r.get("roll_change") or {}
                    k1 = rc.get("by_k") or {}
                    first = k1[min(k1)] if k1 else None
                    row += [
                        _pct(y["R@1"]),
                        _pct(y["R@5"]),
                        _pct(y["R@10"]),
                        _pct(y["R@1%"]),
                        "–" if first is None else f"{first:.3g}",
                        "–" if rc.get("unrelated") is None else f"{rc['unrelated']:.3g}",
                    ]
            sp = r["speed"]
            spread = (r.get("descriptor_spread") or {}).get("images")
            hub = (r.get("hubness") or {}).get("top_share")
            row += [
                "–" if spread is None else f"{spread:.2g}",
                _pct(hub),
                f"{sp['ms_per_image']:.1f}",
                f"{sp['ms_per_cloud']:.1f}",
            ]
            lines.append("| " + " | ".join(row) + " |")
        ch = results.get("chance", {}).get(seq)
        if ch:
            row = [
                seq,
                "*random ranking*",
                "–",
                _pct(ch["R@1"]),
                _pct(ch["R@5"]),
                _pct(ch["R@10"]),
                f"{_pct(ch['R@1%'])} (N={ch['n_1pct']})",
            ]
            row += ["–"] * (len(head) - len(row))
            lines.append("| " + " | ".join(row) + " |")
    q = next(iter(next(iter(seqs.values())).values()))["standard"]
    lines.append("")
    lines.append(
        f"Recall in % of {q['queries']} queries (query's own cloud removed; success = a top-N cloud within "
        f"{results['settings']['threshold']:g} m; {q['queries_without_positive']} queries without any "
        f"cloud in range left out). Views: per cloud at stride {results['settings']['view_stride']} columns. "
        f"*Random ranking*: the expected recall of a uniformly random order (the chance floor). "
        f"spread: mean cosine distance between the descriptors of different query images (near 0 = collapsed). "
        f"hubs: share of all top-10 slots held by the 5 most frequent clouds (a ranking that favours no cloud gives "
        f"about 5 / database size; high values: a few hub clouds top most lists, near the query or not). "
        f"ms: model time per query image and per database cloud (all its views), batch "
        f"{results['settings']['batch']}, {results['settings']['device']}, {results['settings']['torch_threads']} threads."
    )
    if any_yaw:
        lines.append(
            "yaw: database clouds rotated by a seeded random yaw (whole range columns), queries unchanged. "
            "roll Δcos: mean cosine distance between a view and the same content after rolling the cloud by one view "
            "stride (0 = exactly yaw-equivariant); unrelated Δcos: the same between different clouds, for scale."
        )
    return "\n".join(lines) + "\n"


def plot_recall_curves(results: dict[str, Any], path: str | Path, seq: str | None = None) -> Path:
    """Recall@N for N = 1..50, one curve per checkpoint (dashed: random yaw), PNG via the Agg backend."""
    import matplotlib.pyplot as plt

    fig = recall_figure(results, seq)
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def recall_figure(results: dict[str, Any], seq: str | None = None):
    """The matplotlib figure of ``plot_recall_curves`` (the caller closes it)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    seqs = results["sequences"]
    seq = seq or next(iter(seqs))
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, r) in enumerate(seqs[seq].items()):
        c = colours[i % len(colours)]
        curve = np.asarray(r["standard"]["curve"], dtype=float) * 100
        ax.plot(np.arange(1, len(curve) + 1), curve, color=c, label=label)
        if "random_yaw" in r:
            cy = np.asarray(r["random_yaw"]["curve"], dtype=float) * 100
            ax.plot(np.arange(1, len(cy) + 1), cy, color=c, ls="--", label=f"{label} (random yaw)")
    ch = results.get("chance", {}).get(seq)
    if ch and ch["curve"]:
        cc = np.asarray(ch["curve"], dtype=float) * 100
        ax.plot(np.arange(1, len(cc) + 1), cc, color="grey", ls=":", label="random ranking")
    ax.set_xlabel("N (number of top clouds)")
    ax.set_ylabel("Recall@N (%)")
    # A little room beyond 0 and 100: a curve that reaches 100% (or stays at 0%) would otherwise
    # lie on the frame and vanish; the ticks still end at 100.
    ax.set_ylim(-1.5, 101.5)
    ax.set_yticks(np.arange(0, 101, 20))
    ax.set_xlim(1, None)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # N counts clouds
    ax.grid(alpha=0.3)
    ax.set_title(f"Image-to-LiDAR Recall@N, sequence {seq}")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return fig


def figure_links(results: dict[str, Any], prefix: str = "") -> str:
    """A Markdown list: per sequence, the recall plot and each model's figures (paths relative to
    the eval folder, after ``prefix``)."""
    lines = []
    for key, by_model in results["sequences"].items():
        lines.append(f"- sequence {key}: [Recall@N]({prefix}{recall_png(key)})")
        for label, r in by_model.items():
            links = [f"[{text}]({prefix}{r[k]})" for k, text in FIGURES if r.get(k)]
            if links:
                lines.append(f"  - {label}: " + ", ".join(links))
    return "\n".join(lines) + "\n"


def json_default(o):
    """`json.dumps`'s ``default`` for results: NumPy scalars and arrays as plain numbers and lists."""
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def model_line(label: str, e: dict) -> str:
    """The line printed per model and sequence: recalls in %, random-yaw recalls, speed."""
    st = e["standard"]
    txt = f"  {label}: R@1 {_pct(st['R@1'])}  R@5 {_pct(st['R@5'])}  R@10 {_pct(st['R@10'])}  R@1% {_pct(st['R@1%'])}"
    if "random_yaw" in e:
        y = e["random_yaw"]
        txt += f"  | random yaw R@1 {_pct(y['R@1'])}  R@1% {_pct(y['R@1%'])}"
    sp = e["speed"]
    return txt + f"  | {sp['ms_per_image']:.1f} ms/image, {sp['ms_per_cloud']:.1f} ms/cloud"


def console_say(progress: bool):
    """A print function onto stderr (rich markup), or one that prints nothing without ``progress``."""
    if not progress:
        return lambda *_: None
    from rich.console import Console

    c = Console(stderr=True)
    return c.print
