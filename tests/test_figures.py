"""The figures of xmodal-eval: written for every model, linked from results.md, and drawing what
they claim (the matched view, the map's colours, the histogram's counts)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest

from kitti_xmodal.eval import EvalConfig, evaluate, figures
from kitti_xmodal.eval.recall import recall_from_ranking

sys.path.insert(0, str(Path(__file__).parent))
from test_eval import STRIDE, _CodeModel, _FakeStore, _lm  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    import matplotlib.pyplot as plt

    plt.close("all")


def test_eval_writes_every_figure_and_links_them(tmp_path):
    out = tmp_path / "ev"
    res = evaluate(
        _FakeStore(tmp_path / "fake.zarr"),
        "07",
        [_lm("mirrored", _CodeModel(mirror=True), "k-mirror")],  # successes and failures
        out,
        EvalConfig(view_stride=STRIDE, seed=3, batch=8, examples=2),
        progress=False,
    )
    table = (out / "results.md").read_text()
    for label in ("mirrored",):
        r = res["sequences"]["07"][label]
        for key, name in (
            ("examples_png", f"examples-07-{label}.png"),
            ("map_png", f"map-07-{label}.png"),
            ("top1_histogram_png", f"top1-distance-07-{label}.png"),
        ):
            assert r[key] == name and (out / name).stat().st_size > 10_000, name
            assert f"]({name})" in table  # results.md links it
    assert "](recall-07.png)" in table


def test_the_best_view_is_the_one_that_holds_the_query():
    rng = np.random.default_rng(0)
    d, n_v = 8, 6
    q = rng.normal(size=(3, d))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    views = rng.normal(size=(5, n_v, d)) * 0.1  # short vectors: a low score whatever their direction
    planted = {(0, 2): 4, (1, 0): 1, (2, 4): 5}  # (query, cloud) -> the view that is the query itself
    for (qi, ci), v in planted.items():
        views[ci, v] = q[qi]
    ranked = np.array([[2, 0], [0, -1], [4, 1]])
    got = figures.best_views(q, views, [0, 1, 2], ranked, top=2)
    assert got[0, 0] == 4 and got[1, 0] == 1 and got[2, 0] == 5
    assert got[1, 1] == -1  # no cloud at that rank


def test_a_view_that_wraps_around_is_outlined_in_two_parts():
    assert figures._view_spans(1, 20, 10, 60) == [(10, 30)]
    assert figures._view_spans(5, 20, 10, 60) == [(50, 60), (0, 10)]


def _loop(n=120, seed=0):
    """Queries on a loop 1.3 m apart; each top-1 the true place (within 4 frames) or a random one."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pos = np.stack([25 * np.cos(t), np.zeros_like(t), 25 * np.sin(t)], 1)
    rng = np.random.default_rng(seed)
    near = (np.arange(n) + rng.choice([-3, -2, -1, 1, 2, 3], n)) % n
    top = np.where(rng.random(n) < 0.6, near, rng.integers(0, n, n))
    top = np.where(top == np.arange(n), (top + 1) % n, top)  # never its own frame
    return pos, top[:, None]


