"""The joint circle loss against plain per-anchor loops of Eq. 10-15."""

import math

import pytest
import torch
import torch.nn.functional as F

from kitti_xmodal.model import ModelConfig
from kitti_xmodal.train.losses import circle_loss, joint_loss, sample_features

CFG = ModelConfig.preset("tiny")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def circle_loop(dist, pos, neg, mp, mn, lam):
    """Eq. 10 anchor by anchor; the mean over anchors that have both a positive and a negative."""
    losses = []
    for a in range(dist.shape[0]):
        sp = sn = 0.0
        has_p = has_n = False
        for m in range(dist.shape[1]):
            d = dist[a, m]
            if pos[a, m]:
                theta = lam * max(d.item() - mp, 0.0)  # adaptive weight: a constant
                sp = sp + torch.exp(theta * (d - mp))
                has_p = True
            if neg[a, m]:
                theta = lam * max(mn - d.item(), 0.0)
                sn = sn + torch.exp(theta * (mn - d))
                has_n = True
        if has_p and has_n:
            losses.append(torch.log(1 + sp * sn))
    return torch.stack(losses).mean() if losses else torch.zeros((), dtype=dist.dtype)


def test_circle_loss_matches_loop_value_and_gradient():
    g = torch.Generator().manual_seed(0)
    dist = (torch.rand(7, 11, generator=g, dtype=torch.float64) * 2).requires_grad_()
    pos = torch.rand(7, 11, generator=g) < 0.3
    neg = ~pos & (torch.rand(7, 11, generator=g) < 0.7)
    pos[0] = False  # an anchor without positives
    neg[1] = False  # and one without negatives
    loss, valid = circle_loss(dist, pos, neg, 0.1, 1.4, 10.0)
    assert valid.tolist()[:2] == [False, False] and (loss[~valid] == 0).all()
    got = loss[valid].mean()
    expect = circle_loop(dist, pos, neg, 0.1, 1.4, 10.0)
    torch.testing.assert_close(got, expect)
    torch.testing.assert_close(torch.autograd.grad(got, dist)[0], torch.autograd.grad(expect, dist)[0])


def test_circle_loss_is_finite_with_large_scale_and_empty_rows():
    dist = torch.tensor([[0.0, 2.0], [1.0, 1.0]], requires_grad=True)
    loss, valid = circle_loss(
        dist,
        torch.tensor([[True, False], [False, False]]),
        torch.tensor([[False, True], [False, True]]),
        0.1,
        1.4,
        256.0,
    )
    loss.sum().backward()
    assert torch.isfinite(dist.grad).all() and valid.tolist() == [True, False]


def test_sample_features_rescales_store_pixels():
    # A map whose value is its own column (and row) coordinate at half the store resolution.
    h, w = 6, 10
    ramp = torch.stack(
        torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")[::-1]
    )[None]
    xy = torch.tensor([[[3.0, 4.0], [8.5, 2.0], [11.0, 7.0]]], dtype=torch.float64)  # store px at (12, 20)
    got = sample_features(ramp, xy, (12, 20))[0]
    expect = (xy[0] + 0.5) / 2 - 0.5  # pixel centres at integers in both resolutions
    torch.testing.assert_close(got, expect)


