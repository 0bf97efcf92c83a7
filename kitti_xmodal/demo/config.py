"""`DemoConfig`: the demo's towns, training recipe and evaluation, checked by `DEMO_BOUNDS`; and
the baselines it can train next to its model (`ABLATIONS`)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..config import Bound, at_least, check_bounds, non_negative, positive, raise_problems
from ..errors import ConfigError

__all__ = ["ABLATIONS", "COMPARE_BASELINE", "DEMO_BOUNDS", "Ablation", "DemoConfig", "assignments", "lay_over"]


@dataclass(frozen=True)
class Ablation:
    """A baseline trained like the demo's model: settings (field -> value) laid over its
    ModelConfig and its TrainConfig, after the demo's own."""

    model: Mapping[str, Any] = field(default_factory=dict)
    train: Mapping[str, Any] = field(default_factory=dict)


#: "single-360": one global descriptor per cloud (a view as wide as the range image, so no
#: multi-view matching); "no-geoc": vanilla NetVLAD (no geometric compensation branch); "cnn":
#: the CNN backbone of Table VI instead of VMamba; "liploc": the single-view LIP-Loc-style
#: baseline (its cloud crop stays at the forward camera columns, so it trains without the yaw
#: roll; batch 32 of its cheap items, no splicing, no cloud memory, mirroring and colour jitter
#: in place of the yaw roll and splicing it cannot take; every other setting as for
#: the main model, the other processes' items included: its InfoNCE then spans every process's
#: batch; its StepLR period is scaled to its batch, `DemoConfig.ablation_train`).
ABLATIONS: dict[str, Ablation] = {
    "single-360": Ablation(train={"view_width": 900, "view_stride": 900}),
    "no-geoc": Ablation(model={"geo_compensation": False}),
    "cnn": Ablation(model={"backbone": "cnn"}),
    # its items are one image and one cloud crop: 32 of them cost about half a main step of 4
    # (benchmarks/bench_liploc_step.py), and InfoNCE needs the negatives; its labels need one
    # position per item, so no splicing. Without the main model's yaw rolls and splices it
    # memorised its training towns (its loss 0.003 at the end, 11.5 % R@1 on the demo's town);
    # with the augmentations it can take, mirroring and colour jitter, 26.3 % (E29).
    "liploc": Ablation(
        model={"method": "liploc"},
        train={
            "yaw_roll": False,
            "splice": 0.0,
            "batch_size": 32,
            "memory_size": 0,
            "mirror": True,
            "colour_jitter": 0.3,
        },
    ),
}
#: The baseline `compare` trains next to the main model.
COMPARE_BASELINE = "liploc"

#: Train routes (`DemoConfig.train_route`).
TRAIN_ROUTES = ("drive", "default")


# Settings measured to keep the descriptors from collapsing in a short CPU run (the paper's λ and
# margins were tuned for long GPU training): a softer circle-loss scale, the other batch items'
# far clouds as extra view negatives, and random yaw rolls of the training clouds, which take
# away the "positives face forward" shortcut. Splicing 80% of the items from two frames keeps the
# image branch from recognising whole training images; it is the one augmentation that raised
# held-out R@5 and R@10 over three training seeds on two test towns (docs/experiments.md, E8).
# With splicing, more steps help, and the weights' moving average (decay 0.995, about the last
# 200 steps) evens out how far the held-out recall swings from one checkpoint to the next. Steps
# are what the 15 minutes buy, so the paper's random far cloud t3 is not encoded
# (loss_scene=False): the other batch items' clouds, far from each image or in another town, are
# its far negatives already, and a step costs 0.22 s instead of 0.31. At equal time (2000 steps
# against 1400) that was better on both test towns for both training seeds. The store is
# preloaded: a spliced item reads two frames, 3 ms from memory against 30 ms from single-row zarr
# chunks. xNetVLAD runs on the stem grid, `tiny`'s default (docs/paper-notes.md §17): a step costs
# 0.6 of a step on input pixels, and at 2200 steps on sixteen towns it carried over as well (E20).
def _recipe_model() -> dict[str, Any]:
    return {
        "loss_scale": 8.0,
        "loss_batch_negatives": True,
        "loss_distinct_sequences": True,
        "loss_scene": False,
    }