def test_map_colours_follow_the_top1_distances():
    pos, ranked = _loop()
    dist = figures.top1_distances(ranked, pos, pos)
    np.testing.assert_allclose(dist, np.linalg.norm(pos[ranked[:, 0]] - pos, axis=1))
    counted = np.ones(len(pos), bool)
    counted[:5] = False
    fig = figures.trajectory_map_figure(pos, pos, dist, counted, 10.0, "t")
    fig.canvas.draw()  # the colours a reader sees: mapped at drawing time
    dots, rings = fig.axes[0].collections[:2]
    rgba = dots.get_facecolors()
    d = dist[counted]
    assert len(rgba) == counted.sum() and len(rings.get_offsets()) == 5
    np.testing.assert_allclose(dots.get_offsets(), pos[counted][:, [0, 2]])  # the ground plane: x and z
    green, red = rgba[:, 1] > rgba[:, 0], rgba[:, 0] > rgba[:, 1]
    assert (green == (d <= 10.0)).all() and (red == (d > 10.0)).all()  # green within 10 m, red beyond
    # Darker the nearer within the radius, darker the farther beyond it.
    inside, outside = np.flatnonzero(d <= 10.0), np.flatnonzero(d > 10.0)
    lum = rgba[:, :3].sum(1)
    assert np.all(np.diff(lum[inside[np.argsort(d[inside])]]) >= -1e-9)
    assert np.all(np.diff(lum[outside[np.argsort(d[outside])]]) <= 1e-9)
    # The title's share is R@1 of the counted queries as the recall code computes it.
    r = recall_from_ranking(ranked[counted], pos[counted], pos, ns=(1,), threshold=10.0, db_size=len(pos))
    share = float(re.search(r"([\d.]+)% of", fig.axes[0].get_title()).group(1))
    assert share == pytest.approx(100 * r["recall"][1], abs=0.05)


def test_histogram_counts_the_counted_queries_split_at_the_radius():
    pos, ranked = _loop(seed=1)
    dist = figures.top1_distances(ranked, pos, pos)
    counted = np.ones(len(pos), bool)
    counted[-7:] = False
    fig = figures.top1_histogram_figure(dist, counted, 10.0, "t")
    bars = fig.axes[0].patches
    heights = np.array([b.get_height() for b in bars])
    left = np.array([b.get_x() for b in bars])
    right = left + np.array([b.get_width() for b in bars])
    d = dist[counted]
    assert heights.sum() == len(d)
    assert heights[right <= 10.0 * (1 + 1e-9)].sum() == (d <= 10.0).sum()  # a bin edge sits at the radius
    for b in range(len(bars)):  # each bar counts the distances in its bin
        assert heights[b] == ((d >= left[b]) & (d < right[b])).sum() + (b == len(bars) - 1) * (d == right[b]).sum()
    share = float(re.search(r"([\d.]+)% of", fig.axes[0].get_title()).group(1))
    assert share == pytest.approx(100 * (d <= 10.0).mean(), abs=0.05)


def test_examples_mark_success_and_outline_the_view(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    n, h, w = 6, 8, 60
    images = np.full((n, 12, 60, 3), 128, np.uint8)
    ranges = np.full((n, h, w), 10.0, np.float32)
    pos = np.stack([np.arange(n) * 6.0, np.zeros(n), np.zeros(n)], 1)
    ranked = np.array([[1, 5]] * n)
    scores = np.array([[0.9, 0.4]] * n)
    views = np.array([[5, 1]])
    seen = {}
    real_save = figures._save

    def keep(fig, path):
        seen["fig"] = fig
        return real_save(fig, path)

    monkeypatch.setattr(figures, "_save", keep)
    path = figures.plot_examples(
        images,
        ranges,
        [0],
        ranked,
        scores,
        pos,
        pos,
        10.0,
        tmp_path / "e.png",
        top=2,
        views=views,
        view_width=20,
        view_stride=10,
    )
    assert path.stat().st_size > 0
    fig = seen["fig"]
    titles = [ax.get_title(loc="left") for ax in fig.axes]
    assert titles[1].startswith("✓ #1: cloud 1") and "6.0 m away, s = 0.90" in titles[1]  # 6 m: a success
    assert titles[2].startswith("✗ #2: cloud 5") and "30.0 m away" in titles[2]  # 30 m: a failure
    boxes = [[(p.get_x(), p.get_width()) for p in ax.patches] for ax in fig.axes[1:]]
    assert boxes[0] == [(49.5, 10), (-0.5, 10)] and boxes[1] == [(9.5, 20)]  # view 5 wraps; view 1 does not
    legend = " ".join(" ".join(t.get_text() for t in fig.texts).split())
    assert "s = the cosine similarity" in legend and "within 10 m" in legend
    plt.close(fig)
