"""The training loop, its run directory, checkpoints, resume, DDP and the `xmodal-train` CLI."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from kitti_xmodal.config import PairConfig, PrepConfig
from kitti_xmodal.errors import StoreError
from kitti_xmodal.model import ModelConfig
from kitti_xmodal.train.config import TrainConfig
from kitti_xmodal.train.loop import CheckpointError, load_checkpoint, train

sys.path.insert(0, str(Path(__file__).parent))
from test_dataset import make_tiny_store  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# Paper-sized store arrays (so the presets' size ratios hold) with few frames and correspondences.
SMALL = PrepConfig(pair=PairConfig(corr_cap=96), frames_per_block=16, pairs_per_block=256, corr_pairs_per_block=64)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("trainstore") / "s.zarr"
    make_tiny_store(path, n=40, cfg=SMALL, seed=3)
    return path


def _cfgs(**train_kw):
    kw = dict(steps=4, batch_size=2, n_s=48, limit=6, seed=1, log_every=1)
    kw.update(train_kw)
    return ModelConfig.preset("tiny"), TrainConfig(**kw)


def _read_log(run: Path) -> list[dict[str, str]]:
    with (run / "log.csv").open() as f:
        return list(csv.DictReader(f))


def _params(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)["model"]


# ------------------------------------------------------------------ run directory and checkpoint
def test_run_directory_contents(store, tmp_path):
    mc, tc = _cfgs(steps=3, ckpt_every=2)
    ck = train(store, tmp_path / "run", mc, tc, progress=False)
    assert ck == tmp_path / "run" / "last.pt" and ck.is_file()
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["train"]["lr"] == 1e-4 and cfg["train"]["lr_gamma"] == 0.8 and cfg["train"]["lr_step_epochs"] == 5
    assert cfg["model"]["name"] == "tiny" and cfg["store"]["sequences"] == ["00"]
    assert cfg["store"]["format_version"] == 3 and len(cfg["store"]["signature_sha256"]) == 16
    assert cfg["data"]["num_views"] == 90 and cfg["data"]["batches_per_epoch"] == 3
    rows = _read_log(tmp_path / "run")
    assert [int(r["step"]) for r in rows] == [1, 2, 3]
    assert {"pixel", "view", "total", "lr", "epoch"} <= set(rows[0])
    for r in rows:
        assert abs(float(r["total"]) - float(r["pixel"]) - float(r["view"])) < 1e-3 * max(1.0, float(r["total"]))

    model, mcfg, meta = load_checkpoint(ck)
    assert mcfg == ModelConfig.preset("tiny") and meta["step"] == 3 and meta["epoch"] == 1
    assert not model.training
    saved = _params(ck)
    for k, v in model.state_dict().items():
        assert torch.equal(v, saved[k]), k
    # trained weights differ from a fresh model's
    from kitti_xmodal.model import build_model

    torch.manual_seed(1)
    fresh = build_model(mcfg).state_dict()
    assert any(not torch.equal(fresh[k], saved[k]) for k in saved if saved[k].is_floating_point())


def test_lr_decays_by_epoch(store, tmp_path):
    # 2 batches per epoch, StepLR(2 epochs, x0.5): the lr halves after every fourth step.
    mc, tc = _cfgs(steps=5, limit=4, lr=1e-3, lr_step_epochs=2, lr_gamma=0.5)
    train(store, tmp_path / "run", mc, tc, progress=False)
    rows = _read_log(tmp_path / "run")
    assert [float(r["lr"]) for r in rows] == pytest.approx([1e-3] * 4 + [5e-4])
    assert [int(r["epoch"]) for r in rows] == [0, 0, 1, 1, 2]


def test_epochs_mode_runs_whole_epochs(store, tmp_path):
    mc, tc = _cfgs(steps=0, epochs=2, limit=2)
    train(store, tmp_path / "run", mc, tc, progress=False)
    assert len(_read_log(tmp_path / "run")) == 2


def test_refuses_existing_run_and_bad_resume(store, tmp_path):
    mc, tc = _cfgs(steps=1)
    run = tmp_path / "run"
    with pytest.raises(CheckpointError, match="nothing to resume"):
        train(store, run, mc, tc, resume=True, progress=False)
    train(store, run, mc, tc, progress=False)
    with pytest.raises(ValueError, match="--resume"):
        train(store, run, mc, tc, progress=False)
    with pytest.raises(CheckpointError, match="other model, training or store settings"):
        train(
            store,
            run,
            mc.with_overrides(["d_g=32"]),
            TrainConfig(**{**tc.to_dict(), "steps": 2}),
            resume=True,
            progress=False,
        )


def test_load_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(bad)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="not a kitti-xmodal checkpoint"):
        load_checkpoint(foreign)


def test_load_checkpoint_truncated(store, tmp_path):
    mc, tc = _cfgs(steps=1)
    ck = train(store, tmp_path / "run", mc, tc, progress=False)
    data = ck.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError):
        load_checkpoint(cut)


def test_store_without_correspondences_is_refused(tmp_path):
    path = tmp_path / "nocorr.zarr"
    make_tiny_store(path, n=30, cfg=SMALL, with_corr=False)
    mc, tc = _cfgs(steps=1)
    with pytest.raises(StoreError, match="no pixel correspondences"):
        train(path, tmp_path / "run", mc, tc, progress=False)


def test_batch_larger_than_split_is_refused(store, tmp_path):
    mc, tc = _cfgs(steps=1, batch_size=8, limit=6)
    with pytest.raises(StoreError, match="fewer than batch_size"):
        train(store, tmp_path / "run", mc, tc, progress=False)


# ------------------------------------------------------------------ resume
def test_resume_equals_uninterrupted(store, tmp_path):
    # 4 steps over two epochs (3 batches each) so that resuming crosses an epoch mid-way.
    mc, _ = _cfgs()
    straight = train(store, tmp_path / "a", mc, _cfgs(steps=4)[1], progress=False)
    train(store, tmp_path / "b", mc, _cfgs(steps=2)[1], progress=False)
    resumed = train(store, tmp_path / "b", mc, _cfgs(steps=4)[1], resume=True, progress=False)
    pa, pb = _params(straight), _params(resumed)
    assert pa.keys() == pb.keys()
    for k in pa:
        torch.testing.assert_close(pa[k], pb[k], rtol=1e-5, atol=1e-6, msg=k)
    la, lb = _read_log(tmp_path / "a"), _read_log(tmp_path / "b")
    assert [r["step"] for r in lb] == ["1", "2", "3", "4"]
    for ra, rb in zip(la, lb):
        assert float(ra["total"]) == pytest.approx(float(rb["total"]), rel=1e-4)
        assert ra["lr"] == rb["lr"]
    ca, cb = torch.load(straight, weights_only=True), torch.load(resumed, weights_only=True)
    assert ca["scheduler"] == cb["scheduler"] and ca["step"] == cb["step"] == 4


def test_the_cloud_memory_is_checkpointed_and_survives_resume(store, tmp_path):
    # the memory's negatives change the loss from the second step on, so a resume that lost it would differ
    mem = dict(memory_size=3, memory_k=8)
    mc, _ = _cfgs()
    straight = train(store, tmp_path / "a", mc, _cfgs(steps=4, **mem)[1], progress=False)
    train(store, tmp_path / "b", mc, _cfgs(steps=2, **mem)[1], progress=False)
    resumed = train(store, tmp_path / "b", mc, _cfgs(steps=4, **mem)[1], resume=True, progress=False)
    pa, pb = _params(straight), _params(resumed)
    for k in pa:
        torch.testing.assert_close(pa[k], pb[k], rtol=1e-5, atol=1e-6, msg=k)
    ck = torch.load(straight, weights_only=True)  # what load_checkpoint and --resume read
    # 4 steps of 2 items, each pushing its t2 and its t3 (the scene term encodes it)
    assert ck["memory"]["count"] == 16 and ck["memory"]["views"].shape[0] == 3
    plain = train(store, tmp_path / "c", mc, _cfgs(steps=4)[1], progress=False)
    assert torch.load(plain, weights_only=True)["memory"] is None
    assert any(not torch.equal(pa[k], _params(plain)[k]) for k in pa)  # the memory took part
    load_checkpoint(straight)


def test_ema_is_the_moving_average_and_survives_resume(store, tmp_path):
    """ema_decay d: after the first step the average is the weights themselves, after step k
    it is d * average + (1 - d) * weights (checked against the raw weights each step left)."""
    mc, _ = _cfgs()
    d = 0.7
    one = train(store, tmp_path / "b", mc, _cfgs(steps=1, ema_decay=d)[1], progress=False)
    raw1 = _params(one)
    ck1 = torch.load(one, weights_only=True)
    for k in raw1:
        torch.testing.assert_close(ck1["model_ema"][k], raw1[k], msg=k)
    resumed = train(store, tmp_path / "b", mc, _cfgs(steps=2, ema_decay=d)[1], resume=True, progress=False)
    ck2 = torch.load(resumed, weights_only=True)
    straight = torch.load(
        train(store, tmp_path / "a", mc, _cfgs(steps=2, ema_decay=d)[1], progress=False), weights_only=True
    )
    moved = 0
    for k, raw2 in ck2["model"].items():
        want = d * raw1[k] + (1 - d) * raw2
        torch.testing.assert_close(ck2["model_ema"][k], want, rtol=1e-5, atol=1e-6, msg=k)
        torch.testing.assert_close(straight["model_ema"][k], ck2["model_ema"][k], rtol=1e-5, atol=1e-6, msg=k)
        moved += int(not torch.equal(raw1[k], raw2))
    assert moved > 0  # the second step changed weights, so the average differs from both
    model, _, meta = load_checkpoint(resumed)
    assert meta["weights"] == "ema"
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, ck2["model_ema"][k], msg=k)
    model, _, meta = load_checkpoint(resumed, weights="last")
    assert meta["weights"] == "last"
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, ck2["model"][k], msg=k)


def test_ema_errors(store, tmp_path):
    mc, _ = _cfgs()
    plain = train(store, tmp_path / "p", mc, _cfgs(steps=1)[1], progress=False)
    assert torch.load(plain, weights_only=True)["model_ema"] is None
    assert load_checkpoint(plain)[2]["weights"] == "last"
    with pytest.raises(CheckpointError, match="no moving average"):
        load_checkpoint(plain, weights="ema")
    with pytest.raises(ValueError, match="weights must be"):
        load_checkpoint(plain, weights="best")
    with pytest.raises(CheckpointError, match="other model, training or store settings"):
        train(store, tmp_path / "p", mc, _cfgs(steps=2, ema_decay=0.9)[1], resume=True, progress=False)
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(steps=1, ema_decay=1.0)


# ------------------------------------------------------------------ learning
@pytest.mark.slow
def test_tiny_training_loss_falls(prep_store, tmp_path):
    """A fixed pair of images from the synthetic store at the paper's lr: the joint loss falls.

    Measured on 2 CPU cores: 77.6 -> 45.5 over 12 steps (each term falls; the pixel term
    levels off near 26 first).
    """
    mc = ModelConfig.preset("tiny")
    tc = TrainConfig(steps=12, batch_size=2, limit=2, n_s=128, seed=0, shuffle=False)
    train(prep_store, tmp_path / "run", mc, tc, progress=False)
    rows = _read_log(tmp_path / "run")
    total = [float(r["total"]) for r in rows]
    first, last = sum(total[:2]) / 2, sum(total[-3:]) / 3
    assert last < 0.75 * first, total
    for term in ("pixel", "view"):
        t = [float(r[term]) for r in rows]
        assert sum(t[-3:]) / 3 < sum(t[:2]) / 2, (term, t)


def test_without_the_scene_term_the_far_cloud_is_not_encoded(store, tmp_path, monkeypatch):
    """`model.loss_scene=false` (the demo's setting): each range encoding sees the batch's t2 clouds
    only, the loss has no far-cloud terms, and training still runs and logs finite losses."""
    from kitti_xmodal.model import net

    seen = []
    orig = net.XModalNet.encode_range

    def spy(self, rng, *a, **k):
        seen.append(rng.shape[0])
        return orig(self, rng, *a, **k)

    monkeypatch.setattr(net.XModalNet, "encode_range", spy)
    mc, tc = _cfgs(steps=3, batch_size=2)
    train(store, tmp_path / "scene", mc, tc, progress=False)
    assert seen and set(seen) == {4}  # t2 and t3 of two items in one call
    seen.clear()
    train(store, tmp_path / "noscene", mc.with_overrides(["loss_scene=false"]), tc, progress=False)
    assert seen and set(seen) == {2}
    rows = _read_log(tmp_path / "noscene")
    assert len(rows) == 3 and all(np.isfinite(float(r["total"])) for r in rows)
    # keeping images without a far cloud is refused where the scene term would need one
    with pytest.raises(ValueError, match="require_far"):
        train(store, tmp_path / "nofar", mc, dataclasses.replace(tc, require_far=False), progress=False)


def _branch(params: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k: v for k, v in params.items() if k.startswith(prefix)}


def test_staged_training_freezes_the_range_branch_from_its_step(store, tmp_path):
    """train.freeze_range_at=2: steps 1-2 train both branches, steps 3-4 the image branch alone.
    The range branch then ends exactly where a 2-step joint run left it (weight decay included),
    while the image branch goes on changing; resuming across the switch changes nothing."""
    mc, _ = _cfgs()
    joint2 = _params(train(store, tmp_path / "joint2", mc, _cfgs(steps=2)[1], progress=False))
    joint4 = _params(train(store, tmp_path / "joint4", mc, _cfgs(steps=4)[1], progress=False))
    staged = _params(train(store, tmp_path / "staged", mc, _cfgs(steps=4, freeze_range_at=2)[1], progress=False))
    ranges = ("range_backbone.", "range_vlad.")
    frozen = {k: v for p in ranges for k, v in _branch(staged, p).items()}
    assert frozen and all(torch.equal(v, joint2[k]) for k, v in frozen.items())
    # image-only steps are real steps: the image branch moves on from the joint run's step 2 ...
    image = _branch(staged, "image_")
    assert any(not torch.equal(v, joint2[k]) for k, v in image.items())
    # ... and differently from joint steps 3-4, whose gradients came through both branches' loss
    assert any(not torch.equal(v, joint4[k]) for k, v in image.items())
    # the stage follows the step count, so a run resumed past the switch is the same run
    train(store, tmp_path / "resumed", mc, _cfgs(steps=3, freeze_range_at=2)[1], progress=False)
    resumed = train(store, tmp_path / "resumed", mc, _cfgs(steps=4, freeze_range_at=2)[1], resume=True, progress=False)
    for k, v in _params(resumed).items():
        torch.testing.assert_close(v, staged[k], rtol=1e-5, atol=1e-6, msg=k)


def test_staged_training_is_refused_for_liploc(store, tmp_path):
    mc = ModelConfig.preset("tiny").with_overrides(["method=liploc"])
    tc = _cfgs(freeze_range_at=2, yaw_roll=False, splice=0.0)[1]
    with pytest.raises(ValueError, match="freeze_range_at"):
        train(store, tmp_path / "liploc", mc, tc, progress=False)


def test_peer_negatives_are_refused_in_one_process(store, tmp_path):
    """Without other processes there are no peers' clouds: the setting would do nothing, so it is refused."""
    mc, tc = _cfgs(peer_negatives=True)
    with pytest.raises(ValueError, match="peer_negatives needs several training processes"):
        train(store, tmp_path / "one", mc, tc, progress=False)


# ------------------------------------------------------------------ DDP
@pytest.mark.slow
def test_ddp_two_gloo_processes(store, tmp_path):
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_THREADING_LAYER": "workqueue"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "kitti_xmodal.cli.train",
        "--store",
        str(store),
        "--preset",
        "tiny",
        "--out",
        str(run),
        "--steps",
        "3",
        "--set",
        "batch_size=2",
        "--set",
        "n_s=32",
        "--set",
        "limit=6",
        "--set",
        "device=cpu",
        "--quiet",
    ]
    res = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=170)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["world_size"] == 2
    # 6 items over 2 ranks: 3 per rank, one batch of 2 per epoch
    assert cfg["data"]["batches_per_epoch"] == 1
    assert [int(r["step"]) for r in _read_log(run)] == [1, 2, 3]
    model, _, meta = load_checkpoint(run / "last.pt")
    assert meta["step"] == 3

    # train_processes starts the same two ranks from Python: the same run, weight for weight
    from kitti_xmodal.train.config import resolve_configs
    from kitti_xmodal.train.processes import train_processes

    mc, tc = resolve_configs("tiny", assignments=["batch_size=2", "n_s=32", "limit=6", "device=cpu"], steps=3)
    ck = train_processes(store, tmp_path / "spawned", mc, tc, processes=2, threads=1, progress=False)
    assert json.loads((tmp_path / "spawned" / "config.json").read_text())["world_size"] == 2
    ours, theirs = _params(ck), _params(run / "last.pt")
    assert ours.keys() == theirs.keys()
    for k in ours:
        assert torch.equal(ours[k], theirs[k]), k
    # staged training under DDP: the frozen range branch gets no gradient on either rank, so the
    # all-reduce neither waits for it nor hands it zeros that weight decay would act on
    staged = _params(
        train_processes(
            store, tmp_path / "staged", mc, dataclasses.replace(tc, freeze_range_at=2), processes=2, progress=False
        )
    )
    joint2 = _params(
        train_processes(store, tmp_path / "joint2", mc, dataclasses.replace(tc, steps=2), processes=2, progress=False)
    )
    frozen = {k: v for k, v in staged.items() if k.startswith(("range_backbone.", "range_vlad."))}
    assert frozen and all(torch.equal(v, joint2[k]) for k, v in frozen.items())
    assert any(not torch.equal(v, joint2[k]) for k, v in _branch(staged, "image_").items())
    # peer negatives: each rank gathers the other's clouds (with their gradients) over gloo, and they change the image branch
    peer = _params(
        train_processes(
            store, tmp_path / "peers", mc, dataclasses.replace(tc, peer_negatives=True), processes=2, progress=False
        )
    )
    assert any(not torch.equal(v, ours[k]) for k, v in _branch(peer, "image_").items())
    # an error in the ranks comes back as itself, not as the launcher's summary
    with pytest.raises(StoreError):
        train_processes(tmp_path / "missing.zarr", tmp_path / "bad", mc, tc, processes=2, progress=False)


