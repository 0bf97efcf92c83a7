"""The commands behave alike: --version, --set with several values, exit codes 0/1/2/130 with one
line on stderr and no traceback, results on stdout and progress on stderr; xmodal-info's label
statistics (against a plain NumPy count) and its pair picture."""

from __future__ import annotations

import builtins
import errno
import importlib
import io
import json
import os
import sys
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

import kitti_xmodal
from kitti_xmodal.cli import _app
from kitti_xmodal.config import PairConfig, PrepConfig
from kitti_xmodal.errors import InputError, StoreError

sys.path.insert(0, str(Path(__file__).parent))
from test_dataset import TINY, make_tiny_store  # noqa: E402

COMMANDS = ("prep", "info", "train", "eval", "synth", "demo")
# Paper-sized store arrays (what the tiny preset expects) with few frames and correspondences.
SMALL = PrepConfig(pair=PairConfig(corr_cap=96), frames_per_block=16, pairs_per_block=256, corr_pairs_per_block=64)


def _main(cmd: str):
    return importlib.import_module(f"kitti_xmodal.cli.{cmd}").main


def _run_main(cmd: str, argv: list[str], capsys) -> tuple[int, str, str]:
    """Run a console-script entry point as the shell would: (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as e:
        _main(cmd)(argv)
        raise SystemExit(0)  # a command that returns normally has succeeded
    out = capsys.readouterr()
    code = e.value.code
    return (0 if code is None else int(code)), out.out, out.err


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def small_store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("clistore") / "s.zarr"
    make_tiny_store(path, n=40, cfg=SMALL, seed=3)
    return path


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("tinystore") / "t.zarr"
    truth = make_tiny_store(path, n=30, cfg=TINY, seed=5, bad_frames=(4,))
    return path, truth


# ------------------------------------------------------------------------------------ --version


@pytest.mark.parametrize("cmd", COMMANDS)
def test_version_of_every_command(cmd, capsys):
    code, out, err = _run_main(cmd, ["--version"], capsys)
    assert code == 0, err
    assert out.strip() == f"xmodal-{cmd} {kitti_xmodal.__version__}"


# ------------------------------------------------------------------------------ the wrapper


def _app_raising(exc: BaseException | None) -> typer.Typer:
    app = typer.Typer(add_completion=False)

    @app.command()
    @_app.command("t", kept="what was written is kept in {out}; rerun the same command to resume")
    def t(out: Path = typer.Option(Path("o"), "--out")) -> None:
        if exc is not None:
            raise exc
        typer.echo("result")

    return app


@pytest.mark.parametrize(
    "exc, code, words",
    [
        (
            InputError("/data/velodyne/000011.bin", "truncated: 12 bytes, not a multiple of 16"),
            2,
            ["/data/velodyne/000011.bin", "truncated"],
        ),
        (ValueError("unknown setting PrepConfig.nonsense"), 2, ["unknown setting"]),
        (_app.UsageError("give --out STORE"), 2, ["give --out STORE"]),
        (StoreError("/s.zarr: made with other settings; pass --overwrite"), 1, ["/s.zarr", "--overwrite"]),
        (
            OSError(errno.ENOSPC, "No space left on device", "/full/s.zarr/kitti/00/range/c/0"),
            1,
            ["/full/s.zarr/kitti/00/range/c/0", "no space left on device"],
        ),
        (PermissionError(errno.EACCES, "Permission denied", "/ro/run"), 1, ["/ro/run", "permission denied"]),
        (OSError(errno.EROFS, "Read-only file system", "/mnt/ro/x"), 1, ["/mnt/ro/x", "read-only file system"]),
        (NotADirectoryError(errno.ENOTDIR, "Not a directory", "/a/file/x"), 1, ["/a/file/x", "is a file"]),
        (MemoryError(), 1, ["out of memory", "what was written is kept"]),
        (
            BrokenProcessPool("A process in the process pool was terminated abruptly"),
            1,
            ["worker process died", "what was written is kept", "rerun the same command"],
        ),
    ],
)
def test_exit_code_and_one_line_per_error_class(exc, code, words):
    res = CliRunner().invoke(_app_raising(exc), [])
    assert res.exit_code == code, res.output
    line = _one_error_line(res.stderr)
    for w in words:
        assert w in line
    assert res.stdout == ""


def test_success_exits_0_and_prints_to_stdout_only():
    res = CliRunner().invoke(_app_raising(None), [])
    assert res.exit_code == 0 and res.stdout == "result\n" and res.stderr == ""


def test_ctrl_c_says_what_was_kept_and_exits_130():
    res = CliRunner().invoke(_app_raising(KeyboardInterrupt()), ["--out", "run7"])
    assert res.exit_code == 130
    assert "Traceback" not in res.output
    assert res.stderr.strip() == "interrupted: what was written is kept in run7; rerun the same command to resume"


def test_debug_flag_and_env_show_the_traceback_with_the_same_exit_code(monkeypatch):
    exc = StoreError("/s.zarr: incomplete")
    res = CliRunner().invoke(_app_raising(exc), ["--debug"])
    assert res.exit_code == 1 and "Traceback" in res.stderr and "error: /s.zarr: incomplete" in res.stderr
    monkeypatch.setenv("XMODAL_DEBUG", "1")
    res = CliRunner().invoke(_app_raising(exc), [])
    assert res.exit_code == 1 and "Traceback" in res.stderr


def test_a_bug_keeps_its_traceback():
    # Not an expected failure: hiding it would hide the bug.
    res = CliRunner().invoke(_app_raising(ZeroDivisionError("division by zero")), [])
    assert res.exit_code == 1 and isinstance(res.exception, ZeroDivisionError)


def test_a_message_with_newlines_stays_one_line():
    res = CliRunner().invoke(_app_raising(StoreError("first\nsecond")), [])
    assert _one_error_line(res.stderr) == "error: first second"


# --------------------------------------------------------------------------- --set A=1 B=2


def test_set_takes_several_values_after_one_flag_everywhere():
    from kitti_xmodal.cli._args import expand_list_flags

    argv = ["--set", "model.d_g=32", "train.lr=2e-4", "n_s=8", "--quiet", "STORE"]
    assert expand_list_flags(argv, _app.LIST_FLAGS) == [
        "--set",
        "model.d_g=32",
        "--set",
        "train.lr=2e-4",
        "--set",
        "n_s=8",
        "--quiet",
        "STORE",
    ]
    # A positional argument after the settings is not taken for one.
    assert expand_list_flags(["--set", "a=1", "b=2", "STORE"], _app.LIST_FLAGS) == [
        "--set",
        "a=1",
        "--set",
        "b=2",
        "STORE",
    ]


def test_train_set_with_several_values_reaches_both_configs(small_store, tmp_path, monkeypatch, capsys):
    seen = {}

    def fake_train(store, out, model_cfg, train_cfg, **kw):
        seen.update(model=model_cfg, train=train_cfg)
        return out / "last.pt"

    monkeypatch.setattr("kitti_xmodal.train.loop.train", fake_train)
    code, out, err = _run_main(
        "train",
        [
            "--store",
            str(small_store),
            "--out",
            str(tmp_path / "run"),
            "--steps",
            "5",
            "--set",
            "model.d_g=32",
            "train.lr=2e-4",
            "batch_size=3",
        ],
        capsys,
    )
    assert code == 0, err
    assert seen["model"].d_g == 32 and seen["train"].lr == 2e-4 and seen["train"].batch_size == 3
    assert seen["train"].steps == 5
    # The second value is read as a setting too: a bad one there is a usage error (exit 2).
    code, out, err = _run_main(
        "train",
        ["--store", str(small_store), "--out", str(tmp_path / "run"), "--set", "batch_size=3", "model.nonsense=1"],
        capsys,
    )
    assert code == 2 and "nonsense" in _one_error_line(err)


def test_prep_set_with_several_values(tmp_path, capsys, monkeypatch):
    from kitti_xmodal.testing.fixtures import straight_route, write_sequence

    root = tmp_path / "kitti"
    write_sequence(root, "00", n=6, poses_cam0=straight_route(6, step=3.0), seed=1, rays=(32, 120))
    monkeypatch.setenv("KITTI_ROOT", str(root))
    code, out, err = _run_main(
        "prep",
        ["kitti", "--seq", "00", "--dry-run", "--set", "pairs_per_block=24", "view.stride=20", "pair.epsilon=0.5"],
        capsys,
    )
    assert code == 0, err
    assert '"stride": 20' in out and '"epsilon": 0.5' in out and '"pairs_per_block": 24' in out


# ------------------------------------------------------------- --out: a file, or read-only


def _read_only_under(monkeypatch, top: Path) -> None:
    """Writes under `top` fail as on a read-only mount (root ignores file modes, so chmod cannot show it)."""
    top = str(top)

    def under(p) -> bool:
        try:
            return os.path.abspath(os.fspath(p)).startswith(top + os.sep)
        except TypeError:
            return False

    def ro(p):
        raise OSError(errno.EROFS, "Read-only file system", os.fspath(p))

    real_mkdir, real_os_open, real_open = os.mkdir, os.open, builtins.open

    def mkdir(p, *a, **k):
        if under(p):
            ro(p)
        return real_mkdir(p, *a, **k)

    def os_open(p, flags, *a, **k):
        if under(p) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            ro(p)
        return real_os_open(p, flags, *a, **k)

    def open_(p, mode="r", *a, **k):
        if under(p) and any(c in mode for c in "wax+"):
            ro(p)
        return real_open(p, mode, *a, **k)

    monkeypatch.setattr(os, "mkdir", mkdir)
    monkeypatch.setattr(os, "open", os_open)
    monkeypatch.setattr(builtins, "open", open_)
    monkeypatch.setattr(io, "open", open_)


def _argv(cmd: str, store: Path, root: Path, out: Path) -> list[str]:
    return {
        "prep": ["kitti", "--root", str(root), "--seq", "00", "--out", str(out), "--quiet"],
        "train": [
            "--store",
            str(store),
            "--out",
            str(out),
            "--steps",
            "1",
            "--quiet",
            "--set",
            "batch_size=2",
            "n_s=16",
            "limit=2",
            "device=cpu",
        ],
        "eval": [
            "--store",
            str(store),
            "--seq",
            "00",
            "--untrained",
            "tiny",
            "--out",
            str(out),
            "--quiet",
            "--device",
            "cpu",
        ],
    }[cmd]


@pytest.fixture(scope="module")
def small_root(tmp_path_factory) -> Path:
    from kitti_xmodal.testing.fixtures import straight_route, write_sequence

    root = tmp_path_factory.mktemp("kitti")
    write_sequence(root, "00", n=6, poses_cam0=straight_route(6, step=3.0), seed=1, rays=(32, 120))
    return root


@pytest.mark.parametrize("cmd", ["prep", "train", "eval"])
def test_out_pointing_at_a_file_is_a_usage_error(cmd, small_store, small_root, tmp_path, capsys):
    f = tmp_path / "taken.txt"
    f.write_text("not a folder")
    code, out, err = _run_main(cmd, _argv(cmd, small_store, small_root, f), capsys)
    assert code == 2
    assert _one_error_line(err) == f"error: --out {f}: is a file, not a folder"
    code, out, err = _run_main(cmd, _argv(cmd, small_store, small_root, f / "sub"), capsys)
    assert code == 2 and f"lies under {f}, which is a file" in _one_error_line(err)
    assert f.read_text() == "not a folder" and out == ""


@pytest.mark.parametrize("cmd", ["prep", "train", "eval"])
def test_read_only_out_is_one_line_naming_the_path(cmd, small_store, small_root, tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    out = ro / "result"
    _read_only_under(monkeypatch, ro)
    code, stdout, err = _run_main(cmd, _argv(cmd, small_store, small_root, out), capsys)
    assert code == 1, err
    line = _one_error_line(err)
    assert str(ro) in line and "read-only file system" in line
    assert not out.exists()


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="file modes do not bind root")
def test_prep_into_a_folder_without_write_permission(small_root, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, out, err = _run_main("prep", _argv("prep", Path(), small_root, ro / "s.zarr"), capsys)
    finally:
        ro.chmod(0o755)
    assert code == 1 and "permission denied" in _one_error_line(err)


# ------------------------------------------------------------ results on stdout, bars on stderr


def test_prep_and_train_and_eval_print_results_to_stdout_and_progress_to_stderr(
    small_store, small_root, tmp_path, capsys
):
    store = tmp_path / "p.zarr"
    code, out, err = _run_main("prep", ["kitti", "--root", str(small_root), "--seq", "00", "--out", str(store)], capsys)
    assert code == 0, err
    assert out.splitlines() == [ln for ln in out.splitlines() if ln.startswith(f"wrote {store}")] and out
    assert "frame" in err.lower()  # the progress bars
    run = tmp_path / "run"
    code, out, err = _run_main(
        "train",
        [
            "--store",
            str(small_store),
            "--out",
            str(run),
            "--steps",
            "1",
            "--set",
            "batch_size=2",
            "n_s=16",
            "limit=2",
            "device=cpu",
        ],
        capsys,
    )
    assert code == 0, err
    assert out.strip() == f"wrote {run / 'last.pt'}, {run / 'config.json'} and {run / 'log.csv'}"
    assert "train" in err
    ev = tmp_path / "ev"
    code, out, err = _run_main(
        "eval",
        [
            "--store",
            str(store),
            "--seq",
            "00",
            "--checkpoint",
            str(run / "last.pt"),
            "--out",
            str(ev),
            "--device",
            "cpu",
        ],
        capsys,
    )
    assert code == 0, err
    assert out.startswith((ev / "results.md").read_text().rstrip("\n")[:40]) and "R@1" in out
    assert "━" not in out and "%|" not in out  # no bar in the results
    assert err.strip()  # the bars went here


def test_eval_root_defaults_to_kitti_root(monkeypatch):
    from kitti_xmodal.cli.eval import app

    seen = {}
    monkeypatch.setattr("kitti_xmodal.eval.evaluate", lambda *a, **kw: seen.update(kw, config=a[4]))
    monkeypatch.setenv("KITTI_ROOT", "/data/kitti")
    args = ["--store", "s.zarr", "--seq", "00", "--untrained", "tiny", "--out", "o"]
    CliRunner().invoke(app, args)  # results.md is absent afterwards: the fake evaluate wrote nothing
    assert seen["root"] == Path("/data/kitti")
    res = CliRunner().invoke(app, [*args, "--random-yaw"])
    assert seen["root"] == Path("/data/kitti") and seen["config"].random_yaw
    assert "note: re-projecting the raw scans of /data/kitti ($KITTI_ROOT)" in res.stderr
    res = CliRunner().invoke(app, [*args, "--random-yaw", "--root", "/data/other"])
    assert seen["root"] == Path("/data/other") and "note:" not in res.stderr


# ------------------------------------------------------------------------ xmodal-info statistics


def _numpy_stats(path: Path, tau: float, revisit: int, bands) -> dict:
    """The same figures by plain loops over pairs, with S recomputed from visible_columns (Eq. 9)."""
    import zarr

    g = zarr.open_group(str(path / "kitti" / "00"), mode="r")
    cfg = PrepConfig.from_dict(dict(g.attrs)["config"])
    L, step = cfg.view.width, cfg.view.stride
    ok, fid = g["frame_ok"][:], g["frame_id"][:]
    pairs, dist, vc, cam = g["pairs"][:], g["pair_distance"][:], g["visible_columns"][:], g["camera_points"][:]
    W = vc.shape[1]
    best, used = [], []
    for (a, b), v in zip(pairs, vc):
        s = max(sum(int(v[(j * step + k) % W]) for k in range(L)) for j in range(W // step)) / cam[a]
        best.append(s)
        used.append(a != b and ok[a] and ok[b])
    best, used = np.array(best), np.array(used)
    pos = used & (best >= tau)
    per_image = [int(pos[pairs[:, 0] == t].sum()) for t in range(len(ok)) if ok[t]]
    rev = used & (np.abs(fid[pairs[:, 0]] - fid[pairs[:, 1]]) > revisit)
    counts = [int(c) for q, c in zip(g["corr_pair"][:], g["corr_count"][:]) if used[q]]
    band_s = []
    for i, (lo, hi) in enumerate(bands):
        inb = used & (dist >= lo) & ((dist <= hi) if i == len(bands) - 1 else (dist < hi))
        band_s.append(best[inb])
    return dict(
        pos=int(pos.sum()),
        per_image=per_image,
        rev=int(rev.sum()),
        rev_pos=int((rev & pos).sum()),
        counts=counts,
        bands=band_s,
        pairs=int(used.sum()),
    )


def test_label_statistics_equal_a_numpy_count(tiny_store):
    from kitti_xmodal.store import open_store
    from kitti_xmodal.store.stats import sequence_stats

    path, _ = tiny_store
    bands = ((0.0, 3.0), (3.0, 10.0), (10.0, 20.0))
    got = sequence_stats(open_store(path)["00"], tau_pos=0.45, revisit_frames=12, bands=bands)
    ref = _numpy_stats(path, 0.45, 12, bands)
    assert got["frames"] == 30 and got["frames_ok"] == 29
    assert got["pairs"] == ref["pairs"]
    assert got["positives"] == ref["pos"] and 0 < ref["pos"] < ref["pairs"]  # the threshold splits the pairs
    pi = got["positives_per_image"]
    assert pi["count"] == 29 and pi["mean"] == pytest.approx(np.mean(ref["per_image"]))
    assert pi["median"] == pytest.approx(np.median(ref["per_image"])) and pi["max"] == max(ref["per_image"])
    assert pi["images_without_positive"] == sum(1 for v in ref["per_image"] if v == 0)
    assert got["revisit_pairs"]["pairs"] == ref["rev"] > 0
    assert got["revisit_pairs"]["positives"] == ref["rev_pos"]
    cp = got["correspondences_per_pair"]
    assert cp["count"] == len(ref["counts"]) > 0
    assert cp["mean"] == pytest.approx(np.mean(ref["counts"])) and cp["median"] == pytest.approx(
        np.median(ref["counts"])
    )
    for row, s in zip(got["best_view_similarity_by_distance"], ref["bands"]):
        assert row["count"] == len(s) > 0
        assert row["mean"] == pytest.approx(s.mean(), rel=1e-5) and row["median"] == pytest.approx(
            np.median(s), rel=1e-5
        )
        assert row["positive_fraction"] == pytest.approx((s >= 0.45).mean())


def test_info_json_holds_what_the_text_shows(small_root, tmp_path, capsys):
    from kitti_xmodal.prep import PrepOptions, prepare
    from kitti_xmodal.store import open_store
    from kitti_xmodal.store.stats import store_stats

    path = prepare(
        small_root, ["00"], tmp_path / "p.zarr", config=PrepConfig(), options=PrepOptions(progress=False)
    ).store
    code, out, err = _run_main("info", [str(path), "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["statistics"] == json.loads(json.dumps(store_stats(open_store(path))))
    assert doc["sequences"][0]["frames"] == 6 and doc["parameters"]["config"]["pair"]["epsilon"] == 1.0
    assert [a["array"] for a in doc["arrays"]["arrays"]][:3] == ["frame_id", "pose", "range"]
    st = doc["statistics"]["sequences"]["00"]
    assert doc["statistics"]["rules"]["tau_s_pos"] == 0.6 and doc["statistics"]["rules"]["revisit_frames"] == 100
    code, text, err = _run_main("info", [str(path)], capsys)
    assert code == 0, err
    assert "positives per image (" in text and f"{st['pairs']} pairs, {st['positives']} positive" in text
    for row in st["best_view_similarity_by_distance"]:
        lo, hi = row["band_m"]
        line = next(ln for ln in text.splitlines() if f"best-view S, {lo:g}-{hi:g} m" in ln)
        assert str(row["count"]) in line and (row["mean"] is None or f"{row['mean']:.3f}" in line)


def test_show_pair_writes_a_picture(tiny_store, tmp_path, capsys):
    import matplotlib.image as mpimg

    path, _ = tiny_store
    png = tmp_path / "pair.png"
    code, out, err = _run_main("info", [str(path), "--show-pair", "3", "--out", str(png)], capsys)
    assert code == 0, err
    assert out.strip() == f"wrote {png}"
    img = mpimg.imread(png)
    assert img.shape[0] >= 600 and img.shape[1] >= 1000
    # Non-trivial: many colours (the image, the range image, the dots), not a blank canvas.
    colours = np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 500
    code, out, err = _run_main("info", [str(path), "--show-pair", "99999", "--out", str(png)], capsys)
    assert code == 2 and "sequence 00 has pairs 0.." in _one_error_line(err)
    code, out, err = _run_main("info", [str(path), "--show-pair", "3"], capsys)
    assert code == 2 and "--out" in _one_error_line(err)


# ------------------------------------------------------------------------------ Recall@N plot


def test_recall_plot_shows_curves_at_100_and_integer_n_ticks():
    import matplotlib.pyplot as plt

    from kitti_xmodal.eval.report import recall_figure

    results = {"sequences": {"00": {"a": {"standard": {"curve": [0.5, 1.0, 1.0, 1.0]}}}}, "chance": {}}
    fig = recall_figure(results)
    ax = fig.axes[0]
    fig.canvas.draw()
    lo, hi = ax.get_ylim()
    assert hi > 100 and lo < 0  # a line at 100% (or 0%) lies inside the frame
    assert max(ax.get_yticks()) <= 100
    x0, x1 = ax.get_xlim()
    ticks = [t for t in ax.get_xticks() if x0 <= t <= x1]
    assert ticks and all(float(t).is_integer() for t in ticks)
    plt.close(fig)


# ------------------------------------------------------------------------------ optional extras


def _scan_pscan():
    import torch

    from kitti_xmodal.model.scan import selective_scan

    b, d, n, l = 1, 2, 3, 4
    selective_scan(
        torch.zeros(b, d, l),
        torch.ones(b, d, l),
        -torch.ones(d, n),
        torch.zeros(b, n, l),
        torch.zeros(b, n, l),
        backend="pscan",
    )


def _dask():
    from kitti_xmodal.prep.executors import DaskExecutor

    DaskExecutor("tcp://127.0.0.1:1")


def _faiss():
    from kitti_xmodal.eval.retrieve import _import_faiss

    _import_faiss()


@pytest.mark.parametrize(
    "module, extra, call",
    [("faiss", "faiss", _faiss), ("distributed", "dask", _dask), ("mambapy.pscan", "mamba", _scan_pscan)],
)
def test_a_missing_optional_package_names_its_extra(module, extra, call, monkeypatch):
    from kitti_xmodal.optional import MissingExtraError

    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` fail as if not installed
    with pytest.raises(MissingExtraError, match=rf"pip install 'kitti-xmodal\[{extra}\]'"):
        call()
    code, message = _app.classify(MissingExtraError("x"))
    assert code == 1


def test_every_runtime_import_is_declared():
    """Third-party modules imported by the package are dependencies or extras in pyproject.toml."""
    import ast
    import tomllib

    repo = Path(__file__).resolve().parents[1]
    project = tomllib.loads((repo / "pyproject.toml").read_text())["project"]
    declared = " ".join(project["dependencies"] + sum(project["optional-dependencies"].values(), [])).lower()
    distribution = {
        "cv2": "opencv-python-headless",
        "distributed": "dask[distributed]",
        "faiss": "faiss-cpu",
        "google_crc32c": "google-crc32c",
    }
    optional_guarded = {"mamba_ssm"}  # the CUDA kernels: used when present, never required
    stdlib = set(sys.stdlib_module_names)
    found = set()
    for path in (repo / "kitti_xmodal").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split(".")[0])
    third_party = found - stdlib - {"kitti_xmodal", "__future__"} - optional_guarded
    missing = [m for m in sorted(third_party) if distribution.get(m, m).lower() not in declared]
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


def test_a_full_disk_while_saving_a_checkpoint_names_the_file(tmp_path, monkeypatch):
    import torch

    from kitti_xmodal.train import checkpoint

    ckpt = tmp_path / "last.pt"
    checkpoint.write_checkpoint({"step": 1}, ckpt)

    class FullDisk:
        def __init__(self, path, mode):
            self.path = path

        def __enter__(self):
            Path(self.path).write_bytes(b"partial")
            return self

        def __exit__(self, *exc):
            return False

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")  # as the OS reports it: no file name

    monkeypatch.setattr(checkpoint, "open", FullDisk, raising=False)
    with pytest.raises(OSError) as e:
        checkpoint.write_checkpoint({"step": 2}, ckpt)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(tmp_path / "last.pt.tmp")
    assert _app.classify(e.value) == (1, f"{tmp_path / 'last.pt.tmp'}: no space left on device")
    assert not (tmp_path / "last.pt.tmp").exists()
    assert torch.load(ckpt, weights_only=True)["step"] == 1  # the previous checkpoint is intact
