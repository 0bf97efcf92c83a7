"""The demo: its held-out route, and a smoke run of the whole pipeline at toy sizes."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from kitti_xmodal.demo import DemoConfig, held_out_route, run_demo
from kitti_xmodal.demo.runner import _Stages


def test_held_out_route_is_a_valid_kitti_trajectory_with_an_opposite_direction_revisit():
    n = 200
    T = held_out_route(n)
    assert T.shape == (n, 4, 4)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(T[0], np.eye(4))  # KITTI: the first pose is the identity
    p = T[:, :3, 3]
    assert np.allclose(p[:, 1], 0.0)  # flat ground: y is down in KITTI's world frame
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert steps.max() <= 1.0 + 1e-9
    forward = R[:, :, 2]  # camera z axis in the world
    # Every place of the way out is passed again on the way back, one lane (3.5 m) over, facing
    # the other way.
    out_idx = np.arange(5, 80)
    d = np.linalg.norm(p[out_idx, None] - p[None, 110:], axis=-1)
    back = 110 + d.argmin(axis=1)
    assert d.min(axis=1).max() < 3.6
    assert (np.einsum("ij,ij->i", forward[out_idx], forward[back]) < -0.9).all()
    # A left-hand bend: the heading turns by -90° about y (towards -x) between start and U-turn.
    assert forward[0] @ [0, 0, 1] > 0.99 and forward[90] @ [-1, 0, 0] > 0.99


def test_held_out_route_refuses_too_few_frames():
    with pytest.raises(ValueError, match="at least 8"):
        held_out_route(5)


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("XMODAL_DEMO_SMOKE") != "1",
    reason="the demo smoke run synthesises 158 frames and trains (about 2 minutes on 2 busy cores); "
    "set XMODAL_DEMO_SMOKE=1 to run it",
)
def test_quick_demo_runs_end_to_end_and_reuses_finished_stages(tmp_path):
    out = tmp_path / "demo"
    cfg = DemoConfig.quick()
    summary = run_demo(out, cfg, progress=False)
    report = (out / "report.md").read_text()
    # Two training towns (sequences 00 and 01, one store), so the held-out town is sequence 02.
    assert "| 02 | trained-tiny |" in report and "| 02 | untrained-tiny |" in report
    assert "sequences 00-01, seeds 11-12" in report
    from kitti_xmodal.store import open_store

    assert sorted(open_store(out / "stores" / "train.zarr").sequences) == ["00", "01"]
    figures = (
        "eval/examples-02-trained-tiny.png",
        "eval/map-02-trained-tiny.png",
        "eval/top1-distance-02-trained-tiny.png",
    )
    for f in ("eval/recall-02.png", *figures, "eval/results.json", "loss.png"):
        assert (out / f).stat().st_size > 0, f
    for f in figures:
        assert f"]({f})" in report, f  # linked from the report
    assert set(summary["stage_seconds"]) == {"synth_train", "synth_test", "prep_train", "prep_test", "train", "eval"}
    res = json.loads((out / "eval" / "results.json").read_text())
    assert res["sequences"]["02"]["trained-tiny"]["random_yaw"] is not None
    # A rerun with the same settings reuses every stage.
    again = run_demo(out, cfg, progress=False)
    assert all(v is None for v in again["stage_seconds"].values())
    assert (out / "report.md").read_text().count("reused") == 6


def test_stages_rerun_exactly_what_a_changed_setting_reaches(tmp_path):
    ran = []

    def pipeline(a, b):
        st = _Stages(tmp_path, progress=False)
        for name, settings, deps in (
            ("s1", {"a": a}, ()),
            ("s2", {"b": b}, ()),
            ("s3", {}, ("s1",)),
            ("s4", {}, ("s2", "s3")),
        ):
            folder = tmp_path / name
            st.run(name, name, settings, lambda n=name, f=folder: (ran.append(n), f.mkdir()), folder, deps=deps)

    pipeline(1, 1)
    assert ran == ["s1", "s2", "s3", "s4"]
    ran.clear()
    pipeline(1, 1)
    assert ran == []  # all reused
    pipeline(1, 2)
    assert ran == ["s2", "s4"]  # s2 changed; s4 depends on it; s1 and s3 do not
    ran.clear()
    pipeline(5, 2)
    assert ran == ["s1", "s3", "s4"]
    # An interrupted stage (folder there, no stamp) starts again from a clean folder.
    ran.clear()
    (tmp_path / ".stages" / "s4.json").unlink()
    pipeline(5, 2)
    assert ran == ["s4"]


def test_unknown_ablation_is_refused():
    with pytest.raises(ValueError, match="unknown ablation.*choose from"):
        DemoConfig(ablations=("resnet",))


def test_training_towns_get_their_own_seeds_and_the_test_town_stays_out():
    cfg = DemoConfig(train_towns=3, train_seed=5, test_seed=9)
    assert cfg.train_seqs == ["00", "01", "02"] and cfg.train_seeds == [5, 6, 7] and cfg.test_seq == "03"
    with pytest.raises(ValueError, match="test_seed 6 is also a training town"):
        DemoConfig(train_towns=3, train_seed=5, test_seed=6)
    with pytest.raises(ValueError, match="train_towns=0 must be an integer >= 1"):
        DemoConfig(train_towns=0)


def test_verdict_names_hub_clouds_when_r5_falls_below_chance():
    from kitti_xmodal.demo.report import _verdict

    chance = {"R@1": 0.19, "R@5": 0.64}
    un = {"standard": {"R@1": 0.20, "R@5": 0.57}}
    hubby = {
        "standard": {"R@1": 0.30, "R@5": 0.45},
        "descriptor_spread": {"images": 0.4, "views": 0.3},
        "hubness": {"n": 10, "top": 5, "top_share": 0.6, "max_query_share": 0.9, "uniform_share": 0.025},
    }
    v = _verdict(hubby, un, chance)
    assert "NOT clearly" in v and "hub clouds" in v and "60% of all top-10 slots" in v and "90% of the queries" in v
    # the same recall with lists that favour no cloud: no hub sentence; a clear win: the positive verdict
    spread_out = {**hubby, "hubness": {**hubby["hubness"], "top_share": 0.05}}
    assert "hub" not in _verdict(spread_out, un, chance)
    win = {**spread_out, "standard": {"R@1": 0.40, "R@5": 0.75}}
    assert _verdict(win, un, chance).startswith("**Verdict: the trained model clearly beats")
    # Beating untrained weights that rank below chance is not enough: R@5 0.66 < random 0.64 + 5 points.
    below_chance = {**spread_out, "standard": {"R@1": 0.40, "R@5": 0.66}}
    v = _verdict(below_chance, {"standard": {"R@1": 0.10, "R@5": 0.30}}, chance)
    assert "NOT clearly" in v and "short at R@5" in v


def test_table3_verdict_per_length():
    """Table III's line per drive length: the demo's rule (5 points of R@1 and R@5 over the better of
    untrained and random), with the margins over the random ranking written out."""
    from kitti_xmodal.demo.kitti360 import table3_verdict

    chance = {"R@1": 0.062, "R@5": 0.273, "R@10": 0.472}
    untrained = {"standard": {"R@1": 0.062, "R@5": 0.26, "R@10": 0.417}}
    results = {
        "sequences": {
            "kitti360/0000": {
                "trained": {"standard": {"R@1": 0.15, "R@5": 0.327, "R@10": 0.478}},
                "untrained": untrained,
            },
            "kitti360/0000@third": {
                "trained": {"standard": {"R@1": 0.17, "R@5": 0.37, "R@10": 0.51}},
                "untrained": untrained,
            },
        },
        "chance": {"kitti360/0000": chance, "kitti360/0000@third": {"R@1": 0.093, "R@5": 0.39, "R@10": 0.631}},
    }
    full = table3_verdict(results, "kitti360/0000")
    assert "carries over**" in full and "NOT" not in full
    assert "+8.8 points of R@1, +5.4 points of R@5, +0.6 points of R@10" in full
    third = table3_verdict(results, "kitti360/0000@third")  # R@5 2 points under chance
    assert "NOT clearly carry over** (short at R@5)" in third and "-2.0 points of R@5" in third
    # untrained weights above chance raise the bar: 0.327 < 0.30 + 0.05
    results["sequences"]["kitti360/0000"]["untrained"] = {"standard": {"R@1": 0.062, "R@5": 0.30, "R@10": 0.4}}
    assert "(short at R@5)" in table3_verdict(results, "kitti360/0000")
    # a drive of fewer clouds than N has no R@N: the margins it has, and no verdict without R@5
    for d in (results["sequences"]["kitti360/0000"]["trained"]["standard"], chance):
        d["R@10"] = None
    assert "R@10" not in table3_verdict(results, "kitti360/0000")
    chance["R@5"] = None
    assert "too few clouds to judge" in table3_verdict(results, "kitti360/0000")


def _entry(r1, yaw_r1, views):
    st = {"R@1": r1, "R@5": min(1.0, r1 + 0.2), "R@1%": r1}
    return {
        "standard": st,
        "random_yaw": {"R@1": yaw_r1, "R@5": min(1.0, yaw_r1 + 0.2), "R@1%": yaw_r1},
        "n_views": views,
    }


def test_comparison_table_rows_and_the_claims_two_tests():
    from kitti_xmodal.demo import comparison_table

    chance = {"R@1": 0.10, "R@5": 0.40, "R@1%": 0.10}
    by = {"trained-tiny": _entry(0.50, 0.48, 30), "liploc": _entry(0.40, 0.12, 1)}
    table, verdict = comparison_table(by, chance, "trained-tiny", "liploc")
    rows = table.splitlines()
    assert (
        rows[2]
        == "| multi-view (the paper's model): `trained-tiny` | 30 | 50.0 | 70.0 | 50.0 | 48.0 | 68.0 | 48.0 | -2.0 |"
    )
    assert rows[3] == "| single view (LIP-Loc-style): `liploc` | 1 | 40.0 | 60.0 | 40.0 | 12.0 | 32.0 | 12.0 | -28.0 |"
    assert rows[4].startswith("| *random ranking* | – | 10.0 | 40.0 | 10.0 | 10.0 |")
    assert verdict.startswith("**The paper's claim shows here**")
    # The single view keeps more than half its 30-point margin (0.26 > 0.10 + 0.15): no collapse.
    by["liploc"] = _entry(0.40, 0.26, 1)
    v = comparison_table(by, chance, "trained-tiny", "liploc")[1]
    assert "does not fully show" in v and "does not collapse" in v and "multi-view" not in v.split("(")[0]
    # The multi-view model loses 6 points: it does not hold.
    by = {"trained-tiny": _entry(0.50, 0.44, 30), "liploc": _entry(0.40, 0.12, 1)}
    assert "loses more than 5 points" in comparison_table(by, chance, "trained-tiny", "liploc")[1]
    # A single view no better than chance has nothing to lose.
    by["liploc"] = _entry(0.12, 0.11, 1)
    assert comparison_table(by, chance, "trained-tiny", "liploc")[1].startswith("**No verdict on the collapse**")


def test_compare_trains_the_baseline_once():
    assert DemoConfig(compare=True).extra_runs == ("liploc",)
    assert DemoConfig(compare=True, ablations=("cnn", "liploc")).extra_runs == ("cnn", "liploc")
    assert DemoConfig().extra_runs == ()
    mc, tc = DemoConfig().train_configs("liploc")
    ref_m, ref_t = DemoConfig().train_configs()
    assert mc.method == "liploc" and not tc.yaw_roll and ref_t.yaw_roll
    # Its own: no splicing, batch 32, no memory, mirroring and colour jitter in place of the yaw
    # roll and splices, and the lr period of batch 32 (the main model's steps). Everything else is
    # the main model's training: same steps, seed, the other process's items.
    own = {"yaw_roll", "splice", "batch_size", "memory_size", "mirror", "colour_jitter", "lr_step_epochs"}
    assert (tc.splice, tc.batch_size, tc.memory_size, tc.mirror, tc.colour_jitter) == (0.0, 32, 0, True, 0.3)
    assert tc.lr_step_epochs == ref_t.lr_step_epochs * 32 // ref_t.batch_size
    assert tc.peer_negatives and ref_t.peer_negatives
    assert {k: v for k, v in tc.to_dict().items() if k not in own} == {
        k: v for k, v in ref_t.to_dict().items() if k not in own
    }


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("XMODAL_DEMO_SMOKE") != "1",
    reason="the demo smoke run synthesises 158 frames and trains twice (a few minutes on 2 busy cores); "
    "set XMODAL_DEMO_SMOKE=1 to run it",
)
def test_quick_demo_compare_writes_table_ii(tmp_path):
    import dataclasses

    out = tmp_path / "demo"
    summary = run_demo(out, dataclasses.replace(DemoConfig.quick(), compare=True), progress=False)
    report = (out / "report.md").read_text()
    assert "## Single view against multi-view under random yaw (the paper's Table II)" in report
    assert "| single view (LIP-Loc-style): `liploc` | 1 |" in report
    assert "| multi-view (the paper's model): `trained-tiny` | 30 |" in report
    assert "| 02 | liploc | 1 |" in report  # the full results table holds the baseline's row too
    assert "train_liploc" in summary["stage_seconds"] and "verdict" in summary["comparison"]
    from kitti_xmodal.train.loop import load_checkpoint

    _, cfg, meta = load_checkpoint(out / "run-liploc" / "last.pt")
    _, ref_cfg, ref_meta = load_checkpoint(out / "run" / "last.pt")
    assert cfg.method == "liploc" and meta["step"] == ref_meta["step"] == DemoConfig.quick().steps
    assert meta["train_config"]["seed"] == ref_meta["train_config"]["seed"]


@pytest.mark.parametrize("route", ["default", "drive"])
def test_training_towns_are_synthesised_along_routes_with_the_asked_attitude(tmp_path, monkeypatch, route):
    """With train_attitude each training town's poses file is its route with `with_attitude` of its
    own seed laid over it, and xmodal-synth is given that file."""
    import kitti_xmodal.synth as synth
    from kitti_xmodal.demo.stages import DemoRun, synth_train
    from kitti_xmodal.readers import load_poses
    from kitti_xmodal.synth.routes import default_route, drive_route, with_attitude

    calls = []
    monkeypatch.setattr(synth, "generate_towns", lambda root, towns, **kw: calls.extend(towns))
    cfg = DemoConfig(train_towns=2, train_frames=40, train_route=route, train_attitude=1.5)
    run = DemoRun(_Stages(tmp_path, progress=False), cfg, tmp_path, progress=False)
    synth_train(run, "1/1")
    assert [c["seed"] for c in calls] == cfg.train_seeds
    for c in calls:
        level = default_route(40) if route == "default" else drive_route(40, seed=c["seed"], step=cfg.train_step)
        np.testing.assert_allclose(load_poses(c["trajectory"]), with_attitude(level, c["seed"], 1.5), atol=1e-6)
    calls.clear()
    synth_train(
        DemoRun(
            _Stages(tmp_path / "level", progress=False),
            DemoConfig(train_towns=1, train_route="default", train_attitude=0.0),
            tmp_path / "level",
            False,
        ),
        "1/1",
    )
    assert calls[0]["trajectory"] is None  # level default route: the synthesiser's own
