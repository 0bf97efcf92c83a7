"""Each bad input or environment gets one line that names the right file, with the right exit
code, and nothing else on stderr: no line of libpng's, no warning of the resource tracker."""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from kitti_xmodal.errors import InputError
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.readers import load_odometry_calib
from kitti_xmodal.readers.kitti import read_image_record
from kitti_xmodal.store import open_store
from kitti_xmodal.testing.fixtures import small_blocks_config, write_straight_sequence

CFG = small_blocks_config()
N = 6


@pytest.fixture(scope="module")
def base_root(tmp_path_factory) -> Path:
    return write_straight_sequence(tmp_path_factory.mktemp("kitti"), N)


@pytest.fixture
def root(base_root, tmp_path) -> Path:
    return Path(shutil.copytree(base_root, tmp_path / "kitti"))


def _image(root: Path, i: int) -> Path:
    return root / "sequences" / "00" / "image_2" / f"{i:06d}.png"


# ---------------------------------------------------------------------------- calibration
def _calib_with(root: Path, key: str, edit) -> Path:
    path = root / "sequences" / "00" / "calib.txt"
    lines = path.read_text().splitlines()
    k = next(j for j, ln in enumerate(lines) if ln.startswith(f"{key}:"))
    lines[k] = edit(lines[k])
    path.write_text("\n".join(lines) + "\n")
    return path


def _word(k: int, new: str):
    def edit(line: str) -> str:
        words = line.split()
        words[k] = new
        return " ".join(words)

    return edit


def test_a_word_among_the_numbers_of_calib_is_named_not_taken_for_a_missing_key(root):
    path = _calib_with(root, "P2", _word(3, "abc"))
    with pytest.raises(InputError) as info:
        load_odometry_calib(path)
    assert str(info.value) == f"{path}: line 3: P2 holds 'abc', which is not a number"
    _calib_with(root, "P2", lambda line: "P2: abc")
    with pytest.raises(InputError) as info:
        load_odometry_calib(path)
    assert str(info.value) == f"{path}: P2 holds 'abc', not 12 numbers"
    # A date is still no matrix: skipped, as KITTI's calib_time lines are.
    path.write_text(path.read_text().replace("P2: abc", "calib_time: 09-Jan-2012 13:57:47\nP2: abc"))
    with pytest.raises(InputError, match="P2 holds 'abc'"):
        load_odometry_calib(path)


def test_calib_cli_exit_2_in_one_line(root, tmp_path):
    from kitti_xmodal.cli import prep as prep_cli

    path = _calib_with(root, "Tr", _word(5, "1.0e-2x"))
    res = CliRunner().invoke(
        prep_cli.app, ["kitti", "--root", str(root), "--seq", "00", "--out", str(tmp_path / "s"), "--quiet"]
    )
    assert res.exit_code == 2
    assert res.output.splitlines() == [f"error: {path}: line 5: Tr holds '1.0e-2x', which is not a number"]


# ---------------------------------------------------------------------------------- images
def _truncate(path: Path) -> None:
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])