# ------------------------------------------------------------------ CLI
def test_cli_smoke_and_errors(store, tmp_path):
    from typer.testing import CliRunner

    from kitti_xmodal.cli.train import app
    from kitti_xmodal.train.config import resolve_configs

    r = CliRunner().invoke(
        app,
        [
            "--store",
            str(store),
            "--preset",
            "tiny",
            "--out",
            str(tmp_path / "run"),
            "--steps",
            "2",
            "--set",
            "batch_size=2",
            "--set",
            "train.n_s=32",
            "--set",
            "limit=4",
            "--quiet",
        ],
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "run" / "last.pt").is_file()
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["train"]["steps"] == 2 and cfg["train"]["n_s"] == 32
    # resume to 3 steps
    r = CliRunner().invoke(
        app,
        [
            "--store",
            str(store),
            "--preset",
            "tiny",
            "--out",
            str(tmp_path / "run"),
            "--steps",
            "3",
            "--set",
            "batch_size=2",
            "--set",
            "train.n_s=32",
            "--set",
            "limit=4",
            "--quiet",
            "--resume",
        ],
    )
    assert r.exit_code == 0, r.output
    assert len(_read_log(tmp_path / "run")) == 3

    r = CliRunner().invoke(app, ["--store", str(tmp_path / "none.zarr"), "--out", str(tmp_path / "x"), "--steps", "1"])
    assert r.exit_code == 2 and "no label store" in r.output  # a missing store is bad input in every command
    r = CliRunner().invoke(app, ["--store", str(store), "--out", str(tmp_path / "x"), "--steps", "1", "--epochs", "1"])
    assert r.exit_code == 2 and "not both" in r.output
    r = CliRunner().invoke(app, ["--store", str(store), "--out", str(tmp_path / "x"), "--set", "nonsense=1"])
    assert r.exit_code == 2 and "nonsense" in r.output
    r = CliRunner().invoke(app, ["--store", str(store), "--out", str(tmp_path / "x"), "--preset", "huge"])
    assert r.exit_code == 2 and "unknown model preset" in r.output
    r = CliRunner().invoke(app, ["--store", str(store), "--out", str(tmp_path / "x"), "--set", "batch_size=0"])
    assert r.exit_code == 2 and "train.batch_size=0 must be an integer >= 1" in r.output
    for flag in ("--steps", "--epochs"):  # 0 must not fall back to the default 10 epochs
        for bad in ("0", "-3"):
            r = CliRunner().invoke(app, ["--store", str(store), "--out", str(tmp_path / "x"), flag, bad])
            assert r.exit_code == 2 and flag in r.output, r.output
            assert not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match="--steps 0: must be an integer >= 1"):
        resolve_configs("tiny", None, [], None, 0)

    # settings: preset < file < --set < --steps; bare keys go to training settings when they name one
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"model": {"backbone": "cnn"}, "train": {"batch_size": 3, "lr": 5e-4}}))
    mc, tc = resolve_configs("tiny", f, ["lr=2e-4", "model.d_g=32"], None, 9)
    assert mc.backbone == "cnn" and mc.d_g == 32 and mc.name == "tiny"
    assert tc.batch_size == 3 and tc.lr == 2e-4 and tc.steps == 9
    from kitti_xmodal.cli.train import _expand_lists

    assert _expand_lists(["--seq", "00", "05", "--out", "x", "--seq", "07"]) == [
        "--seq",
        "00",
        "--seq",
        "05",
        "--out",
        "x",
        "--seq",
        "07",
    ]
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        resolve_configs("tiny", bad, [], None, None)


