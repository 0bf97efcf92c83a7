"""`ModelConfig`: every setting of the dual pyramid, xNetVLAD and the joint loss, in one frozen dataclass.

The loss settings live here too (``loss_*``, ``pixel_*``, ``view_*``), so that one resolved
config, dumped next to a run, says both what was built and how it was trained; `joint_loss`
takes this config. Sizes are (height, width).

Stage strides are per modality. The range pyramid's width strides are chosen so that their
running products (2, 6, 30, 30 for `paper`) divide the test view stride (30 columns): every
convolution then commutes with a yaw roll by k·30 columns (docs/paper-notes.md §10); only the
SSM scans, which start at column 0, do not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from kitti_xmodal.config import Bound, Settings, at_least, check_bounds, non_negative, positive, raise_problems
from kitti_xmodal.errors import ConfigError


def tuplify(v: Any) -> Any:
    """Lists and tuples, nested to any depth, as tuples (JSON and ``--set`` give lists; frozen
    settings and ``random.setstate`` want tuples); anything else as it is."""
    return tuple(tuplify(x) for x in v) if isinstance(v, (list, tuple)) else v


#: Where xNetVLAD runs (`ModelConfig.head_grid`): on input pixels, or on the stem grid.
HEAD_GRIDS = ("pixel", "stem")

#: The methods a ModelConfig can build (`method`): the paper's model and the single-view baseline.
METHODS = ("xmodal", "liploc")


@dataclass(frozen=True)
class ModelConfig(Settings):
    name: str = "paper"
    # Inputs. The data pipeline resizes to these; view widths/strides and correspondences arrive
    # in store units (store_image_size, store_range_size) and are rescaled by the model/loss.
    image_size: tuple = (120, 600)
    range_size: tuple = (48, 900)
    store_image_size: tuple = (120, 600)
    store_range_size: tuple = (48, 900)
    range_scale: float = 50.0  # metres -> network input (range / range_scale, plus a return mask)

    # Backbone: "vmamba" (VSS blocks) or "cnn" (residual conv blocks, Table VI), same pyramid.
    backbone: str = "vmamba"
    dims: tuple = (96, 192, 384, 768)
    depths: tuple = (2, 2, 4, 2)
    image_strides: tuple = ((4, 4), (2, 2), (2, 2), (2, 2))  # stage 0 is the stem
    range_strides: tuple = ((4, 2), (2, 3), (2, 5), (3, 1))
    circular_range: bool = True  # wrap-around padding along the range width
    d_state: int = 1  # VMamba v2 setting; Mamba/VMamba v1 used 16
    ssm_ratio: float = 1.0
    mlp_ratio: float = 4.0
    scan_backend: str = "auto"  # see model/scan.py
    d_fuse: int = 64  # per-stage channels before the multi-scale concatenation

    # xNetVLAD
    d_f: int = 64
    clusters: int = 48
    d_g: int = 256
    mlp_hidden: int = 512
    geo_compensation: bool = True  # Table IV "GEOC"
    geo_channels: int = 64
    geo_kernel: int = 5
    geo_layers: int = 2
    geo_bins: int = 8  # horizontal bins of the conv branch: its output keeps the left-to-right layout
    efficient_views: bool = True  # Table IV "EFFI": windowed column sums; False crops every view
    # Where xNetVLAD runs (`HEAD_GRIDS`): "pixel", on the fused features upsampled to input pixels
    # (the paper's f, H x W x d_f); "stem", on the fused features at the stem grid (stage 0's
    # resolution), with L and Δ scaled to it, skipping the final upsampling. The pixel term's
    # features are the same either way (losses.pixel_features). Missing from a config dict
    # (checkpoints before this setting): "pixel", what those models ran.
    head_grid: str = "pixel"

    # Joint loss (paper Eq. 10-15)
    loss_pixel: bool = True
    loss_view: bool = True
    loss_scene: bool = True  # far cloud t3 as extra negatives of both terms
    loss_scale: float = 24.0  # λ of Eq. 10 (not given by the paper; GeoTransformer's value for these margins)
    pixel_margins: tuple = (0.1, 1.4)  # Δ+, Δ-
    pixel_radii: tuple = (2.0, 8.0)  # store image px: positive within, negative beyond
    view_margins: tuple = (0.4, 1.2)
    view_thresholds: tuple = (0.6, 0.2)  # τs+, τs-
    # Extension (off in `paper`): the other batch items' clouds farther than τd- from an image
    # are extra negatives of its view term (see losses.view_loss); needs camera positions in the batch.
    loss_batch_negatives: bool = False
    batch_negative_distance: float = 20.0  # τd-, metres: keep equal to TrainConfig.far_distance
    # With loss_batch_negatives: every sequence is a different place (synthetic towns of different
    # seeds), so the other sequences' clouds are far negatives too. Off by default and wrong for
    # real KITTI, whose sequences can cross the same streets (and poses of two sequences live in
    # different world frames, so their distance says nothing either way).
    loss_distinct_sequences: bool = False

    # Which method this config builds and trains (`METHODS`): "xmodal", the paper's multi-view
    # model, or "liploc", the single-view LIP-Loc-style baseline of `model/liploc.py`, which
    # uses dims, depths, d_g, range_scale and the two settings below and ignores the rest.
    method: str = "xmodal"
    # liploc: (c0, c1) store range columns of the camera crop (c1 exclusive), recorded from the
    # store when training starts (kitti_xmodal.data.camera_columns); () = not yet known.
    camera_columns: tuple = ()
    infonce_temperature: float = 0.07  # liploc: T of the symmetric InfoNCE (CLIP's initial value)

    def __post_init__(self):
        for f in fields(self):  # JSON and --set give lists; keep the dataclass hashable
            object.__setattr__(self, f.name, tuplify(getattr(self, f.name)))
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if not self.infonce_temperature > 0:
            raise ValueError(f"infonce_temperature must be positive, got {self.infonce_temperature}")
        cc = self.camera_columns
        if cc and not (
            len(cc) == 2
            and all(isinstance(c, int) for c in cc)
            and 0 <= cc[0] < cc[1] <= cc[0] + self.store_range_size[1]
        ):
            raise ValueError(
                f"camera_columns must be () or (c0, c1) with 0 <= c0 < c1 <= c0 + "
                f"{self.store_range_size[1]}, got {cc!r}"
            )
        if self.head_grid not in HEAD_GRIDS:
            raise ConfigError(f"head_grid must be one of {', '.join(map(repr, HEAD_GRIDS))}, got {self.head_grid!r}")
        if self.backbone not in ("vmamba", "cnn"):
            raise ConfigError(f"backbone must be 'vmamba' or 'cnn', got {self.backbone!r}")
        problems = check_bounds(self, MODEL_BOUNDS, "model.")
        if not problems:
            lo, hi = self.view_thresholds[1], self.view_thresholds[0]
            if not lo < hi:
                problems.append(f"model.view_thresholds={self.view_thresholds} must be (τs+, τs-) with τs- < τs+")
            if not self.pixel_radii[0] < self.pixel_radii[1]:
                problems.append(
                    f"model.pixel_radii={self.pixel_radii} must be (positive within, negative beyond), rising"
                )
            for name in (
                "image_size",
                "range_size",
                "store_image_size",
                "store_range_size",
                "pixel_margins",
                "pixel_radii",
                "view_margins",
                "view_thresholds",
            ):
                if len(getattr(self, name)) != 2:
                    problems.append(f"model.{name}={getattr(self, name)!r} must hold two numbers")
        raise_problems(problems)
        n = len(self.dims)
        if not (len(self.depths) == len(self.image_strides) == len(self.range_strides) == n):
            raise ValueError("dims, depths, image_strides and range_strides need one entry per stage")
        width_stride = 1
        for _, sw in self.range_strides:
            width_stride *= sw
        if self.range_size[1] % width_stride:
            raise ValueError(
                f"range width {self.range_size[1]} is not divisible by the width strides' product {width_stride}"
            )

    @classmethod
    def preset(cls, name: str) -> ModelConfig:
        if name == "paper":
            return cls()
        if name == "tiny":
            # Half the input size, a few channels, one block per stage: a training step with
            # batch 4 takes well under a second on 2 CPU cores (see benchmarks/bench_forward.py).
            return cls(
                name="tiny",
                image_size=(60, 300),
                range_size=(24, 450),
                dims=(16, 32, 48, 64),
                depths=(1, 1, 1, 1),
                image_strides=((4, 4), (2, 2), (2, 2), (2, 2)),
                range_strides=((2, 5), (2, 3), (2, 1), (3, 1)),
                d_fuse=16,
                d_f=32,
                clusters=16,
                d_g=64,
                mlp_hidden=128,
                geo_channels=16,
                geo_bins=4,
                # The head at the stem grid (90 of 450 range columns): the training step skips the
                # final upsampling and runs xNetVLAD on 1/16 of the pixels (docs/paper-notes.md §17).
                head_grid="stem",
            )
        raise ValueError(f"unknown model preset {name!r}; choose 'tiny' or 'paper'")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown model settings {sorted(unknown)}")
        return cls(**d)

    @property
    def head_width(self) -> int:
        """Columns of the range map xNetVLAD runs on: the input width, or the stem grid's (`head_grid`).

        liploc has no xNetVLAD and ignores the setting."""
        w = self.range_size[1]
        return w if self.head_grid == "pixel" or self.method != "xmodal" else w // self.range_strides[0][1]

    def view_geometry(self, view_width: int, view_stride: int, grid: str = "input") -> tuple[int, int]:
        """(L, Δ) in store columns -> in this preset's range columns (``grid="input"``) or in the
        columns xNetVLAD runs on (``grid="head"``, `head_width`). Both must stay whole on both
        grids, so one check here also refuses views the head could not place."""
        if grid not in ("input", "head"):
            raise ValueError(f"grid must be 'input' or 'head', got {grid!r}")
        ws = self.store_range_size[1]
        w, wh = self.range_size[1], self.head_width
        if (view_width * w) % ws or (view_stride * w) % ws:
            raise ValueError(f"views ({view_width}, {view_stride}) of a {ws}-wide store do not scale to width {w}")
        if (view_width * wh) % ws or (view_stride * wh) % ws:
            unit = ws // math.gcd(ws, wh)
            raise ValueError(
                f"views ({view_width}, {view_stride}) of a {ws}-wide store do not map to whole columns of the "
                f"{wh}-column stem grid (model.head_grid=stem): L and Δ must be multiples of {unit} stored columns"
            )
        n = w if grid == "input" else wh
        return view_width * n // ws, view_stride * n // ws


#: The valid range of the numeric ModelConfig settings (tuples: every element).
MODEL_BOUNDS: dict[str, Bound] = {
    "image_size": at_least(1, "pixels"),
    "range_size": at_least(1, "pixels"),
    "store_image_size": at_least(1, "pixels"),
    "store_range_size": at_least(1, "pixels"),
    "range_scale": positive("metres"),
    "dims": at_least(1),
    "depths": at_least(1),
    "image_strides": at_least(1),
    "range_strides": at_least(1),
    "d_state": at_least(1),
    "ssm_ratio": positive(),
    "mlp_ratio": positive(),
    "d_fuse": at_least(1),
    "d_f": at_least(1),
    "clusters": at_least(1),
    "d_g": at_least(1),
    "mlp_hidden": at_least(1),
    "geo_channels": at_least(1),
    "geo_kernel": at_least(1),
    "geo_layers": at_least(1),
    "geo_bins": at_least(1),
    "loss_scale": positive("λ of Eq. 10"),
    "pixel_margins": non_negative(),
    "pixel_radii": non_negative("store image pixels"),
    "view_margins": non_negative(),
    "view_thresholds": Bound(0, 1, note="τs+, τs-"),
    "batch_negative_distance": positive("metres"),
}
