"""DemoConfig's typed settings: the same training configs as the ``--set`` strings it used to
hold, and every value checked against its bounds when a config is made."""

from __future__ import annotations

import dataclasses

import pytest

from kitti_xmodal.demo import ABLATIONS, COMPARE_BASELINE, DemoConfig
from kitti_xmodal.demo.config import DEMO_BOUNDS, lay_over
from kitti_xmodal.errors import ConfigError
from kitti_xmodal.train.config import TrainConfig, resolve_configs

# The demo's recipe and ablations as `--set` strings, the form they were held in before they were typed.
STRING_MODEL_SET = (
    "loss_scale=8",
    "loss_batch_negatives=true",
    "loss_distinct_sequences=true",
    "loss_scene=false",
)
STRING_TRAIN_SET = ("yaw_roll=true", "splice=0.8", "preload=true", "ema_decay=0.995")
STRING_ABLATIONS = {
    "single-360": ([], ["view_width=900", "view_stride=900"]),
    "no-geoc": (["geo_compensation=false"], []),
    "cnn": (["backbone=cnn"], []),
    "liploc": (
        ["method=liploc"],
        ["yaw_roll=false", "splice=0", "batch_size=32", "memory_size=0", "mirror=true", "colour_jitter=0.3"],
    ),
}


def _string_arguments(cfg: DemoConfig, ablation: str | None) -> list[str]:
    sets = [f"model.{a}" for a in STRING_MODEL_SET]
    sets += [
        f"train.batch_size={cfg.batch_size}",
        f"train.lr={cfg.lr!r}",
        f"train.n_s={cfg.n_s}",
        f"train.seed={cfg.seed}",
        f"train.ckpt_every={max(1, cfg.steps)}",
        f"train.peer_negatives={'true' if cfg.train_processes > 1 and cfg.peer_negatives else 'false'}",  # one process has no peers
    ]
    sets += [f"train.{a}" for a in STRING_TRAIN_SET]
    if ablation is not None:
        m_set, t_set = STRING_ABLATIONS[ablation]
        if ablation == "liploc":  # batch 32: the lr period in epochs scaled so that it falls at the same steps
            t_set = [*t_set, f"lr_step_epochs={round(5 * 32 / cfg.batch_size)}"]
        sets += [f"model.{a}" for a in m_set] + [f"train.{a}" for a in t_set]
    return sets


CONFIGS = {
    "default": DemoConfig(),
    "quick": DemoConfig.quick(),
    "compare": DemoConfig(compare=True),
    "other-numbers": DemoConfig(steps=7, batch_size=3, lr=1e-3, n_s=100, seed=4),
    "no-peers": DemoConfig(peer_negatives=False),
}


@pytest.mark.parametrize("ablation", [None, *STRING_ABLATIONS])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_typed_settings_resolve_to_the_configs_of_the_string_form(name, ablation):
    cfg = CONFIGS[name]
    sets = _string_arguments(cfg, ablation)
    want_model, want_train = resolve_configs(cfg.preset, None, sets, steps=cfg.steps)
    got_model, got_train = cfg.train_configs(ablation)
    assert (got_model, got_train) == (want_model, want_train)
    # the same JSON too (8.0, not 8): stage stamps and a run's config.json stay as they were
    assert got_model.to_json() == want_model.to_json() and got_train.to_json() == want_train.to_json()
    # and the command line shown for xmodal-train is the string form itself
    assert cfg.train_arguments(ablation) == (cfg.preset, sets, cfg.steps)


