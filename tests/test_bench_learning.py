"""benchmarks/bench_learning.py's ``--set``: a variant of the demo's recipe, checked before anything is built."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "bench_learning.py"


def test_settings_take_each_demo_fields_type():
    """``--set`` goes through the project's ``apply_overrides``: text, numbers, a tuple and a mapping,
    each typed by the field it sets (an integer for a float field becomes a float)."""
    from kitti_xmodal.config import apply_overrides
    from kitti_xmodal.demo import DemoConfig

    cfg = apply_overrides(
        DemoConfig(),
        [
            "train_route=default",
            "train_attitude=1",
            "steps=10",
            'ablations=["cnn"]',
            'train_overrides={"splice": 0.5, "peer_negatives": true}',
        ],
    )
    assert (cfg.train_route, cfg.train_attitude, cfg.steps, cfg.ablations) == ("default", 1.0, 10, ("cnn",))
    assert isinstance(cfg.train_attitude, float)
    assert cfg.train_overrides == {"splice": 0.5, "peer_negatives": True}


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("train_route", "--set expects key=value, got 'train_route'"),
        ("train_overrides=[1, 2]", "bad value for 'train_overrides': expected a JSON object"),
        ("train_overrides={splice", "bad value for 'train_overrides'"),
    ],
)
def test_a_malformed_setting_is_refused_by_name(setting, message):
    from kitti_xmodal.config import apply_overrides
    from kitti_xmodal.demo import DemoConfig
    from kitti_xmodal.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        apply_overrides(DemoConfig(), [setting])
    assert message in str(e.value)


@pytest.mark.parametrize(
    ("setting", "message"),
    [("bogus=1", "unknown setting 'bogus'"), ("train_route=nowhere", "train_route='nowhere' must be one of")],
)
def test_a_bad_setting_exits_2_naming_it_and_builds_nothing(tmp_path, setting, message):
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(tmp_path / "bench"), "--set", setting],
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        cwd=tmp_path,
        timeout=120,
    )
    assert out.returncode == 2, out.stderr
    assert message in out.stderr
    assert "Traceback" not in out.stderr
    assert list(tmp_path.iterdir()) == []
