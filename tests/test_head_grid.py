"""`model.head_grid`: xNetVLAD on the stem grid, with the pixel term's features unchanged.

The pixel term must see exactly the features of the full-resolution path (the fused features
upsampled to input pixels, made unit vectors, then sampled at the store's pixels); the views
must stay exact against cropping each view, at the stem grid; views must map to whole stem
columns; old checkpoints keep the pixel grid.
"""

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from kitti_xmodal.model import ModelConfig, build_model
from kitti_xmodal.model.net import unit_channels
from kitti_xmodal.model.vmamba import upsample, upsample_at
from kitti_xmodal.train.losses import joint_loss, pixel_features, sample_features

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = ModelConfig.preset("tiny")  # head_grid "stem" by default


def _pair(cfg, seed=0):
    """Two models with the same weights, xNetVLAD on input pixels and on the stem grid."""
    torch.manual_seed(seed)
    pix = build_model(dataclasses.replace(cfg, head_grid="pixel")).eval()
    stem = build_model(dataclasses.replace(cfg, head_grid="stem")).eval()
    stem.load_state_dict(pix.state_dict())
    return pix, stem


def _range(cfg, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    rng = torch.rand(b, 1, *cfg.range_size, generator=g) * 60
    rng[rng < 8] = 0
    return rng


def _store_points(b, n, size, seed, integer):
    """Store pixels (x, y) over the whole image, the four corners and the two edge columns included."""
    g = torch.Generator().manual_seed(seed)
    h, w = size
    xy = torch.rand(b, n, 2, generator=g, dtype=torch.float64) * torch.tensor([w - 1.0, h - 1.0], dtype=torch.float64)
    xy[:, :6] = torch.tensor([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [0, h // 2], [w - 1, h // 3]])
    return xy.floor() if integer else xy


@pytest.mark.parametrize(
    "stem_shape,net_size,store_size,circular,integer",
    [
        ((2, 5, 15, 75), (60, 300), (120, 600), False, False),  # tiny image: store pixels between net pixels
        ((2, 5, 12, 90), (24, 450), (48, 900), True, True),  # tiny range: the seam wraps in the upsampling
        ((1, 3, 12, 450), (48, 900), (48, 900), True, True),  # paper range: store pixels are net pixels
        ((1, 3, 4, 7), (9, 14), (13, 20), False, False),  # sizes that divide nothing
    ],
)
def test_pixel_features_from_the_stem_grid_equal_upsample_then_sample(
    stem_shape, net_size, store_size, circular, integer
):
    g = torch.Generator().manual_seed(1)
    stem = torch.randn(stem_shape, generator=g, dtype=torch.float64)
    xy = _store_points(stem_shape[0], 40, store_size, seed=2, integer=integer)
    a, b = stem.clone().requires_grad_(), stem.clone().requires_grad_()
    full = sample_features(unit_channels(upsample(a, net_size, circular)), xy, store_size)  # the existing path
    got = pixel_features({"stem_feat": b}, xy, store_size, net_size, circular)
    torch.testing.assert_close(got, full, rtol=1e-12, atol=1e-12)
    w = torch.randn(got.shape, generator=g, dtype=torch.float64)
    (full * w).sum().backward()
    (got * w).sum().backward()
    torch.testing.assert_close(b.grad, a.grad, rtol=1e-10, atol=1e-12)


def test_upsample_at_indexes_the_upsampled_map():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 4, 6, 9, generator=g, dtype=torch.float64)
    for circular in (False, True):
        full = upsample(x, (12, 27), circular)  # (2, 4, 12, 27)
        rows = torch.randint(0, 12, (2, 50), generator=g)
        cols = torch.randint(0, 27, (2, 50), generator=g)
        cols[:, :2] = torch.tensor([0, 26])  # the seam
        expect = torch.stack([full[i][:, rows[i], cols[i]].T for i in range(2)])
        torch.testing.assert_close(upsample_at(x, (12, 27), circular, rows, cols), expect, rtol=1e-12, atol=1e-12)


def _batch(cfg, b, n_s, seed):
    g = torch.Generator().manual_seed(seed)
    (hs, ws), (hr, wr) = cfg.store_image_size, cfg.store_range_size
    rc = torch.stack([torch.randint(0, hr, (b, n_s), generator=g), torch.randint(0, wr, (b, n_s), generator=g)], -1)
    rc[:, :2, 1] = torch.tensor([0, wr - 1])  # both sides of the seam
    uv = torch.rand(b, n_s, 2, generator=g) * torch.tensor([ws - 1.0, hs - 1.0])
    uv[:, 1::4] = uv[:, ::4][:, : uv[:, 1::4].shape[1]] + 1.0  # neighbours, so that positives exist
    return dict(
        image=torch.rand(b, 3, *cfg.image_size, generator=g),
        range_pos=_range(cfg, b, seed),
        range_neg=_range(cfg, b, seed + 1),
        view_sim=torch.rand(b, wr // 10, generator=g),
        corr_image_uv=uv,
        corr_range_rc=rc,
        corr_valid=torch.rand(b, n_s, generator=g) > 0.1,
    )


def test_the_pixel_term_is_the_same_on_either_grid():
    """Same weights: the pixel term (with the scene term's far cloud) is equal, the view term not."""
    pix, stem = _pair(TINY)
    batch = _batch(TINY, 2, 64, seed=4)
    terms = {}
    for name, m in (("pixel", pix), ("stem", stem)):
        with torch.no_grad():
            out = (
                m.encode_image(batch["image"]),
                m.encode_range(batch["range_pos"], 200, 10),
                m.encode_range(batch["range_neg"], 200, 10),
            )
        assert ("feat" in out[0]) == (name == "pixel") and ("stem_feat" in out[1]) == (name == "stem")
        terms[name] = joint_loss(*out, batch, m.cfg)
    torch.testing.assert_close(terms["stem"]["pixel"], terms["pixel"]["pixel"], rtol=1e-5, atol=1e-5)
    assert terms["pixel"]["pixel"] > 0
    assert abs(terms["stem"]["view"] - terms["pixel"]["view"]) > 1e-4  # the head itself does run elsewhere


def test_stem_grid_shapes_and_every_parameter_learns():
    _, stem = _pair(TINY)
    stem.train()
    batch = _batch(TINY, 2, 64, seed=5)
    out_i = stem.encode_image(batch["image"])
    out_r = stem.encode_range(batch["range_pos"], 200, 10)
    assert out_i["stem_feat"].shape == (2, TINY.d_f, 15, 75) and out_i["global"].shape == (2, TINY.d_g)
    assert out_r["stem_feat"].shape == (2, TINY.d_f, 12, 90) and out_r["views"].shape == (2, 90, TINY.d_g)
    with torch.no_grad():  # views at stride 10 include those at stride 30, as on the pixel grid
        torch.testing.assert_close(out_r["views"][:, ::3], stem.encode_range(batch["range_pos"], 200, 30)["views"])
    out_n = stem.encode_range(batch["range_neg"], 200, 10)
    joint_loss(out_i, out_r, out_n, batch, stem.cfg)["total"].backward()
    dead = [n for n, p in stem.named_parameters() if p.grad is None or p.grad.abs().max() == 0]
    assert not dead, dead


def test_efficient_views_equal_cropping_each_view_at_the_stem_grid():
    _, stem = _pair(TINY)
    rng = _range(TINY)
    with torch.no_grad():
        fast = stem.encode_range(rng, 200, 10)["views"]
        # Crop-per-view by hand: view j covers stored columns 10j … 10j+199, stem columns j … j+19 (mod 90).
        grid = unit_channels(stem.range_backbone.fused(stem.range_input(rng)))
        assert grid.shape[-1] == 90
        for j in (0, 41, 75, 89):  # 75 and 89 wrap around the seam
            crop = grid[..., [(j + c) % 90 for c in range(20)]]
            torch.testing.assert_close(fast[:, j], stem.range_vlad(crop), rtol=1e-5, atol=2e-6)


def test_views_must_map_to_whole_stem_columns():
    assert (TINY.head_grid, ModelConfig.preset("paper").head_grid) == ("stem", "pixel")
    stem, pixel = (dataclasses.replace(TINY, head_grid=g) for g in ("stem", "pixel"))
    paper = dataclasses.replace(ModelConfig.preset("paper"), head_grid="stem")
    assert (stem.head_width, paper.head_width, pixel.head_width) == (90, 450, 450)
    assert dataclasses.replace(stem, method="liploc").head_width == 450  # no xNetVLAD: nothing to place
    # Training (Δ 10) and test (Δ 30) strides, and the single-360 baseline's one view, on both presets.
    assert [stem.view_geometry(200, s, grid="head") for s in (10, 30)] == [(20, 1), (20, 3)]
    assert [paper.view_geometry(200, s, grid="head") for s in (10, 30)] == [(100, 5), (100, 15)]
    assert stem.view_geometry(900, 900, grid="head") == (90, 90) and stem.view_geometry(200, 30) == (100, 15)
    for geometry in [(200, 12), (206, 30)]:  # whole columns at the input (450 wide), not at the stem (90)
        assert pixel.view_geometry(*geometry)
        with pytest.raises(ValueError, match="whole columns of the 90-column stem grid.*multiples of 10 stored"):
            stem.view_geometry(*geometry)
    with pytest.raises(ValueError, match="multiples of 2 stored"):
        paper.view_geometry(200, 15)
    with pytest.raises(ValueError, match="head_grid must be one of"):
        TINY.with_overrides(["head_grid=stage1"])


def test_eval_refuses_a_test_stride_off_the_stem_grid(tmp_path):
    from test_eval import _default_sized_store, _save_checkpoint

    from kitti_xmodal.eval import CheckpointMismatchError, EvalConfig, evaluate

    st = _default_sized_store(tmp_path)
    ck = _save_checkpoint(tmp_path / "stem.pt", TINY.with_overrides(["head_grid=stem"]))
    with pytest.raises(CheckpointMismatchError, match="stem grid.*view-stride"):
        evaluate(st, "07", [ck], tmp_path / "ev", EvalConfig(view_stride=12), progress=False)


def test_a_checkpoint_without_the_setting_keeps_the_pixel_grid(tmp_path):
    from kitti_xmodal.train.checkpoint import CKPT_FORMAT, CKPT_VERSION, load_checkpoint

    old = TINY.to_dict()
    del old["head_grid"]  # written before the setting existed
    torch.manual_seed(0)
    ref = build_model(dataclasses.replace(TINY, head_grid="pixel"))
    torch.save(
        {"format": CKPT_FORMAT, "version": CKPT_VERSION, "model_config": old, "model": ref.state_dict(), "step": 1},
        tmp_path / "old.pt",
    )
    model, cfg, _ = load_checkpoint(tmp_path / "old.pt")
    assert cfg.head_grid == "pixel"
    rng = _range(TINY, b=1)
    with torch.no_grad():
        torch.testing.assert_close(
            model.encode_range(rng, 200, 30)["views"], ref.eval().encode_range(rng, 200, 30)["views"]
        )
    stem = TINY.with_overrides(["head_grid=stem"])
    assert ModelConfig.from_dict(stem.to_dict()).head_grid == "stem"  # and a new one records it


def test_pixel_features_keep_the_full_path_for_pixel_outputs():
    g = torch.Generator().manual_seed(6)
    feat = F.normalize(torch.randn(1, 3, 6, 10, generator=g, dtype=torch.float64), dim=1)
    xy = _store_points(1, 10, (12, 20), seed=7, integer=False)
    torch.testing.assert_close(
        pixel_features({"feat": feat}, xy, (12, 20), (6, 10), False), sample_features(feat, xy, (12, 20))
    )


def test_training_refuses_a_stride_off_the_stem_grid_before_the_first_step(tmp_path):
    from test_dataset import make_tiny_store
    from test_train import SMALL

    from kitti_xmodal.train.config import TrainConfig
    from kitti_xmodal.train.loop import train

    store = tmp_path / "s.zarr"
    make_tiny_store(store, n=40, cfg=SMALL, seed=3)
    tc = TrainConfig(steps=1, batch_size=2, n_s=16, view_stride=12)  # 6 input columns, 1.2 stem columns
    with pytest.raises(ValueError, match="stem grid"):
        train(store, tmp_path / "run", TINY, tc, progress=False)
    assert not (tmp_path / "run" / "last.pt").exists()
