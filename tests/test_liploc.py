"""The LIP-Loc-style single-view baseline (kitti_xmodal.model.liploc): its loss, its crop, training it
with `model.method=liploc`, and evaluating it next to the paper's model."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from kitti_xmodal.model import ModelConfig, build_model
from kitti_xmodal.model.liploc import LipLocNet, info_nce, liploc_loss, model_columns, pair_labels
from kitti_xmodal.train.config import TrainConfig
from kitti_xmodal.train.loop import load_checkpoint, train

sys.path.insert(0, str(Path(__file__).parent))
from test_dataset import make_tiny_store  # noqa: E402
from test_frame_pair_datasets import calib_attrs  # noqa: E402
from test_train import SMALL  # noqa: E402

# Narrow encoders: a step takes a fraction of a second on 2 CPU cores.
FAST = ["method=liploc", "dims=[8,16,16,16]", "d_g=16"]


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("liploc") / "s.zarr"
    make_tiny_store(path, n=40, cfg=SMALL, seed=3, attrs=calib_attrs())
    return path


# ------------------------------------------------------------------ the loss
def _np_info_nce(a, b, pos, T):
    """By hand: per row, −log(Σ_pos e^s / Σ_all e^s), both directions, averaged."""
    s = a @ b.T / T

    def one(s, pos):
        return np.mean([-math.log(np.exp(s[i][pos[i]]).sum() / np.exp(s[i]).sum()) for i in range(len(s))])

    return one(s, pos), one(s.T, pos.T)


def test_info_nce_equals_a_hand_computation_and_is_symmetric():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 5))
    b = rng.normal(size=(4, 5))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    pos = np.eye(4, dtype=bool)
    pos[0, 2] = pos[2, 0] = pos[3, 1] = True  # several positives per row, not a symmetric pattern
    T = 0.1
    out = info_nce(torch.tensor(a), torch.tensor(b), torch.tensor(pos), T)
    i2c, c2i = _np_info_nce(a, b, pos, T)
    assert float(out["image_to_cloud"]) == pytest.approx(i2c, rel=1e-12)
    assert float(out["cloud_to_image"]) == pytest.approx(c2i, rel=1e-12)
    assert float(out["total"]) == pytest.approx(0.5 * (i2c + c2i), rel=1e-12)
    swapped = info_nce(torch.tensor(b), torch.tensor(a), torch.tensor(pos.T), T)
    assert float(swapped["total"]) == pytest.approx(float(out["total"]), rel=1e-12)
    assert float(swapped["image_to_cloud"]) == pytest.approx(float(out["cloud_to_image"]), rel=1e-12)


def test_info_nce_of_one_item_per_place_is_the_two_way_cross_entropy():
    """Diagonal positives only: CLIP's loss, the mean of two cross-entropies; perfect, well-separated
    descriptors drive it to 0."""
    rng = np.random.default_rng(1)
    a, b = torch.tensor(rng.normal(size=(3, 4))), torch.tensor(rng.normal(size=(3, 4)))
    logits = a @ b.T / 0.5
    ce = 0.5 * (
        torch.nn.functional.cross_entropy(logits, torch.arange(3))
        + torch.nn.functional.cross_entropy(logits.T, torch.arange(3))
    )
    assert float(info_nce(a, b, torch.eye(3, dtype=torch.bool), 0.5)["total"]) == pytest.approx(float(ce), rel=1e-12)
    e = torch.eye(3, dtype=torch.float64)
    assert float(info_nce(e, e, torch.eye(3, dtype=torch.bool), 0.01)["total"]) < 1e-40


def _np_labels(xyz0, seqs0, xyz1, seqs1, d_pos, d_far, distinct):
    """The rule, one pair at a time: same town within τd+ positive, beyond τd- negative, in
    between neither; another town negative only when towns are distinct places."""
    pos = np.zeros((len(xyz0), len(xyz1)), bool)
    neg = np.zeros_like(pos)
    for i in range(len(xyz0)):
        for j in range(len(xyz1)):
            if seqs0[i] == seqs1[j]:
                d = math.dist(xyz0[i], xyz1[j])
                pos[i, j], neg[i, j] = d <= d_pos, d > d_far
            else:
                neg[i, j] = distinct
    return pos, neg


def test_pair_labels_follow_the_rule_on_a_constructed_batch():
    # Two towns; distances on and around both thresholds; a town "01" whose frame coincides with
    # one of "00" (poses of two sequences are not comparable).
    xyz = np.array(
        [[0, 0, 0], [3, 0, 0], [3.01, 0, 0], [0, 20, 0], [0, 20.01, 0], [12, 0, 0], [0, 0, 0], [50, 0, 0]], float
    )
    seqs = ["00", "00", "00", "00", "00", "00", "01", "01"]
    order = np.random.default_rng(4).permutation(len(xyz))  # the clouds: the same frames in another order
    clouds, cseqs = xyz[order], [seqs[i] for i in order]
    for distinct in (False, True):
        got = pair_labels(torch.tensor(xyz), seqs, torch.tensor(clouds), cseqs, 3.0, 20.0, distinct)
        want = _np_labels(xyz, seqs, clouds, cseqs, 3.0, 20.0, distinct)
        assert np.array_equal(got[0].numpy(), want[0]) and np.array_equal(got[1].numpy(), want[1])
    pos, neg = (t.numpy() for t in pair_labels(torch.tensor(xyz), seqs, torch.tensor(xyz), seqs, 3.0, 20.0))
    assert pos[0, 1] and not pos[0, 2] and not neg[0, 2]  # 3 m: positive; 3.01 m: left out
    assert not neg[0, 3] and neg[0, 4]  # 20 m: left out; 20.01 m: negative
    assert not pos[0, 6] and not neg[0, 6]  # the same coordinates in another town: left out


def _np_masked_info_nce(a, b, pos, neg, T):
    """By hand: per row with a negative, −log(Σ_pos e^s / Σ_(pos or neg) e^s); the mean over those rows."""
    s = a @ b.T / T

    def one(s, pos, neg):
        terms = [
            -math.log(np.exp(s[i][pos[i]]).sum() / np.exp(s[i][pos[i] | neg[i]]).sum())
            for i in range(len(s))
            if neg[i].any()
        ]
        return sum(terms) / len(terms)

    return one(s, pos, neg), one(s.T, pos.T, neg.T)


def test_info_nce_leaves_the_excluded_entries_out():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(5, 6)), rng.normal(size=(5, 6))
    pos = np.eye(5, dtype=bool)
    pos[1, 3] = True
    neg = ~pos
    neg[0, 1] = neg[2, :] = False  # image 2 has no negative: it drops out of its direction's mean
    neg[4, 0] = False
    T = 0.2
    out = info_nce(torch.tensor(a), torch.tensor(b), torch.tensor(pos), T, torch.tensor(neg))
    i2c, c2i = _np_masked_info_nce(a, b, pos, neg, T)
    assert float(out["image_to_cloud"]) == pytest.approx(i2c, rel=1e-12)
    assert float(out["cloud_to_image"]) == pytest.approx(c2i, rel=1e-12)
    # An entry left out does not count at all: moving the excluded pair's cloud changes nothing
    # in image 0's term, and excluding nothing is the plain loss.
    plain = info_nce(torch.tensor(a), torch.tensor(b), torch.tensor(pos), T)
    assert float(plain["total"]) == pytest.approx(0.5 * sum(_np_info_nce(a, b, pos, T)), rel=1e-12)
    assert float(plain["total"]) != pytest.approx(float(out["total"]))
    with pytest.raises(ValueError, match="both a positive and a negative"):
        info_nce(torch.tensor(a), torch.tensor(b), torch.tensor(pos), T, torch.tensor(pos))


def test_info_nce_without_negatives_is_zero_and_differentiable():
    a = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    eye = torch.eye(3, dtype=torch.bool)
    out = info_nce(a, a.detach(), eye, 0.1, torch.zeros(3, 3, dtype=torch.bool))
    out["total"].backward()
    assert float(out["total"].detach()) == 0.0 and torch.equal(a.grad, torch.zeros_like(a))


def test_liploc_loss_labels_a_batch_by_its_frames():
    """Image i of a batch against cloud j: the same rule, its own pair always positive."""
    cfg = ModelConfig.preset("tiny").with_overrides(["method=liploc", "loss_distinct_sequences=true"])
    rng = np.random.default_rng(5)
    xyz1 = torch.tensor([[0.0, 0, 0], [10, 0, 0], [40, 0, 0], [0, 0, 0]])
    xyz2 = xyz1 + torch.tensor([[2.0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 2, 0]])
    batch = {"xyz_t1": xyz1, "xyz_t2": xyz2, "seq": ["00", "00", "00", "01"]}
    d0, d1 = (torch.tensor(rng.normal(size=(4, 8))) for _ in range(2))
    got = liploc_loss((d0, d1), batch, cfg, 3.0, 20.0)
    pos, neg = _np_labels(xyz1.numpy(), batch["seq"], xyz2.numpy(), batch["seq"], 3.0, 20.0, True)
    np.fill_diagonal(pos, True)
    i2c, c2i = _np_masked_info_nce(d0.numpy(), d1.numpy(), pos, neg, cfg.infonce_temperature)
    assert float(got["total"]) == pytest.approx(0.5 * (i2c + c2i), rel=1e-6)
    assert float(got["negatives"]) == pytest.approx(neg.sum(1).mean())  # images 0, 1: 2 each; 2: 3; 3: 3


# ------------------------------------------------------------------ the crop
def test_model_columns_scale_the_store_span_outward():
    cfg = ModelConfig.preset("tiny").with_overrides(["method=liploc", "camera_columns=[349,554]"])
    cols = model_columns(cfg)  # tiny: 450 of the store's 900 columns
    assert cols[0] == 174 and cols[-1] == 276 and len(cols) == 103
    with pytest.raises(ValueError, match="camera_columns"):
        ModelConfig(method="liploc", camera_columns=(600, 100))
    with pytest.raises(ValueError, match="method must be one of"):
        ModelConfig(method="lip-loc")


def test_the_cloud_descriptor_sees_the_camera_columns_only(one_torch_thread):
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny").with_overrides(FAST + ["camera_columns=[349,554]"])
    model = build_model(cfg).eval()
    assert isinstance(model, LipLocNet)
    r = torch.rand(2, 1, 24, 450) * 40
    with torch.no_grad():
        g = model.encode_range(r)
        other = r.clone()
        other[..., :174] = 0
        other[..., 277:] = 7.0  # everything outside the crop changed
        assert torch.equal(model.encode_range(other)["global"], g["global"])
        rolled = model.encode_range(torch.roll(r, 225, dims=-1))["global"]  # a 180° yaw
    assert g["views"].shape == (2, 1, 16) and torch.allclose(g["views"][:, 0], g["global"])
    assert not torch.allclose(rolled, g["global"])
    with pytest.raises(ValueError, match="camera_columns"):
        build_model(ModelConfig.preset("tiny").with_overrides(FAST)).encode_range(r)


# ------------------------------------------------------------------ training
def _log(run: Path) -> list[dict[str, str]]:
    with (run / "log.csv").open() as f:
        return list(csv.DictReader(f))


def test_a_few_training_steps_give_a_finite_falling_loss(store, tmp_path, one_torch_thread):
    """The store's frames lie 1 m apart: τd+ = 1 m and τd- = 2.5 m give the first 4 items
    positives, clouds left out and negatives."""
    mc = ModelConfig.preset("tiny").with_overrides(FAST)
    tc = TrainConfig(
        steps=10, batch_size=4, n_s=16, limit=4, seed=0, shuffle=False, lr=1e-3, positive_distance=1, far_distance=2.5
    )
    ck = train(store, tmp_path / "run", mc, tc, progress=False)
    log = _log(tmp_path / "run")
    total = [float(r["total"]) for r in log]
    assert len(total) == 10 and all(np.isfinite(total))
    assert all(0 < float(r["negatives"]) < 3 for r in log)  # some of the 3 other clouds are left out
    assert sum(total[-3:]) / 3 < sum(total[:3]) / 3, total
    model, cfg, meta = load_checkpoint(ck)
    assert isinstance(model, LipLocNet) and cfg.method == "liploc"
    assert cfg.camera_columns == (349, 554)  # recorded from the store's calibration
    assert json.loads((tmp_path / "run" / "config.json").read_text())["model"]["camera_columns"] == [349, 554]


def test_training_refuses_a_yaw_roll_and_splicing(store, tmp_path):
    mc = ModelConfig.preset("tiny").with_overrides(FAST)
    with pytest.raises(ValueError, match="yaw_roll=false"):
        train(store, tmp_path / "run", mc, TrainConfig(steps=1, batch_size=2, limit=2, yaw_roll=True), progress=False)
    with pytest.raises(ValueError, match="splice=0"):
        train(store, tmp_path / "run", mc, TrainConfig(steps=1, batch_size=2, limit=2, splice=0.5), progress=False)


def test_cli_trains_liploc_and_eval_writes_both_rows(store, tmp_path, one_torch_thread):
    from typer.testing import CliRunner

    from kitti_xmodal.cli.eval import app as eval_app
    from kitti_xmodal.cli.train import app as train_app

    def sets(*items):  # the Typer app itself takes one value per --set (main() splits lists)
        return [a for item in items for a in ("--set", item)]

    common = [
        "--store",
        str(store),
        "--preset",
        "tiny",
        "--steps",
        "2",
        "--quiet",
        *sets("batch_size=2", "train.n_s=16", "limit=4"),
    ]
    r = CliRunner().invoke(train_app, common + ["--out", str(tmp_path / "lip"), *sets(*(f"model.{a}" for a in FAST))])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(train_app, common + ["--out", str(tmp_path / "xm")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(train_app, common + ["--out", str(tmp_path / "bad"), *sets("model.method=pointnet")])
    assert r.exit_code == 2 and "method must be one of" in r.output
    r = CliRunner().invoke(
        eval_app,
        [
            "--store",
            str(store),
            "--seq",
            "00",
            "--out",
            str(tmp_path / "eval"),
            "--checkpoint",
            f"liploc={tmp_path / 'lip' / 'last.pt'}",
            "--checkpoint",
            f"xmodal={tmp_path / 'xm' / 'last.pt'}",
            "--random-yaw",
            "--batch",
            "8",
            "--quiet",
        ],
    )
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "eval" / "results.json").read_text())["sequences"]["00"]
    assert res["liploc"]["n_views"] == 1 and res["xmodal"]["n_views"] == 30
    assert res["liploc"]["random_yaw"]["R@1"] is not None and res["liploc"]["roll_change"] is None
    table = (tmp_path / "eval" / "results.md").read_text()
    assert "| 00 | liploc | 1 |" in table and "| 00 | xmodal | 30 |" in table


def test_a_run_recorded_before_a_model_setting_existed_resumes(store, tmp_path, one_torch_thread):
    """config.json of an older run lacks the newer model settings: they count as their defaults."""
    mc = ModelConfig.preset("tiny").with_overrides(FAST)
    run = tmp_path / "run"
    train(store, run, mc, TrainConfig(steps=1, batch_size=2, n_s=16, limit=2), progress=False)
    cfg = json.loads((run / "config.json").read_text())
    del cfg["model"]["infonce_temperature"]
    (run / "config.json").write_text(json.dumps(cfg))
    train(store, run, mc, TrainConfig(steps=2, batch_size=2, n_s=16, limit=2), resume=True, progress=False)
    assert len(_log(run)) == 2
    cfg["model"]["infonce_temperature"] = 0.5  # a recorded value that differs is still refused
    (run / "config.json").write_text(json.dumps(cfg))
    from kitti_xmodal.train.loop import CheckpointError

    with pytest.raises(CheckpointError, match="other model"):
        train(store, run, mc, TrainConfig(steps=3, batch_size=2, n_s=16, limit=2), resume=True, progress=False)


# ------------------------------------------------------------------ every process's batch (train.peer_negatives)
def _peer_rank_batch(rank: int):
    """Rank ``rank``'s 3 items: descriptors, camera centres along one street of town 00, and one
    item of town 01 on rank 1 (its positions say nothing there)."""
    rng = np.random.default_rng(40 + rank)
    xyz1 = torch.tensor([[0.0 + 25 * rank, 0, 0], [8 + 25 * rank, 0, 0], [60.0 * rank, 5, 0]], dtype=torch.float64)
    batch = {
        "xyz_t1": xyz1,
        "xyz_t2": xyz1 + torch.tensor([[1.0, 0, 0], [0, 2, 0], [2, 0, 0]], dtype=torch.float64),
        "piece_seq_id": torch.tensor([[0, -1], [0, -1], [rank, -1]]),
    }
    d0, d1 = (torch.tensor(rng.normal(size=(3, 6)), dtype=torch.float32) for _ in range(2))
    return batch, d0, d1


def _peer_batch_rank(rank: int, init: str, out: str) -> None:
    import torch.distributed as dist

    from kitti_xmodal.train.peers import PeerBatch

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        cfg = ModelConfig.preset("tiny").with_overrides(["method=liploc", "loss_distinct_sequences=true"])
        batch, d0, d1 = _peer_rank_batch(rank)
        d0.requires_grad_(True)
        d1.requires_grad_(True)
        everyone = PeerBatch(dist.new_group(backend="gloo")).step((d0, d1), batch, None, grad=True)
        loss = liploc_loss((d0, d1), batch, cfg, 3.0, 20.0, everyone)
        loss["total"].backward()
        torch.save({"loss": loss["total"].detach(), "g0": d0.grad, "g1": d1.grad}, f"{out}/{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_the_infonce_over_every_process_batch_is_the_step_s_whole_batch(tmp_path):
    """Two gloo processes of 3 items each: each process's loss is the InfoNCE of its own rows and
    columns against all 6 items (by hand), and its descriptors' gradients are those of the sum of
    both processes' losses, so that DDP's average trains as one process with the 6 items would."""
    import torch.multiprocessing as mp

    init = f"file://{tmp_path / 'rendezvous'}"
    mp.spawn(_peer_batch_rank, args=(init, str(tmp_path)), nprocs=2, join=True)
    cfg = ModelConfig.preset("tiny").with_overrides(["method=liploc", "loss_distinct_sequences=true"])
    parts = [_peer_rank_batch(r) for r in (0, 1)]
    xyz1 = torch.cat([p[0]["xyz_t1"] for p in parts]).numpy()
    xyz2 = torch.cat([p[0]["xyz_t2"] for p in parts]).numpy()
    seqs = [int(s) for p in parts for s in p[0]["piece_seq_id"][:, 0]]
    pos, neg = _np_labels(xyz1, seqs, xyz2, seqs, 3.0, 20.0, True)
    np.fill_diagonal(pos, True)
    neg &= ~np.eye(6, dtype=bool)
    a = torch.cat([p[1] for p in parts]).double().requires_grad_(True)
    b = torch.cat([p[2] for p in parts]).double().requires_grad_(True)
    T = cfg.infonce_temperature
    s = (a @ b.T / T).detach().numpy()

    def by_hand(sm, pm, nm, rows):
        terms = [
            -math.log(np.exp(sm[i][pm[i]]).sum() / np.exp(sm[i][pm[i] | nm[i]]).sum()) for i in rows if nm[i].any()
        ]
        return sum(terms) / max(1, len(terms))

    total = 0.0
    for r in (0, 1):
        rows = range(3 * r, 3 * r + 3)
        want = 0.5 * (by_hand(s, pos, neg, rows) + by_hand(s.T, pos.T, neg.T, rows))
        got = torch.load(tmp_path / f"{r}.pt")
        assert float(got["loss"]) == pytest.approx(want, rel=1e-5)
        total = total + info_nce(a, b, torch.tensor(pos), T, torch.tensor(neg), slice(3 * r, 3 * r + 3))["total"]
    total.backward()
    for r in (0, 1):
        got = torch.load(tmp_path / f"{r}.pt")
        torch.testing.assert_close(got["g0"].double(), a.grad[3 * r : 3 * r + 3], rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(got["g1"].double(), b.grad[3 * r : 3 * r + 3], rtol=1e-4, atol=1e-6)
    # every row has a negative here, so the two processes' mean is the InfoNCE of all 6 items
    whole = info_nce(a, b, torch.tensor(pos), T, torch.tensor(neg))["total"]
    assert float(whole.detach()) == pytest.approx(0.5 * float(total.detach()), rel=1e-9)


@pytest.mark.slow
def test_two_processes_with_peer_negatives_meet_the_other_batch(store, tmp_path):
    """Two training processes of 4 items each, frames 1 m apart: with the other process's batch,
    each image meets its negatives among all 8 clouds, not its own 4, and the run trains otherwise."""
    from kitti_xmodal.train.processes import train_processes

    mc = ModelConfig.preset("tiny").with_overrides(FAST)
    tc = TrainConfig(
        steps=2,
        batch_size=4,
        n_s=16,
        limit=8,
        seed=0,
        shuffle=False,
        positive_distance=1,
        far_distance=2.5,
        log_every=1,
    )
    runs = {}
    for peers in (False, True):
        cfg = dataclasses.replace(tc, peer_negatives=peers)
        runs[peers] = torch.load(train_processes(store, tmp_path / f"p{peers}", mc, cfg, processes=2, progress=False))
    negatives = {p: [float(r["negatives"]) for r in _log(tmp_path / f"p{p}")] for p in runs}
    assert all(b > a for a, b in zip(negatives[False], negatives[True])), negatives
    assert any(not torch.equal(v, runs[False]["model"][k]) for k, v in runs[True]["model"].items())
