"""Labels against clouds outside an item's own pair: pieces of spliced items, and the cloud memory.

References are plain loops over the rule as docs/training.md states it, and the store's arrays
read with zarr directly (not through the Dataset).
"""

from __future__ import annotations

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
