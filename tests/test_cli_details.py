"""Details of the commands a user meets first: xmodal-info output that a pipe never cuts, one
exit code per error in every command, clean --help, the package's own help, export's progress."""

from __future__ import annotations

import importlib
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_dataset import TINY, make_tiny_store  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _run(cmd: str, argv: list[str], capsys) -> tuple[int, str, str]:
    """A console-script entry point as the shell runs it (stdout a pipe): (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as e:
        importlib.import_module(f"kitti_xmodal.cli.{cmd}").main(argv)
        raise SystemExit(0)
    out = capsys.readouterr()
    return (0 if e.value.code is None else int(e.value.code)), out.out, out.err


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    # A long path: the first line and the tables must carry it whole.
    path = tmp_path_factory.mktemp("details") / ("a_store_with_a_rather_long_name_" * 3 + ".zarr")
    calib = {
        "K_net": [[30.0, 0, 30.0], [0, 30.0, 6.0], [0, 0, 1]],
        "T_L_C2": [[1.0 * (i == j) for j in range(4)] for i in range(4)],
    }
    make_tiny_store(
        path,
        n=30,
        cfg=TINY,
        seed=2,
        attrs={**calib, "raw_image_size": [376, 1241], "crop_box_raw_px": [0, 126, 1241, 376]},
    )
    return path


# ------------------------------------------------------------------------- output never cut


def test_piped_info_output_is_never_cut(store, capsys):
    code, out, _ = _run("info", [str(store)], capsys)
    assert code == 0
    assert "…" not in out and "..." not in out
    assert str(store) in out.splitlines()[0]
    row = next(ln for ln in out.splitlines() if ln.startswith("│") and " 00 " in ln)
    assert "1241x376" in row and "[0, 126, 1241, 376]" in row  # every cell of the row whole, on one line
    for name in ("visible_columns", "view_similarity", "corr_image_uv", "corr_range_rc"):
        assert any(name in ln for ln in out.splitlines()), name


def test_a_narrow_terminal_folds_cells_instead_of_cutting_them():
    from rich.console import Console

    from kitti_xmodal.cli.info import _table

    name, value = "pair.occlusion_window_of_a_long_name", "[[347.553, 0.0, 293.55], [0.0, 347.553, 27.597]]"
    t = _table("t", "<setting", "value")
    t.add_row(name, value)
    buf = io.StringIO()
    Console(file=buf, width=30, force_terminal=True, color_system=None).print(t)
    text = buf.getvalue()
    assert "…" not in text
    rows = [ln.split("│") for ln in text.splitlines() if ln.count("│") == 3]
    assert len(rows) > 2  # folded onto several lines ...
    for col, want in ((1, name), (2, value)):  # ... and every character still there, in order
        assert "".join(r[col].strip() for r in rows).replace(" ", "") == want.replace(" ", "")


# ------------------------------------------------------------- one exit code for one error


def _argv_missing_store(cmd: str, missing: Path, tmp: Path) -> tuple[str, list[str]]:
    return {
        "info": ("info", [str(missing)]),
        "info --check": ("info", ["--check", str(missing)]),
        "export hdf5": ("export", ["hdf5", str(missing), str(tmp / "x.h5")]),
        "export overlapnet": ("export", ["overlapnet", str(missing), "--seq", "00", "--out", str(tmp / "on")]),
        "train": ("train", ["--store", str(missing), "--out", str(tmp / "run"), "--quiet"]),
        "eval": ("eval", ["--store", str(missing), "--seq", "00", "--untrained", "tiny", "--out", str(tmp / "ev")]),
    }[cmd]


def _one_error(code: int, err: str, words: str) -> None:
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], err
    assert "Traceback" not in err


@pytest.mark.parametrize("cmd", ["info", "info --check", "export hdf5", "export overlapnet", "train", "eval"])
def test_a_missing_store_exits_2_in_every_command(cmd, tmp_path, capsys):
    name, argv = _argv_missing_store(cmd, tmp_path / "none.zarr", tmp_path)
    _one_error(*_run(name, argv, capsys)[::2], "none.zarr: no label store here")


@pytest.mark.parametrize("cmd", ["export overlapnet", "train", "eval"])
def test_a_missing_sequence_exits_2_in_every_command(cmd, store, tmp_path, capsys):
    name, argv = _argv_missing_store(cmd, store, tmp_path)
    argv = [("07" if a == "00" else a) for a in argv] + (["--seq", "07"] if name == "train" else [])
    _one_error(*_run(name, argv, capsys)[::2], "no sequence")


def test_an_unfinished_store_is_bad_input_too(store, tmp_path, capsys):
    import shutil

    half = tmp_path / "half.zarr"
    shutil.copytree(store, half)
    meta = json.loads((half / "zarr.json").read_text())
    meta["attributes"]["complete"] = False
    (half / "zarr.json").write_text(json.dumps(meta))
    code, _, err = _run("info", [str(half)], capsys)
    assert code == 2 and "incomplete" in err
    code, _, err = _run("export", ["hdf5", str(half), str(tmp_path / "x.h5")], capsys)
    assert code == 2 and "incomplete" in err


# ------------------------------------------------------------------------------ clean --help

HELPS = [
    ("prep", []),
    ("prep", ["kitti"]),
    ("prep", ["kitti360"]),
    ("info", []),
    ("export", []),
    ("export", ["hdf5"]),
    ("export", ["overlapnet"]),
    ("train", []),
    ("eval", []),
    ("synth", []),
    ("demo", []),
]


@pytest.mark.parametrize("cmd, sub", HELPS, ids=[" ".join([c, *s]) for c, s in HELPS])
def test_help_shows_no_type_on_flags_and_no_internal_notes(cmd, sub, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    code, out, _ = _run(cmd, [*sub, "--help"], capsys)
    assert code == 0
    assert "--help" in out and "--version" in out or sub  # the group carries --version
    for bad in ("<bool>", "(thin:", "``", "`xmodal", "kitti_xmodal."):
        assert bad not in out, f"{bad!r} in xmodal-{cmd} {' '.join(sub)} --help"
    flag = next(ln for ln in out.splitlines() if "--help" in ln)
    assert "<" not in flag  # a flag shows no value type ...


def test_options_with_values_keep_their_type(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    _, out, _ = _run("info", ["--help"], capsys)
    show = next(ln for ln in out.splitlines() if "--show-pair" in ln)
    check = next(ln for ln in out.splitlines() if "--check" in ln)
    assert "<int>" in show and "<" not in check.split("verify")[0]  # ... an option with a value does


# ------------------------------------------------------------------------- the package itself


def test_importing_the_package_loads_none_of_its_parts():
    code = "import sys, kitti_xmodal; print(sorted(m.split('.')[0] for m in sys.modules if m.startswith(('torch', 'open3d', 'matplotlib', 'numba', 'zarr'))))"
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_package_help_names_the_parts_and_all_lists_them():
    import kitti_xmodal as kx

    doc = kx.__doc__
    assert len(doc.splitlines()) > 15 and "[train]" in doc and "[synth]" in doc
    for name in ("prepare", "open_store", "check_store", "export_h5", "evaluate", "XModalDataset", "generate"):
        assert name in kx.__all__ and f"``{name}" in doc, name


def test_every_name_in_all_is_the_object_it_names():
    import kitti_xmodal as kx
    from kitti_xmodal.prep import prepare
    from kitti_xmodal.store import open_store

    assert kx.prepare is prepare and kx.open_store is open_store
    for name in kx.__all__:
        obj = getattr(kx, name)
        assert obj is not None and not isinstance(obj, type(kx)), name  # never a subpackage by accident
    with pytest.raises(AttributeError):
        kx.no_such_name  # noqa: B018


# ------------------------------------------------------------------------- export's progress


def test_export_shows_a_progress_bar_on_stderr_one_step_per_block(store, tmp_path, capsys):
    import zarr

    from kitti_xmodal.store import schema

    g = zarr.open_group(store, mode="r")["kitti/00"]
    blocks = 0
    for name in (*schema.ARRAY_NAMES, *schema.DONE_ARRAYS):
        a = g[name]
        blocks += math.ceil(a.shape[0] / (a.shards or a.chunks)[0])
    code, out, err = _run("export", ["hdf5", str(store), str(tmp_path / "p.h5")], capsys)
    assert code == 0 and out.startswith("wrote ")  # results on stdout, the bar on stderr
    assert "HDF5 p.h5" in err and f"{blocks}/{blocks}" in err, err
    code, out, err = _run("export", ["hdf5", str(store), str(tmp_path / "q.h5"), "--quiet"], capsys)
    assert code == 0 and err == ""


def test_track_steps_once_per_item(monkeypatch):
    from kitti_xmodal import progress

    steps = []
    monkeypatch.setattr(progress.Bars, "advance", lambda self, task, n=1: steps.append(n))
    assert list(progress.track([3, 1, 2], "x", enabled=False)) == [3, 1, 2]
    assert steps == [1, 1, 1]