def _outputs(b, n_s, n_v, seed, h=24, w=90, hi=30, wi=60, c=8, dg=6):
    g = torch.Generator().manual_seed(seed)
    unit = lambda *s: F.normalize(
        torch.randn(*s, generator=g, dtype=torch.float64), dim=1 if len(s) == 4 else -1
    ).requires_grad_()
    out_img = {"feat": unit(b, c, hi, wi), "global": unit(b, dg)}
    out_pos = {"feat": unit(b, c, h, w), "views": unit(b, n_v, dg)}
    out_neg = {"feat": unit(b, c, h, w), "views": unit(b, n_v, dg)}
    # Integer pixels at the feature maps' own resolution, a few on top of each other to make positives.
    uv = torch.stack(
        [torch.randint(0, wi, (b, n_s), generator=g), torch.randint(0, hi, (b, n_s), generator=g)], -1
    ).double()
    uv[:, 1::4] = uv[:, ::4][:, : uv[:, 1::4].shape[1]] + torch.tensor([1.0, 1.0], dtype=torch.float64)
    rc = torch.stack([torch.randint(0, h, (b, n_s), generator=g), torch.randint(0, w, (b, n_s), generator=g)], -1)
    range_neg = torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) * 50
    range_neg[range_neg < 20] = 0
    batch = dict(
        corr_image_uv=uv,
        corr_range_rc=rc,
        corr_valid=torch.rand(b, n_s, generator=g) > 0.2,
        view_sim=torch.rand(b, n_v, generator=g, dtype=torch.float64),
        range_neg=range_neg,
    )
    return out_img, out_pos, out_neg, batch


def _cfg(**kw):
    return ModelConfig.preset("tiny").with_overrides(
        [f"{k}={v}" for k, v in kw.items()]
        + ["store_image_size=[30,60]", "store_range_size=[24,90]", "range_size=[24,90]"]
    )


def pixel_loop(out_img, out_pos, out_neg, batch, cfg, scene):
    # Sampled features are renormalised (bilinear sampling mixes unit vectors), so renormalise here too.
    dist = lambda a, b: torch.linalg.vector_norm(F.normalize(a, dim=0) - F.normalize(b, dim=0))
    uv, rc, ok = batch["corr_image_uv"], batch["corr_range_rc"], batch["corr_valid"]
    b, n = ok.shape
    rows = []  # (distances, pos, neg) of each anchor, as a 1 x M problem for circle_loop
    for i in range(b):
        for a in range(n):
            if not ok[i, a]:
                continue
            anchor = out_img["feat"][i, :, int(uv[i, a, 1]), int(uv[i, a, 0])]
            ds, ps, ns = [], [], []
            for m in range(n):
                if not ok[i, m]:
                    continue
                r, c = rc[i, m].tolist()
                px = math.dist(uv[i, a].tolist(), uv[i, m].tolist())
                ds.append(dist(anchor, out_pos["feat"][i, :, r, c]))
                ps.append(px <= cfg.pixel_radii[0])
                ns.append(px > cfg.pixel_radii[1])
                if scene and batch["range_neg"][i, 0, r, c] > 0:
                    ds.append(dist(anchor, out_neg["feat"][i, :, r, c]))
                    ps.append(False)
                    ns.append(True)
            rows.append((torch.stack(ds), ps, ns))
    per_anchor = [
        circle_loop(d[None], torch.tensor([p]), torch.tensor([q]), *cfg.pixel_margins, cfg.loss_scale)
        for d, p, q in rows
        if any(p) and any(q)
    ]
    return torch.stack(per_anchor).mean()


def view_loop(out_img, out_pos, out_neg, batch, cfg, scene):
    per_anchor = []
    for i in range(out_img["global"].shape[0]):
        ds, ps, ns = [], [], []
        for j in range(out_pos["views"].shape[1]):
            s = batch["view_sim"][i, j].item()
            ds.append(torch.linalg.vector_norm(out_img["global"][i] - out_pos["views"][i, j]))
            ps.append(s >= cfg.view_thresholds[0])
            ns.append(s <= cfg.view_thresholds[1])
        if scene:
            for j in range(out_neg["views"].shape[1]):
                ds.append(torch.linalg.vector_norm(out_img["global"][i] - out_neg["views"][i, j]))
                ps.append(False)
                ns.append(True)
        if any(ps) and any(ns):
            per_anchor.append(
                circle_loop(
                    torch.stack(ds)[None], torch.tensor([ps]), torch.tensor([ns]), *cfg.view_margins, cfg.loss_scale
                )
            )
    return torch.stack(per_anchor).mean()