# ------------------------------------------------------------------ workers
def test_worker_start_method_avoids_fork_after_numba_threads(monkeypatch):
    import types

    from kitti_xmodal.train.loop import worker_start_method

    fake = types.SimpleNamespace()
    monkeypatch.setitem(sys.modules, "numba", fake)

    def not_initialised():
        raise ValueError("Threading layer is not initialized.")

    fake.threading_layer = not_initialised
    assert worker_start_method() is None  # no parallel kernel ran: forking is safe
    fake.threading_layer = lambda: "workqueue"
    assert worker_start_method() is None
    fake.threading_layer = lambda: "omp"
    assert worker_start_method() == "spawn"
    monkeypatch.delitem(sys.modules, "numba")
    assert worker_start_method() is None


@pytest.mark.slow
def test_training_with_workers_equals_without(store, tmp_path):
    mc, _ = _cfgs()
    a = train(store, tmp_path / "w0", mc, _cfgs(steps=2, num_workers=0)[1], progress=False)
    b = train(store, tmp_path / "w2", mc, _cfgs(steps=2, num_workers=2)[1], progress=False)
    pa, pb = _params(a), _params(b)
    for k in pa:
        torch.testing.assert_close(pa[k], pb[k], rtol=1e-5, atol=1e-6, msg=k)


