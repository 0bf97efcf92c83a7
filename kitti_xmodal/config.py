"""Typed settings for preprocessing, in one place.

Every store records the resolved `PrepConfig` (``PrepConfig.to_dict()``) in its attributes, so a
store always says how it was made, and a rerun with other settings can be refused.
Defaults follow ``paper-notes.md`` (settings table and points 2, 5, 6, 9).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields
from typing import Any, Iterable


class Settings:
    """What every typed settings dataclass offers: dict/JSON round trip and ``key=value`` overrides."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        return _from_dict(cls, d)

    def with_overrides(self, assignments: Iterable[str]):
        """Apply ``dotted.key=value`` strings such as ``range.width=1024`` or ``pair.epsilon=0.5``."""
        return apply_overrides(self, assignments)


@dataclass(frozen=True)
class RangeConfig:
    """Spherical projection of a 360° scan (SemanticKITTI convention, paper-notes point 2)."""

    height: int = 48
    width: int = 900
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0
    max_range: float = 120.0  # returns beyond this are dropped (HDL-64E reaches about 120 m)
    min_range: float = 0.5  # the vehicle's own body and sensor ghosts sit inside this radius


@dataclass(frozen=True)
class ImageConfig:
    """Crop of the raw colour image and its resize to the network input (paper-notes point 9).

    The crop keeps the lower band of the image at full width with the aspect ratio of the
    network input (5:1 by default), so resizing does not distort. It is defined relative to the
    image, because KITTI sequences differ in image size; the crop in raw pixels is recorded in
    each store.
    """

    height: int = 120
    width: int = 600
    anchor: str = "bottom"  # which band to keep: "bottom" or "center"


@dataclass(frozen=True)
class ViewConfig:
    """Circular views of the 360° range image (paper-notes point 3)."""

    width: int = 200  # L, columns per view
    stride: int = 10  # Δ stored in view_similarity (training); testing uses 30


@dataclass(frozen=True)
class PairConfig:
    """Which (image t1, cloud t2) pairs get labels (paper-notes points 5-7)."""

    max_distance: float = 20.0  # τd-: labels for every pair whose camera centres are this close
    corr_distance: float = 3.0  # τd+: pixel correspondences for pairs this close
    epsilon: float = 1.0  # ε of Eq. 8, metres
    corr_cap: int = 1024  # at most this many pixel correspondences stored per pair
    occlusion_margin: float = 0.5  # metres: depth-test slack against camera t1's own points
    occlusion_window: int = 2  # half-size in network pixels of the depth-test neighbourhood
    lidar_overlap: bool = False  # compute lidar_overlap / lidar_yaw (data_spec.md §3.6); off stores NaN (it would cost ~2x the prep time)
    overlap_epsilon: float = 1.0  # metres: range agreement of the LiDAR overlap (OverlapNet's 1 m)


@dataclass(frozen=True)
class PrepConfig(Settings):
    range: RangeConfig = field(default_factory=RangeConfig)
    image: ImageConfig = field(default_factory=ImageConfig)
    view: ViewConfig = field(default_factory=ViewConfig)
    pair: PairConfig = field(default_factory=PairConfig)
    frames_per_block: int = 64  # frame-array chunks; one work unit writes one block
    pairs_per_block: int = 4096  # pair-array chunks
    corr_pairs_per_block: int = 256  # correspondence-array chunks
    seed: int = 0  # the subsampling of correspondences above corr_cap


def _from_dict(cls, d: dict[str, Any]):
    kwargs = {}
    known = {f.name: f for f in fields(cls)}
    for key, value in d.items():
        if key not in known:
            raise ValueError(f"unknown setting {cls.__name__}.{key}")
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            kwargs[key] = _from_dict(type(default), value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def _coerce(text: str, like: Any) -> Any:
    if isinstance(like, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected a boolean, got {text!r}")
    if isinstance(like, int):
        return int(text)
    if isinstance(like, float):
        return float(text)
    if isinstance(like, (list, tuple)):
        return type(like)(json.loads(text))
    return text


def apply_overrides(cfg, assignments: Iterable[str]):
    """Return a copy of a (nested, frozen) dataclass with ``dotted.key=value`` assignments applied."""
    for item in assignments:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        path = key.strip().split(".")
        cfg = _replace_path(cfg, path, text.strip(), key)
    return cfg


def _replace_path(obj, path: list[str], text: str, full_key: str):
    name = path[0]
    if not dataclasses.is_dataclass(obj) or name not in {f.name for f in fields(obj)}:
        raise ValueError(f"unknown setting {full_key!r}")
    current = getattr(obj, name)
    if len(path) == 1:
        if dataclasses.is_dataclass(current):
            raise ValueError(f"{full_key!r} is a group of settings; set one of its fields")
        try:
            value = _coerce(text, current)
        except ValueError as exc:
            raise ValueError(f"bad value for {full_key!r}: {exc}") from None
        return dataclasses.replace(obj, **{name: value})
    return dataclasses.replace(obj, **{name: _replace_path(current, path[1:], text, full_key)})
