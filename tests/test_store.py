"""The store reader, its checks, the HDF5 export, and data_spec.md's plain-zarr example."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from kitti_xmodal.config import PrepConfig
from kitti_xmodal.errors import StoreError
from kitti_xmodal.prep import PrepOptions, prepare
from kitti_xmodal.readers import load_odometry_calib
from kitti_xmodal.store import FORMAT_VERSION, open_store, schema, writer
from kitti_xmodal.store.check import check_store
from kitti_xmodal.testing.fixtures import straight_route, write_sequence

REPO = Path(__file__).resolve().parents[1]
CFG = PrepConfig(frames_per_block=5, pairs_per_block=32, corr_pairs_per_block=8)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    r = tmp_path_factory.mktemp("kitti")
    write_sequence(r, "00", n=10, poses_cam0=straight_route(10, step=2.5), seed=5, rays=(64, 200))
    return r


@pytest.fixture(scope="module")
def store(root, tmp_path_factory) -> Path:
    return prepare(
        root, ["00"], tmp_path_factory.mktemp("st") / "s.zarr", config=CFG, options=PrepOptions(progress=False)
    ).store


def _copy(store: Path, tmp_path: Path) -> Path:
    out = tmp_path / "copy.zarr"
    shutil.copytree(store, out)
    return out


def _set_root_attr(path: Path, key: str, value) -> None:
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"][key] = value
    (path / "zarr.json").write_text(json.dumps(meta))


def test_reader_api(store, root):
    s = open_store(store)
    assert s.sequences == ["00"] and len(s) == 1
    assert s.attrs["format"] == "kitti-xmodal" and s.attrs["format_version"] == FORMAT_VERSION == 3
    q = s["00"]
    assert q.config == CFG and q.fov_rule == "sensor" == q.attrs["config"]["pair"]["fov_rule"]
    calib = load_odometry_calib(root / "sequences" / "00" / "calib.txt")
    np.testing.assert_allclose(q.T_L_C2, calib.T_L_C2)
    np.testing.assert_allclose(q.K_raw, calib.K)
    assert q.K_net.shape == (3, 3) and q.K_net[0, 0] > 0
    for name in schema.ARRAY_NAMES:
        assert isinstance(q[name], zarr.Array) and getattr(q, name).shape == q[name].shape
    assert q.range.dtype == np.float32 and q.range.shape == (10, 48, 900)
    assert q.image.dtype == np.uint8 and q.image.shape == (10, 120, 600, 3)
    assert q.visible_columns.dtype == np.uint16 and q.view_similarity.shape == (q.n_pairs, 90)
    assert q.corr_range_rc.dtype == np.int16 and q.corr_image_uv.shape == (q.n_corr_pairs, 1024, 2)
    with pytest.raises(KeyError):
        q["not_an_array"]
    with pytest.raises(StoreError, match="no sequence '07'"):
        s["07"]
    far = int(np.flatnonzero(q.pair_corr[:] < 0)[0])
    p = q.pair(far)
    assert p["corr_image_uv"] is None and p["distance"] > CFG.pair.corr_distance
    near = int(np.flatnonzero(q.pair_corr[:] >= 0)[-1])
    p = q.pair(near)
    k = int(q.pair_corr[near])
    assert len(p["corr_image_uv"]) == q.corr_count[k] > 0 and p["corr_range_rc"].shape == (q.corr_count[k], 2)


def test_other_view_settings_derive_from_visible_columns(store):
    q = open_store(store)["00"]
    np.testing.assert_allclose(q.views(slice(None), 200, 10), q.view_similarity[:], atol=1e-6)
    # Δ = 30 (testing) by a plain loop over the circular windows: an oracle independent of the kernel.
    vc = q.visible_columns[:].astype(np.int64)
    cam = q.camera_points[:][q.pairs[:][:, 0]]
    L, D, W = 200, 30, 900
    want = np.zeros((len(vc), W // D))
    for j in range(W // D):
        cols = (np.arange(L) + j * D) % W
        want[:, j] = vc[:, cols].sum(1) / np.maximum(cam, 1)
    np.testing.assert_allclose(q.views(np.arange(len(vc)), L, D), want, atol=1e-6)
    assert (q.views([0, 3], 100, 30)[0] <= q.views([0, 3], 200, 30)[0] + 1e-6).all()


def test_missing_incomplete_and_foreign_stores_are_refused(store, tmp_path):
    with pytest.raises(StoreError, match="no label store"):
        open_store(tmp_path / "nothing.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(StoreError, match="no zarr.json"):
        open_store(tmp_path / "plain")
    other = tmp_path / "other.zarr"
    zarr.open_group(other, mode="w", attributes={"format": "something-else"})
    with pytest.raises(StoreError, match="not a kitti-xmodal label store"):
        open_store(other)
    half = _copy(store, tmp_path)
    _set_root_attr(half, "complete", False)
    with pytest.raises(StoreError, match="incomplete"):
        open_store(half)
    assert open_store(half, require_complete=False).sequences == ["00"]


def test_flag_without_consolidated_metadata_is_incomplete(store, tmp_path):
    out = _copy(store, tmp_path)
    meta = json.loads((out / "zarr.json").read_text())
    meta.pop("consolidated_metadata", None)  # the run died between the flag and consolidation
    (out / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="consolidated metadata"):
        open_store(out)
    assert any("consolidated" in p for p in check_store(out))


def test_other_format_version(store, tmp_path):
    out = _copy(store, tmp_path)
    _set_root_attr(out, "format_version", 99)
    with pytest.raises(StoreError, match="format version 99.*version 3"):
        open_store(out)
    assert any("format version 99" in p for p in check_store(out))


def test_version_2_store_is_refused_naming_the_layout_change(store, tmp_path):
    out = _copy(store, tmp_path)
    _set_root_attr(out, "format_version", 2)
    with pytest.raises(
        StoreError,
        match=r"format version 2, made without the chunk inventory.*whose visible_columns hold one pair block per chunk.*--overwrite",
    ):
        open_store(out)


def _as_version_1(out: Path) -> None:
    """Make a copy look like a store of format version 1 (made before the field-of-view rule)."""
    _set_root_attr(out, "format_version", 1)
    meta_path = out / "kitti" / "00" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"]["format_version"] = 1
    del meta["attributes"]["config"]["pair"]["fov_rule"]
    meta_path.write_text(json.dumps(meta))


def test_version_1_store_is_refused_naming_the_old_rule_and_the_rebuild(store, tmp_path):
    from typer.testing import CliRunner

    from kitti_xmodal.cli import info as info_cli
    from kitti_xmodal.data import XModalDataset

    out = _copy(store, tmp_path)
    _as_version_1(out)
    for read in (open_store, XModalDataset):
        with pytest.raises(StoreError, match=r"format version 1, made with the old clipped-row rule.*--overwrite"):
            read(out)
    assert any("clipped-row rule" in p for p in check_store(out))
    res = CliRunner().invoke(info_cli.app, [str(out)])
    assert res.exit_code == 2 and "clipped-row rule" in res.output and "xmodal-prep" in res.output


def test_info_names_the_fov_rule(store):
    from typer.testing import CliRunner

    from kitti_xmodal.cli import info as info_cli

    res = CliRunner().invoke(info_cli.app, [str(store)])
    assert res.exit_code == 0 and "field-of-view rule: sensor (points outside" in res.output


def test_check_finds_tampering(store, tmp_path):
    assert check_store(store) == []
    out = _copy(store, tmp_path)
    g = zarr.open_group(out, mode="r+", use_consolidated=False)["kitti/00"]
    vc = g["visible_columns"][0]
    vc[:50] += 7
    g["visible_columns"][0] = vc
    writer.finalise(out, {"00": {}})  # the inventory records the edit: only the values tell
    assert any("view_similarity does not follow" in p for p in check_store(out))

    out2 = tmp_path / "c2.zarr"
    shutil.copytree(store, out2)
    g = zarr.open_group(out2, mode="r+", use_consolidated=False)["kitti/00"]
    k = int(np.flatnonzero(g["corr_count"][:] > 3)[0])
    g["corr_count"][k] = 3  # rows beyond the count are now data, not padding
    writer.finalise(out2, {"00": {}})  # the inventory records the edit: only the values tell
    assert any("padding" in p for p in check_store(out2))

    out3 = tmp_path / "c3.zarr"
    shutil.copytree(store, out3)
    g = zarr.open_group(out3, mode="r+", use_consolidated=False)["kitti/00"]
    d = g["pair_distance"][:]
    g["pair_distance"][0] = d[0] + 5.0
    writer.finalise(out3, {"00": {}})  # the inventory records the edit: only the values tell
    assert any("pair_distance" in p for p in check_store(out3))


def test_chunks_align_with_blocks(store):
    q = open_store(store)["00"]
    # Writers own whole blocks: a block is one chunk, or one shard of one-row chunks.
    assert q.range.shards[0] == q.image.shards[0] == q.frame_ok.chunks[0] == CFG.frames_per_block
    assert q.range.chunks[0] == q.image.chunks[0] == 1
    assert q.visible_columns.shards[0] == q.pairs.chunks[0] == CFG.pairs_per_block
    assert q.visible_columns.chunks[0] == 32  # gcd(64, 32): 64-row inner chunks where blocks allow
    assert q.corr_image_uv.shards == (CFG.corr_pairs_per_block, CFG.pair.corr_cap, 2)
    assert q.corr_image_uv.chunks == (1, CFG.pair.corr_cap, 2)
    assert q.group[schema.DONE_PAIRS].chunks == (1,)


def test_data_spec_example_runs_with_plain_zarr(store):
    """The ten-line example of data_spec.md, run as written against a real store."""
    text = (REPO / "data_spec.md").read_text()
    m = re.search(r"<!-- example -->\s*```python\n(.*?)```", text, re.S)
    assert m, "data_spec.md lost its marked example"
    code = m.group(1)
    assert "kitti_xmodal" not in code  # plain zarr + numpy only
    ns: dict = {"STORE": str(store)}
    exec(compile(code.replace('"kitti.zarr"', "STORE"), "data_spec example", "exec"), ns)
    q = open_store(store)["00"]
    i = ns["i"]
    np.testing.assert_array_equal(ns["vis"], q.visible_columns[i])
    np.testing.assert_array_equal(ns["uv"], q.pair(i)["corr_image_uv"])


@pytest.mark.slow
def test_synth_store_fixture(request):
    """The conftest store (the synthetic world, default settings) passes every check."""
    synth = pytest.importorskip("kitti_xmodal.synth")
    if not hasattr(synth, "generate"):
        pytest.skip("kitti_xmodal.synth.generate is not there yet")
    path = request.getfixturevalue("prep_store")
    assert check_store(path) == []
    q = open_store(path)["00"]
    assert q.n_frames == 60 and q.attrs["counts"]["frames_skipped"] == 0
    self_rows = np.flatnonzero(q.pairs[:][:, 0] == q.pairs[:][:, 1])
    assert np.median(q.view_similarity.get_orthogonal_selection((self_rows, slice(None))).max(1)) > 0.6
