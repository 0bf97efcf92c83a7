"""Figures of one model's retrieval on one sequence, each readable at a glance (PNG, Agg backend).

- ``plot_examples``: query images beside the range images of their top clouds, the view that
  matched outlined, success in green with a tick, a legend that says what every mark means;
- ``plot_trajectory_map``: the route seen from above, every query coloured by the distance to
  its top-1 cloud (greens within the success radius, reds beyond);
- ``plot_top1_histogram``: how far the top-1 clouds lie, on a log axis, split at the radius.

The distances are those ``recall_from_ranking`` judges: query camera centre to cloud origin.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

__all__ = [
    "colourise_range",
    "best_views",
    "top1_distances",
    "plot_examples",
    "plot_trajectory_map",
    "plot_top1_histogram",
    "trajectory_map_figure",
    "top1_histogram_figure",
    "distance_colours",
]

GOOD, BAD, NONE = "#1a7f37", "#c62828", "#9e9e9e"  # success, failure, not counted


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def colourise_range(rng: np.ndarray, max_range: float = 50.0) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) float RGB, near = bright, no return = black."""
    _plt()
    from matplotlib import colormaps

    v = np.clip(1.0 - np.asarray(rng) / max_range, 0.0, 1.0)
    rgb = colormaps["turbo"](v)[..., :3]
    rgb[np.asarray(rng) <= 0] = 0.0
    return rgb


def best_views(q_desc: np.ndarray, d_desc: np.ndarray, queries, ranked: np.ndarray, top: int) -> np.ndarray:
    """(len(queries), top) index of the view of each listed cloud that scored highest (-1: none).

    q_desc: (Q, d) query descriptors; d_desc: (D, n_v, d) view descriptors; ranked: (Q, K).
    """
    queries = np.asarray(list(queries), dtype=np.int64)
    out = np.full((len(queries), top), -1, np.int64)
    for r, qi in enumerate(queries):
        for j in range(min(top, ranked.shape[1])):
            ci = int(ranked[qi, j])
            if ci >= 0:
                out[r, j] = int(np.argmax(np.asarray(d_desc[ci], np.float32) @ np.asarray(q_desc[qi], np.float32)))
    return out


def top1_distances(ranked: np.ndarray, query_pos: np.ndarray, db_pos: np.ndarray) -> np.ndarray:
    """(Q,) metres from each query to its top-1 cloud; NaN where the list is empty."""
    top = np.asarray(ranked)[:, 0]
    safe = np.where(top >= 0, top, 0)
    d = np.linalg.norm(np.asarray(db_pos, np.float64)[safe] - np.asarray(query_pos, np.float64), axis=1)
    return np.where(top >= 0, d, np.nan)


def _view_spans(view: int, view_width: int, view_stride: int, width: int) -> list[tuple[int, int]]:
    """Column spans [a, b) of view ``view`` (columns stride·view ... + L - 1, mod W), split at the wrap."""
    a = view * view_stride
    b = a + view_width
    return [(a, min(b, width))] + ([(0, b - width)] if b > width else [])


def plot_examples(
    images,
    ranges,
    query_rows,
    ranked,
    scores,
    query_pos,
    db_pos,
    threshold,
    path,
    top: int = 3,
    frame_ids=None,
    views: np.ndarray | None = None,
    view_width: int | None = None,
    view_stride: int | None = None,
) -> Path:
    """One block per query: its image (left) and the range images of its top clouds (right).

    Args:
        images: (N, h, w, 3) uint8 (zarr or numpy); ranges: (D, H, W) metres.
        query_rows: which queries to show; ranked / scores: (Q, K) search results.
        views, view_width, view_stride: the best view of each shown cloud (``best_views``,
            (len(query_rows), top)) and the view geometry, to outline the columns that matched.
    """
    plt = _plt()
    rows = list(query_rows)
    if not rows:
        raise ValueError("no queries to show")
    top = min(top, ranked.shape[1])
    fig = plt.figure(figsize=(13.0, 2.1 * len(rows) + 1.3), dpi=110)
    outer = fig.add_gridspec(
        len(rows),
        1,
        hspace=0.55,
        left=0.01,
        right=0.99,
        top=1 - 0.45 / fig.get_figheight(),
        bottom=1.0 / fig.get_figheight(),
    )
    for r, qi in enumerate(rows):
        block = outer[r].subgridspec(top, 2, width_ratios=[5.0, 7.6], wspace=0.03, hspace=0.9)
        ax = fig.add_subplot(block[:, 0])
        ax.imshow(np.asarray(images[qi]))
        ax.set_anchor("E")  # beside its clouds
        fid = "" if frame_ids is None else f", frame {int(frame_ids[qi])}"
        ax.set_title(f"query {qi}{fid}", fontsize=9, loc="left")
        ax.axis("off")
        for j in range(top):
            ax = fig.add_subplot(block[j, 1])
            ax.set_xticks([])
            ax.set_yticks([])
            ci = int(ranked[qi, j])
            if ci < 0:
                ax.axis("off")
                continue
            rng = np.asarray(ranges[ci])
            _draw_cloud(ax, rng, j, ci, qi, float(scores[qi, j]), query_pos, db_pos, threshold, frame_ids)
            v = -1 if views is None else int(views[r, j])
            if v >= 0 and view_width and view_stride:
                _outline_view(ax, rng.shape, v, view_width, view_stride)
    legend = _examples_legend(top, threshold, views is not None and view_width, view_width)
    fig.text(0.01, 0.01, "\n".join(textwrap.wrap(legend, 170)), fontsize=8, va="bottom")
    fig.suptitle(f"Top-{top} clouds per query", fontsize=11, x=0.01, ha="left")
    return _save(fig, path)