@pytest.mark.parametrize("scene", [True, False])
def test_joint_loss_matches_loops(scene):
    cfg = _cfg(loss_scene=scene, loss_scale=8.0)
    out_img, out_pos, out_neg, batch = _outputs(2, 24, 9, seed=3)
    got = joint_loss(out_img, out_pos, out_neg, batch, cfg)
    pix, view = (
        pixel_loop(out_img, out_pos, out_neg, batch, cfg, scene),
        view_loop(out_img, out_pos, out_neg, batch, cfg, scene),
    )
    torch.testing.assert_close(got["pixel"].double(), pix)
    torch.testing.assert_close(got["view"].double(), view)
    torch.testing.assert_close(got["total"], got["pixel"] + got["view"])
    leaves = [out_img["feat"], out_img["global"], out_pos["feat"], out_pos["views"]]
    g_got = torch.autograd.grad(got["total"], leaves)
    g_exp = torch.autograd.grad(pix + view, leaves)
    for a, e in zip(g_got, g_exp):
        torch.testing.assert_close(a.double(), e, rtol=1e-4, atol=1e-6)


def test_switched_off_terms_are_zero_and_scene_needs_the_far_cloud():
    out_img, out_pos, out_neg, batch = _outputs(2, 16, 9, seed=4)
    no_pixel = joint_loss(out_img, out_pos, out_neg, batch, _cfg(loss_pixel=False))
    assert no_pixel["pixel"].item() == 0 and no_pixel["view"].item() > 0
    torch.testing.assert_close(no_pixel["total"], no_pixel["view"])
    no_view = joint_loss(out_img, out_pos, None, batch, _cfg(loss_view=False, loss_scene=False))
    assert no_view["view"].item() == 0 and no_view["pixel"].item() > 0
    with pytest.raises(ValueError, match="out_neg"):
        joint_loss(out_img, out_pos, None, batch, _cfg())
    with pytest.raises(ValueError, match="view_sim"):
        joint_loss(out_img, out_pos, out_neg, {**batch, "view_sim": batch["view_sim"][:, :5]}, _cfg())


def test_scene_negatives_raise_the_loss():
    # More negatives can only add terms to Σ- in Eq. 10.
    out_img, out_pos, out_neg, batch = _outputs(2, 24, 9, seed=5)
    with_scene = joint_loss(out_img, out_pos, out_neg, batch, _cfg())
    without = joint_loss(out_img, out_pos, out_neg, batch, _cfg(loss_scene=False))
    assert with_scene["view"] > without["view"] and with_scene["pixel"] > without["pixel"]


def view_loop_batch(out_img, out_pos, out_neg, batch, cfg):
    """The view term with the other items' far clouds as extra negatives, anchor by anchor."""
    b = out_img["global"].shape[0]
    clouds = [(j, "t2", out_pos["views"][j]) for j in range(b)] + [(j, "t3", out_neg["views"][j]) for j in range(b)]
    per_anchor = []
    for i in range(b):
        ds, ps, ns = [], [], []
        for j, which, views in clouds:
            same_seq = batch["seq"][i] == batch["seq"][j]
            far = (
                math.dist(batch["xyz_t1"][i].tolist(), batch[f"xyz_{which}"][j].tolist()) > cfg.batch_negative_distance
                and same_seq
            ) or (cfg.loss_distinct_sequences and not same_seq)
            for v in range(views.shape[0]):
                ds.append(torch.linalg.vector_norm(out_img["global"][i] - views[v]))
                if j == i and which == "t2":
                    s = batch["view_sim"][i, v].item()
                    ps.append(s >= cfg.view_thresholds[0])
                    ns.append(s <= cfg.view_thresholds[1])
                else:
                    ps.append(False)
                    ns.append(j == i or far)
        if any(ps) and any(ns):
            per_anchor.append(
                circle_loop(
                    torch.stack(ds)[None], torch.tensor([ps]), torch.tensor([ns]), *cfg.view_margins, cfg.loss_scale
                )
            )
    return torch.stack(per_anchor).mean()


