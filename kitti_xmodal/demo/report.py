"""The demo's report: OUT/report.md (recall table, verdict, the paper's Table II with
``compare``, figures, stage times) and OUT/summary.json, and the loss plot."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

from .config import ABLATIONS, COMPARE_BASELINE, DemoConfig, assignments
from .spread import spread_lines

__all__ = ["comparison_table", "plot_loss", "write_report"]


def plot_loss(log_csv: Path, png: Path) -> Path | None:
    """The training loss of ``log_csv`` (a run's log.csv) drawn into ``png``; None without a log."""
    if not log_csv.exists():
        return None
    import csv

    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    with open(log_csv) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    steps = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6.0, 3.2), dpi=110)
    for key in ("total", "pixel", "view"):
        if key in rows[0]:
            ax.plot(steps, [float(r[key]) for r in rows], label=key, lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("training loss (tiny preset, training towns)")
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return png


def verdict_shortfall(trained: dict, untrained: dict, chance: dict) -> list[str]:
    """The demo's rule: the recalls (of R@1, R@5) at which ``trained`` does not beat the better of
    ``untrained`` and ``chance`` (dicts of recall by key) by five points; empty when it does."""
    margin = 0.05  # five points of R@1 and of R@5 count as "clearly"
    # Untrained weights can rank below chance (hub clouds), so beating them alone proves little:
    # the bar is the better of the two.
    return [k for k in ("R@1", "R@5") if trained[k] < max(untrained[k], chance[k]) + margin]


def _verdict(tr: dict, un: dict, chance: dict) -> str:
    """A plain sentence on whether training helped, with the collapse diagnosis when it did not."""
    t = tr["standard"]
    short = verdict_shortfall(t, un["standard"], chance)
    if not short:
        msg = (
            "**Verdict: the trained model clearly beats the untrained weights and the random ranking on the "
            "held-out town** (by at least 5 points of R@1 and of R@5)."
        )
    else:
        msg = (
            "**Verdict: the trained model does NOT clearly beat the untrained weights and the random ranking "
            f"here** (needed: +5 points of R@1 and R@5 over the better of the two; short at {', '.join(short)})."
        )
    sp = tr.get("descriptor_spread") or {}
    if sp.get("images") is not None and sp["images"] < 1e-3:
        msg += (
            f" Its image descriptors have collapsed (mean cosine distance between different images "
            f"{sp['images']:.2g}, between different clouds' views {sp['views']:.2g}), so its ranking is noise."
        )
    hub = tr.get("hubness") or {}
    if hub.get("top_share") is not None and hub["top_share"] >= 3 * hub["uniform_share"] and t["R@5"] < chance["R@5"]:
        # Recall below the random ranking needs a ranking that favours some clouds: say which.
        msg += (
            f" Its R@5 lies below the random ranking, and a few hub clouds top most lists: the "
            f"{hub['top']} most frequent clouds hold {100 * hub['top_share']:.0f}% of all top-{hub['n']} "
            f"slots (about {100 * hub['uniform_share']:.0f}% if no cloud were favoured), one of them in the "
            f"top {hub['n']} of {100 * hub['max_query_share']:.0f}% of the queries."
        )
    return msg


def comparison_table(by_model: dict, chance: dict, multi: str, single: str) -> tuple[str, str]:
    """(markdown table, sentence) of the paper's Table II on one sequence: the multi-view model
    ``multi`` and the single-view baseline ``single`` (labels of ``by_model``, an evaluate() result
    of one sequence with random yaw), R@1 / R@5 / R@1% with and without random yaw.

    The sentence applies two fixed tests: the single view *collapses* when it beats the random
    ranking's R@1 by 5 points or more without yaw and loses at least half of that margin under
    random yaw; the multi-view model *holds* when its R@1 under random yaw is at most 5 points
    below its R@1 without.
    """
    keys = ("R@1", "R@5", "R@1%")
    lines = [
        "| method | descriptors per cloud | "
        + " | ".join(keys)
        + " | "
        + " | ".join(f"yaw {k}" for k in keys)
        + " | R@1 change under yaw |",
        "|" + "---|" * 9,
    ]
    for label, name in ((multi, "multi-view (the paper's model)"), (single, "single view (LIP-Loc-style)")):
        e = by_model[label]
        st, y = e["standard"], e.get("random_yaw") or {}
        d = None if y.get("R@1") is None else 100 * (y["R@1"] - st["R@1"])
        lines.append(
            f"| {name}: `{label}` | {e['n_views']} | "
            + " | ".join(_pct(st[k]) for k in keys)
            + " | "
            + " | ".join(_pct(y.get(k)) for k in keys)
            + f" | {'–' if d is None else f'{d:+.1f}'} |"
        )
    lines.append(
        "| *random ranking* | – | "
        + " | ".join(_pct(chance[k]) for k in keys)
        + " | "
        + " | ".join(_pct(chance[k]) for k in keys)
        + " | – |"
    )
    m, sv = by_model[multi], by_model[single]
    m0, m1 = m["standard"]["R@1"], (m.get("random_yaw") or {}).get("R@1")
    s0, s1 = sv["standard"]["R@1"], (sv.get("random_yaw") or {}).get("R@1")
    if m1 is None or s1 is None:
        return "\n".join(lines), "Random yaw was not evaluated: no comparison."
    margin = s0 - chance["R@1"]
    collapses = margin >= 0.05 and s1 <= chance["R@1"] + margin / 2
    holds = m1 >= m0 - 0.05
    said = (
        f"R@1 of the single view {100 * s0:.1f}% -> {100 * s1:.1f}% under random yaw, of the multi-view model "
        f"{100 * m0:.1f}% -> {100 * m1:.1f}% (random ranking {100 * chance['R@1']:.1f}%)"
    )
    if collapses and holds:
        verdict = f"**The paper's claim shows here**: the single view collapses under random yaw while multi-view matching holds ({said})."
    elif margin < 0.05:
        verdict = (
            f"**No verdict on the collapse**: the single view does not beat the random ranking by 5 points of R@1 "
            f"even without yaw, so it has nothing to lose ({said})."
        )
    else:
        parts = (
            [] if collapses else ["the single view does not collapse (it keeps more than half its margin over chance)"]
        )
        parts += [] if holds else ["the multi-view model loses more than 5 points of R@1"]
        verdict = f"**The paper's claim does not fully show here**: {' and '.join(parts)} ({said})."
    return "\n".join(lines), verdict


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def _machine() -> str:
    from ..machine import cpu_name

    cpu = cpu_name()
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{cpu}, {n} CPU cores available, Python {platform.python_version()}, {platform.system()}"


def _comparison_section(cfg: DemoConfig, by: dict, chance: dict, trained_label: str) -> list[str]:
    if not cfg.compare:
        return []
    table, verdict = comparison_table(by, chance, trained_label, COMPARE_BASELINE)
    return [
        "## Single view against multi-view under random yaw (the paper's Table II)",
        "",
        f"Both trained on the same store with the same settings, {cfg.steps} steps, seed {cfg.seed} (the single "
        "view without the yaw roll, which would turn its forward crop away from the image), and evaluated on the "
        "held-out town with the stored clouds as they are and with every database cloud rotated by a seeded "
        "random yaw. The single view always encodes the cloud's forward camera columns, so a rotated cloud shows "
        "it another part of the street; the multi-view model compares the image with every view. "
        "Command: `xmodal-demo --compare`.",
        "",
        table,
        "",
        verdict,
        "",
    ]


#: Report names of the stages.
_STAGE_NAMES = {
    "synth_train": "synthesise training towns",
    "synth_test": "synthesise test town",
    "prep_train": "prepare training store",
    "prep_test": "prepare test store",
    "train": "train",
    "eval": "evaluate",
    **{f"train_{a}": f"train ablation {a}" for a in ABLATIONS},
}


def _header_lines(cfg: DemoConfig, seq: str, threads: int) -> list[str]:
    return [
        "# kitti-xmodal demo report",
        "",
        f"Machine: {_machine()}; torch {__import__('torch').__version__}, {threads} threads.",
        "",
        f"Training towns: {cfg.train_towns} synthetic {cfg.towns_text()}, "
        f"{cfg.train_frames} frames each, "
        + (
            f"one-way drives at {cfg.train_step:g} m a frame (`towns/train/routes/`)"
            if cfg.train_route == "drive"
            else "the synthesiser's default route"
        )
        + (
            f", with hills and about {cfg.train_attitude:g}° of body roll and pitch"
            + (f" in {sum(1 for a in cfg.train_attitudes if a)} of them" if cfg.train_attitude_share < 1 else "")
            + ". "
            if any(cfg.train_attitudes)
            else ". "
        )
        + f"Held-out test town: sequence {seq}, {cfg.test_frames} frames, seed {cfg.test_seed}, "
        "a route with a left-hand bend"
        + (f", hills and about {cfg.test_attitude:g}° of body roll and pitch" if cfg.test_attitude else "")
        + " (see `routes/held_out_route.txt`). "
        f"Model: `{cfg.preset}` preset, {cfg.steps} steps of batch {cfg.batch_text()}"
        + (_processes_text(cfg) if cfg.train_processes > 1 else "")
        + f", lr {cfg.lr:g}.",
        "",
    ]


def _processes_text(cfg: DemoConfig) -> str:
    peers = (
        "; each process's loss also meets the other processes' items of the step"
        if cfg.peers_on
        else "; without the other processes' items as negatives"
    )
    return f" ({cfg.train_processes} training processes of one torch thread, DDP{peers})"


def _recall_lines(cfg: DemoConfig, results: dict, seq: str) -> list[str]:
    """The recall table, the trained-against-untrained sentence and verdict, and Table II."""
    from ..eval.report import markdown_table

    by, chance = results["sequences"][seq], results["chance"][seq]
    trained_label, untrained_label = list(by)[:2]
    tr, un = by[trained_label]["standard"], by[untrained_label]["standard"]
    return [
        "## Recall on the held-out town",
        "",
        markdown_table(results),
        f"Trained vs untrained weights: R@1 {100 * tr['R@1']:.1f}% vs {100 * un['R@1']:.1f}%, "
        f"R@5 {100 * tr['R@5']:.1f}% vs {100 * un['R@5']:.1f}% "
        f"(random ranking: R@1 {100 * chance['R@1']:.1f}%, R@5 {100 * chance['R@5']:.1f}%).",
        "",
        _verdict(by[trained_label], by[untrained_label], chance),
        "",
        *_comparison_section(cfg, by, chance, trained_label),
    ]


def _figure_lines(seq: str, tr: dict, un: dict, loss_png: Path | None) -> list[str]:
    lines = [
        f"![Recall@N](eval/recall-{seq}.png)",
        "",
        "## Retrieval examples (trained model)",
        "",
        "Each block: the query image, then the range images of its three best clouds, the view that matched "
        "in a white box (title green with ✓ when the cloud lies within the threshold of the query camera; "
        "s: the cosine similarity of the descriptors).",
        "",
        f"![examples, trained](eval/{tr.get('examples_png', '')})",
        "",
        "The same queries with untrained weights:",
        "",
        f"![examples, untrained](eval/{un.get('examples_png', '')})",
        "",
        "## Where the trained model succeeds",
        "",
        "Every query on the route, coloured by the distance to its top-1 cloud (greens within the threshold), "
        "and how those distances spread:",
        "",
        f"![map of the top-1 distances](eval/{tr.get('map_png', '')})",
        f"![top-1 distances](eval/{tr.get('top1_histogram_png', '')})",
        "",
    ]
    if loss_png is not None:
        lines += ["## Training loss", "", "![loss](loss.png)", ""]
    return lines


def _time_lines(times: dict, total: float, cpu: dict) -> list[str]:
    lines = [
        "## Time per stage",
        "",
        "Wall seconds, and CPU seconds of the demo and its worker processes (on a machine shared with other "
        "jobs the wall time grows, the CPU time does not).",
        "",
        "| stage | wall s | CPU s |",
        "|---|---|---|",
    ]
    for k, (dt, reused) in times.items():
        c = cpu.get(k)
        lines.append(
            f"| {_STAGE_NAMES.get(k, k)} | {'reused' if reused else f'{dt:.1f}'} | "
            f"{'–' if reused or c is None else f'{c:.1f}'} |"
        )
    return lines + [f"| **total** | **{total:.1f}** | **{sum(cpu.values()):.1f}** |", ""]


def _ablation_lines(cfg: DemoConfig) -> list[str]:
    if not cfg.extra_runs:
        return []
    said = (
        f"`{a}`: model {assignments(ABLATIONS[a].model) or '-'}, training {assignments(cfg.ablation_train(ABLATIONS[a])) or '-'}"
        for a in cfg.extra_runs
    )
    return ["Ablations (same training): " + "; ".join(said), ""]


def _summary(cfg: DemoConfig, results: dict, seq: str, times: dict, total: float, cpu: dict) -> dict[str, Any]:
    by, chance = results["sequences"][seq], results["chance"][seq]
    trained_label, untrained_label = list(by)[:2]
    tr, un = by[trained_label], by[untrained_label]
    summary = {
        "config": cfg.to_dict(),
        "machine": _machine(),
        "total_seconds": total,
        "stage_seconds": {k: (None if r else dt) for k, (dt, r) in times.items()},
        "stage_cpu_seconds": dict(cpu),
        "trained": tr["standard"],
        "untrained": un["standard"],
        "trained_random_yaw": tr.get("random_yaw"),
        "untrained_random_yaw": un.get("random_yaw"),
        "chance": {k: chance[k] for k in ("R@1", "R@5", "R@10", "R@1%")},
    }
    if cfg.compare:
        b = by[COMPARE_BASELINE]
        summary["comparison"] = {
            "single_view": b["standard"],
            "single_view_random_yaw": b.get("random_yaw"),
            "verdict": comparison_table(by, chance, trained_label, COMPARE_BASELINE)[1],
        }
    return summary


def write_report(
    out: Path,
    cfg: DemoConfig,
    results: dict,
    times: dict,
    total: float,
    seq: str,
    loss_png: Path | None,
    threads: int,
    cpu: dict | None = None,
) -> dict[str, Any]:
    """Write ``out/report.md`` and ``out/summary.json`` for the evaluation ``results`` of the
    held-out sequence ``seq``; ``times``/``cpu``: the stages' wall (and reuse) and CPU seconds.
    Returns the summary."""
    by = results["sequences"][seq]
    tr, un = (by[label] for label in list(by)[:2])
    cpu = cpu or {}
    lines = [
        *_header_lines(cfg, seq, threads),
        *_recall_lines(cfg, results, seq),
        *spread_lines(cfg, tr["standard"]),
        *_figure_lines(seq, tr, un, loss_png),
        *_time_lines(times, total, cpu),
        *_ablation_lines(cfg),
        "Full results: `eval/results.json`; settings: `summary.json`.",
        "",
    ]
    (out / "report.md").write_text("\n".join(lines))
    summary = _summary(cfg, results, seq, times, total, cpu)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary
