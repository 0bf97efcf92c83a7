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
from kitti_xmodal.prep.testing import write_sequence
from kitti_xmodal.readers import KittiOdometrySequence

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


def test_a_kept_frame_reads_back_bit_for_bit(frame, tmp_path):
    assert frame.camera_points > 100 and (frame.range > 0).any()
    scratch.save(tmp_path, 7, frame, 0xDEADBEEF, TAG)
    _assert_same_geometry(scratch.load(tmp_path, 7, 0xDEADBEEF, TAG), frame)
    # compressed, and no temporary file left behind
    raw = sum(a.nbytes for a in (frame.range, frame.range_xyz, frame.cam_points, frame.cam_depth))
    assert [p.name for p in tmp_path.iterdir()] == [scratch.frame_path(tmp_path, 7).name]
    assert scratch.frame_path(tmp_path, 7).stat().st_size < raw


def test_another_scan_other_settings_or_a_damaged_file_read_as_absent(frame, tmp_path):
    scratch.save(tmp_path, 3, frame, 11, TAG)
    path = scratch.frame_path(tmp_path, 3)
    assert scratch.load(tmp_path, 3, 12, TAG) is None  # another scan's digest
    other = scratch.settings_tag(PrepConfig().with_overrides(["pair.epsilon=0.5"]).to_dict())
    assert other != TAG and scratch.load(tmp_path, 3, 11, other) is None
    assert scratch.load(tmp_path, 4, 11, TAG) is None  # never written
    data = path.read_bytes()
    for damaged in (data[: len(data) // 2], data[:-1], b"", data[:100] + bytes([data[100] ^ 1]) + data[101:]):
        path.write_bytes(damaged)
        assert scratch.load(tmp_path, 3, 11, TAG) is None
    path.write_bytes(data)
    assert scratch.load(tmp_path, 3, 11, TAG) is not None


def test_the_scratch_lies_beside_the_store_and_goes_with_remove(frame, tmp_path):
    out = tmp_path / "s.zarr"
    d = scratch.sequence_dir(out, "kitti360/0000")
    assert d == tmp_path / "s.zarr.scratch" / "kitti360" / "0000"
    scratch.save(d, 0, frame, 1, TAG)
    scratch.remove(out)
    assert not (tmp_path / "s.zarr.scratch").exists() and not out.exists()