def _recipe_train() -> dict[str, Any]:
    return {"yaw_roll": True, "splice": 0.8, "preload": True, "ema_decay": 0.995}


@dataclass(frozen=True)
class DemoConfig:
    """Frame counts, seeds, the training recipe and the evaluation of one demo run."""

    # Sixteen short towns rather than six long ones, for twice the synthesis: more towns is what
    # carried over to a town of another seed (E17, E20); one-way drives with hills (E21)
    train_towns: int = 16
    train_frames: int = 60  # per training town
    test_frames: int = 600
    train_seed: int = 11  # town i has seed train_seed + i
    # "default": the synthesiser's out-and-back route at 1 m a frame (each place twice, both ways);
    # "drive": each training town a one-way drive (`synth.routes.drive_route`) at train_step m a
    # frame, 4.7x the distinct 10 m places for the same frames (E16)
    train_route: str = "drive"
    train_step: float = 2.0
    # Degrees (standard deviation) of road grade and body roll of the training towns' cars
    # (`synth.routes.with_attitude`); 0 = the synthesiser's level routes. A model trained on level
    # towns is at chance on towns along real KITTI routes and carries over to the same routes
    # levelled; with 2° it clears chance there (docs/experiments.md, E21).
    train_attitude: float = 2.0
    # The share of the training towns that get it, spread evenly (0.5: every second town, from the
    # second); the others stay level.
    train_attitude_share: float = 1.0
    test_seed: int = 29  # another town: other buildings, colours, lighting
    # Degrees of road grade and body roll of the held-out route (`synth.routes.with_attitude`, with
    # the test seed); 0 = level. The training towns' 2°, so that the test town drives like them
    # and like a real drive (E21).
    test_attitude: float = 2.0
    preset: str = "tiny"
    # The 15 minutes must hold on the slower of the two 2-core machines measured (an AMD EPYC takes
    # about 1.5x an Intel Xeon's CPU time for the same steps). A step on the stem grid costs 0.6 of
    # one on input pixels, so 3300 steps cost about what 2000 did; from 1100 to 3300 steps the
    # mean R@1 on two held-out towns rose from 15-19 % to 30-34 % (docs/experiments.md, E20).
    steps: int = 3300
    batch_size: int = 4  # items a step in each training process
    # Training processes, one torch thread each, averaging their gradients (DDP over gloo;
    # `train.processes`): on 2 cores they see 1.5x the items a second of one process on two
    # threads and twice the items a step, which carried over better on every held-out town for
    # the same steps (docs/experiments.md, E22). 1 = one process on all threads.
    train_processes: int = 2
    # With several training processes, each process's view term also meets the clouds the other
    # processes encoded in the same step, with their gradients (`train.peer_negatives`): an image
    # then meets the step's 7 other places instead of its own batch's 3. Over three training seeds
    # that raised mean R@1 on both test towns (A +3.4, B +4.2 points) and over six towns by 3.1
    # (docs/experiments.md, E25, E28). The single-view baseline's InfoNCE then spans every
    # process's batch, as CLIP's does across devices. One training process has no peers: off.
    peer_negatives: bool = True
    lr: float = 3e-4  # 3x the paper's: a few hundred steps instead of tens of epochs (1e-3 collapsed fastest)
    # ModelConfig and TrainConfig fields laid over the preset and the training settings above
    # (`_recipe_model`, `_recipe_train`: why these)
    model_overrides: Mapping[str, Any] = field(default_factory=_recipe_model)
    train_overrides: Mapping[str, Any] = field(default_factory=_recipe_train)
    n_s: int = 256
    eval_batch: int = 16
    view_stride: int = 30
    seed: int = 0
    workers: int = 2  # processes for xmodal-synth and the xmodal-prep pool (same output for any count)
    threshold: float = 10.0
    # Baselines of the paper's Tables IV-VI, each trained like the main model and evaluated in
    # the same table (each costs one more training run): any of ABLATIONS.
    ablations: tuple = ()
    # Train the single-view baseline too and report the paper's Table II (with and without random yaw).
    compare: bool = False

    def __post_init__(self):
        # plain dicts: what to_dict copies and JSON writes, whatever Mapping was given
        object.__setattr__(self, "model_overrides", dict(self.model_overrides))
        object.__setattr__(self, "train_overrides", dict(self.train_overrides))
        object.__setattr__(self, "ablations", tuple(self.ablations))
        problems = check_bounds(self, DEMO_BOUNDS)
        if not problems:  # the relations below assume every single value is in range
            if self.test_seed in self.train_seeds:
                problems.append(
                    f"test_seed {self.test_seed} is also a training town's seed: the test town would not be held out"
                )
            unknown = set(self.ablations) - set(ABLATIONS)
            if unknown:
                problems.append(f"unknown ablation(s) {sorted(unknown)}; choose from {sorted(ABLATIONS)}")
        raise_problems(problems)

    @property
    def extra_runs(self) -> tuple[str, ...]:
        """The ablations, and the baseline of `compare`, each trained once (in this order)."""
        runs = tuple(self.ablations)
        return runs + (COMPARE_BASELINE,) if self.compare and COMPARE_BASELINE not in runs else runs

    @property
    def train_seeds(self) -> list[int]:
        return [self.train_seed + i for i in range(self.train_towns)]

    @property
    def train_attitudes(self) -> list[float]:
        """Each training town's attitude in degrees: train_attitude for a share
        train_attitude_share of them, spread evenly over the towns, 0 (level) for the others."""
        share = self.train_attitude_share
        return [
            self.train_attitude if int((i + 1) * share + 1e-9) > int(i * share + 1e-9) else 0.0
            for i in range(self.train_towns)
        ]

    @property
    def train_seqs(self) -> list[str]:
        return [f"{i:02d}" for i in range(self.train_towns)]

    @property
    def test_seq(self) -> str:
        """The number after the training towns', so that no two towns share a sequence name."""
        return f"{self.train_towns:02d}"

    def towns_text(self) -> str:
        seqs, seeds = self.train_seqs, self.train_seeds
        if len(seqs) == 1:
            return f"sequence {seqs[0]}, seed {seeds[0]}"
        return f"sequences {seqs[0]}-{seqs[-1]}, seeds {seeds[0]}-{seeds[-1]}"

    @classmethod
    def quick(cls) -> DemoConfig:
        """A smoke run (tests): tiny towns, a handful of steps; the numbers mean nothing."""
        # 64 frames: the shortest default route with clouds more than 20 m apart (the far negatives).
        return cls(
            train_towns=2,
            train_frames=64,
            test_frames=30,
            steps=4,
            batch_size=2,
            train_processes=1,
            n_s=64,
            eval_batch=8,
            workers=1,
        )

    def batch_text(self) -> str:
        """The items of a step, as the report and the progress say them ("2 x 4", or "4")."""
        return f"{self.train_processes} x {self.batch_size}" if self.train_processes > 1 else f"{self.batch_size}"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def _train_base(self) -> dict[str, Any]:
        """The TrainConfig fields this config sets by name (the steps come apart, last)."""
        return {
            "batch_size": self.batch_size,
            "lr": self.lr,
            "n_s": self.n_s,
            "seed": self.seed,
            "ckpt_every": max(1, self.steps),
            "peer_negatives": self.peers_on,
        }

    @property
    def peers_on(self) -> bool:
        """Whether the runs train with the other processes' items (``peer_negatives``, which one
        process cannot have)."""
        return self.peer_negatives and self.train_processes > 1

    def train_arguments(self, ablation: str | None = None) -> tuple[str, list[str], int]:
        """(preset, --set assignments, --steps) of the training run: what `xmodal-train` would be
        given to train what `train_configs` resolves. With ``ablation`` (one of ABLATIONS), its
        settings come last."""
        sets = [f"model.{a}" for a in assignments(self.model_overrides)]
        sets += [f"train.{a}" for a in assignments({**self._train_base(), **self.train_overrides})]
        if ablation is not None:
            sets += [f"model.{a}" for a in assignments(ABLATIONS[ablation].model)]
            sets += [f"train.{a}" for a in assignments(self.ablation_train(ABLATIONS[ablation]))]
        return self.preset, sets, self.steps

    def ablation_train(self, extra: Ablation) -> dict[str, Any]:
        """``extra``'s train settings; where it trains at another batch under the StepLR schedule,
        also its lr period scaled by the batch's ratio, so that its lr falls at the same steps as
        the main model's: an epoch of batch 32 is an eighth of the steps of one of batch 4, and
        the lr would otherwise be 0.8^44 of its start by the demo's last step instead of 0.8^5."""
        from ..train.config import TrainConfig

        train = dict(extra.train)
        base = {**dataclasses.asdict(TrainConfig()), **self._train_base(), **self.train_overrides}
        batch = train.get("batch_size", base["batch_size"])
        if batch != base["batch_size"] and base["lr_schedule"] == "step" and "lr_step_epochs" not in train:
            train["lr_step_epochs"] = max(1, round(base["lr_step_epochs"] * batch / base["batch_size"]))
        return train

    def train_configs(self, ablation: str | None = None):
        """(ModelConfig, TrainConfig) of the training run (with ``ablation``'s settings laid over
        it): the preset and ``TrainConfig()``'s defaults with the demo's fields laid over them."""
        from ..model.config import ModelConfig
        from ..train.config import TrainConfig

        extra = ABLATIONS[ablation] if ablation is not None else Ablation()
        model = {**self.model_overrides, **extra.model}
        train = {**self._train_base(), **self.train_overrides, **self.ablation_train(extra), "steps": self.steps}
        model_cfg = lay_over(ModelConfig.preset(self.preset), model, "model")
        train_cfg = lay_over(TrainConfig(), train, "train")
        return model_cfg, train_cfg

    def eval_config(self):
        """The evaluation settings: the test stride, random yaw on, this seed, batch and threshold."""
        from ..eval.config import EvalConfig

        return EvalConfig(
            view_stride=self.view_stride,
            random_yaw=True,
            seed=self.seed,
            batch=self.eval_batch,
            threshold=self.threshold,
        )


