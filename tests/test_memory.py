"""Labels against clouds outside an item's own pair: pieces of spliced items, and the cloud memory.

References are plain loops over the rule as docs/training.md states it, and the store's arrays
read with zarr directly (not through the Dataset).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
import zarr

from kitti_xmodal.data import XModalDataset
from kitti_xmodal.model.config import ModelConfig
from kitti_xmodal.train.config import TrainConfig
from kitti_xmodal.train.losses import _batch_far_clouds, view_loss
from kitti_xmodal.train.memory import CloudMemory
from kitti_xmodal.train.places import far_matrix

TAU_POS, TAU_NEG = 0.6, 0.2


def _far_reference(q_seq, q_xyz, c_seq, c_xyz, d_min, distinct):
    out = np.zeros((len(q_seq), len(c_seq)), bool)
    for b in range(len(q_seq)):
        for c in range(len(c_seq)):
            qs = [k for k in range(q_seq.shape[1]) if q_seq[b, k] >= 0]
            cs = [k for k in range(c_seq.shape[1]) if c_seq[c, k] >= 0]
            ok = bool(qs and cs)
            for i in qs:
                for j in cs:
                    if q_seq[b, i] == c_seq[c, j]:
                        ok &= float(np.linalg.norm(q_xyz[b, i] - c_xyz[c, j])) > d_min
                    else:
                        ok &= distinct
            out[b, c] = ok
    return out


@pytest.mark.parametrize("distinct", [False, True])
def test_far_matrix_matches_the_rule_piece_by_piece(distinct):
    rng = np.random.default_rng(4)
    q_seq = rng.integers(-1, 3, (7, 3))
    q_seq[:, 0] = rng.integers(0, 3, 7)  # every item has at least its first piece
    c_seq = rng.integers(-1, 3, (9, 2))
    c_seq[3] = -1  # a cloud without pieces is never far
    q_xyz, c_xyz = rng.uniform(0, 60, (7, 3, 3)), rng.uniform(0, 60, (9, 2, 3))
    got = far_matrix(*(torch.from_numpy(a) for a in (q_seq, q_xyz, c_seq, c_xyz)), 20.0, distinct).numpy()
    np.testing.assert_array_equal(got, _far_reference(q_seq, q_xyz, c_seq, c_xyz, 20.0, distinct))
    assert not got[:, 3].any()


def _spliced_batch():
    """Item 0 is spliced from a frame at x=0 and one at x=100 (sequence 0); item 1 is one frame at x=95,
    item 2 one frame at x=50, item 3 one frame of sequence 1."""
    seq = torch.tensor([[0, 0], [0, -1], [0, -1], [1, -1]])
    xyz = torch.zeros(4, 2, 3)
    xyz[0, 0, 0], xyz[0, 1, 0], xyz[1, 0, 0], xyz[2, 0, 0] = 0.0, 100.0, 95.0, 50.0
    return {
        "piece_seq_id": seq,
        "piece_xyz": xyz,
        "xyz_t1": xyz[:, 0],
        "xyz_t2": xyz[:, 0],
        "xyz_t3": torch.tensor([[60.0, 0, 0], [30.0, 0, 0], [10.0, 0, 0], [200.0, 0, 0]]),
        "seq": ["00", "00", "00", "01"],
    }


def test_a_spliced_cloud_is_far_only_if_every_piece_is_far():
    batch = _spliced_batch()
    far = _batch_far_clouds(batch, 4, 4, 20.0, "cpu", distinct_sequences=True).numpy()
    # item 1's cloud (x=95) lies 5 m from item 0's second piece: not far from image 0, although the
    # first piece (the item's xyz_t1) is 95 m away
    assert not far[0, 1] and not far[1, 0]
    assert far[0, 2] and far[2, 0]  # x=50 is 50 m from both pieces
    assert far[0, 3] and far[3, 0]  # another town (distinct sequences)
    far_nd = _batch_far_clouds(batch, 4, 4, 20.0, "cpu", distinct_sequences=False).numpy()
    assert not far_nd[0, 3]  # unknown without distinct sequences
    # with the far clouds t3 too: t3 of item 1 (x=30) is 30 m from image 0's first piece, 70 m from its second
    far8 = _batch_far_clouds(batch, 4, 8, 20.0, "cpu", distinct_sequences=True).numpy()
    assert far8[0, 5] and not far8[2, 5]  # image 2 (x=50) is 20 m from x=30: not beyond τd-


def _cfg(**kw):
    base = dict(n_s=32, view_stride=30, include_self=True, seed=3)
    base.update(kw)
    return TrainConfig(**base)


def _plain_view_sim(store, t1, t2, roll, mirrored, L=200, step=30):
    g = zarr.open_group(str(store), mode="r")["kitti/00"] if "kitti" in zarr.open_group(str(store), mode="r") else None
    g = g if g is not None else zarr.open_group(str(store), mode="r")["00"]
    pairs = np.asarray(g["pairs"][:])
    rows = np.flatnonzero((pairs[:, 0] == t1) & (pairs[:, 1] == t2))
    if len(rows) == 0:
        return None
    vis = np.asarray(g["visible_columns"][int(rows[0])], np.float64)
    if mirrored:
        vis = vis[::-1]
    cam = float(g["camera_points"][t1])
    w = len(vis)
    sim = np.array([sum(vis[(j * step + c) % w] for c in range(L)) / cam if cam else 0.0 for j in range(w // step)])
    return np.roll(sim, roll)


def test_memory_labels_equal_the_stores(prep_store):
    ds = XModalDataset(prep_store, _cfg(yaw_roll=True))
    n_v = ds.num_views
    mem = CloudMemory(size=12, k=5, dataset=ds, far_distance=20.0, view_thresholds=(TAU_POS, TAU_NEG), distinct=False)
    items = [ds[i] for i in range(0, len(ds), max(1, len(ds) // 16))][:16]
    stack = {k: torch.stack([it[k] for it in items]) for k in items[0] if torch.is_tensor(items[0][k])}
    mem.push(
        torch.randn(len(items), n_v, 8),
        stack["piece_seq_id"],
        stack["piece_t"],
        stack["piece_xyz"],
        stack["roll_pos"],
        stack["mirrored"],
    )
    assert len(mem) == 12  # a FIFO: the first four were pushed out
    query = {k: v[:6] for k, v in stack.items()}
    pos, neg = mem.labels(query)
    kept = list(range(4, 16))
    slots = [(i % 12) for i in kept]
    near_seen = 0
    for b in range(6):
        t1 = int(query["piece_t"][b, 0])
        for i, slot in zip(kept, slots):
            t2 = int(stack["piece_t"][i, 0])
            d = float(np.linalg.norm(stack["piece_xyz"][b, 0] - stack["piece_xyz"][i, 0]))
            if d > 20.0:
                assert neg[b, slot].all() and not pos[b, slot].any()
                continue
            sim = _plain_view_sim(prep_store, t1, t2, int(stack["roll_pos"][i]), False)
            if sim is None:
                assert not (pos[b, slot].any() or neg[b, slot].any())
                continue
            near_seen += 1
            np.testing.assert_array_equal(pos[b, slot], sim >= TAU_POS)
            np.testing.assert_array_equal(neg[b, slot], sim <= TAU_NEG)
    assert near_seen >= 3


def test_memory_candidates_are_the_hardest_labelled_views():
    class _NoPairs:
        def pair_view_sim(self, *a):
            return None

    mem = CloudMemory(size=4, k=3, dataset=_NoPairs(), far_distance=20.0, view_thresholds=(0.6, 0.2), distinct=True)
    views = torch.nn.functional.normalize(torch.randn(4, 5, 6, generator=torch.Generator().manual_seed(0)), dim=-1)
    seq = torch.tensor([[1], [0], [1], [2]])
    mem.push(
        views, seq, torch.tensor([[0], [1], [2], [3]]), torch.zeros(4, 1, 3), torch.zeros(4), torch.zeros(4, dtype=bool)
    )
    img = torch.nn.functional.normalize(torch.randn(1, 6, generator=torch.Generator().manual_seed(1)), dim=-1)
    batch = {
        "piece_seq_id": torch.tensor([[0]]),
        "piece_xyz": torch.zeros(1, 1, 3),
        "piece_t": torch.tensor([[9]]),
        "mirrored": torch.tensor([False]),
    }
    dist, pos, neg = mem.candidates(img, batch)
    # clouds of sequences 1 and 2 are far (distinct towns); cloud 1 (sequence 0, same spot) has no stored pair
    d_all = torch.cdist(img, views[[0, 2, 3]].flatten(0, 1))[0]
    np.testing.assert_allclose(dist[0, :3].numpy(), d_all.sort().values[:3].numpy(), rtol=1e-5)
    assert neg[0, :3].all() and not pos.any() and not neg[0, 3:].any()
    # they enter the view term: its loss changes, and the gradient reaches the image only
    out_img = {"global": img.clone().requires_grad_(True)}
    out_pos = {"views": views[:1].clone().requires_grad_(True)}
    b = {"view_sim": torch.tensor([[0.9, 0.1, 0.1, 0.1, 0.1]])}
    cfg = ModelConfig()
    plain = view_loss(out_img, out_pos, None, b, cfg)
    with_mem = view_loss(out_img, out_pos, None, b, cfg, mem.candidates(out_img["global"], batch))
    assert float(with_mem.detach()) != pytest.approx(float(plain.detach()))
    with_mem.backward()
    assert out_img["global"].grad is not None and mem.views.grad is None


def test_spliced_items_carry_their_pieces(prep_store):
    ds = XModalDataset(prep_store, _cfg(splice=1.0, splice_pieces=2))
    seen = 0
    for index in range(len(ds)):
        plan = ds.splice_plan(index)
        if plan is None:
            continue
        item = ds[index]
        (s0, f0), (s1, f1) = plan[0]
        assert item["piece_t"].tolist() == [f0, f1] and item["piece_seq_id"].tolist() == [s0, s1]
        np.testing.assert_allclose(item["piece_xyz"][1].numpy(), ds._index[s1].positions[f1], rtol=1e-6)
        # the far cloud lies beyond τd- from every piece of the sequence, wherever such a cloud exists
        pos = ds._index[0].positions
        far_all = (np.linalg.norm(pos[:, None] - pos[[f0, f1]][None], axis=-1) > 20.0).all(1) & ds._index[0].frame_ok
        t3 = int(item["t3"])
        if far_all.any():
            assert far_all[t3]
        else:
            assert np.linalg.norm(pos[t3] - pos[f0]) > 20.0  # the first piece's own far cloud
        seen += 1
    assert seen >= 3, seen


def test_a_spliced_items_far_cloud_is_redrawn_away_from_every_piece():
    from types import SimpleNamespace

    # frames along a line 5 m apart: pieces at 0 m and 50 m; only frames beyond 70 m are far from both
    positions = np.stack([np.arange(30) * 5.0, np.zeros(30), np.zeros(30)], 1)
    fake = SimpleNamespace(
        _index=[SimpleNamespace(positions=positions, frame_ok=np.ones(30, bool))],
        config=SimpleNamespace(far_distance=20.0, seed=0),
        epoch=0,
    )
    pieces = [(0, 0), (0, 10)]
    for index in range(20):
        t3 = XModalDataset._far_from_pieces(fake, index, 0, 9, pieces)  # frame 9 (45 m) is far from piece 0 only
        assert t3 >= 15
    assert XModalDataset._far_from_pieces(fake, 0, 0, 20, pieces) == 20  # already far from both: kept
    assert XModalDataset._far_from_pieces(fake, 0, 0, 9, [(0, 0), (1, 3)]) == 9  # another sequence's piece


def _rank_clouds(rank: int, width: int) -> dict[str, torch.Tensor]:
    """Two clouds of one rank, ``width`` pieces each (the first piece at x = 100·rank, 0 m or 50 m on)."""
    g = torch.Generator().manual_seed(rank)
    seq = torch.full((2, width), -1, dtype=torch.long)
    seq[:, 0] = rank
    xyz = torch.zeros(2, width, 3, dtype=torch.float64)
    xyz[:, 0, 0] = torch.tensor([100.0 * rank, 100.0 * rank + 50.0])
    return {
        "views": torch.nn.functional.normalize(torch.randn(2, 5, 6, generator=g), dim=-1),
        "seq": seq,
        "t": torch.where(seq >= 0, torch.tensor([[3], [4]]), -1),
        "xyz": xyz,
        "roll": torch.tensor([rank, 0]),
        "mirrored": torch.tensor([False, bool(rank)]),
    }


def test_peer_clouds_are_the_other_ranks_clouds_labelled_as_the_memory_labels_them():
    from kitti_xmodal.train.peers import Candidates, PeerClouds, gather_clouds

    # three ranks whose batches splice differently (1, 2 and 1 pieces), seen from rank 1
    ranks = [_rank_clouds(0, 1), _rank_clouds(1, 2), _rank_clouds(2, 1)]

    # all_gather stood in by threads, one a rank: each deposits its tensor, then reads everyone's
    slots, barrier, results = [None] * 3, threading.Barrier(3), [None] * 3

    def gather_of(rank):
        def gather(t):
            slots[rank] = t.clone()
            barrier.wait()
            out = [x.clone() for x in slots]
            barrier.wait()
            return out

        return gather

    def run(rank):
        results[rank] = gather_clouds(ranks[rank], gather=gather_of(rank), rank=rank)

    threads = [threading.Thread(target=run, args=(r,)) for r in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    got = results[1]
    assert got["views"].shape == (4, 5, 6) and got["seq"].shape == (4, 2)
    torch.testing.assert_close(got["views"], torch.cat([ranks[0]["views"], ranks[2]["views"]]))
    assert got["seq"].tolist() == [[0, -1], [0, -1], [2, -1], [2, -1]]  # padded to rank 1's two pieces
    assert got["t"].tolist() == [[3, -1], [4, -1], [3, -1], [4, -1]]
    assert got["mirrored"].tolist() == [False, False, False, True] and got["mirrored"].dtype == torch.bool
    assert got["roll"].tolist() == [0, 0, 2, 0]
    assert results[0]["views"].shape[0] == 4 and results[0]["seq"].shape == (4, 2)  # every rank pads alike

    class _NoPairs:
        def pair_view_sim(self, *a):
            return None

    peers = PeerClouds(_NoPairs(), far_distance=20.0, view_thresholds=(0.6, 0.2), distinct=True)
    assert peers.candidates(torch.zeros(1, 6), {}) is None  # nothing before the first step
    peers.refill(got)
    # an image of sequence 0 at x = 45: rank 0's first cloud (x = 0) is far, its second (x = 50)
    # is near and has no stored pair (no label), rank 2's clouds are another town (far)
    img = torch.nn.functional.normalize(torch.randn(1, 6, generator=torch.Generator().manual_seed(9)), dim=-1)
    batch = {
        "piece_seq_id": torch.tensor([[0]]),
        "piece_xyz": torch.tensor([[[45.0, 0.0, 0.0]]]),
        "piece_t": torch.tensor([[7]]),
        "mirrored": torch.tensor([False]),
    }
    dist, pos, neg = peers.candidates(img, batch)
    far_views = torch.cat([got["views"][0], got["views"][2], got["views"][3]])  # 15 views, every one negative
    assert not pos.any() and int(neg.sum()) == 15
    np.testing.assert_allclose(np.sort(dist[neg].numpy()), np.sort(torch.cdist(img, far_views)[0].numpy()), rtol=1e-5)
    # with the memory beside it, both sources' candidates go into the loss side by side
    both = Candidates(None, peers, peers).candidates(img, batch)
    assert both[0].shape[1] == 2 * dist.shape[1] and int(both[2].sum()) == 30


def _gather_grad_rank(rank: int, init: str, out: str) -> None:
    import torch.distributed as dist

    from kitti_xmodal.train.peers import gather_clouds

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        w = torch.tensor([1.0 + rank, 2.0 - rank], requires_grad=True)
        mine = _rank_clouds(rank, 1)
        mine["views"] = (mine["views"] * w[:, None, None]).requires_grad_(True)  # (2, 5, 6), depends on w
        group = dist.new_group(backend="gloo")
        peers = gather_clouds(mine, group=group)
        # each rank's loss: its weights 3 + rank times the sum of the other rank's views
        ((3.0 + rank) * peers["views"].sum()).backward()
        torch.save({"grad": w.grad, "views": peers["views"].detach()}, f"{out}/{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_peer_views_gathered_with_gradients_send_each_process_the_other_losses_gradient(tmp_path):
    """Two gloo processes: rank r's views v_r = w_r · base_r enter only the other rank's loss,
    (3 + s) · Σ v_r for s ≠ r, so dL/dw_r = (3 + s) · Σ base_r (row by row), and nothing else."""
    import torch.multiprocessing as mp

    init = f"file://{tmp_path / 'rendezvous'}"
    mp.spawn(_gather_grad_rank, args=(init, str(tmp_path)), nprocs=2, join=True)
    for rank in (0, 1):
        got = torch.load(tmp_path / f"{rank}.pt")
        other = 1 - rank
        base = _rank_clouds(rank, 1)["views"]
        torch.testing.assert_close(got["grad"], (3.0 + other) * base.sum((1, 2)))
        w_other = torch.tensor([1.0 + other, 2.0 - other])
        torch.testing.assert_close(got["views"], _rank_clouds(other, 1)["views"] * w_other[:, None, None])
