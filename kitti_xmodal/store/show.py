"""One picture of one pair's labels (``xmodal-info STORE --show-pair I --out pair.png``).

The image t1 with its pixel correspondences, the range image t2 with the same correspondences
and the visible points per column, and S per view: what a user checks first when a label looks
wrong. Correspondences share one colour scale, the range column, so that a dot in the image and
its partner in the range image have the same colour.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .stats import TAU_S_POS


def _view_spans(start: int, width: int, total: int) -> list[tuple[int, int]]:
    """Column spans [a, b) of a view that may wrap around the 360° image."""
    end = start + width
    if end <= total:
        return [(start, end)]
    return [(start, total), (0, end - total)]


def show_pair(seq, row: int, out: str | Path, tau_neg: float = 0.2) -> Path:
    """Draw pair ``row`` of a ``SequenceStore`` into the PNG ``out``; returns its path."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display is needed or wanted
    import matplotlib.pyplot as plt

    n = seq.n_pairs
    if not 0 <= row < n:
        raise InputError(None, f"--show-pair {row}: sequence {seq.name} has pairs 0..{n - 1}")
    p = seq.pair(row)
    t1, t2 = p["t1"], p["t2"]
    g = seq.group
    image = np.asarray(g["image"][t1])
    rng = np.asarray(g["range"][t2], dtype=np.float32)
    frame_id = (int(g["frame_id"][t1]), int(g["frame_id"][t2]))
    cfg = seq.config
    L, step = cfg.view.width, cfg.view.stride
    s = np.asarray(p["view_similarity"], dtype=np.float64)
    best = int(np.argmax(s)) if s.size else 0

    fig, axes = plt.subplots(4, 1, figsize=(12, 9), gridspec_kw={"height_ratios": [2.2, 1.4, 1.0, 1.0]})
    ax_img, ax_rng, ax_col, ax_s = axes
    fig.suptitle(
        f"sequence {seq.name}, pair {row}: image of frame {frame_id[0]} (row {t1}) and cloud of frame "
        f"{frame_id[1]} (row {t2}), {p['distance']:.2f} m apart; |P'_t1| = {p['camera_points']}, "
        f"best view {best} with S = {s[best] if s.size else 0:.3f}",
        fontsize=10,
    )

    corr = _draw_image(ax_img, image, p)
    _draw_range(fig, ax_rng, rng, corr, best * step, L)
    _draw_columns(ax_col, np.asarray(p["visible_columns"], dtype=np.int64), rng.shape[1], best * step, L)
    _draw_similarity(ax_s, s, tau_neg, step, L)
    fig.tight_layout(rect=(0, 0, 1, 0.97))  # room for the title
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _draw_image(ax, image: np.ndarray, p: dict) -> tuple:
    """Image t1 with its pixel correspondences; returns (valid, range (row, col), colour range)
    of the correspondences, for the range image to draw the same ones in the same colours."""
    ax.imshow(image)
    ax.set_title(f"image t1 (network input {image.shape[1]}x{image.shape[0]})", fontsize=9)
    valid, rc, c_lo, c_hi = np.zeros(0, dtype=bool), None, 0, 0
    if p["corr_image_uv"] is not None and len(p["corr_image_uv"]):
        uv, rc = p["corr_image_uv"], p["corr_range_rc"]
        valid = (uv[:, 0] >= 0) & (rc[:, 0] >= 0)
        if valid.any():
            # The colour spans the columns present, so that neighbouring columns differ visibly.
            c_lo, c_hi = int(rc[valid, 1].min()), int(rc[valid, 1].max()) + 1
        ax.scatter(
            uv[valid, 0], uv[valid, 1], c=rc[valid, 1], cmap="turbo", vmin=c_lo, vmax=c_hi, s=6, edgecolors="none"
        )
        ax.set_title(f"image t1 with {int(valid.sum())} pixel correspondences (colour = range column)", fontsize=9)
    else:
        ax.set_title("image t1 (no pixel correspondences: the pair is farther than corr_distance)", fontsize=9)
    ax.set_axis_off()
    return valid, rc, c_lo, c_hi


def _draw_range(fig, ax, rng: np.ndarray, corr: tuple, first: int, L: int) -> None:
    """Range image t2 with the correspondences and the best view (columns from ``first``) shaded."""
    valid, rc, c_lo, c_hi = corr
    H, W = rng.shape
    shown = np.where(rng > 0, rng, np.nan)
    im = ax.imshow(shown, cmap="viridis", aspect="auto", interpolation="nearest")
    # An inset colour bar: a side bar would narrow this axis and misalign its columns with the plot below.
    fig.colorbar(im, cax=ax.inset_axes((1.003, 0.0, 0.008, 1.0)), label="m")
    if valid.any():
        ax.scatter(
            rc[valid, 1],
            rc[valid, 0],
            c=rc[valid, 1],
            cmap="turbo",
            vmin=c_lo,
            vmax=c_hi,
            s=4,
            edgecolors="k",
            linewidths=0.2,
        )
    for a, b in _view_spans(first, L, W):
        ax.axvspan(a - 0.5, b - 0.5, facecolor="tab:orange", alpha=0.15, edgecolor="tab:orange", lw=1.5)
    ax.set_title(f"range image t2 ({W}x{H}; shaded: best view, columns {first}..{(first + L - 1) % W})", fontsize=9)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_yticks([])


def _draw_columns(ax, vc: np.ndarray, W: int, first: int, L: int) -> None:
    """Visible points of P'_t1 per range column of t2 (``W`` columns), the best view shaded."""
    ax.bar(np.arange(W), vc, width=1.0, color="tab:blue")
    for a, b in _view_spans(first, L, W):
        ax.axvspan(a - 0.5, b - 0.5, color="tab:orange", alpha=0.2)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_title(f"visible points of P'_t1 per range column of t2 ({int(vc.sum())} in all)", fontsize=9)
    ax.set_xlabel("range column")


def _draw_similarity(ax, s: np.ndarray, tau_neg: float, step: int, L: int) -> None:
    """S per view, coloured by the positive and negative thresholds."""
    colours = np.where(s >= TAU_S_POS, "tab:green", np.where(s <= tau_neg, "tab:red", "tab:gray"))
    ax.bar(np.arange(len(s)), s, width=0.9, color=colours)
    ax.axhline(TAU_S_POS, color="tab:green", lw=0.8, ls="--", label=f"τs+ = {TAU_S_POS}")
    ax.axhline(tau_neg, color="tab:red", lw=0.8, ls="--", label=f"τs- = {tau_neg}")
    ax.set_ylim(0, 1.02)
    ax.set_xlim(-0.5, max(len(s), 1) - 0.5)
    ax.set_xlabel(f"view j (columns {step}·j .. {step}·j + {L - 1}, wrapping)")
    ax.set_ylabel("S")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"S per view ({len(s)} views, L = {L}, Δ = {step})", fontsize=9)
