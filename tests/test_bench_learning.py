"""benchmarks/bench_learning.py's ``--set``: a variant of the demo's recipe, checked before anything is built."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "bench_learning.py"


def _module():
    spec = importlib.util.spec_from_file_location("bench_learning", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_settings_are_read_as_json_where_they_parse_and_as_text_otherwise():
    got = _module()._demo_settings(["train_route=default", "train_attitude=1.5", "steps=10", 'ablations=["cnn"]'])
    assert got == {"train_route": "default", "train_attitude": 1.5, "steps": 10, "ablations": ("cnn",)}
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        _module()._demo_settings(["train_route"])


def test_the_settings_reach_the_demo_config_as_its_own_fields():
    from kitti_xmodal.demo import DemoConfig
    from kitti_xmodal.demo.config import lay_over

    cfg = lay_over(DemoConfig(), _module()._demo_settings(["train_route=default", "train_attitude=1"]), "demo")
    assert (cfg.train_route, cfg.train_attitude) == ("default", 1.0)
    assert isinstance(cfg.train_attitude, float)  # an integer for a float field, as the demo's own CLI makes it


@pytest.mark.parametrize(
    ("setting", "message"),
    [("bogus=1", "unknown demo setting(s) ['bogus']"), ("train_route=nowhere", "train_route='nowhere' must be one of")],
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
