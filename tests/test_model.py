"""XModalNet: presets, shapes, gradient flow, xNetVLAD's two multi-view paths, ablation switches, yaw rolls."""

import dataclasses

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from kitti_xmodal.model import ModelConfig, XModalNet, build_model, view_roll_change
from kitti_xmodal.model.cnn import ConvBlock
from kitti_xmodal.model.vmamba import SS2D, cross_merge, cross_scan
from kitti_xmodal.model.xnetvlad import XNetVLAD
from kitti_xmodal.train.losses import joint_loss

TINY = ModelConfig.preset("tiny")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _model(overrides=(), seed=0) -> XModalNet:
    torch.manual_seed(seed)
    return build_model(TINY.with_overrides(list(overrides)))


def _inputs(cfg, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(b, 3, *cfg.image_size, generator=g)
    rng = torch.rand(b, 1, *cfg.range_size, generator=g) * 60
    rng[rng < 8] = 0  # about 13 % empty pixels
    return image, rng


def _n_params(cfg) -> int:
    return sum(p.numel() for p in build_model(cfg).parameters())


def test_presets_build_with_the_paper_sizes():
    paper = ModelConfig.preset("paper")
    assert (paper.image_size, paper.range_size, paper.d_f, paper.clusters, paper.d_g) == (
        (120, 600),
        (48, 900),
        64,
        48,
        256,
    )
    with pytest.raises(ValueError, match="unknown model preset"):
        ModelConfig.preset("huge")


@pytest.mark.parametrize(
    "preset,backbone,count",
    [
        ("paper", "vmamba", 53_977_648),
        ("paper", "cnn", 81_617_584),
        ("tiny", "vmamba", 480_888),
        ("tiny", "cnn", 583_608),
    ],
)
def test_parameter_count_per_preset(preset, backbone, count):
    # Exact, so that any change to the architecture shows up here and in docs/paper-notes.md.
    assert _n_params(ModelConfig.preset(preset).with_overrides([f"backbone={backbone}"])) == count


def test_paper_count_differs_from_the_paper_only_by_the_range_strides():
    """With the image pyramid's isotropic strides the range pyramid gives the paper's 50.8 M.

    A strided conv with stride s has a 2s-1 kernel (3 where s = 1), so the anisotropic range
    strides widen three downsampling kernels; the closed-form difference is their extra weights.
    """
    paper = ModelConfig.preset("paper")
    # 896 columns: divisible by the isotropic width strides' product (32); the count does not
    # depend on the input size.
    iso = dataclasses.replace(paper, range_size=(48, 896), range_strides=paper.image_strides)
    assert _n_params(iso) == 50_770_480

    def kernel(s):
        return (2 * s - 1) if s > 1 else 3

    extra = 0
    for i in range(1, len(paper.dims)):
        (ah, aw), (ih, iw) = paper.range_strides[i], paper.image_strides[i]
        extra += paper.dims[i - 1] * paper.dims[i] * (kernel(ah) * kernel(aw) - kernel(ih) * kernel(iw))
    # The stems agree too: (4, 2) and (4, 4) both start with a stride-2 conv and end with a 3x3 kernel.
    assert extra == 3_207_168
    assert _n_params(paper) - _n_params(iso) == extra


def test_config_round_trips_and_overrides():
    cfg = TINY.with_overrides(["backbone=cnn", "dims=[8,16,24,32]", "loss_scene=false", "pixel_radii=[1.5,6]"])
    assert cfg.dims == (8, 16, 24, 32) and cfg.backbone == "cnn" and not cfg.loss_scene and cfg.pixel_radii == (1.5, 6)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    hash(cfg)
    with pytest.raises(ValueError):
        TINY.with_overrides(["nonsense=1"])
    with pytest.raises(ValueError, match="divisible"):
        TINY.with_overrides(["range_size=[24,448]"])
    assert TINY.view_geometry(200, 30) == (100, 15)
    with pytest.raises(ValueError, match="do not scale"):
        TINY.view_geometry(201, 30)


def test_encoder_shapes_and_unit_norms():
    model = _model(["head_grid=pixel"]).eval()  # the stem grid's shapes: tests/test_head_grid.py
    image, rng = _inputs(TINY)
    with torch.no_grad():
        out_i = model.encode_image(image)
        out_r = model.encode_range(rng, 200, 10)
        out_r30 = model.encode_range(rng, 200, 30)
    assert out_i["feat"].shape == (2, TINY.d_f, *TINY.image_size) and out_i["global"].shape == (2, TINY.d_g)
    assert out_r["feat"].shape == (2, TINY.d_f, *TINY.range_size)
    assert out_r["views"].shape == (2, 90, TINY.d_g) and out_r30["views"].shape == (2, 30, TINY.d_g)
    for t, dim in [(out_i["feat"], 1), (out_i["global"], -1), (out_r["feat"], 1), (out_r["views"], -1)]:
        torch.testing.assert_close(t.norm(dim=dim), torch.ones_like(t.norm(dim=dim)))
    # Views at stride 10 include those at stride 30 (view 3j at stride 10 starts where view j does at 30).
    torch.testing.assert_close(out_r["views"][:, ::3], out_r30["views"], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="columns wide"):
        model.encode_range(rng[..., :300], 200, 30)


def _batch(cfg, b, n_s, seed):
    g = torch.Generator().manual_seed(seed)
    image, rng = _inputs(cfg, b, seed)
    _, far = _inputs(cfg, b, seed + 1)
    return dict(
        image=image,
        range_pos=rng,
        range_neg=far,
        view_sim=torch.rand(b, 90, generator=g),
        corr_image_uv=torch.rand(b, n_s, 2, generator=g) * torch.tensor([599.0, 119.0]),
        corr_range_rc=(torch.rand(b, n_s, 2, generator=g) * torch.tensor([48.0, 900.0])).long(),
        corr_valid=torch.rand(b, n_s, generator=g) > 0.1,
    )


@pytest.mark.parametrize("backbone,head_grid", [("vmamba", "stem"), ("cnn", "stem"), ("vmamba", "pixel")])
def test_every_parameter_receives_gradient(backbone, head_grid):
    model = _model([f"backbone={backbone}", f"head_grid={head_grid}"])
    batch = _batch(TINY, 2, 128, seed=1)
    out = joint_loss(
        model.encode_image(batch["image"]),
        model.encode_range(batch["range_pos"], 200, 10),
        model.encode_range(batch["range_neg"], 200, 10),
        batch,
        model.cfg,
    )
    out["total"].backward()
    dead = [
        n
        for n, p in model.named_parameters()
        if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().max() == 0
    ]
    assert not dead, dead


def _features(b, d, h, w, seed):
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(b, d, h, w, generator=g, dtype=torch.float64), dim=1)