# ------------------------------------------------------------------ mixed precision and compile
def test_amp_and_compile_settings_are_checked():
    tc = TrainConfig().with_overrides(["amp=bf16", "compile=true"])
    assert tc.amp == "bf16" and tc.compile is True
    assert TrainConfig().amp == "off" and TrainConfig().compile is False
    for bad in ("fp16", True):
        with pytest.raises(ValueError, match="amp=.* must be 'off' or 'bf16'"):
            TrainConfig(amp=bad)


@pytest.mark.slow
def test_amp_bf16_training_is_finite_and_close_to_float32(store, tmp_path):
    """CPU autocast is applied (accepted there, though measured no faster; docs/gpu.md)."""
    total = {}
    for amp, steps in (("off", 1), ("bf16", 2)):
        mc, tc = _cfgs(steps=steps, amp=amp)
        train(store, tmp_path / amp, mc, tc, progress=False)
        total[amp] = [float(r["total"]) for r in _read_log(tmp_path / amp)]
    assert len(total["bf16"]) == 2 and all(np.isfinite(total["bf16"]))
    # Step 1 starts from the same weights and batch: bfloat16 only rounds (8 bits of mantissa).
    assert total["bf16"][0] != total["off"][0]  # autocast really ran
    assert total["bf16"][0] == pytest.approx(total["off"][0], rel=0.05)