def _draw_cloud(ax, rng, j, ci, qi, score, query_pos, db_pos, threshold, frame_ids) -> None:
    """Cloud ``ci``, ranked ``j`` for query ``qi``: its range image, framed green within the threshold, else red."""
    ax.imshow(colourise_range(rng), aspect="auto", interpolation="nearest")
    dist = float(np.linalg.norm(np.asarray(db_pos[ci]) - np.asarray(query_pos[qi])))
    ok = dist <= threshold
    colour = GOOD if ok else BAD
    cf = "" if frame_ids is None else f" (frame {int(frame_ids[ci])})"
    ax.set_title(
        f"{'✓' if ok else '✗'} #{j + 1}: cloud {ci}{cf}, {dist:.1f} m away, s = {score:.2f}",
        fontsize=8,
        color=colour,
        loc="left",
        pad=2,
    )
    for side in ax.spines.values():
        side.set_edgecolor(colour)
        side.set_linewidth(2)


def _outline_view(ax, shape, v, view_width, view_stride) -> None:
    """Box view ``v`` of a range image of ``shape`` and dim the rest of the panorama."""
    from matplotlib.patches import Rectangle

    h, w = shape
    spans = _view_spans(v, view_width, view_stride, w)
    veil = np.zeros((1, w, 4))
    veil[..., 3] = 0.6  # the rest of the panorama dimmed, so the matched view stands out
    for a, b in spans:
        veil[:, a:b, 3] = 0.0
        ax.add_patch(Rectangle((a - 0.5, -0.5), b - a, h, fill=False, edgecolor="white", linewidth=2.5))
    ax.imshow(veil, aspect="auto", interpolation="nearest", extent=(-0.5, w - 0.5, h - 0.5, -0.5))


def _examples_legend(top, threshold, with_views, view_width) -> str:
    """What the examples figure shows, in words (printed under it)."""
    view_note = (
        f"Bright, in a white box: the view (L = {view_width} of the columns) whose descriptor matched the query best; "
        if with_views
        else ""
    )
    legend = (
        f"Left: the query image. Right: the {top} database clouds ranked highest for it, as range images "
        f"(360° around the LiDAR; bright = near, black = no return). ✓ green: the cloud lies within "
        f"{threshold:g} m of the query camera (a success); ✗ red: farther. {view_note}"
        f"s = the cosine similarity of the query's descriptor and that view's descriptor (1 = the same "
        f"direction), the score the ranking sorts by."
    )
    return legend


def _map_axes(db_pos: np.ndarray) -> tuple[int, int]:
    """The two world axes of the ground plane: the third is the one along which the route varies least."""
    spread = np.ptp(np.asarray(db_pos, np.float64), axis=0)
    keep = sorted(np.argsort(spread)[1:].tolist())
    return keep[0], keep[1]


def distance_colours(threshold: float, vmax: float):
    """(colormap, norm): greens from 0 to ``threshold`` (darker = nearer), reds beyond (darker = farther)."""
    _plt()
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap, TwoSlopeNorm

    low = colormaps["Greens"](np.linspace(0.95, 0.45, 128))
    high = colormaps["Reds"](np.linspace(0.45, 0.95, 128))
    return ListedColormap(np.vstack([low, high])), TwoSlopeNorm(vmin=0.0, vcenter=threshold, vmax=vmax)


def _vmax(dist: np.ndarray, threshold: float) -> float:
    finite = dist[np.isfinite(dist)]
    far = float(finite.max()) if len(finite) else 0.0
    return float(np.clip(far, 2.0 * threshold, 10.0 * threshold))


def plot_trajectory_map(query_pos, db_pos, dist, counted, threshold: float, path, title: str = "") -> Path:
    """The route from above; each query a dot coloured by its top-1 distance ``dist`` (metres).

    ``counted``: (Q,) bool, the queries recall counts (a cloud lies within ``threshold``); the
    others are grey rings, since no ranking could make them succeed.
    """
    return _save(trajectory_map_figure(query_pos, db_pos, dist, counted, threshold, title), path)


