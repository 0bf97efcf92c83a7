"""One typed configuration: `xmodal-train`, given the command line the demo shows, resolves the
settings the demo trains with, and evaluation records its `EvalConfig` in the results file."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from kitti_xmodal.demo import ABLATIONS, Ablation, DemoConfig
from kitti_xmodal.eval.config import EvalConfig
from kitti_xmodal.model import ModelConfig
from kitti_xmodal.train import config as train_config
from kitti_xmodal.train.config import TrainConfig


def _demo_configs_by_hand(cfg: DemoConfig, ablation: str | None = None):
    """What the demo trains, written out field by field (independent of `resolve_configs`)."""
    extra = ABLATIONS[ablation] if ablation else Ablation()
    model = dataclasses.replace(ModelConfig.preset(cfg.preset), **{**cfg.model_overrides, **extra.model})
    own = dict(
        steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, n_s=cfg.n_s, seed=cfg.seed, ckpt_every=max(1, cfg.steps)
    )
    train = TrainConfig(**{**own, **cfg.train_overrides, **extra.train})
    return model, train


@pytest.mark.parametrize("ablation", [None, "single-360", "no-geoc"])
def test_cli_given_the_demos_arguments_resolves_the_demos_configs(monkeypatch, tmp_path, ablation):
    from typer.testing import CliRunner

    from kitti_xmodal.cli.train import app
    from kitti_xmodal.train import loop

    calls = []
    real = train_config.resolve_configs

    def spy(*args, **kwargs):
        calls.append(real(*args, **kwargs))
        return calls[-1]

    trained = []

    def fake_train(store, out, model_cfg, train_cfg, **kw):
        trained.append((model_cfg, train_cfg))
        return Path(out) / "last.pt"

    monkeypatch.setattr(train_config, "resolve_configs", spy)
    monkeypatch.setattr(loop, "train", fake_train)

    cfg = DemoConfig.quick()
    demo = cfg.train_configs(ablation)
    preset, sets, steps = cfg.train_arguments(ablation)
    argv = [
        "--store",
        str(tmp_path / "s.zarr"),
        "--out",
        str(tmp_path / "run"),
        "--preset",
        preset,
        "--steps",
        str(steps),
        "--quiet",
    ]
    for a in sets:
        argv += ["--set", a]
    r = CliRunner().invoke(app, argv)
    assert r.exit_code == 0, r.output

    # The demo lays its typed settings over the preset; the CLI resolves the --set strings it shows.
    assert len(calls) == 1 and calls[0] == demo
    assert trained == [demo]
    assert demo == _demo_configs_by_hand(cfg, ablation)
    # The inputs matter: another step count resolves to another config.
    assert cfg.train_configs(ablation)[1] != train_config.resolve_configs(preset, None, sets, steps=steps + 1)[1]


def test_resolution_order_file_then_assignments_then_length(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[model]\nbackbone = "cnn"\n[train]\nbatch_size = 3\nsteps = 50\n')
    m, t = train_config.resolve_configs("tiny", f, ["train.batch_size=5", "d_g=32"], epochs=2)
    assert (m.name, m.backbone, m.d_g) == ("tiny", "cnn", 32)
    assert (t.batch_size, t.epochs, t.steps) == (5, 2, 0)
    assert train_config.split_assignments(["lr=1", "model.lr_x=2", "train.seed=3", "dims=[1]"]) == (
        ["lr_x=2", "dims=[1]"],
        ["lr=1", "seed=3"],
    )


def test_dataset_settings_are_checked_once_by_train_config():
    # The bounds the Dataset used to check on its own now live in TrainConfig only.
    TrainConfig(colour_jitter=0.99)
    for bad, msg in (
        ({"colour_jitter": 1.0}, r"colour_jitter=1.0 must be a number in \[0, 1\)"),
        ({"colour_jitter": -0.1}, "colour_jitter"),
        ({"splice": 1.5}, r"splice=1.5 must be a number in \[0, 1\]"),
        ({"n_s": 0}, "n_s=0 must be"),
        ({"far_distance": 2.0}, "far_distance"),
    ):
        with pytest.raises(ValueError, match=msg):
            TrainConfig(**bad)


def test_eval_config_checks_its_ranges():
    for bad, msg in (
        ({"batch": 0}, "batch=0 must be an integer >= 1"),
        ({"view_stride": 0}, "view_stride"),
        ({"threshold": 0.0}, "threshold=0.0 must be a number > 0"),
        ({"seed": -1}, "seed"),
        ({"index": "annoy"}, "index='annoy' must be one of 'chunked', 'faiss'"),
        ({"device": "tpu"}, "device"),
        ({"examples": -1}, "examples"),
        ({"roll_ks": (1, 0)}, "roll_ks"),
        ({"roll_clouds": 0}, "roll_clouds"),
    ):
        with pytest.raises(ValueError, match=msg):
            EvalConfig(**bad)
    assert EvalConfig(roll_ks=[2, 3]).roll_ks == (2, 3)


def test_eval_cli_refuses_batch_zero_in_one_line(tmp_path):
    from typer.testing import CliRunner

    from kitti_xmodal.cli.eval import app

    r = CliRunner().invoke(
        app,
        [
            "--store",
            str(tmp_path / "none.zarr"),
            "--seq",
            "00",
            "--untrained",
            "tiny",
            "--out",
            str(tmp_path / "o"),
            "--batch",
            "0",
        ],
    )
    assert r.exit_code != 0 and "batch=0 must be an integer >= 1" in r.output and "Traceback" not in r.output


def test_eval_config_round_trips_through_the_results_file(tmp_path):
    from test_eval import STRIDE, _CodeModel, _FakeStore, _lm

    from kitti_xmodal.eval import evaluate

    cfg = EvalConfig(
        view_stride=STRIDE, random_yaw=True, seed=4, batch=7, threshold=2.5, examples=0, roll_ks=(1, 2), roll_clouds=3
    )
    res = evaluate(
        _FakeStore(tmp_path / "fake.zarr"), "07", [_lm("good", _CodeModel(), "k")], tmp_path / "ev", cfg, progress=False
    )
    on_disk = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert EvalConfig.from_dict(on_disk["config"]) == cfg == EvalConfig.from_dict(res["config"])
    assert on_disk["settings"]["threshold"] == 2.5 and on_disk["settings"]["batch"] == 7
    # What the config says is what ran: the roll changes were measured for k = 1 and 2.
    roll = on_disk["sequences"]["07"]["good"]["roll_change"]
    assert sorted(int(k) for k in roll["by_k"]) == [1, 2] and roll["clouds"] == 3