@pytest.mark.parametrize("geo", [True, False])
@pytest.mark.parametrize("w,width,stride", [(90, 40, 10), (90, 40, 7), (60, 60, 20), (45, 23, 1)])
def test_efficient_views_equal_crop_per_view(geo, w, width, stride):
    torch.manual_seed(0)
    head = XNetVLAD(8, 5, 16, 32, geo=geo, geo_channels=6, geo_kernel=3, geo_layers=2, geo_bins=3).double()
    f = _features(2, 8, 6, w, seed=w + stride)
    fast, naive = head.views(f, width, stride), head.views_naive(f, width, stride)
    assert fast.shape == (2, w // stride, 16)
    torch.testing.assert_close(fast, naive, rtol=1e-10, atol=1e-10)
    # Gradients agree too: training uses the efficient path in place of the naive one.
    gf = torch.autograd.grad(fast.square().sum(), list(head.parameters()))
    gn = torch.autograd.grad(naive.square().sum(), list(head.parameters()))
    for a, e in zip(gf, gn):
        torch.testing.assert_close(a, e, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("head_grid", ["pixel", "stem"])
def test_efficient_views_equal_crop_per_view_in_float32_model(head_grid):
    model = _model([f"head_grid={head_grid}"]).eval()
    _, rng = _inputs(TINY)
    with torch.no_grad():
        fast = model.encode_range(rng, 200, 10)["views"]
        model.cfg = model.cfg.with_overrides(["efficient_views=false"])
        naive = model.encode_range(rng, 200, 10)["views"]
    torch.testing.assert_close(fast, naive, rtol=1e-5, atol=2e-6)


def test_vlad_residuals_follow_eq3():
    """With the MLP and the conv branch removed, the descriptor is the normalised Eq. 3 residual sum."""
    torch.manual_seed(0)
    head = XNetVLAD(4, 3, 12, 8, geo=False).double()
    head.mlp = nn.Identity()
    f = _features(1, 4, 3, 5, seed=2)
    gamma = torch.softmax(torch.einsum("kd,bdhw->bkhw", head.assign.weight, f) + head.assign.bias[:, None, None], 1)
    expect = torch.zeros(3, 4, dtype=torch.float64)
    for k in range(3):
        for i in range(3):
            for j in range(5):
                expect[k] += gamma[0, k, i, j] * (f[0, :, i, j] - head.centroids[k])
    expect = F.normalize(F.normalize(expect, dim=1).flatten(), dim=0)
    torch.testing.assert_close(head(f)[0], expect)


def test_cross_scan_orders_and_merge_inverts_them():
    x = torch.arange(6.0).view(1, 1, 2, 3)
    xs = cross_scan(x)[0, :, 0]
    assert xs.tolist() == [[0, 1, 2, 3, 4, 5], [0, 3, 1, 4, 2, 5], [5, 4, 3, 2, 1, 0], [5, 2, 4, 1, 3, 0]]
    torch.testing.assert_close(cross_merge(cross_scan(x), 2, 3), 4 * x)


def test_ablation_switches_change_the_architecture():
    base = _model()
    assert any(isinstance(m, SS2D) for m in base.modules()) and not any(
        isinstance(m, ConvBlock) for m in base.modules()
    )
    cnn = _model(["backbone=cnn"])
    assert any(isinstance(m, ConvBlock) for m in cnn.modules()) and not any(isinstance(m, SS2D) for m in cnn.modules())
    nogeo = _model(["geo_compensation=false"])
    assert nogeo.range_vlad.geo is None and base.range_vlad.geo is not None
    assert nogeo.range_vlad.mlp[0].in_features == TINY.clusters * TINY.d_f
    assert base.range_vlad.mlp[0].in_features == TINY.clusters * TINY.d_f + TINY.geo_bins * TINY.geo_channels
    flat = _model(["circular_range=false"])
    assert all(not getattr(m, "circular", False) for m in flat.range_backbone.modules())
    assert any(getattr(m, "circular", False) for m in base.range_backbone.modules())
    assert all(not getattr(m, "circular", False) for m in base.image_backbone.modules())


def test_efficient_switch_selects_the_crop_path(monkeypatch):
    model = _model(["efficient_views=false"]).eval()
    called = []
    monkeypatch.setattr(XNetVLAD, "views", lambda *a: called.append("views"))
    _, rng = _inputs(TINY, b=1)
    with torch.no_grad():
        model.encode_range(rng, 200, 30)
    assert not called  # the naive path never touches the windowed sums


def test_cnn_with_circular_padding_is_exactly_yaw_equivariant_and_vmamba_is_measured():
    _, rng = _inputs(TINY, b=1)
    cnn = view_roll_change(_model(["backbone=cnn"]).eval(), rng, 200, 30, shifts=(1, 7))
    on_pixels = view_roll_change(_model(["backbone=cnn", "head_grid=pixel"]).eval(), rng, 200, 30, shifts=(1, 7))
    assert on_pixels["max"] < 1e-5  # the head on either grid (tiny's default is the stem grid)
    flat = view_roll_change(_model(["backbone=cnn", "circular_range=false"]).eval(), rng, 200, 30, shifts=(1, 7))
    assert cnn["max"] < 1e-5  # every layer commutes with a roll by whole view strides
    assert flat["mean"] > 100 * cnn["max"]  # zero padding at the seam breaks it
    vm = view_roll_change(_model().eval(), rng, 200, 30, shifts=(1,))
    assert vm["mean"] >= 0 and vm["between_views"] > 0  # the scans start at column 0: only approximate (reported)


def test_unit_channels_is_f_normalize():
    from kitti_xmodal.model.net import unit_channels

    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 5, 3, 4, generator=g, dtype=torch.float64)
    x[0, :, 1, 2] = 0.0  # a zero feature stays zero, as with F.normalize's eps
    x[1, :, 0, 0] = 1e-15
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    ya, yb = unit_channels(a), F.normalize(b, dim=1)
    torch.testing.assert_close(ya, yb, rtol=1e-12, atol=1e-12)
    norms = ya.norm(dim=1)
    assert torch.all(norms[0, 1, 2] == 0) and torch.allclose(norms[1, 1:], torch.ones_like(norms[1, 1:]))
    w = torch.randn(x.shape, generator=g, dtype=torch.float64)
    (ya * w).sum().backward()
    (yb * w).sum().backward()
    keep = (
        x.norm(dim=1, keepdim=True).expand_as(x) > 1e-12
    )  # below eps both scale by 1/eps; their gradients differ there
    torch.testing.assert_close(a.grad[keep], b.grad[keep], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "shape,size,circular",
    [
        ((2, 3, 15, 75), (60, 300), False),
        ((2, 3, 12, 90), (24, 450), True),
        ((1, 2, 3, 5), (7, 11), False),
        ((1, 2, 3, 5), (9, 15), True),
    ],
)
def test_upsample_matrices_equal_the_interpolation(shape, size, circular):
    from kitti_xmodal.model.vmamba import interpolate_bilinear, upsample

    g = torch.Generator().manual_seed(5)
    x = torch.randn(shape, generator=g, dtype=torch.float64)
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    ya, yb = upsample(a, size, circular), interpolate_bilinear(b, size, circular)
    torch.testing.assert_close(ya, yb, rtol=1e-12, atol=1e-12)
    w = torch.randn(ya.shape, generator=g, dtype=torch.float64)
    (ya * w).sum().backward()
    (yb * w).sum().backward()
    torch.testing.assert_close(a.grad, b.grad, rtol=1e-12, atol=1e-12)
    if circular:  # a roll by one coarse column is a roll by one factor's worth of fine ones
        f = size[1] // shape[-1]
        torch.testing.assert_close(upsample(torch.roll(x, 1, -1), size, True), torch.roll(ya.detach(), f, -1))
