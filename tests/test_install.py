"""The light install: prep, info and export (and a Dask worker of prep) run without the extras
that bring torch, open3d and matplotlib; the commands that need an extra name it in one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "open3d", "matplotlib")

# Runs the light commands in one fresh interpreter, as their console scripts would, then prints
# which heavy packages that interpreter imported. The prep kernels come from numba's on-disk cache
# after the first compilation, so this stays a few seconds.
LIGHT_RUN = r"""
import json, sys
from pathlib import Path

def call(module, argv):
    import importlib
    try:
        importlib.import_module(module).main(argv)
    except SystemExit as e:
        if e.code not in (0, None):
            raise SystemExit(f"{module} {argv}: exit {e.code}")

tmp = Path(sys.argv[1])
from kitti_xmodal.testing.fixtures import straight_route, write_sequence

write_sequence(tmp / "kitti", "00", n=5, poses_cam0=straight_route(5, step=3.0), seed=1, rays=(32, 120))
for m in ("prep", "info", "export"):
    call(f"kitti_xmodal.cli.{m}", ["--help"])
store = str(tmp / "s.zarr")
call("kitti_xmodal.cli.prep", ["kitti", "--root", str(tmp / "kitti"), "--seq", "00", "--out", store, "--quiet",
     "--set", "pair.corr_cap=16", "range.height=16", "range.width=120", "image.height=32", "image.width=96",
     "view.width=30", "view.stride=30"])
call("kitti_xmodal.cli.info", [store])
call("kitti_xmodal.cli.info", ["--check", store])
call("kitti_xmodal.cli.export", ["hdf5", store, str(tmp / "s.h5")])
import kitti_xmodal, kitti_xmodal.store, kitti_xmodal.prep.executors, kitti_xmodal.prep.run, kitti_xmodal.optional
heavy = sys.argv[2].split(",")
print("HEAVY=" + json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in heavy)))
"""


def _python(code: str, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})},
        timeout=300,
    )


def test_prep_info_export_import_neither_torch_nor_open3d(tmp_path):
    r = _python(LIGHT_RUN, str(tmp_path), ",".join(HEAVY))
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "s.h5").stat().st_size > 0  # the commands really ran
    heavy = json.loads(r.stdout.rsplit("HEAVY=", 1)[1])
    assert heavy == [], f"the light commands imported {heavy}"


def test_the_light_dependencies_hold_no_heavy_package():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    base = " ".join(project["dependencies"]).lower()
    for pkg in HEAVY:
        assert pkg not in base, f"{pkg} is a hard dependency; it belongs to an extra"
    extras = project["optional-dependencies"]
    assert any(d.startswith("torch") for d in extras["train"])
    assert any(d.startswith("open3d") for d in extras["synth"])
    # The Makefile's default EXTRAS install everything the demo and the tests use.
    make_extras = next(ln for ln in (REPO / "Makefile").read_text().splitlines() if ln.startswith("EXTRAS"))
    assert {"train", "synth"} <= set(make_extras.split("=", 1)[1].strip().split(","))


# A command whose extra is missing: one line naming the extra, exit 1, no traceback.
BLOCKED_RUN = r"""
import sys
for m in sys.argv[1].split(","):
    sys.modules[m] = None  # `import m` now fails as if m were not installed
import importlib
importlib.import_module("kitti_xmodal.cli." + sys.argv[2]).main(sys.argv[3:])
"""


@pytest.mark.parametrize(
    "blocked, cmd, argv, extra",
    [
        ("torch", "train", ["--store", "{tmp}/none.zarr", "--out", "{tmp}/run"], "train"),
        ("torch", "demo", ["--out", "{tmp}/demo", "--quick"], "train"),
        ("open3d", "synth", ["--out", "{tmp}/synth", "--frames", "3"], "synth"),
    ],
)
def test_a_command_without_its_extra_names_it_in_one_line(blocked, cmd, argv, extra, tmp_path):
    r = _python(BLOCKED_RUN, blocked, cmd, *(a.format(tmp=tmp_path) for a in argv))
    assert r.returncode == 1, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert lines == [
        f"error: xmodal-{cmd} needs the optional package {blocked}: pip install 'kitti-xmodal[{extra}]' "
        f"(or pip install '{blocked}')"
    ], r.stderr
    assert "Traceback" not in r.stderr


def test_a_typo_in_an_import_is_not_taken_for_a_missing_extra():
    from kitti_xmodal.optional import MissingExtraError, as_missing_extra

    exc = ModuleNotFoundError("No module named 'torchh'", name="torchh")
    assert as_missing_extra(exc, "x") is exc
    assert isinstance(as_missing_extra(ModuleNotFoundError("", name="torch.nn"), "x"), MissingExtraError)
    assert isinstance(as_missing_extra(ModuleNotFoundError("", name="matplotlib.pyplot"), "x"), MissingExtraError)


def test_the_version_is_written_once_and_every_command_reports_it(capsys):
    """pyproject.toml takes the version from kitti_xmodal.__version__; the installed metadata, the
    package and each console script's --version all say the same."""
    from importlib import metadata

    import kitti_xmodal

    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "kitti_xmodal.__version__"}
    assert metadata.version("kitti-xmodal") == kitti_xmodal.__version__
    scripts = [ep for ep in metadata.distribution("kitti-xmodal").entry_points if ep.group == "console_scripts"]
    assert {ep.name for ep in scripts} >= {"xmodal-prep", "xmodal-info", "xmodal-export", "xmodal-train"}
    for ep in scripts:
        with pytest.raises(SystemExit) as e:
            ep.load()(["--version"])
        assert e.value.code in (0, None), ep.name
        assert capsys.readouterr().out.strip() == f"{ep.name} {metadata.version('kitti-xmodal')}"