def _flip(path: Path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("damage,problem", [(_truncate, "truncated PNG: its IDAT chunk"), (_flip, "damaged PNG")])
def test_a_damaged_png_gets_our_line_and_none_of_libpng(root, capfd, damage, problem):
    path = _image(root, 2)
    damage(path)
    capfd.readouterr()
    with pytest.raises(InputError) as info:
        read_image_record(path)
    assert info.value.path == path and info.value.problem.startswith(problem)
    assert capfd.readouterr().err == ""  # libpng writes to file descriptor 2 itself when it decodes


def test_a_whole_png_decodes_to_the_pixels_of_opencv(base_root):
    path = _image(base_root, 1)
    img, rec = read_image_record(path)
    np.testing.assert_array_equal(img, cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
    assert rec.size == path.stat().st_size


def _png(pixels: np.ndarray, colour_type: int) -> bytes:
    """An 8-bit PNG written by hand (PNG specification §5, §11): signature, IHDR, one IDAT of
    unfiltered rows, IEND, each chunk with its CRC-32."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    h, w = pixels.shape[:2]
    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, colour_type, 0, 0, 0])
    rows = b"".join(b"\x00" + pixels[r].tobytes() for r in range(h))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b"")


@pytest.mark.parametrize("channels", [1, 2])
def test_a_greyscale_png_is_refused_naming_it(root, tmp_path, channels):
    from kitti_xmodal.cli import prep as prep_cli

    path = _image(root, 3)
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    h, w = grey.shape
    colour_type = 0 if channels == 1 else 4  # grey, grey and alpha
    pixels = grey[..., None] if channels == 1 else np.stack([grey, np.full_like(grey, 255)], -1)
    path.write_bytes(_png(pixels, colour_type))
    assert cv2.imread(str(path), cv2.IMREAD_COLOR).shape == (h, w, 3)  # what OpenCV would have made of it
    res = CliRunner().invoke(
        prep_cli.app, ["kitti", "--root", str(root), "--seq", "00", "--out", str(tmp_path / "s"), "--quiet"]
    )
    assert res.exit_code == 2
    assert res.output.splitlines() == [
        f"error: {path}: greyscale PNG ({w}x{h}, colour type {colour_type}); the camera images must be "
        f"colour (RGB), as KITTI's image_2 are"
    ]


def _resize_image(path: Path, dw: int) -> tuple[int, int]:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    h, w = img.shape[:2]
    cv2.imwrite(str(path), cv2.resize(img, (w + dw, h)))
    return w, h


def test_an_odd_sized_first_image_is_the_one_named(root, tmp_path):
    w, h = _resize_image(_image(root, 0), 3)
    with pytest.raises(InputError) as info:
        prepare(root, ["00"], tmp_path / "s.zarr", config=CFG, options=PrepOptions(progress=False))
    assert info.value.path == _image(root, 0)
    assert info.value.problem == (
        f"image is {w + 3}x{h} px, the sequence's next images are {w}x{h} (the crop and intrinsics are per sequence)"
    )
    # With --skip-bad it is the one frame skipped, for that reason.
    out = prepare(
        root, ["00"], tmp_path / "k.zarr", config=CFG, options=PrepOptions(progress=False, skip_bad=True)
    ).store
    seq = open_store(out)["00"]
    assert seq.frame_ok[:].tolist() == [False] + [True] * (N - 1)
    [skipped] = seq.attrs["skipped_frames"]
    assert skipped["row"] == 0 and skipped["reason"].startswith(f"{_image(root, 0)}: image is {w + 3}x{h} px")


def test_a_later_odd_sized_image_is_still_the_one_named(root, tmp_path):
    w, h = _resize_image(_image(root, 4), -2)
    with pytest.raises(InputError) as info:
        prepare(root, ["00"], tmp_path / "s.zarr", config=CFG, options=PrepOptions(progress=False))
    assert info.value.path == _image(root, 4) and info.value.problem.startswith(f"image is {w - 2}x{h} px")


# --------------------------------------------------------------------------- xmodal-synth
def test_synth_on_a_read_only_disk_exits_1_as_prep_does(tmp_path, monkeypatch):
    from kitti_xmodal.cli import synth as synth_cli
    from kitti_xmodal.synth import writer

    class _ReadOnly:
        f_flag = os.ST_RDONLY

    monkeypatch.setattr(writer.os, "access", lambda *a, **k: False)  # what a read-only mount answers
    monkeypatch.setattr(writer.os, "statvfs", lambda *a: _ReadOnly())
    res = CliRunner().invoke(synth_cli.app, ["--out", str(tmp_path / "w"), "--frames", "2"])
    assert res.exit_code == 1
    assert res.output.splitlines() == [
        f"error: {tmp_path / 'w'}: output is not writable ({tmp_path} is on a read-only file system)"
    ]


def test_synth_on_a_full_disk_exits_1(tmp_path, monkeypatch):
    from kitti_xmodal.cli import synth as synth_cli
    from kitti_xmodal.synth import writer

    def full(self, i):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(writer.SynthWorld, "render", full)
    res = CliRunner().invoke(synth_cli.app, ["--out", str(tmp_path / "w"), "--frames", "2"])
    assert res.exit_code == 1 and "writing failed: [Errno 28] No space left on device" in res.output
    # A file where the folder should be stays bad input.
    (tmp_path / "f").write_text("x")
    res = CliRunner().invoke(synth_cli.app, ["--out", str(tmp_path / "f"), "--frames", "2"])
    assert res.exit_code == 2


# ---------------------------------------------------------------------- resource tracker
_DRIVER = """
import time
from kitti_xmodal.prep.executors import ProcessPoolExecutorAdapter
ex = ProcessPoolExecutorAdapter(2)
for _ in ex.map_unordered(time.sleep, [600, 600, 600]):
    pass
"""


def _descendants(pid: int) -> set[int]:
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")
def test_no_resource_tracker_warning_after_sigterm(tmp_path):
    err = tmp_path / "stderr"
    with open(err, "wb") as f:
        driver = subprocess.Popen([sys.executable, "-c", _DRIVER], stderr=f)
    kids: set[int] = set()
    try:
        deadline = time.time() + 120
        while time.time() < deadline and len(kids) < 3:  # two workers and the resource tracker
            kids = {p for p in _descendants(driver.pid) if _running(p)}
            time.sleep(0.1)
        assert len(kids) >= 3, f"the pool did not start: {kids}"
        time.sleep(1.0)
        driver.send_signal(signal.SIGTERM)
        driver.wait(timeout=30)
        deadline = time.time() + 30  # the tracker warns, if it does, once the last worker is gone
        while time.time() < deadline and any(_running(p) for p in kids):
            time.sleep(0.1)
        assert not any(_running(p) for p in kids)
    finally:
        for p in kids:
            try:
                os.kill(p, signal.SIGKILL)
            except OSError:
                pass
        if driver.poll() is None:
            driver.kill()
    assert "resource_tracker" not in err.read_text() and "leaked" not in err.read_text()