#: The valid range of every DemoConfig setting, checked when a config is made.
DEMO_BOUNDS: dict[str, Bound] = {
    "train_towns": at_least(1, "one seed each"),
    "train_frames": at_least(1, "frames per training town"),
    "test_frames": at_least(8, "the held-out route's shortest"),
    "train_seed": non_negative(integer=True),
    "train_route": Bound(choices=TRAIN_ROUTES),
    "train_step": positive("metres a frame of a one-way drive"),
    "train_attitude": Bound(0, 10, note="degrees of grade and roll; 0 = level"),
    "train_attitude_share": Bound(0, 1, note="share of the training towns with train_attitude"),
    "test_seed": non_negative(integer=True),
    "test_attitude": Bound(0, 10, note="degrees of grade and roll; 0 = level"),
    "steps": at_least(1),
    "batch_size": at_least(1),
    "train_processes": at_least(1, "processes, one torch thread each"),
    "lr": positive(),
    "n_s": at_least(1, "correspondences per item"),
    "eval_batch": at_least(1),
    "view_stride": at_least(1, "test view stride, stored columns"),
    "seed": non_negative(integer=True),
    "workers": at_least(1, "processes"),
    "threshold": positive("metres"),
    "compare": Bound(choices=(True, False)),
    "peer_negatives": Bound(choices=(True, False)),
}


def lay_over(cfg, settings: Mapping[str, Any], group: str):
    """``cfg`` (a frozen settings dataclass) with ``settings`` (field -> value) laid over it,
    checked once as a whole. An integer given for a float setting becomes a float, as ``--set``
    makes it, so that the resolved config and its JSON are the same either way."""
    current = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    unknown = sorted(set(settings) - set(current))
    if unknown:
        raise ConfigError(f"unknown {group} setting(s) {unknown}")
    values = {
        k: float(v) if isinstance(current[k], float) and isinstance(v, int) and not isinstance(v, bool) else v
        for k, v in settings.items()
    }
    return dataclasses.replace(cfg, **values)


def assignments(settings: Mapping[str, Any]) -> list[str]:
    """``KEY=VALUE`` strings of ``settings``, as ``--set`` reads them back."""
    return [f"{k}={_text(v)}" for k, v in settings.items()]


def _text(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() else repr(v)
    if isinstance(v, (tuple, list)):
        return json.dumps(v)
    return str(v)