def trajectory_map_figure(query_pos, db_pos, dist, counted, threshold: float, title: str = ""):
    """The figure of ``plot_trajectory_map`` (the caller closes it); its first collection holds the query dots."""
    plt = _plt()
    qp, dp = np.asarray(query_pos, np.float64), np.asarray(db_pos, np.float64)
    dist, counted = np.asarray(dist, np.float64), np.asarray(counted, bool)
    ax0, ax1 = _map_axes(dp)
    cmap, norm = distance_colours(threshold, _vmax(dist, threshold))
    fig, ax = plt.subplots(figsize=(7.5, 6.2), dpi=110)
    ax.plot(dp[:, ax0], dp[:, ax1], color="#bdbdbd", lw=3, zorder=1, label="route (database clouds)")
    on = counted & np.isfinite(dist)
    sc = ax.scatter(
        qp[on, ax0],
        qp[on, ax1],
        c=dist[on],
        cmap=cmap,
        norm=norm,
        s=22,
        zorder=3,
        edgecolors="none",
        label="query (colour: its top-1 distance)",
    )
    off = ~on
    if off.any():
        ax.scatter(
            qp[off, ax0],
            qp[off, ax1],
            s=22,
            facecolors="none",
            edgecolors=NONE,
            zorder=2,
            label=f"query without a cloud within {threshold:g} m (not counted)",
        )
    ax.scatter(qp[:1, ax0], qp[:1, ax1], marker="*", s=160, color="black", zorder=4, label="start")
    cb = fig.colorbar(sc, ax=ax, extend="max" if np.nanmax(np.r_[dist, 0]) > norm.vmax else "neither", shrink=0.85)
    cb.set_label("distance from the query to its top-1 cloud (m)")
    cb.set_ticks([t * threshold for t in (0, 0.5, 1, 2, 5, 10) if t * threshold <= norm.vmax])
    cb.ax.axhline(threshold, color="black", lw=1.5)
    share = float((dist[on] <= threshold).mean()) if on.any() else float("nan")
    ax.set_title(
        f"{title}\ntop-1 within {threshold:g} m (green): {100 * share:.1f}% of {int(on.sum())} queries (= R@1)",
        fontsize=10,
    )
    names = "xyz"
    ax.set_xlabel(f"{names[ax0]} (m)")
    ax.set_ylabel(f"{names[ax1]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    fig.tight_layout()
    return fig


def _log_edges(lo: float, hi: float, at: float, per_decade: int = 8) -> np.ndarray:
    """Bin edges equally spaced in log10 (``per_decade`` a decade), one of them exactly ``at``."""
    k0 = int(np.floor(np.log10(lo / at) * per_decade))
    k1 = int(np.ceil(np.log10(hi / at) * per_decade))
    return at * 10.0 ** (np.arange(k0, max(k1, k0 + 1) + 1) / per_decade)


def top1_histogram_figure(dist, counted, threshold: float, title: str = ""):
    """The figure of ``plot_top1_histogram`` (the caller closes it)."""
    plt = _plt()
    from matplotlib.patches import Patch
    from matplotlib.ticker import FixedLocator, FuncFormatter, MaxNLocator, NullFormatter

    dist, counted = np.asarray(dist, np.float64), np.asarray(counted, bool)
    d = dist[counted & np.isfinite(dist)]
    fig, ax = plt.subplots(figsize=(7.5, 4.0), dpi=110)
    if len(d):
        lo = max(min(float(d.min()), threshold) * 0.95, threshold / 100)
        hi = max(float(d.max()), threshold) * 1.05
        edges = _log_edges(lo, hi, threshold)
        counts, _ = np.histogram(np.clip(d, edges[0], edges[-1]), bins=edges)
        colours = [GOOD if b <= threshold * (1 + 1e-9) else BAD for b in edges[1:]]
        ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color=colours, edgecolor="white")
        ax.set_xscale("log")
        ax.axvline(threshold, color="black", ls="--", lw=1.2)
        ticks = [m * 10.0**e for e in range(-3, 5) for m in (1, 2, 5) if edges[0] <= m * 10.0**e <= edges[-1]]
        ax.xaxis.set_major_locator(FixedLocator(sorted({*ticks, float(threshold)})))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        share = float((d <= threshold).mean())
        title = f"{title}\n{100 * share:.1f}% of {len(d)} queries have their top-1 cloud within {threshold:g} m (= R@1)"
        ax.legend(
            handles=[
                Patch(color=GOOD, label=f"within {threshold:g} m: a success"),
                Patch(color=BAD, label=f"farther than {threshold:g} m"),
            ],
            fontsize=8,
            loc="upper left",
        )
    else:
        ax.text(0.5, 0.5, "no counted queries", ha="center", transform=ax.transAxes)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    low = int((d < threshold / 100).sum()) if len(d) else 0
    note = f"; {low} below {threshold / 100:g} m counted in the first bar" if low else ""
    ax.set_xlabel(f"distance from the query to its top-1 cloud (m, log scale{note})")
    ax.set_ylabel("queries")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return fig


def plot_top1_histogram(dist, counted, threshold: float, path, title: str = "") -> Path:
    """Counts of the counted queries' top-1 distances in log-spaced bins, one edge at ``threshold``."""
    return _save(top1_histogram_figure(dist, counted, threshold, title), path)


def _save(fig, path) -> Path:
    path = Path(path)
    fig.savefig(path)
    _plt().close(fig)
    return path