def test_the_baseline_s_lr_falls_at_the_main_model_s_steps():
    """960 training items on two processes: batch 4 gives 120 steps an epoch, batch 32 fifteen;
    the main model's lr falls every 5 epochs (600 steps), the baseline's every 40 (600 steps)."""
    cfg = DemoConfig()
    main, base = cfg.train_configs()[1], cfg.train_configs("liploc")[1]
    per_epoch = {t.batch_size: 960 // (cfg.train_processes * t.batch_size) for t in (main, base)}
    assert main.lr_step_epochs * per_epoch[main.batch_size] == base.lr_step_epochs * per_epoch[base.batch_size] == 600
    # a cosine counts steps already, and a baseline at the main model's batch keeps its period
    cosine = DemoConfig(train_overrides={**cfg.train_overrides, "lr_schedule": "cosine"})
    assert cosine.train_configs("liploc")[1].lr_step_epochs == TrainConfig().lr_step_epochs
    assert cfg.train_configs("cnn")[1].lr_step_epochs == main.lr_step_epochs


def test_the_ablations_and_the_compare_baseline_are_the_string_forms():
    assert set(ABLATIONS) == set(STRING_ABLATIONS) and COMPARE_BASELINE in ABLATIONS
    assert DemoConfig(compare=True).extra_runs == (COMPARE_BASELINE,)


def test_lay_over_refuses_an_unknown_setting_and_makes_an_integer_a_float():
    with pytest.raises(ConfigError, match=r"unknown train setting\(s\) \['no_such'\]"):
        lay_over(TrainConfig(), {"no_such": 1}, "train")
    cfg = lay_over(TrainConfig(), {"splice": 1, "batch_size": 3}, "train")
    assert (
        isinstance(cfg.splice, float)
        and cfg.to_json() == TrainConfig().with_overrides(["splice=1", "batch_size=3"]).to_json()
    )


BAD_VALUES = {
    "train_towns": 0,
    "train_frames": 0,
    "test_frames": 7,
    "train_seed": -1,
    "train_route": "loop",
    "train_step": 0.0,
    "train_attitude": -1.0,
    "train_attitude_share": 1.5,
    "test_attitude": 11.0,
    "test_seed": 1.5,
    "steps": 0,
    "batch_size": 0,
    "train_processes": 0,
    "lr": 0.0,
    "n_s": 0,
    "eval_batch": 0,
    "view_stride": 0,
    "seed": -1,
    "workers": 0,
    "threshold": -1.0,
    "compare": "yes",
    "peer_negatives": "on",
}


def test_every_bound_has_a_bad_value_here():
    assert set(BAD_VALUES) == set(DEMO_BOUNDS)


@pytest.mark.parametrize("key", list(BAD_VALUES))
def test_a_value_out_of_bounds_is_refused_by_name(key):
    with pytest.raises(ConfigError, match=f"invalid settings: {key}="):
        DemoConfig(**{key: BAD_VALUES[key]})


def test_the_relations_are_checked_once_the_values_are_in_range():
    with pytest.raises(ConfigError, match="test_seed 12 is also a training town's seed"):
        DemoConfig(train_towns=2, train_seed=11, test_seed=12)
    with pytest.raises(ConfigError, match=r"unknown ablation\(s\) \['resnet'\]"):
        DemoConfig(ablations=("resnet",))
    # an out-of-range value is named alone: the relations assume every value is in range
    with pytest.raises(ConfigError, match="steps=0") as e:
        DemoConfig(ablations=("resnet",), steps=0)
    assert "ablation" not in str(e.value)
    DemoConfig(**{k: getattr(DemoConfig(), k) for k in BAD_VALUES})  # the defaults pass


def test_the_cli_refuses_a_bad_value_in_one_line_with_exit_2(tmp_path):
    from typer.testing import CliRunner

    from kitti_xmodal.cli.demo import app

    for argv, said in (
        (["--steps", "0"], "steps=0 must be an integer >= 1"),
        (["--train-towns", "0"], "train_towns=0 must be an integer >= 1"),
        (["--lr", "-1"], "lr=-1.0 must be a number > 0"),
        (["--ablations", "resnet"], "unknown ablation(s) ['resnet']"),
    ):
        r = CliRunner().invoke(app, ["--out", str(tmp_path / "demo"), "--quiet", *argv])
        lines = [ln for ln in r.output.splitlines() if ln.strip()]
        assert r.exit_code == 2, r.output
        assert len(lines) == 1 and lines[0].startswith("error: ") and said in lines[0], r.output
        assert not (tmp_path / "demo").exists()  # refused before any stage ran


def test_replace_checks_the_new_values_too():
    with pytest.raises(ConfigError, match="batch_size=0"):
        dataclasses.replace(DemoConfig.quick(), batch_size=0)


# ----------------------------------------------------------------- the recipe's spread in the report
def test_the_report_places_a_run_within_or_outside_the_measured_spread():
    """Town A's measured R@1 runs are 20.3%, 22.8% and 22.7%: a default run at 21.5% lies within, one at 30%
    above, one at 10% below; a run of other settings is told the spread is for comparison only."""
    from kitti_xmodal.demo.spread import RECIPE_SPREAD, spread_lines

    assert RECIPE_SPREAD[0].low_high(0) == (0.2033, 0.2283)
    inside = "\n".join(spread_lines(DemoConfig(), {"R@1": 0.215}))
    assert "lies within the range measured on town A (20.3-22.8%)" in inside
    row = "| A: the demo's own test town | 20.3 / 50.2 / 61.7 | 22.8 / 47.0 / 57.5 | 22.7 / 43.0 / 56.0 | 21.9 / 46.7 / 58.4 |"
    assert row in inside
    assert "| town | seed 0 | seed 1 | seed 2 | mean | R@1 range | random ranking |" in inside
    assert "lies above" in "\n".join(spread_lines(DemoConfig(), {"R@1": 0.30}))
    assert "lies below" in "\n".join(spread_lines(DemoConfig(seed=3), {"R@1": 0.10}))  # another seed: same recipe
    for changed in (
        DemoConfig(steps=200),
        DemoConfig(train_attitude=DemoConfig().train_attitude + 1.0),
        DemoConfig(train_attitude_share=0.5),
        DemoConfig(test_attitude=0.0),
        DemoConfig(train_processes=1),
        DemoConfig(peer_negatives=False),
    ):
        other = "\n".join(spread_lines(changed, {"R@1": 0.15}))
        assert "differ from the measured recipe" in other and "lies within" not in other
    other = "\n".join(spread_lines(DemoConfig(steps=200), {"R@1": 0.15}))
    assert "differ from the measured recipe" in other and "lies within" not in other


def test_the_attitude_share_picks_evenly_spread_towns():
    def hilly(share, towns=8):
        return [
            i
            for i, a in enumerate(
                DemoConfig(train_towns=towns, train_attitude=2.0, train_attitude_share=share).train_attitudes
            )
            if a
        ]

    assert hilly(1.0) == list(range(8)) and hilly(0.0) == []
    assert hilly(0.5) == [1, 3, 5, 7]
    assert hilly(0.25) == [3, 7]
    assert len(hilly(0.3, towns=10)) == 3
    assert DemoConfig(train_towns=3, train_attitude=0.0, train_attitude_share=0.5).train_attitudes == [0.0] * 3