def test_amp_bf16_descriptors_match_float32():
    from kitti_xmodal.model import build_model

    torch.manual_seed(0)
    model = build_model(ModelConfig.preset("tiny")).eval()
    g = torch.Generator().manual_seed(0)
    image, rng = torch.rand(2, 3, 60, 300, generator=g), torch.rand(2, 1, 24, 450, generator=g) * 50
    with torch.no_grad():
        ref = model.encode_image(image)["global"], model.encode_range(rng, 200, 10)["views"]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model.encode_image(image)["global"], model.encode_range(rng, 200, 10)["views"]
    for r, lo in zip(ref, low):
        cos = torch.nn.functional.cosine_similarity(r.flatten(1), lo.float().flatten(1))
        assert not torch.equal(r, lo.float()) and (cos > 0.99).all(), cos


def test_compile_flag_compiles_the_step_in_place(store, tmp_path, monkeypatch):
    """The flag reaches `nn.Module.compile` of the step module, whose checkpoint keeps the eager
    parameter names. Tracing the whole step, even with dynamo's code-free "eager" backend, took
    218 s on 2 shared CPU cores, so the compile itself is replaced by a recorder here; the
    compiled code's values are checked on the smallest module below."""
    from kitti_xmodal.model.vmamba import Mlp

    m = Mlp(4, 2.0)
    names = set(m.state_dict())
    m.compile()  # lazy: nothing is traced before the first call
    assert set(m.state_dict()) == names  # torch.compile(m) would prefix them with "_orig_mod."
    compiled = []
    monkeypatch.setattr(torch.nn.Module, "compile", lambda self, *a, **kw: compiled.append(type(self).__name__))
    mc, tc = _cfgs(steps=1, compile=True)
    load_checkpoint(train(store, tmp_path / "run", mc, tc, progress=False))
    assert compiled == ["_TrainStep"]


@pytest.mark.slow
def test_inductor_compiled_module_matches_eager():
    """torch.compile's default backend (C++ code on CPU; needs a C compiler) on the smallest module, forward and backward."""
    import shutil

    from kitti_xmodal.model.vmamba import Mlp

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler: torch.compile's CPU backend cannot build here")
    torch.manual_seed(0)
    m = Mlp(8, 2.0)
    x = torch.randn(2, 8, 3, 5, requires_grad=True)
    y = m(x)
    g = torch.autograd.grad(y.square().sum(), [x, m[0].weight])
    yc = torch.compile(m)(x)
    gc = torch.autograd.grad(yc.square().sum(), [x, m[0].weight])
    torch.testing.assert_close(yc, y, rtol=1e-5, atol=1e-5)
    for a, e in zip(gc, g):
        torch.testing.assert_close(a, e, rtol=1e-5, atol=1e-5)