def test_batch_negatives_match_loop_and_need_positions():
    out_img, out_pos, out_neg, batch = _outputs(4, 8, 9, seed=6)
    g = torch.Generator().manual_seed(7)
    # Items 0 and 1 close together (not negatives of each other), 2 and 3 far; item 3 in another sequence.
    batch["xyz_t1"] = torch.tensor([[0.0, 0, 0], [5.0, 0, 0], [100.0, 0, 0], [0.0, 0, 1]], dtype=torch.float64)
    batch["xyz_t2"] = batch["xyz_t1"] + torch.rand(4, 3, generator=g, dtype=torch.float64)
    batch["xyz_t3"] = batch["xyz_t1"] + torch.tensor([[30.0, 0, 0]], dtype=torch.float64)
    batch["seq"] = ["00", "00", "00", "01"]
    cfg = _cfg(loss_batch_negatives=True, loss_scale=8.0)
    got = joint_loss(out_img, out_pos, out_neg, batch, cfg)["view"]
    expect = view_loop_batch(out_img, out_pos, out_neg, batch, cfg)
    torch.testing.assert_close(got.double(), expect)
    leaves = [out_img["global"], out_pos["views"], out_neg["views"]]
    for a, e in zip(torch.autograd.grad(got, leaves), torch.autograd.grad(expect, leaves)):
        torch.testing.assert_close(a.double(), e, rtol=1e-4, atol=1e-6)
    # More negatives only add terms; without positions the loss falls back to the paper's (with a warning).
    assert got > joint_loss(out_img, out_pos, out_neg, batch, _cfg(loss_scale=8.0))["view"]
    plain = {k: v for k, v in batch.items() if not k.startswith("xyz_")}
    with pytest.warns(RuntimeWarning, match="camera positions"):
        import kitti_xmodal.train.losses as losses_mod

        losses_mod._warned = False
        fallback = joint_loss(out_img, out_pos, out_neg, plain, cfg)["view"]
    torch.testing.assert_close(fallback, joint_loss(out_img, out_pos, out_neg, plain, _cfg(loss_scale=8.0))["view"])


def _far(batch, distinct):
    """The (4, 8) far-cloud mask of a 4-item batch (t2 then t3 of each item), τd- = 20 m."""
    from kitti_xmodal.train.losses import _batch_far_clouds

    return _batch_far_clouds(batch, 4, 8, 20.0, "cpu", distinct)


def test_distinct_sequences_make_other_sequences_negatives():
    out_img, out_pos, out_neg, batch = _outputs(4, 8, 9, seed=6)
    # Item 3 lies 1 m from item 0 in its own world frame, but in another sequence (another town).
    batch["xyz_t1"] = torch.tensor([[0.0, 0, 0], [5.0, 0, 0], [100.0, 0, 0], [0.0, 0, 1]], dtype=torch.float64)
    batch["xyz_t2"] = batch["xyz_t1"] + 0.5
    batch["xyz_t3"] = batch["xyz_t1"] + torch.tensor([[30.0, 0, 0]], dtype=torch.float64)
    batch["seq"] = ["00", "00", "00", "01"]
    far = _far(batch, distinct=False)
    assert not far[0, 3] and not far[3, 0] and not far[3, 4 + 0]  # other sequence: no label
    assert far[0, 2] and not far[0, 1]  # same sequence: by distance
    far_d = _far(batch, distinct=True)
    assert far_d[0, 3] and far_d[3, 0] and far_d[3, 1] and far_d[3, 4 + 0]  # other sequence: always far
    assert (far_d[:3, :3] == far[:3, :3]).all() and not far_d[0, 1]  # within a sequence nothing changes
    cfg = _cfg(loss_batch_negatives=True, loss_distinct_sequences=True, loss_scale=8.0)
    got = joint_loss(out_img, out_pos, out_neg, batch, cfg)["view"]
    torch.testing.assert_close(got.double(), view_loop_batch(out_img, out_pos, out_neg, batch, cfg))
    assert got > joint_loss(out_img, out_pos, out_neg, batch, _cfg(loss_batch_negatives=True, loss_scale=8.0))["view"]
