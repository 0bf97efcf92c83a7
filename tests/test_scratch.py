"""The geometry kept between the phases of a prep (kitti_xmodal.prep.scratch): a file gives back
exactly the FrameData it was made from, and anything but a whole file of this scan under these
settings reads as absent, so that the pair blocks recompute instead of trusting it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kitti_xmodal.config import PrepConfig
from kitti_xmodal.labels import compute_frame
from kitti_xmodal.prep import scratch
from kitti_xmodal.readers import KittiOdometrySequence
from kitti_xmodal.testing.fixtures import write_sequence

CFG = PrepConfig()
TAG = scratch.settings_tag(CFG.to_dict())


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    root = tmp_path_factory.mktemp("k")
    write_sequence(root, "00", n=2, seed=1, rays=(64, 360))
    r = KittiOdometrySequence(root, "00")
    return compute_frame(r.load_scan(1), r.load_image(1), r.calib, CFG)


def _assert_same_geometry(got, want):
    for f in dataclasses.fields(want):
        a, b = getattr(got, f.name), getattr(want, f.name)
        if f.name == "image":
            assert a is None
        elif isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), f.name
            assert a.flags.writeable and a.flags.c_contiguous, f.name
        else:
            assert a == b and type(a) is type(b), f.name


FPB = 4  # frames a block


def _save(directory, rows, frame, digest, tag=TAG, block=1):
    scratch.save_block(directory, block, [(r, scratch.encode(frame, digest + r, tag)) for r in rows])


def test_a_kept_frame_reads_back_bit_for_bit(frame, tmp_path):
    assert frame.camera_points > 100 and (frame.range > 0).any()
    _save(tmp_path, [4, 6, 7], frame, 100)  # row 5 did not load
    for r in (4, 6, 7):
        _assert_same_geometry(scratch.load(tmp_path, r, 100 + r, TAG, FPB), frame)
    assert scratch.load(tmp_path, 5, 105, TAG, FPB) is None
    # one compressed file a block, no temporary file left behind
    raw = sum(a.nbytes for a in (frame.range, frame.range_xyz, frame.cam_points, frame.cam_depth))
    assert [p.name for p in tmp_path.iterdir()] == [scratch.block_path(tmp_path, 1).name]
    assert scratch.block_path(tmp_path, 1).stat().st_size < 3 * raw


def test_another_scan_other_settings_or_a_damaged_file_read_as_absent(frame, tmp_path):
    _save(tmp_path, [12, 13], frame, 10, block=3)
    assert scratch.load(tmp_path, 12, 11, TAG, FPB) is None  # another scan's digest
    other = scratch.settings_tag(PrepConfig().with_overrides(["pair.epsilon=0.5"]).to_dict())
    assert other != TAG and scratch.load(tmp_path, 12, 22, other, FPB) is None
    assert scratch.load(tmp_path, 16, 26, TAG, FPB) is None  # a block never written
    path, offset, size = scratch.locate(tmp_path, 12, FPB)
    data = path.read_bytes()
    # A flipped byte in one frame's record costs that frame alone.
    path.write_bytes(data[: offset + 100] + bytes([data[offset + 100] ^ 1]) + data[offset + 101 :])
    assert scratch.load(tmp_path, 12, 22, TAG, FPB) is None
    assert scratch.load(tmp_path, 13, 23, TAG, FPB) is not None
    for damaged in (data[: len(data) // 2], data[:-1], b"", b"XMGEB\x01" + data[6:20]):
        path.write_bytes(damaged)
        assert scratch.load(tmp_path, 12, 22, TAG, FPB) is None
    path.write_bytes(data)
    assert scratch.load(tmp_path, 12, 22, TAG, FPB) is not None


def test_the_scratch_lies_beside_the_store_and_goes_with_remove(frame, tmp_path):
    out = tmp_path / "s.zarr"
    d = scratch.sequence_dir(out, "kitti360/0000")
    assert d == tmp_path / "s.zarr.scratch" / "kitti360" / "0000"
    _save(d, [0], frame, 1, block=0)
    scratch.remove(out)
    assert not (tmp_path / "s.zarr.scratch").exists() and not out.exists()
