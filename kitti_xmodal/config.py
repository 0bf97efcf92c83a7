"""Typed settings for preprocessing, in one place.

Every store records the resolved `PrepConfig` (``PrepConfig.to_dict()``) in its attributes, so a
store always says how it was made, and a rerun with other settings can be refused.
Defaults follow ``docs/paper-notes.md`` (settings table and points 2, 5, 6, 9).
"""

from __future__ import annotations

import contextvars
import dataclasses
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

from .errors import ConfigError


class Settings:
    """What every typed settings dataclass offers: dict/JSON round trip and ``key=value`` overrides."""

    # Declared for the type checker: every subclass is a dataclass (see `dataclasses.asdict`).
    __dataclass_fields__: ClassVar[dict[str, Any]]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        return _from_dict(cls, d)

    def with_overrides(self, assignments: Iterable[str]):
        """Apply ``dotted.key=value`` strings such as ``range.width=1024`` or ``pair.epsilon=0.5``.

        The result is validated once all are applied (an intermediate state, say a new width
        before its new stride, may be inconsistent), so a bad value is refused here, by name.
        """
        out = apply_overrides(self, assignments)
        validate = getattr(out, "validate", None)
        if validate is not None:
            validate()
        return out


# ------------------------------------------------------------------------------ valid ranges
@dataclass(frozen=True)
class Bound:
    """The valid range of one numeric setting (or of each element of a tuple setting)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False  # lo itself excluded
    hi_open: bool = False
    integer: bool = False
    choices: tuple | None = None
    note: str = ""

    def ok(self, v: Any) -> bool:
        if self.choices is not None:
            return v in self.choices
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return False
        if self.integer and not float(v).is_integer():
            return False
        if not math.isfinite(v):
            return False
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        if self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi):
            return False
        return True

    def text(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        kind = "an integer" if self.integer else "a number"
        if self.lo is not None and self.hi is not None:
            return f"{kind} in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        if self.lo is not None:
            return f"{kind} {'>' if self.lo_open else '>='} {self.lo:g}"
        if self.hi is not None:
            return f"{kind} {'<' if self.hi_open else '<='} {self.hi:g}"
        return kind


def positive(note: str = "") -> Bound:
    return Bound(0, lo_open=True, note=note)


def at_least(n: int, note: str = "") -> Bound:
    return Bound(n, integer=True, note=note)


def non_negative(note: str = "", integer: bool = False) -> Bound:
    return Bound(0, integer=integer, note=note)


def check_bounds(obj: Any, rules: dict[str, Bound], prefix: str = "") -> list[str]:
    """Problems of ``obj``'s settings against ``rules`` (dotted key -> Bound), one line each.

    A tuple setting is checked element by element.
    """
    problems = []
    for key, bound in rules.items():
        value = obj
        for part in key.split("."):
            value = getattr(value, part)
        values = value if isinstance(value, (tuple, list)) and bound.choices is None else (value,)
        flat: list[Any] = []
        for v in values:  # nested tuples such as strides ((4, 2), ...)
            flat.extend(v if isinstance(v, (tuple, list)) else (v,))
        if not flat or not all(bound.ok(v) for v in flat):
            note = f" ({bound.note})" if bound.note else ""
            problems.append(f"{prefix}{key}={value!r} must be {bound.text()}{note}")
    return problems


def raise_problems(problems: list[str]) -> None:
    if problems:
        raise ConfigError("invalid settings: " + "; ".join(problems))


@dataclass(frozen=True)
class RangeConfig:
    """Spherical projection of a 360° scan (SemanticKITTI convention, docs/paper-notes.md §2)."""

    height: int = 48
    width: int = 900
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0
    max_range: float = 120.0  # returns beyond this are dropped (HDL-64E reaches about 120 m)
    min_range: float = 0.5  # the vehicle's own body and sensor ghosts sit inside this radius


@dataclass(frozen=True)
class ImageConfig:
    """Crop of the raw colour image and its resize to the network input (docs/paper-notes.md §9).

    The crop keeps the lower band of the image at full width with the aspect ratio of the
    network input (5:1 by default), so resizing does not distort. It is defined relative to the
    image, because KITTI sequences differ in image size; the crop in raw pixels is recorded in
    each store. A KITTI-360 drive is cut narrower, to KITTI camera 2's field
    (`KITTI_CAMERA2_FIELD_DEG`), at the same aspect, in the band that looks as high above the
    LiDAR's level as KITTI's (`KITTI_CAMERA2_TOP_ELEVATION_DEG`).
    """

    height: int = 120
    width: int = 600
    anchor: str = "bottom"  # which band to keep: "bottom" or "center"


#: The horizontal field of view of KITTI odometry camera 2, degrees: from the left edge of pixel 0
#: to the right edge of pixel 1240 on the principal row, with sequence 00's ``calib.txt`` (P2: fx =
#: 718.856 px, cx = 607.1928 px; 1241 px wide), 81.59°. A KITTI store's network image spans it
#: (the full-width crop), and L = 200 of 900 range columns (80°) is the paper's view of it.
#: KITTI-360's camera 0 spans 103.7°: its network image is cut to this field instead
#: (`kitti_xmodal.readers.kitti360.Kitti360Sequence.network_crop`, data_spec.md §3.1), so that a
#: model trained on KITTI sees objects at the scale it learned and the camera spans the same columns.
KITTI_CAMERA2_FIELD_DEG = math.degrees(
    math.atan((607.1928 + 0.5) / 718.856) + math.atan((1241 - 0.5 - 607.1928) / 718.856)
)

#: How far above the LiDAR's horizontal plane the top edge of KITTI's network image looks, degrees:
#: the band's top row 128 of 376 (the bottom band of 248 rows, edge at v = 127.5) lies
#: atan((cy - 127.5) / fy) above camera 2's axis (sequence 00's P2: cy = 185.2157 px, fy = 718.856
#: px), and that axis points 0.41° below the LiDAR's level (the z component of the axis in the
#: LiDAR frame is -0.0072069, from the same calib.txt's Tr): 4.18°. KITTI-360's camera 0 is
#: pitched 4.8° down against its Velodyne, so a bottom band would show the street from 0.6°
#: above the level instead, everything about 21 network rows higher than a KITTI-trained model saw;
#: its band is placed so that its top edge looks this high instead (data_spec.md §3.1).
KITTI_CAMERA2_TOP_ELEVATION_DEG = math.degrees(math.atan((185.2157 - 127.5) / 718.856) - math.asin(0.0072069))


@dataclass(frozen=True)
class ViewConfig:
    """Circular views of the 360° range image (docs/paper-notes.md §3)."""

    width: int = 200  # L, columns per view
    stride: int = 10  # Δ stored in view_similarity (training); testing uses 30


@dataclass(frozen=True)
class PairConfig:
    """Which (image t1, cloud t2) pairs get labels (docs/paper-notes.md §5-§7)."""

    max_distance: float = 20.0  # τd-: labels for every pair whose camera centres are this close
    corr_distance: float = 3.0  # τd+: pixel correspondences for pairs this close
    epsilon: float = 1.0  # ε of Eq. 8, metres
    corr_cap: int = 1024  # at most this many pixel correspondences stored per pair
    occlusion_margin: float = 0.5  # metres: depth-test slack against camera t1's own points
    occlusion_window: int = 2  # half-size in network pixels of the depth-test neighbourhood
    # Points outside the LiDAR's vertical field of view: "sensor" = not in the range image, not
    # in P'_t, never visible (what the sensor saw); "clip" = clipped into the border rows on both
    # sides of Eq. 8 (SemanticKITTI's projection, the paper read literally). data_spec.md §3.2.
    fov_rule: str = "sensor"
    lidar_overlap: bool = (
        False  # compute lidar_overlap / lidar_yaw (data_spec.md §3.6); off stores NaN (it would cost ~2x the prep time)
    )
    overlap_epsilon: float = 1.0  # metres: range agreement of the LiDAR overlap (OverlapNet's 1 m)


#: The values of `PairConfig.fov_rule`.
FOV_RULES = ("sensor", "clip")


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

    def __post_init__(self):
        if not _OVERRIDING.get():
            self.validate()

    def validate(self) -> None:
        """Refuse a setting outside its range (`PREP_BOUNDS`) or inconsistent with another."""
        raise_problems(prep_problems(self))

    def with_overrides(self, assignments: Iterable[str]) -> PrepConfig:
        """`Settings.with_overrides`, checked once all are applied: settings that only make sense
        together (a new width and its new stride) are inconsistent one at a time."""
        token = _OVERRIDING.set(True)
        try:
            out = apply_overrides(self, assignments)
        finally:
            _OVERRIDING.reset(token)
        out.validate()
        return out


#: True while `PrepConfig.with_overrides` builds its intermediate configs, which it checks once
#: at the end instead.
_OVERRIDING: contextvars.ContextVar[bool] = contextvars.ContextVar("prep_config_overriding", default=False)


#: The valid range of every PrepConfig setting, checked when a config is made (data_spec.md §5).
PREP_BOUNDS: dict[str, Bound] = {
    "range.height": at_least(1, "rows of the range image"),
    "range.width": at_least(1, "columns of the range image"),
    "range.fov_up_deg": Bound(-90, 90, lo_open=True, note="degrees"),
    "range.fov_down_deg": Bound(-90, 90, hi_open=True, note="degrees"),
    "range.max_range": positive("metres"),
    "range.min_range": non_negative("metres"),
    "image.height": at_least(1, "network image rows"),
    "image.width": at_least(1, "network image columns"),
    "image.anchor": Bound(choices=("bottom", "center")),
    "view.width": at_least(1, "L, columns per view"),
    "view.stride": at_least(1, "Δ, columns"),
    "pair.max_distance": positive("τd-, metres"),
    "pair.corr_distance": positive("τd+, metres"),
    "pair.epsilon": positive("ε of Eq. 8, metres"),
    "pair.corr_cap": at_least(1, "correspondences per pair"),
    "pair.occlusion_margin": non_negative("metres"),
    "pair.occlusion_window": non_negative("network pixels", integer=True),
    "pair.lidar_overlap": Bound(choices=(True, False), note="compute lidar_overlap / lidar_yaw"),
    "pair.overlap_epsilon": positive("metres, range agreement of the LiDAR overlap"),
    "pair.fov_rule": Bound(
        choices=FOV_RULES, note="sensor: only inside the vertical field of view; clip: the paper's literal reading"
    ),
    "frames_per_block": at_least(1),
    "pairs_per_block": at_least(1),
    "corr_pairs_per_block": at_least(1),
    "seed": non_negative("a seed of numpy's SeedSequence", integer=True),
}


def prep_problems(cfg: PrepConfig) -> list[str]:
    problems = check_bounds(cfg, PREP_BOUNDS)
    if problems:  # the relations below assume every single value is in range
        return problems
    r, W = cfg.range, cfg.range.width
    if not r.fov_up_deg > r.fov_down_deg:
        problems.append(f"range.fov_up_deg={r.fov_up_deg} must exceed range.fov_down_deg={r.fov_down_deg}")
    if not r.min_range < r.max_range:
        problems.append(f"range.min_range={r.min_range} must be below range.max_range={r.max_range}")
    if W % cfg.view.stride:
        problems.append(f"view.stride={cfg.view.stride} must divide range.width={W} (views tile the circle)")
    if cfg.view.width > W:
        problems.append(f"view.width={cfg.view.width} must lie in 1..range.width={W}")
    if W > 32767 or r.height > 32767:
        problems.append("range image larger than 32767 px: corr_range_rc is int16")
    if cfg.pair.corr_distance > cfg.pair.max_distance:
        problems.append(
            f"pair.corr_distance={cfg.pair.corr_distance} must not exceed pair.max_distance="
            f"{cfg.pair.max_distance} (correspondences are for mined pairs)"
        )
    return problems


def _from_dict(cls, d: dict[str, Any]):
    kwargs = {}
    known = {f.name: f for f in fields(cls)}
    for key, value in d.items():
        if key not in known:
            raise ConfigError(f"unknown setting {cls.__name__}.{key}")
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
    if isinstance(like, Mapping):  # a whole mapping at once, as a JSON object
        value = json.loads(text)
        if not isinstance(value, dict):
            raise ValueError(f"expected a JSON object, got {text!r}")
        return value
    return text


def apply_overrides(cfg, assignments: Iterable[str]):
    """Return a copy of a (nested, frozen) dataclass with ``dotted.key=value`` assignments applied."""
    for item in assignments:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        path = key.strip().split(".")
        cfg = _replace_path(cfg, path, text.strip(), key)
    return cfg


def _replace_path(obj, path: list[str], text: str, full_key: str):
    name = path[0]
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type) or name not in {f.name for f in fields(obj)}:
        raise ConfigError(f"unknown setting {full_key!r}")
    current = getattr(obj, name)
    if len(path) == 1:
        if dataclasses.is_dataclass(current):
            raise ConfigError(f"{full_key!r} is a group of settings; set one of its fields")
        try:
            value = _coerce(text, current)
        except ValueError as exc:
            raise ConfigError(f"bad value for {full_key!r}: {exc}") from None
        return dataclasses.replace(obj, **{name: value})
    return dataclasses.replace(obj, **{name: _replace_path(current, path[1:], text, full_key)})
